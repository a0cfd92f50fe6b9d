//! The 3×3 stride-1 convolutions with 32 or more channels run by Winograd
//! F(2×2, 3×3) (`kernels/src/winograd.rs`): exact in real arithmetic, so
//! against a float64 direct convolution its float32 error must stay of the
//! order of the direct float32 sum's (`conv2d_scalar`). Post-ReLU-like
//! non-negative inputs (the SPM's and FPN's) and signed ones.

mod common;

use common::rand_vec;
use trackon_kernels::Par;
use trackon_kernels::conv::{Conv2d, conv2d, conv2d_scalar};

/// Direct 3×3 / 1 / pad 1 convolution in float64.
fn conv_f64(
    x: &[f32],
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    wt: &[f32],
    b: &[f32],
) -> Vec<f64> {
    let mut out = vec![0.0f64; cout * h * w];
    for o in 0..cout {
        for y in 0..h {
            for xo in 0..w {
                let mut acc = b[o] as f64;
                for c in 0..cin {
                    for ky in 0..3 {
                        let yi = y as isize + ky as isize - 1;
                        if yi < 0 || yi >= h as isize {
                            continue;
                        }
                        for kx in 0..3 {
                            let xi = xo as isize + kx as isize - 1;
                            if xi < 0 || xi >= w as isize {
                                continue;
                            }
                            acc += wt[((o * cin + c) * 3 + ky) * 3 + kx] as f64
                                * x[(c * h + yi as usize) * w + xi as usize] as f64;
                        }
                    }
                }
                out[(o * h + y) * w + xo] = acc;
            }
        }
    }
    out
}

/// Largest |a − exact| over the largest |exact|; NaN-safe (a NaN gives ∞).
fn err_vs(a: &[f32], exact: &[f64]) -> f64 {
    assert_eq!(a.len(), exact.len());
    let scale = exact.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let mut e = 0.0f64;
    for (&g, &x) in a.iter().zip(exact) {
        let d = (g as f64 - x).abs();
        if !d.is_finite() {
            return f64::INFINITY;
        }
        e = e.max(d);
    }
    e / scale
}

#[test]
fn winograd_error_is_of_the_direct_sums_order() {
    // (cin, cout, h, w, non-negative input)
    for (cin, cout, h, w, relu) in [
        (64, 64, 24, 32, true),
        (64, 64, 17, 9, false),
        (256, 256, 12, 16, true),
        (256, 256, 7, 11, false),
    ] {
        let cv = Conv2d {
            cin,
            cout,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
            groups: 1,
        };
        let mut x = rand_vec(cin * h * w, 41);
        if relu {
            x.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        // Kaiming-like weight scale, so that outputs stay O(1)
        let s = (2.0 / (9 * cin) as f32).sqrt();
        let wt: Vec<f32> = rand_vec(cout * cin * 9, 42).iter().map(|v| v * s).collect();
        let b = rand_vec(cout, 43);
        let exact = conv_f64(&x, h, w, cin, cout, &wt, &b);
        let mut direct = vec![f32::NAN; cout * h * w];
        conv2d_scalar(&x, h, w, &cv, &wt, Some(&b), &mut direct);
        let e_direct = err_vs(&direct, &exact);
        for par in [Par::Seq, Par::Rayon(2)] {
            let mut got = vec![f32::NAN; cout * h * w];
            conv2d(&x, h, w, &cv, &wt, Some(&b), &mut got, par);
            let e = err_vs(&got, &exact);
            eprintln!(
                "{cin}->{cout} {h}x{w} relu={relu} {par:?}: conv2d {e:.3e}, direct f32 {e_direct:.3e}"
            );
            assert!(
                e <= 4.0 * e_direct.max(f32::EPSILON as f64),
                "{cin}->{cout} {h}x{w}: error {e:e} against the direct sum's {e_direct:e}"
            );
        }
    }
}
