//! Helpers shared by the golden parity tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

/// The golden-data root (`$TRACKON_GOLDEN`, else `../shared/golden` beside
/// the repository; see `trackon_testkit`). Tests ask [`have_golden`] first.
pub fn golden_dir() -> PathBuf {
    trackon_testkit::golden_root()
}

/// Whether the golden file `rel` is present; when it is not, `trackon_testkit`
/// has printed and logged the skip (or panicked under
/// `TRACKON_REQUIRE_GOLDEN=1`) and the calling test returns:
/// `if !have_golden("tiny/internals.safetensors") { return; }`.
pub fn have_golden(rel: &str) -> bool {
    trackon_testkit::golden(rel).is_some()
}

/// A file of the tiny case that the repository holds (`testdata/tiny/`:
/// `checkpoint.pt`, `config.json`, `frames/`), byte-identical to golden.
pub fn tiny(rel: &str) -> PathBuf {
    trackon_testkit::testdata(&format!("tiny/{rel}"))
}

/// A golden tensor: shape and values as f32 (bool → 0/1, int64 → exact f64
/// kept in `ints`).
#[derive(Clone, Debug)]
pub struct G {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    pub ints: Vec<i64>,
}

/// Loads every tensor of a golden safetensors file.
pub fn load(rel: &str) -> HashMap<String, G> {
    load_path(&golden_dir().join(rel))
}

/// Loads every tensor of the safetensors file at `path`.
pub fn load_path(path: &std::path::Path) -> HashMap<String, G> {
    let bytes = std::fs::read(path).expect("read golden file");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse golden file");
    let mut m = HashMap::new();
    for (name, v) in st.tensors() {
        let raw = v.data();
        let (data, ints): (Vec<f32>, Vec<i64>) = match v.dtype() {
            safetensors::Dtype::F32 => (
                raw.chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
                vec![],
            ),
            safetensors::Dtype::I64 => {
                let i: Vec<i64> = raw
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                (i.iter().map(|&x| x as f32).collect(), i)
            }
            safetensors::Dtype::BOOL | safetensors::Dtype::U8 => (
                raw.iter().map(|&b| b as f32).collect(),
                raw.iter().map(|&b| b as i64).collect(),
            ),
            d => panic!("unsupported golden dtype {d:?} for {name}"),
        };
        m.insert(
            name,
            G {
                shape: v.shape().to_vec(),
                data,
                ints,
            },
        );
    }
    m
}

/// Asserts `got` equals `want` within `rel` of `want`'s max magnitude
/// (plus a tiny absolute floor), naming the tensor and the worst element.
pub fn assert_close(name: &str, got: &[f32], want: &[f32], rel: f32) {
    assert_eq!(
        got.len(),
        want.len(),
        "{name}: length {} vs {}",
        got.len(),
        want.len()
    );
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    let tol = rel * maxmag.max(1e-30);
    let mut worst = (0usize, 0.0f32);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let d = (g - w).abs();
        assert!(g.is_finite(), "{name}: non-finite value at {i}: {g}");
        if d > worst.1 {
            worst = (i, d);
        }
    }
    assert!(
        worst.1 <= tol,
        "{name}: max abs error {:.3e} at index {} (got {}, want {}), tolerance {:.3e} (= {rel:e} x max |want| {maxmag:.3e})",
        worst.1,
        worst.0,
        got[worst.0],
        want[worst.0],
        tol
    );
}
