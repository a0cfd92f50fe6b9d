//! The row-wise max-pool against its per-tap scalar twin: the same bits on
//! one and two threads, for odd and even sizes down to 1×1, with NaN, −inf
//! and signed zeros among the inputs.

mod common;

use common::{rand_vec, same_bits};
use trackon_kernels::Par;
use trackon_kernels::conv::{max_pool3x3_s2_p1, max_pool3x3_s2_p1_scalar};

#[test]
fn row_wise_pool_matches_the_per_tap_pool() {
    let c = 3;
    for h in 1..=9 {
        for w in 1..=9 {
            let mut x = rand_vec(c * h * w, (h * 16 + w) as u64);
            // specials where the sizes allow: NaN, −inf, ±0 ties
            for (i, v) in [f32::NAN, f32::NEG_INFINITY, 0.0, -0.0, f32::NAN]
                .into_iter()
                .enumerate()
            {
                let at = (i * 7 + h) % x.len();
                x[at] = v;
            }
            let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
            let mut want = vec![f32::NAN; c * ho * wo];
            max_pool3x3_s2_p1_scalar(&x, c, h, w, &mut want);
            for par in [Par::Seq, Par::Rayon(2)] {
                let mut got = vec![f32::NAN; c * ho * wo];
                max_pool3x3_s2_p1(&x, c, h, w, &mut got, par);
                assert!(same_bits(&got, &want), "{h}x{w}, {par:?}");
            }
        }
    }
}

#[test]
fn row_wise_pool_matches_at_the_stem_size() {
    // Track-On's stem output at 384×512: (64, 192, 256) → (64, 96, 128)
    let (c, h, w) = (64, 192, 256);
    let x = rand_vec(c * h * w, 7);
    let mut want = vec![f32::NAN; c * 96 * 128];
    max_pool3x3_s2_p1_scalar(&x, c, h, w, &mut want);
    let mut got = vec![f32::NAN; want.len()];
    max_pool3x3_s2_p1(&x, c, h, w, &mut got, Par::Rayon(2));
    assert!(same_bits(&got, &want));
}
