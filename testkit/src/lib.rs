//! Where the tests of every trackon crate find their reference data.
//!
//! The golden tensors of the reference implementation live outside the
//! repository: `$TRACKON_GOLDEN` when set, else `../shared/golden` beside the
//! repository root. A test that needs a file there asks [`golden`]; when the
//! data is absent it gets `None` (and one line on stderr naming what was
//! skipped and why) and returns early. With `TRACKON_REQUIRE_GOLDEN=1` (CI)
//! absence is a failure instead, so a run can never pass by skipping.
//!
//! Every skip is also appended to a log in the target directory (one line,
//! tagged with the id of the `cargo` process that ran the test binary); the
//! last test binary of `cargo test --workspace`, `testkit/tests/zz_skip_summary.rs`,
//! prints the run's skips and their count and clears the log.
//!
//! The small model and video of `testdata/tiny/` are in the repository;
//! [`testdata`] finds them without any condition.
#![forbid(unsafe_code)]

use std::io::Write;
use std::path::{Path, PathBuf};

/// The directory of the package whose test is running: `$CARGO_MANIFEST_DIR`
/// as `cargo test` sets it when it starts a test binary, else `compiled` (the
/// caller's `env!("CARGO_MANIFEST_DIR")`, for a binary started by hand).
///
/// The run-time value comes first because cargo reuses a test binary built
/// from the same sources in another checkout that shares the target
/// directory (`.ci/fresh-clone` does): the compiled-in path then names the
/// other checkout, while the run-time one names the checkout being tested.
pub fn package_dir(compiled: &str) -> PathBuf {
    match std::env::var_os("CARGO_MANIFEST_DIR") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(compiled),
    }
}

/// The repository root (the workspace directory): the parent of
/// [`package_dir`], since every workspace member sits one level below it.
pub fn repo_root() -> PathBuf {
    package_dir(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace members live one level below the repository root")
        .to_path_buf()
}

/// `testdata/<rel>` in the repository (always present: committed files).
pub fn testdata(rel: &str) -> PathBuf {
    let p = repo_root().join("testdata").join(rel);
    assert!(p.exists(), "testdata {rel} missing at {}", p.display());
    p
}

/// The golden-data root: `$TRACKON_GOLDEN`, else `<repo>/../shared/golden`
/// (whether or not it exists).
pub fn golden_root() -> PathBuf {
    match std::env::var_os("TRACKON_GOLDEN") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => repo_root().join("../shared/golden"),
    }
}

/// Whether absent golden data must fail the test (`TRACKON_REQUIRE_GOLDEN=1`).
pub fn golden_required() -> bool {
    std::env::var("TRACKON_REQUIRE_GOLDEN").is_ok_and(|v| v == "1")
}

/// The path of `rel` under the golden root if it exists. Otherwise prints
/// `trackon-testkit: skipped <test>: needs golden <rel> (…)` on stderr and
/// returns `None`, or panics when [`golden_required`].
pub fn golden(rel: &str) -> Option<PathBuf> {
    let p = golden_root().join(rel);
    if p.exists() {
        return Some(p);
    }
    let test = std::thread::current()
        .name()
        .unwrap_or("<unnamed test>")
        .to_string();
    let why = format!(
        "needs golden {rel}, not found at {} (set TRACKON_GOLDEN or place ../shared/golden beside the repository)",
        p.display()
    );
    if golden_required() {
        panic!("TRACKON_REQUIRE_GOLDEN=1 and {test} {why}");
    }
    eprintln!("trackon-testkit: skipped {test}: {why}");
    record_skip(&test, rel);
    None
}

/// The file where skips are logged: `<target>/<profile>/trackon-golden-skips.log`
/// (beside the test binary's `deps/` folder), or `None` when the running
/// executable is not in a cargo target directory.
pub fn skip_log() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let deps = exe.parent()?;
    if deps.file_name()? != "deps" {
        return None;
    }
    Some(deps.parent()?.join("trackon-golden-skips.log"))
}

/// The id of the process that started this one (`cargo` under `cargo test`):
/// one `cargo test` run's test binaries share it.
pub fn run_id() -> u32 {
    #[cfg(unix)]
    return std::os::unix::process::parent_id();
    #[cfg(not(unix))]
    return 0;
}

/// Appends `<run id>\t<binary>\t<test>\t<rel>` to [`skip_log`]. Best effort:
/// a log that cannot be written loses the line, never the test.
fn record_skip(test: &str, rel: &str) {
    let Some(log) = skip_log() else { return };
    let binary = std::env::current_exe()
        .ok()
        .and_then(|e| e.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .unwrap_or_default();
    // Test binaries are named `<name>-<hash>`; the hash says nothing to a reader.
    let binary = binary
        .rsplit_once('-')
        .map_or(binary.as_str(), |(n, _)| n)
        .to_string();
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
    {
        // One write per line: appends of this size are atomic between processes.
        let _ = f.write_all(format!("{}\t{binary}\t{test}\t{rel}\n", run_id()).as_bytes());
    }
}

/// Like [`golden`], for tests that cannot run at all without the data:
/// returns the path or panics with the reason (for fixtures built once, such
/// as a `OnceLock`, whose callers already checked with [`golden`]).
pub fn golden_or_panic(rel: &str) -> PathBuf {
    let p = golden_root().join(rel);
    assert!(p.exists(), "golden {rel} not found at {}", p.display());
    p
}

/// Asserts that the paths a hostile pickle names (its `Value::absolute_paths`)
/// are exactly `marker`, so that "the marker does not exist" really means
/// "its code did not run" (the robustness tests of the CLI and the model).
#[track_caller]
pub fn assert_names_only_the_marker(what: &str, paths: &[String], marker: &Path) {
    let m = marker.display().to_string();
    assert!(!paths.is_empty(), "{what}: the payload names no path");
    assert!(
        paths.iter().all(|p| *p == m),
        "{what}: the payload names {paths:?}, the test watches only {m}"
    );
}
