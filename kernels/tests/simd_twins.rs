//! Every dispatched kernel against its scalar twin over awkward sizes
//! (1, 3, 7, 63, 64, 65, 1023, non-multiples of the register tile, strided
//! views), by relative error. On a machine without AVX2+FMA, or under
//! `TRACKON_FORCE_SCALAR=1`, both sides run the scalar path and the
//! comparison still checks the blocked scalar GEMM against the naive one.

mod common;

use common::{rand_vec, rel_err, same_bits};
use trackon_kernels::Par;
use trackon_kernels::activation::{
    gelu, gelu_erf_form, gelu_slice_scalar, relu, relu_scalar, silu_mul, silu_mul_scalar,
    softmax_rows, softmax_rows_scalar,
};
use trackon_kernels::gemm::{
    Act, MatMut, MatRef, gemm, gemm_blocked, gemm_blocked_avx2, gemm_faer, gemm_scalar, linear,
};
use trackon_kernels::norm::{layer_norm, layer_norm_scalar, layer_norm_to};

const SIZES: [usize; 9] = [1, 3, 7, 16, 63, 64, 65, 97, 1023];

#[test]
fn reports_isa() {
    eprintln!(
        "kernel ISA: {:?} (forced scalar: {})",
        trackon_kernels::cpu::isa(),
        trackon_kernels::cpu::forced_scalar()
    );
}

