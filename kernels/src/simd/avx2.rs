//! AVX2+FMA bodies of the element-wise and row kernels, and the vector math
//! (`exp`, `erf`) they use. Every function here needs AVX2 and FMA; callers
//! dispatch through [`crate::cpu::isa`].

use core::arch::x86_64::*;

/// Horizontal sum of 8 lanes.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn hsum(v: __m256) -> f32 {
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps::<1>(v);
    let s = _mm_add_ps(lo, hi);
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps::<0b01>(s, s));
    _mm_cvtss_f32(s)
}

/// Horizontal max of 8 lanes.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn hmax(v: __m256) -> f32 {
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps::<1>(v);
    let s = _mm_max_ps(lo, hi);
    let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_max_ss(s, _mm_shuffle_ps::<0b01>(s, s));
    _mm_cvtss_f32(s)
}

/// `e^x` per lane (Cephes polynomial, about 1 ulp); `x < -87.33` gives 0,
/// `x > 88.37` gives +inf, NaN propagates.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn exp_ps(x: __m256) -> __m256 {
    let hi = _mm256_set1_ps(88.376_26);
    let lo = _mm256_set1_ps(-87.336_55);
    let xc = _mm256_max_ps(_mm256_min_ps(x, hi), lo);
    let fx = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
        xc,
        _mm256_set1_ps(core::f32::consts::LOG2_E),
    ));
    let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(0.693_359_4), xc);
    let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut y = _mm256_set1_ps(1.987_569_1e-4);
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.398_2e-3));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(8.333_452e-3));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(4.166_579_6e-2));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.666_666_5e-1));
    y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(0.5));
    let r2 = _mm256_mul_ps(r, r);
    y = _mm256_fmadd_ps(y, r2, _mm256_add_ps(r, _mm256_set1_ps(1.0)));
    // 2^fx; fx in [-126, 128)
    let n = _mm256_cvtps_epi32(fx);
    let pow2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
        n,
        _mm256_set1_epi32(127),
    )));
    let mut out = _mm256_mul_ps(y, pow2);
    // x > 88.37 → inf (pow2 overflows to inf only for n = 128)
    out = _mm256_blendv_ps(
        out,
        _mm256_set1_ps(f32::INFINITY),
        _mm256_cmp_ps::<_CMP_GT_OQ>(x, hi),
    );
    out = _mm256_blendv_ps(out, _mm256_setzero_ps(), _mm256_cmp_ps::<_CMP_LT_OQ>(x, lo));
    // NaN in → NaN out
    _mm256_blendv_ps(out, x, _mm256_cmp_ps::<_CMP_UNORD_Q>(x, x))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn poly(s: __m256, c: &[f32]) -> __m256 {
    // c[0] + s·(c[1] + s·(… c[n-1]))
    let mut acc = _mm256_set1_ps(c[c.len() - 1]);
    for &k in c[..c.len() - 1].iter().rev() {
        acc = _mm256_fmadd_ps(acc, s, _mm256_set1_ps(k));
    }
    acc
}

