//! Where the tests of every trackon crate find their reference data.
//!
//! The golden tensors of the reference implementation live outside the
//! repository: `$TRACKON_GOLDEN` when set, else `../shared/golden` beside the
//! repository root. A test that needs a file there asks [`golden`]; when the
//! data is absent it gets `None` (and one line on stderr naming what was
//! skipped and why) and returns early. With `TRACKON_REQUIRE_GOLDEN=1` (CI)
//! absence is a failure instead, so a run can never pass by skipping.
#![forbid(unsafe_code)]

use std::path::{Path, PathBuf};

/// The repository root (the workspace directory).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("testkit lives one level below the repository root")
        .to_path_buf()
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
    None
}

/// Like [`golden`], for tests that cannot run at all without the data:
/// returns the path or panics with the reason (for fixtures built once, such
/// as a `OnceLock`, whose callers already checked with [`golden`]).
pub fn golden_or_panic(rel: &str) -> PathBuf {
    let p = golden_root().join(rel);
    assert!(p.exists(), "golden {rel} not found at {}", p.display());
    p
}