fn check_gemm(m: usize, n: usize, k: usize, trans_a: bool, trans_b: bool, beta: f32, par: Par) {
    let a = rand_vec(m * k, (m * 31 + k) as u64);
    let b = rand_vec(k * n, (k * 17 + n) as u64);
    let av = if trans_a {
        MatRef::row_major(&a, k, m).t()
    } else {
        MatRef::row_major(&a, m, k)
    };
    let bv = if trans_b {
        MatRef::row_major(&b, n, k).t()
    } else {
        MatRef::row_major(&b, k, n)
    };
    // C with a padded row stride (a strided view)
    let ldc = n + 3;
    let c0 = rand_vec(m * ldc, 7);
    let mut want = c0.clone();
    gemm_scalar(
        1.5,
        av,
        bv,
        beta,
        MatMut {
            data: &mut want,
            rows: m,
            cols: n,
            rs: ldc,
            cs: 1,
        },
    );
    let mut got = if beta == 0.0 {
        vec![f32::NAN; m * ldc]
    } else {
        c0.clone()
    };
    if beta == 0.0 {
        // padding must stay untouched even though C is not read
        for i in 0..m {
            got[i * ldc + n..(i + 1) * ldc].copy_from_slice(&c0[i * ldc + n..(i + 1) * ldc]);
        }
    }
    let c_in = got;
    // The dispatched path, the widest tile (AVX-512F where present), then
    // the AVX2 tile, which the dispatch skips on an AVX-512 CPU.
    type Gemm = fn(f32, MatRef<'_>, MatRef<'_>, f32, MatMut<'_>, Par);
    let paths: [(&str, Gemm); 3] = [
        ("gemm", gemm),
        ("gemm_blocked", gemm_blocked),
        ("gemm_blocked_avx2", gemm_blocked_avx2),
    ];
    for (name, f) in paths {
        let mut got = c_in.clone();
        f(
            1.5,
            av,
            bv,
            beta,
            MatMut {
                data: &mut got,
                rows: m,
                cols: n,
                rs: ldc,
                cs: 1,
            },
            par,
        );
        let e = rel_err(&got, &want);
        assert!(
            e < 1e-5,
            "{name} {m}x{n}x{k} ta={trans_a} tb={trans_b} beta={beta} {par:?}: rel err {e:e}"
        );
    }
}

#[test]
fn gemm_matches_scalar_awkward_shapes() {
    for &m in &SIZES[..8] {
        for &n in &[1usize, 7, 16, 17, 65] {
            for &k in &[1usize, 3, 64, 257] {
                check_gemm(m, n, k, false, true, 0.0, Par::Seq);
            }
        }
    }
    // Around the AVX-512 tile (12 × 32) and its packers (8 columns at a
    // time, depth blocks of up to 256): rows 11-13 and 25, columns 31-33,
    // depths with a packing tail (9, 257) and several depth blocks (600).
    for m in [11usize, 12, 13, 25] {
        for n in [31usize, 32, 33, 96] {
            for k in [9usize, 257, 600] {
                check_gemm(m, n, k, false, true, 0.0, Par::Seq);
            }
        }
    }
    check_gemm(37, 97, 600, false, true, 1.0, Par::Seq);
    check_gemm(37, 97, 600, true, false, -0.5, Par::Seq);
    check_gemm(1023, 65, 63, false, false, 0.0, Par::Seq);
    check_gemm(63, 1023, 7, true, false, 1.0, Par::Seq);
    check_gemm(65, 97, 300, true, true, 0.5, Par::Seq);
}

/// A column-major A (a channel-major map read as tokens, packed a depth
/// step at a time) gives the bits of the same matrix stored row-major, on
/// every tile: panels full and partial (rows around 6 and 12), one and
/// several depth blocks, 1 and 2 threads.
#[test]
fn gemm_column_major_a_keeps_the_row_major_bits() {
    type Gemm = fn(f32, MatRef<'_>, MatRef<'_>, f32, MatMut<'_>, Par);
    let paths: [(&str, Gemm); 3] = [
        ("gemm", gemm),
        ("gemm_blocked", gemm_blocked),
        ("gemm_blocked_avx2", gemm_blocked_avx2),
    ];
    for (m, n, k) in [(5, 16, 9), (13, 33, 257), (97, 40, 384), (1023, 17, 70)] {
        // (k, m) channel-major storage and its (m, k) row-major copy
        let cm = rand_vec(k * m, (m * 7 + k) as u64);
        let rm: Vec<f32> = (0..m * k).map(|x| cm[(x % k) * m + x / k]).collect();
        let b = rand_vec(k * n, 3);
        let bv = MatRef::row_major(&b, k, n);
        for (name, f) in paths {
            for par in [Par::Seq, Par::Rayon(2)] {
                let mut want = vec![0.0; m * n];
                let mut got = vec![0.0; m * n];
                let rows = MatRef::row_major(&rm, m, k);
                f(1.0, rows, bv, 0.0, MatMut::row_major(&mut want, m, n), par);
                let cols = MatRef::row_major(&cm, k, m).t();
                f(1.0, cols, bv, 0.0, MatMut::row_major(&mut got, m, n), par);
                assert!(same_bits(&got, &want), "{name} {m}x{n}x{k} {par:?}");
            }
        }
    }
}

#[test]
fn gemm_threads_match_scalar() {
    for (m, n, k) in [
        (300, 200, 70),
        (97, 1023, 65),
        (1023, 64, 128),
        (6, 4000, 100),
    ] {
        for beta in [0.0, 1.0, -0.5] {
            check_gemm(m, n, k, false, true, beta, Par::Rayon(2));
            check_gemm(m, n, k, true, false, beta, Par::Rayon(3));
        }
    }
}

#[test]
fn gemm_column_major_c_and_faer() {
    // column-major C (rs = 1) and faer on the same views
    let (m, n, k) = (65, 33, 129);
    let a = rand_vec(m * k, 1);
    let b = rand_vec(k * n, 2);
    let av = MatRef::row_major(&a, m, k);
    let bv = MatRef::row_major(&b, k, n);
    let mut want = vec![0.0; m * n];
    gemm_scalar(
        1.0,
        av,
        bv,
        0.0,
        MatMut {
            data: &mut want,
            rows: m,
            cols: n,
            rs: 1,
            cs: m,
        },
    );
    for par in [Par::Seq, Par::Rayon(2)] {
        let mut got = vec![f32::NAN; m * n];
        gemm(
            1.0,
            av,
            bv,
            0.0,
            MatMut {
                data: &mut got,
                rows: m,
                cols: n,
                rs: 1,
                cs: m,
            },
            par,
        );
        assert!(rel_err(&got, &want) < 1e-5);
        let mut gf = vec![f32::NAN; m * n];
        gemm_faer(
            1.0,
            av,
            bv,
            0.0,
            MatMut {
                data: &mut gf,
                rows: m,
                cols: n,
                rs: 1,
                cs: m,
            },
            par,
        );
        assert!(rel_err(&gf, &want) < 1e-5);
    }
}

#[test]
fn gemm_k_zero_scales_c() {
    let mut c = vec![2.0f32; 12];
    gemm(
        1.0,
        MatRef::row_major(&[], 3, 0),
        MatRef::row_major(&[], 0, 4),
        0.5,
        MatMut::row_major(&mut c, 3, 4),
        Par::Seq,
    );
    assert!(c.iter().all(|&v| v == 1.0));
    let mut c = vec![f32::NAN; 12];
    gemm(
        1.0,
        MatRef::row_major(&[], 3, 0),
        MatRef::row_major(&[], 0, 4),
        0.0,
        MatMut::row_major(&mut c, 3, 4),
        Par::Seq,
    );
    assert!(c.iter().all(|&v| v == 0.0));
}

fn linear_ref(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
) -> Vec<f32> {
    let mut y = vec![0.0; m * n];
    gemm_scalar(
        1.0,
        MatRef::row_major(x, m, k),
        MatRef::row_major(w, n, k).t(),
        0.0,
        MatMut::row_major(&mut y, m, n),
    );
    for row in y.chunks_exact_mut(n) {
        for (j, v) in row.iter_mut().enumerate() {
            if let Some(b) = bias {
                *v += b[j];
            }
            *v = match act {
                Act::None => *v,
                Act::Relu => v.max(0.0),
                Act::Gelu => trackon_kernels::activation::gelu_scalar(*v),
            };
        }
    }
    y
}

#[test]
fn linear_fused_epilogue_matches_scalar() {
    for (m, k, n) in [
        (1, 64, 64),
        (7, 33, 17),
        (65, 64, 256),
        (405, 256, 1024),
        (13, 300, 16),
        (64, 1023, 3),
        (25, 257, 33),
        (37, 600, 97),
    ] {
        let x = rand_vec(m * k, 3);
        let w = rand_vec(n * k, 4);
        let b = rand_vec(n, 5);
        for act in [Act::None, Act::Relu, Act::Gelu] {
            for bias in [None, Some(&b[..])] {
                let want = linear_ref(&x, m, k, &w, n, bias, act);
                for par in [Par::Seq, Par::Rayon(2)] {
                    let mut y = vec![f32::NAN; m * n];
                    linear(&x, m, k, &w, n, bias, act, &mut y, par);
                    let e = rel_err(&y, &want);
                    assert!(
                        e < 1e-5,
                        "linear {m}x{k}->{n} {act:?} bias={} {par:?}: {e:e}",
                        bias.is_some()
                    );
                }
            }
        }
    }
}

#[test]
fn silu_mul_matches_libm_exp() {
    // gates swept over [-100, 100] (both ends of e^x's range) plus specials,
    // each multiplying a random value; element by element within 1e-6
    // relative, or 1e-30 absolute: below g ≈ −87.3 the vector e^x's range
    // ends (e^−g = +inf, the product −0) where libm's still gives a value
    // under 1e-36
    let mut g: Vec<f32> = (-200_000..=200_000).map(|i| i as f32 * 5e-4).collect();
    g.extend([
        0.0, -0.0, 1e-30, -1e-30, 87.3, -87.3, 88.4, -88.4, 89.0, -89.0,
    ]);
    let h: Vec<f32> = rand_vec(g.len(), 77).iter().map(|v| v * 3.0).collect();
    for len in [g.len(), 1, 7, 8, 9, 1023] {
        let mut got = h[..len].to_vec();
        silu_mul(&mut got, &g[..len]);
        let mut want = h[..len].to_vec();
        silu_mul_scalar(&mut want, &g[..len]);
        for (i, (&a, &b)) in got.iter().zip(&want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-6 * b.abs() + 1e-30,
                "silu_mul(h = {}, g = {}) = {a}, libm {b}",
                h[i],
                g[i]
            );
        }
    }
}

#[test]
fn gelu_matches_libm_erf() {
    // dense sweep over [-10, 10] plus specials; erf compared through GELU:
    // |gelu_simd − gelu_libm| ≤ 1e-6·|0.5x|·max(|1 + erf|, …) is implied by
    // erf within 1e-6 relative, checked directly below.
    let mut x: Vec<f32> = (-200_000..=200_000).map(|i| i as f32 * 5e-5).collect();
    x.extend([
        0.0, -0.0, 1e-30, -1e-30, 5.9999, 6.0, 6.0001, 30.0, -30.0, 1e-8, 0.84375, 1.25, 2.857_143,
    ]);
    let mut got = x.clone();
    gelu(&mut got);
    let mut want = x.clone();
    gelu_slice_scalar(&mut want);
    for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
        // back out erf: erf = 2·gelu/x − 1 is ill-conditioned for x→0, so
        // compare gelu itself against 1e-6 of |x| (erf error scaled by 0.5·|x|)
        let tol = 1e-6 * x[i].abs() * 0.5 + 1e-37;
        assert!((g - w).abs() <= tol, "gelu({}) = {g}, libm {w}", x[i]);
    }
    for len in SIZES {
        let v = rand_vec(len, len as u64);
        let mut a = v.iter().map(|t| t * 4.0).collect::<Vec<_>>();
        let mut b = a.clone();
        gelu(&mut a);
        gelu_slice_scalar(&mut b);
        assert!(rel_err(&a, &b) < 1e-6, "gelu len {len}");
    }
    let mut n = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
    gelu(&mut n);
    assert!(n[0].is_nan() && n[1] == f32::INFINITY);
}