// The FreeBSD/musl `erff` coefficients: `PP/QQ` for |x| < 0.84375 (in x²),
// `PA/QA` for |x| < 1.25 (in |x| − 1), `RA/SA` for |x| < 1/0.35 and `RB/SB`
// up to 6 (in 1/x²); `ERX` is erf(1) rounded.
#[allow(clippy::excessive_precision)] // libm's own decimal literals
mod erf_coef {
    pub(super) const PP: [f32; 5] = [
        1.2837916613e-01,
        -3.2504209876e-01,
        -2.8481749818e-02,
        -5.7702702470e-03,
        -2.3763017452e-05,
    ];
    pub(super) const QQ: [f32; 6] = [
        1.0,
        3.9791721106e-01,
        6.5022252500e-02,
        5.0813062117e-03,
        1.3249473704e-04,
        -3.9602282413e-06,
    ];
    pub(super) const PA: [f32; 7] = [
        -2.3621185683e-03,
        4.1485610604e-01,
        -3.7220788002e-01,
        3.1834661961e-01,
        -1.1089469492e-01,
        3.5478305072e-02,
        -2.1663755178e-03,
    ];
    pub(super) const QA: [f32; 7] = [
        1.0,
        1.0642088205e-01,
        5.4039794207e-01,
        7.1828655899e-02,
        1.2617121637e-01,
        1.3637083583e-02,
        1.1984500103e-02,
    ];
    pub(super) const RA: [f32; 8] = [
        -9.8649440333e-03,
        -6.9385856390e-01,
        -1.0558626175e+01,
        -6.2375331879e+01,
        -1.6239666748e+02,
        -1.8460508728e+02,
        -8.1287437439e+01,
        -9.8143291473e+00,
    ];
    pub(super) const SA: [f32; 9] = [
        1.0,
        1.9651271820e+01,
        1.3765776062e+02,
        4.3456588745e+02,
        6.4538726807e+02,
        4.2900814819e+02,
        1.0863500214e+02,
        6.5702495575e+00,
        -6.0424413532e-02,
    ];
    pub(super) const RB: [f32; 7] = [
        -9.8649431020e-03,
        -7.9928326607e-01,
        -1.7757955551e+01,
        -1.6063638306e+02,
        -6.3756646729e+02,
        -1.0250950928e+03,
        -4.8351919556e+02,
    ];
    pub(super) const SB: [f32; 8] = [
        1.0,
        3.0338060379e+01,
        3.2579251099e+02,
        1.5367296143e+03,
        3.1998581543e+03,
        2.5530502930e+03,
        4.7452853394e+02,
        -2.2440952301e+01,
    ];
    pub(super) const ERX: f32 = 8.4506291151e-01;
}
use erf_coef::*;

/// `erf(x)` per lane: the FreeBSD/musl `erff` algorithm (same coefficients
/// and intervals) with every branch evaluated and blended; within 1e-6
/// relative of libm's `erff`.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn erf_ps_blend(x: __m256) -> __m256 {
    let sign_mask = _mm256_set1_ps(-0.0);
    let ax = _mm256_andnot_ps(sign_mask, x);
    let sign = _mm256_and_ps(sign_mask, x);
    let one = _mm256_set1_ps(1.0);
    // |x| < 0.84375: x + x·P(z)/Q(z), z = x²
    let z = _mm256_mul_ps(x, x);
    let small = _mm256_fmadd_ps(x, _mm256_div_ps(poly(z, &PP), poly(z, &QQ)), x);
    // 0.84375 ≤ |x| < 1.25: erx + P(s)/Q(s), s = |x| − 1
    let s1 = _mm256_sub_ps(ax, one);
    let mid = _mm256_add_ps(
        _mm256_set1_ps(ERX),
        _mm256_div_ps(poly(s1, &PA), poly(s1, &QA)),
    );
    // 1.25 ≤ |x| < 6: 1 − exp(−z²−0.5625)·exp((z−x)(z+x) + R/S)/x
    let s = _mm256_div_ps(one, _mm256_mul_ps(ax, ax));
    let near = _mm256_cmp_ps::<_CMP_LT_OQ>(ax, _mm256_set1_ps(1.0 / 0.35));
    let r = _mm256_blendv_ps(poly(s, &RB), poly(s, &RA), near);
    let bs = _mm256_blendv_ps(poly(s, &SB), poly(s, &SA), near);
    let zt = _mm256_castsi256_ps(_mm256_and_si256(
        _mm256_castps_si256(ax),
        _mm256_set1_epi32(0xffff_e000_u32 as i32),
    ));
    let e1 = exp_ps(_mm256_fnmadd_ps(zt, zt, _mm256_set1_ps(-0.5625)));
    let e2 = exp_ps(_mm256_fmadd_ps(
        _mm256_sub_ps(zt, ax),
        _mm256_add_ps(zt, ax),
        _mm256_div_ps(r, bs),
    ));
    let far = _mm256_sub_ps(one, _mm256_div_ps(_mm256_mul_ps(e1, e2), ax));
    let mut y = _mm256_blendv_ps(
        far,
        mid,
        _mm256_cmp_ps::<_CMP_LT_OQ>(ax, _mm256_set1_ps(1.25)),
    );
    y = _mm256_blendv_ps(y, one, _mm256_cmp_ps::<_CMP_GE_OQ>(ax, _mm256_set1_ps(6.0)));
    y = _mm256_or_ps(y, sign);
    let out = _mm256_blendv_ps(
        y,
        small,
        _mm256_cmp_ps::<_CMP_LT_OQ>(ax, _mm256_set1_ps(0.84375)),
    );
    // NaN in → NaN out
    _mm256_blendv_ps(out, x, _mm256_cmp_ps::<_CMP_UNORD_Q>(x, x))
}

