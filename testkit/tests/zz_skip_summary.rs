//! The skip summary of a `cargo test --workspace` run: every test that
//! [`trackon_testkit::golden`] skipped in this run (same `cargo` process),
//! then one count line. The log is cleared for the next run; lines of other
//! `cargo` processes still alive are kept.

use std::path::Path;

fn main() {
    let Some(log) = trackon_testkit::skip_log() else {
        println!(
            "trackon-testkit: skip summary unavailable (not run from a cargo target directory)"
        );
        return;
    };
    let run = trackon_testkit::run_id().to_string();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let mut mine = Vec::new();
    let mut others = String::new();
    for line in text.lines() {
        let Some((id, rest)) = line.split_once('\t') else {
            continue;
        };
        if id == run {
            mine.push(rest.replace('\t', " "));
        } else if Path::new("/proc").join(id).exists() {
            others.push_str(line);
            others.push('\n');
        }
    }
    if others.is_empty() {
        let _ = std::fs::remove_file(&log);
    } else {
        let _ = std::fs::write(&log, others);
    }
    for m in &mine {
        println!("trackon-testkit: skipped (binary, test, missing golden file): {m}");
    }
    let root = trackon_testkit::golden_root();
    if mine.is_empty() {
        println!(
            "trackon-testkit: 0 tests skipped (golden data at {})",
            root.display()
        );
    } else {
        println!(
            "trackon-testkit: {} tests skipped: golden data not found at {} (set TRACKON_GOLDEN; TRACKON_REQUIRE_GOLDEN=1 makes absence a failure)",
            mine.len(),
            root.display()
        );
    }
}