#[test]
fn gelu_fused_erf_is_bit_identical_to_blended() {
    // every range boundary and its neighbours, a dense sweep, every
    // exponent's extremes, the specials, and mixed-range vectors
    let mut x: Vec<f32> = (-400_000..=400_000).map(|i| i as f32 * 2.5e-5).collect();
    for b in [0.84375f32, 1.25, 1.0 / 0.35, 6.0] {
        let b = b * core::f32::consts::SQRT_2;
        let mut lo = b;
        let mut hi = b;
        for _ in 0..8 {
            x.extend([lo, hi, -lo, -hi]);
            lo = f32::from_bits(lo.to_bits() - 1);
            hi = f32::from_bits(hi.to_bits() + 1);
        }
    }
    for e in 0u32..255 {
        for m in [0u32, 1, 0x40_0000, 0x7f_ffff] {
            let v = f32::from_bits((e << 23) | m);
            x.extend([v, -v]);
        }
    }
    x.extend([
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        -0.0,
        f32::MIN_POSITIVE,
    ]);
    x.extend(rand_vec(4099, 77).iter().map(|t| t * 6.0));
    let mut fused = x.clone();
    let mut blend = x.clone();
    gelu_erf_form(&mut fused, true);
    gelu_erf_form(&mut blend, false);
    for (i, (f, b)) in fused.iter().zip(&blend).enumerate() {
        assert!(
            f.to_bits() == b.to_bits() || (f.is_nan() && b.is_nan()),
            "gelu({:e}): fused {f:e}, blended {b:e}",
            x[i]
        );
    }
}