/// Range tables of the fused `erf`: row `k` holds coefficient `k` of the
/// four ranges' polynomials, lanes `[|x| < 0.84375, < 1.25, < 1/0.35, ≥]`
/// (the rest zero), shorter polynomials padded with zero leading terms.
struct ErfTables {
    /// Numerators `PP, PA, RA, RB`, coefficient `k` in row `k`.
    num: [[f32; 8]; 8],
    /// Denominators `QQ, QA, SA, SB`.
    den: [[f32; 8]; 9],
}

/// Row `k` of four coefficient lists, zero past a list's end.
const fn erf_rows<const R: usize>(lists: [&[f32]; 4]) -> [[f32; 8]; R] {
    let mut out = [[0.0f32; 8]; R];
    let mut r = 0;
    while r < 4 {
        let mut k = 0;
        while k < lists[r].len() {
            out[k][r] = lists[r][k];
            k += 1;
        }
        r += 1;
    }
    out
}

static ERF_TABLES: ErfTables = ErfTables {
    num: erf_rows::<8>([&PP, &PA, &RA, &RB]),
    den: erf_rows::<9>([&QQ, &QA, &SA, &SB]),
};

/// `c[0] + t·(c[1] + …)` with lane `i`'s coefficients taken from range
/// `idx[i]` of `rows` (Horner from the highest row, as [`poly`]: a zero
/// leading term leaves the accumulator +0 until the range's own first
/// coefficient, so each lane gets [`poly`]'s exact result for its range),
/// for `N` vectors at once: their Horner chains are interleaved step by
/// step, so that one vector's FMA latency hides behind the others'.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn poly_ranged<const N: usize>(
    t: &[__m256; N],
    idx: &[__m256i; N],
    rows: &[[f32; 8]],
) -> [__m256; N] {
    let row = |k: usize| {
        // SAFETY: each row holds 8 floats.
        unsafe { _mm256_loadu_ps(rows[k].as_ptr()) }
    };
    let last = row(rows.len() - 1);
    let mut acc: [__m256; N] = core::array::from_fn(|i| _mm256_permutevar8x32_ps(last, idx[i]));
    for k in (0..rows.len() - 1).rev() {
        let r = row(k);
        for i in 0..N {
            acc[i] = _mm256_fmadd_ps(acc[i], t[i], _mm256_permutevar8x32_ps(r, idx[i]));
        }
    }
    acc
}

