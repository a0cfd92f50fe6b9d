//! Weights packed once (`PackedWeight`) against the `linear` that packs
//! them per call: the same bits, for whole matrices and in-projection-style
//! row slices, on one and two threads.

mod common;

use common::{rand_vec, same_bits};
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, PackedWeight, linear, linear_prepacked};

/// `(n, k)` weights: one column block and one depth block, several depth
/// blocks, a wide hidden layer, an uneven one, and one of two column blocks.
const SHAPES: [(usize, usize); 5] = [(768, 256), (256, 1024), (1024, 256), (100, 37), (4000, 300)];

#[test]
fn unpacking_gives_back_the_weight() {
    for (s, &(n, k)) in SHAPES.iter().enumerate() {
        let w = rand_vec(n * k, 10 + s as u64);
        let p = PackedWeight::new(&w, n, k);
        assert_eq!((p.rows(), p.cols()), (n, k));
        let mut back = vec![f32::NAN; n * k];
        p.unpack_rows(0, n, &mut back);
        assert!(same_bits(&back, &w), "unpack {n}x{k}");
        let (r0, r1) = (n / 3, n / 3 + n / 4);
        let mut part = vec![f32::NAN; (r1 - r0) * k];
        p.unpack_rows(r0, r1, &mut part);
        assert!(
            same_bits(&part, &w[r0 * k..r1 * k]),
            "unpack rows {r0}..{r1} of {n}x{k}"
        );
    }
}

#[test]
fn covers_whole_and_panel_aligned_slices_only() {
    let (n, k) = (768, 256);
    let p = PackedWeight::new(&rand_vec(n * k, 3), n, k);
    for (r0, r1) in [
        (0, 768),
        (0, 256),
        (256, 512),
        (256, 768),
        (512, 768),
        (32, 100),
    ] {
        assert!(p.covers(r0, r1), "{r0}..{r1}");
    }
    for (r0, r1) in [(1, 256), (0, 0), (256, 256), (0, 769)] {
        assert!(!p.covers(r0, r1), "{r0}..{r1}");
    }
    // two column blocks: only the whole matrix
    let (n, k) = (4000, 300);
    let p = PackedWeight::new(&rand_vec(n * k, 4), n, k);
    assert!(p.covers(0, n));
    assert!(!p.covers(0, 2048));
}

#[test]
fn prepacked_linear_is_bit_identical_to_linear() {
    for (s, &(n, k)) in SHAPES.iter().enumerate() {
        let w = rand_vec(n * k, 20 + s as u64);
        let bias = rand_vec(n, 30 + s as u64);
        let p = PackedWeight::new(&w, n, k);
        let mut ranges = vec![(0, n)];
        if p.covers(32, n) {
            ranges.extend([(32, n), (32, n.min(32 + 70)), (0, n / 2 / 32 * 32 + 32)]);
        }
        // (784 rows: a chunk of 16 queries with 48 + 1 memory slots; two row
        // bands on two threads)
        for &m in &[1usize, 13, 200, 784] {
            if m > 200 && n * k > 300_000 {
                continue;
            }
            let x = rand_vec(m * k, 40 + m as u64);
            for &(r0, r1) in &ranges {
                let nn = r1 - r0;
                let wr = &w[r0 * k..r1 * k];
                for (act, with_bias) in [(Act::None, true), (Act::Relu, true), (Act::Gelu, false)] {
                    let b = with_bias.then(|| &bias[r0..r1]);
                    let mut want = vec![0.0f32; m * nn];
                    linear(&x, m, k, wr, nn, b, act, &mut want, Par::Seq);
                    for par in [Par::Seq, Par::Rayon(2)] {
                        let mut got = vec![f32::NAN; m * nn];
                        linear_prepacked(&x, m, &p, r0, r1, b, act, &mut got, par);
                        assert!(
                            same_bits(&got, &want),
                            "{m}x{k} -> rows {r0}..{r1} of {n} {act:?} bias={with_bias} {par:?}"
                        );
                    }
                }
            }
        }
    }
}

/// A per-frame operand packed into the scratch pool on one or two threads
/// (`PackedWeight::pooled`, the correlation target's path) holds the same
/// panels as the load-time packing, a clone of it too (which lands on its
/// own alignment), and gives the same products, also at the correlation's
/// shape (51 unit queries against 96 × 128 target tokens of D = 256).
#[test]
fn pooled_packing_is_the_load_time_packing() {
    let shapes = SHAPES.iter().copied().chain([(12288, 256), (17, 5)]);
    for (s, (n, k)) in shapes.enumerate() {
        let w = rand_vec(n * k, 50 + s as u64);
        let want = PackedWeight::new(&w, n, k);
        let mut want_back = vec![f32::NAN; n * k];
        want.unpack_rows(0, n, &mut want_back);
        for par in [Par::Seq, Par::Rayon(2)] {
            // the pool's recycled buffers hold the last user's values:
            // poison one of this size first, so a float the packing skips
            // would show
            drop(trackon_kernels::scratch::Buf::filled(n * k + 64, f32::NAN));
            let got = PackedWeight::pooled(&w, n, k, par);
            assert_eq!((got.rows(), got.cols()), (n, k));
            assert!(got.covers(0, n), "{n}x{k} {par:?}");
            for p in [&got, &got.clone()] {
                let mut back = vec![f32::NAN; n * k];
                p.unpack_rows(0, n, &mut back);
                assert!(same_bits(&back, &want_back), "{n}x{k} {par:?}");
                for m in [1usize, 51] {
                    let x = rand_vec(m * k, 60 + m as u64);
                    let mut a = vec![f32::NAN; m * n];
                    let mut b = vec![0.0f32; m * n];
                    linear_prepacked(&x, m, p, 0, n, None, Act::None, &mut a, Par::Seq);
                    linear(&x, m, k, &w, n, None, Act::None, &mut b, Par::Seq);
                    assert!(same_bits(&a, &b), "{m}x{k} x {n} {par:?}");
                }
            }
        }
    }
}