#[test]
fn relu_matches_scalar() {
    for len in SIZES {
        let mut a = rand_vec(len, 9);
        let mut b = a.clone();
        relu(&mut a);
        relu_scalar(&mut b);
        assert_eq!(a, b);
    }
}

#[test]
fn softmax_matches_scalar() {
    for n in SIZES {
        for rows in [1usize, 3] {
            let v: Vec<f32> = rand_vec(n * rows, n as u64)
                .iter()
                .map(|t| t * 30.0)
                .collect();
            let mut a = v.clone();
            let mut b = v.clone();
            softmax_rows(&mut a, n);
            softmax_rows_scalar(&mut b, n);
            assert!(
                rel_err(&a, &b) < 1e-6,
                "softmax n={n}: {:e}",
                rel_err(&a, &b)
            );
        }
    }
    // -inf entries (masked logits)
    let mut a = vec![
        f32::NEG_INFINITY,
        1.0,
        2.0,
        f32::NEG_INFINITY,
        0.5,
        0.0,
        -1.0,
        3.0,
        1.0,
    ];
    let mut b = a.clone();
    softmax_rows(&mut a, 9);
    softmax_rows_scalar(&mut b, 9);
    assert!(rel_err(&a, &b) < 1e-6);
}

#[test]
fn layer_norm_matches_scalar() {
    for d in SIZES {
        let x: Vec<f32> = rand_vec(d * 5, d as u64)
            .iter()
            .map(|t| t * 3.0 + 1.0)
            .collect();
        let g = rand_vec(d, 11);
        let bt = rand_vec(d, 12);
        let mut a = x.clone();
        let mut b = x.clone();
        layer_norm(&mut a, d, &g, &bt, 1e-5);
        layer_norm_scalar(&mut b, d, &g, &bt, 1e-5);
        assert!(
            rel_err(&a, &b) < 1e-5,
            "layer_norm d={d}: {:e}",
            rel_err(&a, &b)
        );
        let mut c = vec![f32::NAN; x.len()];
        layer_norm_to(&x, &mut c, d, &g, &bt, 1e-5);
        assert!(rel_err(&c, &b) < 1e-5);
    }
}

use trackon_kernels::attention::{
    AttnShape, attention, attention_avx2, attention_avx512, attention_scalar,
};
use trackon_kernels::conv::{
    Conv2d, avg_pool_hwc, avg_pool_hwc_on, conv_transpose2x2_s2, conv_transpose2x2_s2_tokens,
    conv2d, conv2d_scalar, depthwise3x3_hwc,
};
use trackon_kernels::sample::{
    Level, Padding, grid_sample_hwc, grid_sample_hwc_scalar, msda_sample, msda_sample_scalar,
};