/// [`erf_ps_blend`], bit for bit, on `N` vectors at once, with one rational
/// function per lane instead of four: each lane's range picks its
/// polynomials' coefficients (a lane permute), so the 8 polynomials and 4
/// divisions of the blended form become 2 polynomials and 1 division, and
/// the tail's `1/x²` division and two exponentials run only when a lane is
/// in `1.25 ≤ |x| < 6`. The `N` vectors' dependency chains (≈ 150 cycles
/// of latency each with the tail) are interleaved.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn erf_ps_fused<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let sign_mask = _mm256_set1_ps(-0.0);
    let one = _mm256_set1_ps(1.0);
    let ax: [__m256; N] = core::array::from_fn(|i| _mm256_andnot_ps(sign_mask, x[i]));
    let lt = |v: &[__m256; N], b: f32| -> [__m256; N] {
        core::array::from_fn(|i| _mm256_cmp_ps::<_CMP_LT_OQ>(v[i], _mm256_set1_ps(b)))
    };
    let is_small = lt(&ax, 0.84375);
    let is_mid = lt(&ax, 1.25);
    let is_near = lt(&ax, 1.0 / 0.35);
    let below_six = lt(&ax, 6.0);
    let mut tail_bits = 0;
    for i in 0..N {
        tail_bits |= _mm256_movemask_ps(_mm256_andnot_ps(is_mid[i], below_six[i]));
    }
    let any_tail = tail_bits != 0;
    // range 3 − (small) − (mid) − (near): each true compare is −1
    let idx: [__m256i; N] = core::array::from_fn(|i| {
        _mm256_add_epi32(
            _mm256_set1_epi32(3),
            _mm256_add_epi32(
                _mm256_castps_si256(is_small[i]),
                _mm256_add_epi32(
                    _mm256_castps_si256(is_mid[i]),
                    _mm256_castps_si256(is_near[i]),
                ),
            ),
        )
    });
    let t: [__m256; N] = core::array::from_fn(|i| {
        let z = _mm256_mul_ps(x[i], x[i]);
        let s1 = _mm256_sub_ps(ax[i], one);
        // 1/x² only where a tail lane needs it (other lanes are overwritten)
        let s_tail = if any_tail {
            _mm256_div_ps(one, _mm256_mul_ps(ax[i], ax[i]))
        } else {
            s1
        };
        _mm256_blendv_ps(_mm256_blendv_ps(s_tail, s1, is_mid[i]), z, is_small[i])
    });
    let num = poly_ranged(&t, &idx, &ERF_TABLES.num);
    let den = poly_ranged(&t, &idx, &ERF_TABLES.den);
    // a loop rather than `from_fn`: a closure this large is not inlined
    let mut out = x;
    for i in 0..N {
        let q = _mm256_div_ps(num[i], den[i]);
        // |x| < 0.84375: x + x·P/Q
        let small = _mm256_fmadd_ps(x[i], q, x[i]);
        // 0.84375 ≤ |x| < 1.25: erx + P/Q
        let mid = _mm256_add_ps(_mm256_set1_ps(ERX), q);
        // 1.25 ≤ |x| < 6: 1 − exp(−z²−0.5625)·exp((z−x)(z+x) + R/S)/x
        let far = if any_tail {
            let zt = _mm256_castsi256_ps(_mm256_and_si256(
                _mm256_castps_si256(ax[i]),
                _mm256_set1_epi32(0xffff_e000_u32 as i32),
            ));
            let e1 = exp_ps(_mm256_fnmadd_ps(zt, zt, _mm256_set1_ps(-0.5625)));
            let e2 = exp_ps(_mm256_fmadd_ps(
                _mm256_sub_ps(zt, ax[i]),
                _mm256_add_ps(zt, ax[i]),
                q,
            ));
            _mm256_sub_ps(one, _mm256_div_ps(_mm256_mul_ps(e1, e2), ax[i]))
        } else {
            one
        };
        let mut y = _mm256_blendv_ps(far, mid, is_mid[i]);
        y = _mm256_blendv_ps(
            y,
            one,
            _mm256_cmp_ps::<_CMP_GE_OQ>(ax[i], _mm256_set1_ps(6.0)),
        );
        y = _mm256_or_ps(y, _mm256_and_ps(sign_mask, x[i]));
        let v = _mm256_blendv_ps(y, small, is_small[i]);
        // NaN in → NaN out
        out[i] = _mm256_blendv_ps(v, x[i], _mm256_cmp_ps::<_CMP_UNORD_Q>(x[i], x[i]));
    }
    out
}

/// Exact GELU `0.5·x·(1 + erf(x/√2))` on `N` vectors with
/// [`erf_ps_fused`].
#[inline]
#[target_feature(enable = "avx2,fma")]
fn gelu_ps_fused<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let e = erf_ps_fused::<N>(core::array::from_fn(|i| {
        _mm256_mul_ps(x[i], _mm256_set1_ps(core::f32::consts::FRAC_1_SQRT_2))
    }));
    core::array::from_fn(|i| {
        _mm256_mul_ps(
            _mm256_mul_ps(_mm256_set1_ps(0.5), x[i]),
            _mm256_add_ps(_mm256_set1_ps(1.0), e[i]),
        )
    })
}

