//! `testdata/tiny/` holds byte copies of the golden tiny case (the quick
//! start's model and frames): when the golden data is present they must be
//! identical to it.

use trackon_testkit::{golden, testdata};

/// Every file of `testdata/tiny` that comes from the golden case.
fn copied_files() -> Vec<String> {
    let mut v = vec!["checkpoint.pt".to_string(), "config.json".to_string()];
    v.extend((0..10).map(|i| format!("frames/{i:06}.png")));
    v
}

#[test]
fn testdata_tiny_is_byte_identical_to_the_golden_case() {
    let Some(g) = golden("tiny") else { return };
    for rel in copied_files() {
        let ours = std::fs::read(testdata(&format!("tiny/{rel}"))).unwrap();
        let want = std::fs::read(g.join(&rel)).unwrap_or_else(|e| panic!("golden tiny/{rel}: {e}"));
        assert!(
            ours == want,
            "testdata/tiny/{rel} differs from golden tiny/{rel}"
        );
    }
    // Nothing else among the frames: the quick start counts them.
    let frames = std::fs::read_dir(testdata("tiny/frames")).unwrap().count();
    assert_eq!(
        frames, 10,
        "testdata/tiny/frames holds exactly the 10 golden frames"
    );
}

#[test]
fn testdata_readme_lists_a_sum_for_every_file() {
    let readme = std::fs::read_to_string(testdata("tiny/README.md")).unwrap();
    for rel in copied_files() {
        let line = readme
            .lines()
            .find(|l| l.ends_with(&format!("  {rel}")))
            .unwrap_or_else(|| panic!("testdata/tiny/README.md has no SHA-256 line for {rel}"));
        let sum = line.split_whitespace().next().unwrap();
        assert_eq!(sum.len(), 64, "{rel}: {sum} is not a SHA-256 sum");
        assert!(sum.bytes().all(|b| b.is_ascii_hexdigit()));
    }
}