#[allow(clippy::too_many_arguments)]
fn check_attention(
    batch: usize,
    nq: usize,
    nk: usize,
    heads: usize,
    dh: usize,
    packed: bool,
    masked: bool,
    par: Par,
) {
    let d = heads * dh;
    // packed: q, k, v are column blocks of one (rows, 3d) buffer
    let (ld, q, k, v);
    if packed {
        ld = 3 * d;
        let rows = batch * nq.max(nk);
        let buf = rand_vec(rows * ld, (nq * 7 + nk) as u64);
        q = buf.clone();
        k = buf[d..].to_vec();
        v = buf[2 * d..].to_vec();
    } else {
        ld = d + 5;
        q = rand_vec(batch * nq * ld, 1);
        k = rand_vec(batch * nk * ld, 2);
        v = rand_vec(batch * nk * ld, 3);
    }
    let q: Vec<f32> = q.iter().map(|x| x * 3.0).collect();
    let mask: Vec<bool> = (0..batch * nk)
        .map(|i| masked && (i % 3 == 1 || i / nk == batch - 1))
        .collect();
    let s = AttnShape {
        batch,
        nq,
        nk,
        heads,
        dh,
        ldq: ld,
        ldk: ld,
        ldv: ld,
        ldo: d,
        scale: 1.0 / (dh as f32).sqrt(),
    };
    let mut want = vec![f32::NAN; batch * nq * d];
    attention_scalar(&q, &k, &v, masked.then_some(&mask[..]), &s, &mut want);
    let m = masked.then_some(&mask[..]);
    // the dispatched path, then each SIMD path that this CPU has
    type Path = fn(&[f32], &[f32], &[f32], Option<&[bool]>, &AttnShape, &mut [f32], Par) -> bool;
    let dispatched: Path = |q, k, v, m, s, o, p| {
        attention(q, k, v, m, s, o, p);
        true
    };
    let paths: [(&str, Path); 3] = [
        ("dispatched", dispatched),
        ("avx2", attention_avx2),
        ("avx512", attention_avx512),
    ];
    for (name, path) in paths {
        let mut got = vec![f32::NAN; batch * nq * d];
        if !path(&q, &k, &v, m, &s, &mut got, par) {
            continue;
        }
        let e = rel_err(&got, &want);
        assert!(
            e < 1e-5,
            "attention[{name}] b{batch} nq{nq} nk{nk} h{heads} dh{dh} packed={packed} \
             masked={masked}: {e:e}"
        );
        if masked {
            // the last batch is fully masked → zeros
            assert!(got[(batch - 1) * nq * d..].iter().all(|&x| x == 0.0));
        }
    }
}

#[test]
fn attention_matches_scalar() {
    for (batch, nq, nk) in [
        (1, 1, 1),
        (2, 3, 7),
        (3, 5, 63),
        (1, 7, 64),
        (2, 65, 65),
        (1, 33, 1023),
        (40, 49, 49),
        (5, 1, 7),
        // key tile of 128 plus a last 8-wide / 16-wide block, queries not a
        // multiple of the 6-query register tile
        (2, 13, 136),
        (1, 6, 129),
        (1, 12, 24),
        (2, 97, 300),
        // AVX-512 path: 32-key blocks (last 16 wide), 8-query register tiles
        (1, 63, 136),
        (1, 64, 129),
        (2, 3, 1023),
        (1, 17, 48),
    ] {
        for (heads, dh) in [
            (1, 8),
            (8, 32),
            (4, 8),
            (2, 7),
            (3, 40),
            (2, 64),
            (1, 16),
            (1, 48),
            (2, 17),
        ] {
            for masked in [false, true] {
                check_attention(batch, nq, nk, heads, dh, false, masked, Par::Seq);
            }
        }
        check_attention(batch, nq, nk, 8, 32, true, true, Par::Rayon(2));
    }
    check_attention(1, 405, 3000, 8, 32, false, false, Par::Rayon(2));
    check_attention(1, 193, 193, 6, 64, true, true, Par::Rayon(2));
}

#[test]
fn msda_matches_scalar() {
    let levels = [
        Level {
            h: 24,
            w: 32,
            start: 0,
        },
        Level {
            h: 12,
            w: 16,
            start: 768,
        },
        Level {
            h: 6,
            w: 8,
            start: 960,
        },
        Level {
            h: 3,
            w: 4,
            start: 1008,
        },
    ];
    let nv = 1020;
    for (heads, dh) in [(8, 32), (6, 16), (8, 8), (2, 7), (1, 65), (4, 64)] {
        // items per head: 16, 4 (the adapter's extractor), 3, 12 (its
        // injector), 9 and 1, so that 8-item groups start and end inside
        // heads and straddle head boundaries
        for (nl, points, nq) in [
            (4, 4, 37),
            (1, 4, 5),
            (3, 1, 1),
            (3, 4, 9),
            (3, 3, 4),
            (1, 1, 3),
        ] {
            let ld = heads * dh;
            let value = rand_vec(nv * ld, 5);
            let n = nq * heads * nl * points;
            // locations spread over [-0.2, 1.2] so some taps fall outside,
            // and a few that are not finite
            let mut loc: Vec<f32> = rand_vec(2 * n, 6).iter().map(|x| 0.5 + 0.7 * x).collect();
            for (i, v) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30]
                .into_iter()
                .enumerate()
            {
                let at = (i * 11 + 3) % loc.len();
                loc[at] = v;
            }
            let attn: Vec<f32> = rand_vec(n, 7).iter().map(|x| x.abs()).collect();
            let mut want = vec![f32::NAN; nq * ld];
            msda_sample_scalar(
                &value,
                &levels[..nl],
                heads,
                dh,
                points,
                nq,
                &loc,
                &attn,
                &mut want,
            );
            let mut got = vec![f32::NAN; nq * ld];
            msda_sample(
                &value,
                &levels[..nl],
                heads,
                dh,
                points,
                nq,
                &loc,
                &attn,
                &mut got,
            );
            let e = rel_err(&got, &want);
            assert!(
                e < 1e-6,
                "msda heads {heads} dh {dh} L{nl} P{points}: {e:e}"
            );
        }
    }
}

