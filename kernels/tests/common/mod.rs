//! Golden loader and tolerance check for the kernel parity tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

/// `../shared/golden` relative to the repository root.
pub fn golden_dir() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/golden"))
}

/// A golden tensor: shape and values as f32 (bool → 0/1, int64 also kept
/// exactly in `ints`).
#[derive(Clone, Debug)]
pub struct G {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    pub ints: Vec<i64>,
}

/// Loads every tensor of a golden safetensors file.
pub fn load(rel: &str) -> HashMap<String, G> {
    let bytes = std::fs::read(golden_dir().join(rel)).expect("read golden file");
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

/// Asserts `got` equals `want` within `rel` of `want`'s max magnitude,
/// naming the tensor and the worst element.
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
        assert!(g.is_finite(), "{name}: non-finite value at {i}: {g}");
        let d = (g - w).abs();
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

/// Relative error of `got` against `want`: max |diff| / max |want|.
pub fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs())).max(1e-30);
    let d = got
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (g, w)| a.max((g - w).abs()));
    d / maxmag
}

/// `(c, h, w)` → `(h, w, c)`.
pub fn chw_to_hwc(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut o = vec![0.0; c * h * w];
    for ch in 0..c {
        for p in 0..h * w {
            o[p * c + ch] = x[ch * h * w + p];
        }
    }
    o
}

/// `(h·w, c)` → `(c, h·w)`.
pub fn hwc_to_chw(x: &[f32], hw: usize, c: usize) -> Vec<f32> {
    let mut o = vec![0.0; c * hw];
    for p in 0..hw {
        for ch in 0..c {
            o[ch * hw + p] = x[p * c + ch];
        }
    }
    o
}