/// Exact GELU `0.5·x·(1 + erf(x/√2))` per lane, with [`erf_ps_blend`].
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu_ps(x: __m256) -> __m256 {
    let e = erf_ps_blend(_mm256_mul_ps(
        x,
        _mm256_set1_ps(core::f32::consts::FRAC_1_SQRT_2),
    ));
    _mm256_mul_ps(
        _mm256_mul_ps(_mm256_set1_ps(0.5), x),
        _mm256_add_ps(_mm256_set1_ps(1.0), e),
    )
}

/// GELU in place over a slice, with [`erf_ps_fused`] or (`fused` false)
/// [`erf_ps_blend`].
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu(x: &mut [f32], fused: bool) {
    if fused {
        map_vectors::<2>(x, |v| gelu_ps_fused(v));
    } else {
        map_vectors::<1>(x, |v| [gelu_ps(v[0])]);
    }
}

/// `x ← f(x)` in place, `N` vectors (`8·N` floats, `N ≤ 4`) per call of
/// `f`, the tail zero-padded to a whole call (each lane's result depends on
/// its own input only).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn map_vectors<const N: usize>(x: &mut [f32], f: impl Fn([__m256; N]) -> [__m256; N]) {
    const { assert!(N >= 1 && N <= 4) };
    // SAFETY (both uses): `p` addresses 8·N floats.
    let apply = |p: *mut f32| unsafe {
        let y = f(core::array::from_fn(|i| _mm256_loadu_ps(p.add(8 * i))));
        for (i, v) in y.iter().enumerate() {
            _mm256_storeu_ps(p.add(8 * i), *v);
        }
    };
    let mut blocks = x.chunks_exact_mut(8 * N);
    for c in &mut blocks {
        apply(c.as_mut_ptr());
    }
    let rest = blocks.into_remainder();
    if !rest.is_empty() {
        let mut buf = [0.0f32; 32];
        buf[..rest.len()].copy_from_slice(rest);
        apply(buf.as_mut_ptr());
        rest.copy_from_slice(&buf[..rest.len()]);
    }
}

/// `h ← h · g / (1 + e^(−g))` (SiLU-gated product) per lane pair.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn silu_mul(h: &mut [f32], g: &[f32]) {
    let one = _mm256_set1_ps(1.0);
    let body = |hv: __m256, gv: __m256| -> __m256 {
        let e = exp_ps(_mm256_sub_ps(_mm256_setzero_ps(), gv));
        _mm256_mul_ps(hv, _mm256_div_ps(gv, _mm256_add_ps(one, e)))
    };
    let n = h.len().min(g.len());
    let (h, g) = (&mut h[..n], &g[..n]);
    let mut hc = h.chunks_exact_mut(8);
    let mut gc = g.chunks_exact(8);
    for (hh, gg) in (&mut hc).zip(&mut gc) {
        // SAFETY: hh and gg hold exactly 8 floats each.
        unsafe {
            let v = body(_mm256_loadu_ps(hh.as_ptr()), _mm256_loadu_ps(gg.as_ptr()));
            _mm256_storeu_ps(hh.as_mut_ptr(), v);
        }
    }
    let (hr, gr) = (hc.into_remainder(), gc.remainder());
    if !hr.is_empty() {
        let (mut hb, mut gb) = ([0.0f32; 8], [0.0f32; 8]);
        hb[..hr.len()].copy_from_slice(hr);
        gb[..gr.len()].copy_from_slice(gr);
        // SAFETY: hb and gb hold 8 floats each.
        unsafe {
            let v = body(_mm256_loadu_ps(hb.as_ptr()), _mm256_loadu_ps(gb.as_ptr()));
            _mm256_storeu_ps(hb.as_mut_ptr(), v);
        }
        hr.copy_from_slice(&hb[..hr.len()]);
    }
}