#[test]
fn grid_sample_matches_scalar() {
    for c in [1usize, 3, 7, 64, 65] {
        let (h, w) = (9, 13);
        let map = rand_vec(h * w * c, 8);
        let grid: Vec<f32> = rand_vec(2 * 101, 9).iter().map(|x| x * 1.3).collect();
        for pad in [Padding::Zeros, Padding::Border] {
            let mut a = vec![f32::NAN; 101 * c];
            let mut b = vec![f32::NAN; 101 * c];
            grid_sample_hwc(&map, h, w, c, &grid, pad, &mut a);
            grid_sample_hwc_scalar(&map, h, w, c, &grid, pad, &mut b);
            assert!(rel_err(&a, &b) < 1e-6);
        }
    }
}

#[test]
fn conv2d_matches_scalar() {
    let cases = [
        (3, 8, 3, 2, 1, 1, 17, 23),
        (16, 16, 3, 1, 1, 1, 13, 9),
        (5, 7, 1, 1, 0, 1, 7, 65),
        (3, 16, 14, 14, 0, 1, 28, 42),
        (6, 6, 3, 1, 1, 6, 7, 9),
        (65, 65, 3, 1, 1, 65, 3, 64),
        (8, 4, 3, 2, 1, 2, 11, 11),
        (64, 64, 3, 1, 1, 1, 24, 32),
        // stride 1 (the tap-shifted path): 5x5, no padding (the row slack),
        // many bands, one row
        (9, 12, 5, 1, 2, 1, 13, 11),
        (7, 9, 3, 1, 0, 1, 6, 8),
        (33, 70, 3, 1, 1, 1, 40, 9),
        (4, 5, 3, 1, 1, 1, 1, 6),
        // 3x3 / 1 / pad 1 with 32 or more channels (Winograd F(2x2, 3x3)):
        // odd heights and widths (a half tile), one pixel, many bands
        (48, 40, 3, 1, 1, 1, 13, 27),
        (32, 32, 3, 1, 1, 1, 1, 1),
        (40, 33, 3, 1, 1, 1, 2, 3),
        (256, 64, 3, 1, 1, 1, 9, 33),
        (32, 48, 3, 1, 1, 1, 70, 5),
    ];
    for (cin, cout, kk, stride, pad, groups, h, w) in cases {
        let cv = Conv2d {
            cin,
            cout,
            kh: kk,
            kw: kk,
            stride,
            pad,
            groups,
        };
        let (ho, wo) = cv.out_size(h, w);
        let x = rand_vec(cin * h * w, 10);
        let wt = rand_vec(cout * cin / groups * kk * kk, 11);
        let b = rand_vec(cout, 12);
        let mut want = vec![f32::NAN; cout * ho * wo];
        conv2d_scalar(&x, h, w, &cv, &wt, Some(&b), &mut want);
        for par in [Par::Seq, Par::Rayon(2)] {
            let mut got = vec![f32::NAN; cout * ho * wo];
            conv2d(&x, h, w, &cv, &wt, Some(&b), &mut got, par);
            let e = rel_err(&got, &want);
            assert!(e < 1e-5, "conv {cv:?} {h}x{w}: {e:e}");
        }
    }
}

