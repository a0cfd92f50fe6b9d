//! AVX2+FMA tiled online-softmax ("flash") attention for one (batch, head)
//! and a range of queries: keys are visited in tiles of [`KB`], each tile of
//! K transposed once to `(dh, KB)` so that 8 scores come from `dh` FMAs,
//! with a running max / sum per query. Memory is `O(nq·dh + KB·dh)`.

use super::AttnShape;
use crate::simd::avx2::{exp_ps, hmax, hsum};
use alloc::vec;
use core::arch::x86_64::*;

/// Keys per tile (K and V tiles of 128 × 32 floats stay in L1).
pub(crate) const KB: usize = 128;

/// Raw output pointer for the disjoint row/column blocks the jobs write.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(pub *mut f32);
// SAFETY: jobs receiving an OutPtr write pairwise disjoint elements (checked
// by the dispatcher: one (batch, head, query range) each, ldo ≥ heads·dh).
unsafe impl Send for OutPtr {}
// SAFETY: as above.
unsafe impl Sync for OutPtr {}

/// Attention of queries `[i0, i1)` of batch `b`, head `h`, written to
/// `out[(b·nq + i)·ldo + h·dh ..][..dh]`.
///
/// # Safety
/// AVX2 and FMA must be available; `out` must address every written element
/// (`(b·nq + i)·ldo + h·dh + dh ≤ len`) with no concurrent access to them;
/// `q`, `k`, `v` and `mask` must hold the rows `s` describes (they are
/// bounds-checked slices, so a violation panics instead).
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn head_block(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[bool]>,
    s: &AttnShape,
    b: usize,
    h: usize,
    i0: usize,
    i1: usize,
    out: OutPtr,
) {
    let dh = s.dh;
    let c0 = h * dh;
    let nqb = i1 - i0;
    let mut mx = vec![f32::NEG_INFINITY; nqb];
    let mut sum = vec![0.0f32; nqb];
    let mut acc = vec![0.0f32; nqb * dh]; // (nqb, dh) running numerators
    let mut kt = vec![0.0f32; dh * KB]; // (dh, KB) transposed K tile
    let mut bias = [0.0f32; KB]; // 0 or −inf per key of the tile
    let mut p = [0.0f32; KB];
    let vscale = _mm256_set1_ps(s.scale);
    for t0 in (0..s.nk).step_by(KB) {
        let kb = (s.nk - t0).min(KB);
        let mut live = 0usize;
        for j in 0..KB {
            let masked = j >= kb || mask.is_some_and(|m| m[b * s.nk + t0 + j]);
            bias[j] = if masked { f32::NEG_INFINITY } else { 0.0 };
            live += usize::from(!masked);
        }
        if live == 0 {
            continue;
        }
        for j in 0..kb {
            let kr = &k[(b * s.nk + t0 + j) * s.ldk + c0..][..dh];
            for (d, &x) in kr.iter().enumerate() {
                kt[d * KB + j] = x;
            }
        }
        let nv = kb.div_ceil(8); // score vectors in this tile
        for qi in 0..nqb {
            let qr = &q[(b * s.nq + i0 + qi) * s.ldq + c0..][..dh];
            // scores, 4 vectors (32 keys) at a time
            let mut tmax = f32::NEG_INFINITY;
            let mut jv = 0;
            while jv < nv {
                let w = if nv - jv >= 4 { 4 } else { 1 };
                // SAFETY: (jv + w)·8 ≤ KB for kt rows, bias and p.
                let m = unsafe {
                    if w == 4 {
                        score_group::<4>(qr, &kt, jv * 8, vscale, &bias, &mut p)
                    } else {
                        score_group::<1>(qr, &kt, jv * 8, vscale, &bias, &mut p)
                    }
                };
                tmax = tmax.max(m);
                jv += w;
            }
            if tmax == f32::NEG_INFINITY {
                continue;
            }
            let m_new = mx[qi].max(tmax);
            let corr = if mx[qi] == f32::NEG_INFINITY { 0.0 } else { libm::expf(mx[qi] - m_new) };
            mx[qi] = m_new;
            let vmn = _mm256_set1_ps(m_new);
            let mut vs = _mm256_setzero_ps();
            for x in 0..nv {
                // SAFETY: x·8 + 8 ≤ KB.
                unsafe {
                    let e = exp_ps(_mm256_sub_ps(_mm256_loadu_ps(p.as_ptr().add(8 * x)), vmn));
                    vs = _mm256_add_ps(vs, e);
                    _mm256_storeu_ps(p.as_mut_ptr().add(8 * x), e);
                }
            }
            sum[qi] = sum[qi] * corr + hsum(vs);
            // numerators: acc = acc·corr + Σ_j p_j v_j, 32 columns at a time
            let ar = &mut acc[qi * dh..(qi + 1) * dh];
            let vcorr = _mm256_set1_ps(corr);
            let mut d0 = 0;
            let vbase = (b * s.nk + t0) * s.ldv + c0;
            while d0 + 8 <= dh {
                let w = if dh - d0 >= 32 { 4 } else { 1 };
                // SAFETY: d0 + 8w ≤ dh; rows t0..t0+kb of v hold dh columns
                // from c0 (v is a checked slice, indexed below).
                unsafe {
                    if w == 4 {
                        pv_group::<4>(&p[..kb], v, vbase + d0, s.ldv, vcorr, &mut ar[d0..d0 + 32]);
                    } else {
                        pv_group::<1>(&p[..kb], v, vbase + d0, s.ldv, vcorr, &mut ar[d0..d0 + 8]);
                    }
                }
                d0 += 8 * w;
            }
            for d in d0..dh {
                let mut t = ar[d] * corr;
                for (j, &pj) in p.iter().enumerate().take(kb) {
                    t += pj * v[(b * s.nk + t0 + j) * s.ldv + c0 + d];
                }
                ar[d] = t;
            }
        }
    }
    for qi in 0..nqb {
        let inv = if sum[qi] > 0.0 { 1.0 / sum[qi] } else { 0.0 };
        let base = (b * s.nq + i0 + qi) * s.ldo + c0;
        for d in 0..dh {
            // SAFETY: the caller guarantees out addresses these dh elements
            // of row (b, i0 + qi) exclusively.
            unsafe { *out.0.add(base + d) = acc[qi * dh + d] * inv };
        }
    }
}

