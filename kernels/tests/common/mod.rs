//! Golden loader and tolerance check for the kernel parity tests: the
//! loader is the model tests' one (a single copy serves both crates), plus
//! kernel-only helpers.
#![allow(dead_code)]

#[path = "../../../model/tests/common/mod.rs"]
mod golden;

#[allow(unused_imports)]
pub use golden::{G, assert_close, golden_dir, have_golden, load};

/// Deterministic pseudo-random values in [-1, 1).
pub fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Relative error of `got` against `want`: max |diff| / max |want|, and
/// `f32::INFINITY` when any value of either side is not finite (NaN or ±inf:
/// the twin tests pre-fill outputs with NaN so that an unwritten element
/// fails every `rel_err(..) < tol` comparison). Lengths must agree.
pub fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "rel_err: lengths differ");
    if got.iter().chain(want).any(|v| !v.is_finite()) {
        return f32::INFINITY;
    }
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs())).max(1e-30);
    let d = got
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (g, w)| a.max((g - w).abs()));
    d / maxmag
}

/// Whether `a` and `b` hold the same values bit for bit (same length).
pub fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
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