#[test]
fn depthwise_hwc_matches_the_channel_major_scalar_twin() {
    // the ConvFFN's grids (one row, odd sizes, and more rows than threads)
    for (c, h, w) in [(5, 1, 7), (17, 6, 5), (96, 12, 16), (8, 3, 1)] {
        let x = rand_vec(h * w * c, 31); // (h·w, c)
        let wt = rand_vec(c * 9, 32); // (c, 1, 3, 3)
        let b = rand_vec(c, 33);
        let wt_t: Vec<f32> = (0..9 * c).map(|i| wt[(i % c) * 9 + i / c]).collect();
        let mut xc = vec![0.0f32; c * h * w];
        for p in 0..h * w {
            for ch in 0..c {
                xc[ch * h * w + p] = x[p * c + ch];
            }
        }
        let cv = Conv2d {
            cin: c,
            cout: c,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
            groups: c,
        };
        let mut want = vec![f32::NAN; c * h * w];
        conv2d_scalar(&xc, h, w, &cv, &wt, Some(&b), &mut want);
        for par in [Par::Seq, Par::Rayon(2)] {
            let mut got = vec![f32::NAN; h * w * c];
            depthwise3x3_hwc(&x, h, w, c, &wt_t, &b, &mut got, par);
            for p in 0..h * w {
                for ch in 0..c {
                    let (g, e) = (got[p * c + ch], want[ch * h * w + p]);
                    assert!(
                        (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                        "depthwise hwc {par:?} {c}x{h}x{w} at ({p}, {ch}): {g} vs {e}"
                    );
                }
            }
        }
    }
}

#[test]
fn conv_transpose_tokens_fused_matches_the_unfused_passes() {
    use trackon_kernels::norm::{BatchNorm, batch_norm_chw};
    // the f1 head's shape class: cout·4 and h·w past the GEMM's blocks
    for (cin, cout, h, w) in [(7, 5, 3, 9), (40, 36, 12, 17)] {
        let x = rand_vec(h * w * cin, 21); // (h·w, cin) tokens
        let wt = rand_vec(cin * cout * 4, 22);
        let b = rand_vec(cout, 23);
        let add = rand_vec(cout * 4 * h * w, 24);
        let (g, sh, m) = (rand_vec(cout, 25), rand_vec(cout, 26), rand_vec(cout, 27));
        let var: Vec<f32> = rand_vec(cout, 28).iter().map(|v| v.abs() + 0.1).collect();
        let bn = BatchNorm {
            weight: &g,
            bias: &sh,
            mean: &m,
            var: &var,
            eps: 1e-5,
        };
        // unfused: transposed map, one-thread transposed conv, sum, BatchNorm
        let mut xc = vec![0.0f32; cin * h * w];
        for p in 0..h * w {
            for c in 0..cin {
                xc[c * h * w + p] = x[p * cin + c];
            }
        }
        let mut want = vec![f32::NAN; cout * 4 * h * w];
        conv_transpose2x2_s2(&xc, cin, h, w, &wt, cout, Some(&b), &mut want);
        for (v, a) in want.iter_mut().zip(&add) {
            *v += a;
        }
        batch_norm_chw(&mut want, cout, &bn);
        for par in [Par::Seq, Par::Rayon(2)] {
            let mut got = vec![f32::NAN; cout * 4 * h * w];
            conv_transpose2x2_s2_tokens(
                &x,
                cin,
                h,
                w,
                &wt,
                cout,
                Some(&b),
                Some(&add),
                Some(&bn),
                &mut got,
                par,
            );
            for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                    "fused convT {par:?} at {i}: {g} vs {e}"
                );
            }
        }
    }
}

#[test]
fn conv_transpose_and_avg_pool_match_naive() {
    let (cin, cout, h, w) = (7, 5, 3, 9);
    let x = rand_vec(cin * h * w, 13);
    let wt = rand_vec(cin * cout * 4, 14);
    let b = rand_vec(cout, 15);
    let mut got = vec![f32::NAN; cout * 4 * h * w];
    conv_transpose2x2_s2(&x, cin, h, w, &wt, cout, Some(&b), &mut got);
    for o in 0..cout {
        for i in 0..2 * h {
            for j in 0..2 * w {
                let mut s = b[o];
                for c in 0..cin {
                    s += x[(c * h + i / 2) * w + j / 2]
                        * wt[((c * cout + o) * 2 + i % 2) * 2 + j % 2];
                }
                let g = got[(o * 2 * h + i) * 2 * w + j];
                assert!((g - s).abs() < 1e-5, "convT ({o},{i},{j}): {g} vs {s}");
            }
        }
    }
    for c in [1usize, 7, 64, 65] {
        let (h, w, k) = (13, 18, 4);
        let x = rand_vec(h * w * c, 16);
        let mut got = vec![f32::NAN; (h / k) * (w / k) * c];
        avg_pool_hwc(&x, h, w, c, k, &mut got);
        for yo in 0..h / k {
            for xo in 0..w / k {
                for ch in 0..c {
                    let mut s = 0.0;
                    for ky in 0..k {
                        for kx in 0..k {
                            s += x[((yo * k + ky) * w + xo * k + kx) * c + ch];
                        }
                    }
                    let g = got[(yo * (w / k) + xo) * c + ch];
                    assert!((g - s / 16.0).abs() < 1e-6);
                }
            }
        }
    }
}