/// `max(x, 0)` in place.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn relu(x: &mut [f32]) {
    let z = _mm256_setzero_ps();
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        // SAFETY: c holds exactly 8 floats.
        unsafe {
            _mm256_storeu_ps(
                c.as_mut_ptr(),
                _mm256_max_ps(_mm256_loadu_ps(c.as_ptr()), z),
            )
        };
    }
    for v in chunks.into_remainder() {
        *v = v.max(0.0);
    }
}

/// Loads up to 8 floats of `x` (missing lanes = `fill`).
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn load_partial(x: &[f32], fill: f32) -> __m256 {
    let mut buf = [fill; 8];
    let n = x.len().min(8);
    buf[..n].copy_from_slice(&x[..n]);
    // SAFETY: buf holds 8 floats.
    unsafe { _mm256_loadu_ps(buf.as_ptr()) }
}

/// `y += alpha · x`.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    let n = x.len().min(y.len());
    let va = _mm256_set1_ps(alpha);
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: i + 8 ≤ n ≤ both lengths.
        unsafe {
            let p = y.as_mut_ptr().add(i);
            _mm256_storeu_ps(
                p,
                _mm256_fmadd_ps(va, _mm256_loadu_ps(x.as_ptr().add(i)), _mm256_loadu_ps(p)),
            );
        }
        i += 8;
    }
    for j in i..n {
        y[j] += alpha * x[j];
    }
}

/// `y *= alpha`.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn scale(alpha: f32, y: &mut [f32]) {
    let va = _mm256_set1_ps(alpha);
    let mut chunks = y.chunks_exact_mut(8);
    for c in &mut chunks {
        // SAFETY: c holds exactly 8 floats.
        unsafe {
            _mm256_storeu_ps(
                c.as_mut_ptr(),
                _mm256_mul_ps(va, _mm256_loadu_ps(c.as_ptr())),
            )
        };
    }
    for v in chunks.into_remainder() {
        *v *= alpha;
    }
}

/// Softmax over each row of `n` values, max-subtracted, in place.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn softmax_rows(x: &mut [f32], n: usize) {
    for row in x.chunks_exact_mut(n) {
        let mut vm = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut chunks = row.chunks_exact(8);
        for c in &mut chunks {
            vm = _mm256_max_ps(vm, load_partial(c, f32::NEG_INFINITY));
        }
        let mut m = hmax(vm);
        for &v in chunks.remainder() {
            m = m.max(v);
        }
        let vmx = _mm256_set1_ps(m);
        let mut vs = _mm256_setzero_ps();
        let mut chunks = row.chunks_exact_mut(8);
        for c in &mut chunks {
            // SAFETY: c holds exactly 8 floats.
            unsafe {
                let e = exp_ps(_mm256_sub_ps(_mm256_loadu_ps(c.as_ptr()), vmx));
                vs = _mm256_add_ps(vs, e);
                _mm256_storeu_ps(c.as_mut_ptr(), e);
            }
        }
        let rest = chunks.into_remainder();
        let mut s = 0.0;
        if !rest.is_empty() {
            let mut buf = [f32::NEG_INFINITY; 8];
            buf[..rest.len()].copy_from_slice(rest);
            // SAFETY: buf holds 8 floats.
            unsafe {
                let e = exp_ps(_mm256_sub_ps(_mm256_loadu_ps(buf.as_ptr()), vmx));
                _mm256_storeu_ps(buf.as_mut_ptr(), e);
            }
            rest.copy_from_slice(&buf[..rest.len()]);
            s = rest.iter().sum::<f32>();
        }
        s += hsum(vs);
        scale(1.0 / s, row);
    }
}