/// Scores of `8·W` keys starting at tile column `j0`: `p = scale·q·kᵀ + bias`;
/// returns their max.
///
/// # Safety
/// AVX2+FMA; `j0 + 8·W ≤ KB`, `kt` holds `q.len()` rows of `KB`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_group<const W: usize>(
    q: &[f32],
    kt: &[f32],
    j0: usize,
    vscale: __m256,
    bias: &[f32; KB],
    p: &mut [f32; KB],
) -> f32 {
    let mut a = [_mm256_setzero_ps(); W];
    for (d, &qd) in q.iter().enumerate() {
        let qb = _mm256_set1_ps(qd);
        let row = kt[d * KB + j0..d * KB + j0 + 8 * W].as_ptr();
        for (x, av) in a.iter_mut().enumerate() {
            // SAFETY: 8x + 8 ≤ 8W, inside the sliced row.
            *av = _mm256_fmadd_ps(qb, unsafe { _mm256_loadu_ps(row.add(8 * x)) }, *av);
        }
    }
    let mut vm = _mm256_set1_ps(f32::NEG_INFINITY);
    for (x, av) in a.iter().enumerate() {
        let o = j0 + 8 * x;
        // SAFETY: o + 8 ≤ KB.
        unsafe {
            let sc = _mm256_fmadd_ps(*av, vscale, _mm256_loadu_ps(bias.as_ptr().add(o)));
            vm = _mm256_max_ps(vm, sc);
            _mm256_storeu_ps(p.as_mut_ptr().add(o), sc);
        }
    }
    hmax(vm)
}

/// `acc = acc·corr + Σ_j p_j · v[base + j·ldv ..][..8·W]` over the tile.
///
/// # Safety
/// AVX2+FMA; `acc.len() == 8·W`. `v` is indexed through checked slices.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn pv_group<const W: usize>(p: &[f32], v: &[f32], base: usize, ldv: usize, vcorr: __m256, acc: &mut [f32]) {
    let mut o = [_mm256_setzero_ps(); W];
    for (x, ov) in o.iter_mut().enumerate() {
        // SAFETY: 8x + 8 ≤ 8W = acc.len().
        *ov = _mm256_mul_ps(vcorr, unsafe { _mm256_loadu_ps(acc.as_ptr().add(8 * x)) });
    }
    for (j, &pj) in p.iter().enumerate() {
        if pj == 0.0 {
            continue;
        }
        let vr = v[base + j * ldv..base + j * ldv + 8 * W].as_ptr();
        let pb = _mm256_set1_ps(pj);
        for (x, ov) in o.iter_mut().enumerate() {
            // SAFETY: 8x + 8 ≤ 8W, inside the sliced row.
            *ov = _mm256_fmadd_ps(pb, unsafe { _mm256_loadu_ps(vr.add(8 * x)) }, *ov);
        }
    }
    for (x, ov) in o.iter().enumerate() {
        // SAFETY: 8x + 8 ≤ acc.len().
        unsafe { _mm256_storeu_ps(acc.as_mut_ptr().add(8 * x), *ov) };
    }
}