#[test]
fn avg_pool_hwc_on_threads_gives_the_one_thread_bits() {
    // output heights that split unevenly over 2 and 3 threads, 1 row, none
    for (h, w, c, k) in [
        (13, 18, 7, 2),
        (96, 128, 65, 2),
        (96, 128, 16, 8),
        (2, 9, 3, 2),
        (1, 8, 4, 2),
        (25, 10, 64, 4),
    ] {
        let mut x = rand_vec(h * w * c, 17);
        x[0] = f32::NAN;
        x[(h * w * c) / 2] = f32::INFINITY;
        let len = (h / k) * (w / k) * c;
        let mut want = vec![f32::NAN; len];
        avg_pool_hwc(&x, h, w, c, k, &mut want);
        for par in [Par::Seq, Par::Rayon(1), Par::Rayon(2), Par::Rayon(3)] {
            let mut got = vec![-1.0f32; len];
            avg_pool_hwc_on(&x, h, w, c, k, &mut got, par);
            assert!(
                same_bits(&got, &want),
                "avg_pool_hwc_on {h}x{w}x{c}/{k} {par:?}"
            );
        }
    }
}

/// The comparison every twin test relies on must see unwritten (NaN) outputs.
mod rel_err_tests {
    use super::common::rel_err;

    #[test]
    fn rel_err_fails_on_non_finite_values() {
        assert_eq!(rel_err(&[1.0, 2.0, 3.0, 4.0], &[1.0, 2.0, 3.0, 4.0]), 0.0);
        assert!((rel_err(&[1.0, 2.0, 3.0, 4.5], &[1.0, 2.0, 3.0, 4.0]) - 0.125).abs() < 1e-7);
        // NaN where the kernel never wrote: must not compare as close.
        let nan = rel_err(&[1.0, 2.0, f32::NAN, f32::NAN], &[1.0, 2.0, 3.0, 4.0]);
        assert!(
            nan.partial_cmp(&1e-3) != Some(std::cmp::Ordering::Less),
            "NaN output compared as close: {nan}"
        );
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert!(
                rel_err(&[bad, 1.0], &[1.0, 1.0]).partial_cmp(&1e30)
                    != Some(std::cmp::Ordering::Less),
                "got {bad}"
            );
            assert!(
                rel_err(&[1.0, 1.0], &[bad, 1.0]).partial_cmp(&1e30)
                    != Some(std::cmp::Ordering::Less),
                "want {bad}"
            );
        }
    }

    #[test]
    #[should_panic(expected = "lengths differ")]
    fn rel_err_refuses_different_lengths() {
        rel_err(&[1.0], &[1.0, 2.0]);
    }
}

#[test]
fn threaded_row_bands_are_bit_identical_to_one_thread() {
    // Row bands (m > n) share one packed B (`gemm_shared_b`); their results
    // must be those of the sequential product bit for bit: bands start at
    // whole register tiles, so every element sees the same depth blocks and
    // the same tile kind. Shapes: n off the panel width, several depth
    // blocks (k > 256), several column blocks (k · n > 2^20), and the
    // linear layer with its epilogue.
    for (m, k, n) in [
        (405, 256, 256),
        (997, 300, 33),
        (1300, 1024, 1100),
        (64, 7, 5),
        (4032, 384, 384),
    ] {
        let a = rand_vec(m * k, (m + k) as u64);
        let b = rand_vec(k * n, (k + n) as u64);
        let bias = rand_vec(n, 3);
        for beta in [0.0f32, 0.5] {
            let c0 = rand_vec(m * n, 11);
            let mut seq = c0.clone();
            let mut par = c0.clone();
            gemm(
                1.25,
                MatRef::row_major(&a, m, k),
                MatRef::row_major(&b, k, n),
                beta,
                MatMut::row_major(&mut seq, m, n),
                Par::Seq,
            );
            gemm(
                1.25,
                MatRef::row_major(&a, m, k),
                MatRef::row_major(&b, k, n),
                beta,
                MatMut::row_major(&mut par, m, n),
                Par::Rayon(2),
            );
            assert!(same_bits(&seq, &par), "gemm {m}x{k}x{n} beta {beta}");
        }
        for act in [Act::None, Act::Gelu] {
            let mut seq = vec![0.0f32; m * n];
            let mut par = vec![0.0f32; m * n];
            linear(&a, m, k, &b, n, Some(&bias), act, &mut seq, Par::Seq);
            linear(&a, m, k, &b, n, Some(&bias), act, &mut par, Par::Rayon(2));
            assert!(same_bits(&seq, &par), "linear {m}x{k}x{n} {act:?}");
        }
    }
}