/// LayerNorm of one row of `d` values (biased variance), `x` → `out`;
/// `out` may be `x` itself (each element is read before it is written, and
/// only the final pass writes).
///
/// # Safety
/// AVX2+FMA must be available; `x` must address `d` readable floats and
/// `out` `d` writable floats (the same ones, or disjoint ones, with no other
/// live access); `gamma` and `beta` hold at least `d` values.
#[target_feature(enable = "avx2,fma")]
unsafe fn layer_norm_row(
    x: *const f32,
    out: *mut f32,
    d: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    assert!(gamma.len() >= d && beta.len() >= d);
    let mut vs = _mm256_setzero_ps();
    let mut i = 0;
    while i + 8 <= d {
        // SAFETY: i + 8 ≤ d.
        vs = _mm256_add_ps(vs, unsafe { _mm256_loadu_ps(x.add(i)) });
        i += 8;
    }
    let mut s = hsum(vs);
    for j in i..d {
        // SAFETY: j < d.
        s += unsafe { *x.add(j) };
    }
    let mean = s / d as f32;
    let vmean = _mm256_set1_ps(mean);
    let mut vv = _mm256_setzero_ps();
    i = 0;
    while i + 8 <= d {
        // SAFETY: i + 8 ≤ d.
        let c = _mm256_sub_ps(unsafe { _mm256_loadu_ps(x.add(i)) }, vmean);
        vv = _mm256_fmadd_ps(c, c, vv);
        i += 8;
    }
    let mut var = hsum(vv);
    for j in i..d {
        // SAFETY: j < d.
        let v = unsafe { *x.add(j) };
        var += (v - mean) * (v - mean);
    }
    let inv = 1.0 / libm::sqrtf(var / d as f32 + eps);
    let vinv = _mm256_set1_ps(inv);
    i = 0;
    while i + 8 <= d {
        // SAFETY: i + 8 ≤ d ≤ gamma.len(), beta.len() (asserted); lanes
        // i..i + 8 of x are loaded before the same lanes of out are stored.
        unsafe {
            let c = _mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(x.add(i)), vmean), vinv);
            let r = _mm256_fmadd_ps(
                c,
                _mm256_loadu_ps(gamma.as_ptr().add(i)),
                _mm256_loadu_ps(beta.as_ptr().add(i)),
            );
            _mm256_storeu_ps(out.add(i), r);
        }
        i += 8;
    }
    for j in i..d {
        // SAFETY: j < d; x[j] is read before out[j] is written.
        unsafe { *out.add(j) = (*x.add(j) - mean) * inv * gamma[j] + beta[j] };
    }
}

/// LayerNorm of rows of `d`, `x` → `out`.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn layer_norm_to(
    x: &[f32],
    out: &mut [f32],
    d: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    let (g, b) = (&gamma[..d], &beta[..d]);
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        // SAFETY: AVX2+FMA (this function's contract); two distinct rows of
        // d floats, `or` borrowed exclusively.
        unsafe { layer_norm_row(xr.as_ptr(), or.as_mut_ptr(), d, g, b, eps) };
    }
}

/// LayerNorm of rows of `d`, in place.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn layer_norm_inplace(x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32], eps: f32) {
    let (g, b) = (&gamma[..d], &beta[..d]);
    for row in x.chunks_exact_mut(d) {
        let p = row.as_mut_ptr();
        // SAFETY: AVX2+FMA (this function's contract); one exclusively
        // borrowed row of d floats, read and written in place.
        unsafe { layer_norm_row(p, p, d, g, b, eps) };
    }
}

/// 8×8 transpose of eight 8-float rows: lane `j` of output `i` is lane `i`
/// of input `j` (`r` holds at least 8 rows).
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn transpose8(r: &[__m256]) -> [__m256; 8] {
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// Transpose of four 8-float rows: output `q` holds lane `q` of each row
/// (`r` holds at least 4 rows).
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn transpose4x8(r: &[__m256]) -> [__m128; 8] {
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    [
        _mm256_castps256_ps128(s0),
        _mm256_castps256_ps128(s1),
        _mm256_castps256_ps128(s2),
        _mm256_castps256_ps128(s3),
        _mm256_extractf128_ps::<1>(s0),
        _mm256_extractf128_ps::<1>(s1),
        _mm256_extractf128_ps::<1>(s2),
        _mm256_extractf128_ps::<1>(s3),
    ]
}
