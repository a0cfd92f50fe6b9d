//! AVX2+FMA tiled online-softmax ("flash") attention for one (batch, head)
//! and a range of queries: keys are visited in tiles of [`KB`], each tile of
//! K transposed once to `(dh, KB)` so that 8 scores come from `dh` FMAs,
//! with a running max / sum per query. Memory is `O(nq·dh + KB·dh)`.

use super::AttnShape;
use crate::simd::avx2::{exp_ps, hmax, hsum};
use alloc::vec;
use alloc::vec::Vec;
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

/// Working memory of [`head_block`], allocated once per worker and reused by
/// every (sequence, head, query block) job it runs.
pub(crate) struct FlashScratch {
    mx: Vec<f32>,
    sum: Vec<f32>,
    acc: Vec<f32>,
    kt: Vec<f32>,
}

impl FlashScratch {
    /// Scratch for query blocks of up to `qb` rows of head width `dh`.
    pub(crate) fn new(qb: usize, dh: usize) -> Self {
        Self {
            mx: vec![0.0; qb],
            sum: vec![0.0; qb],
            acc: vec![0.0; qb * dh],
            kt: vec![0.0; dh * KB],
        }
    }
}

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
    scratch: &mut FlashScratch,
) {
    let dh = s.dh;
    let c0 = h * dh;
    let nqb = i1 - i0;
    // Reused scratch, reset to exactly what fresh buffers would hold.
    let mx = &mut scratch.mx[..nqb];
    mx.fill(f32::NEG_INFINITY);
    let sum = &mut scratch.sum[..nqb];
    sum.fill(0.0);
    let acc = &mut scratch.acc[..nqb * dh]; // (nqb, dh) running numerators
    acc.fill(0.0);
    let kt = &mut scratch.kt[..dh * KB]; // (dh, KB) transposed K tile
    kt.fill(0.0);
    let mut bias = [0.0f32; KB]; // 0 or −inf per key of the tile
    let mut p2 = [[0.0f32; KB]; 2]; // probabilities of the query pair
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
        let vbase = (b * s.nk + t0) * s.ldv + c0;
        let qrow = |qi: usize| (b * s.nq + i0 + qi) * s.ldq + c0;
        let t = Tile {
            kt,
            kb,
            nv,
            vscale,
            bias: &bias,
            v,
            vbase,
            ldv: s.ldv,
            dh,
        };
        let mut qi = 0;
        // two queries at a time share every K and V load (8 accumulators)
        while qi + 2 <= nqb {
            let qs = [&q[qrow(qi)..][..dh], &q[qrow(qi + 1)..][..dh]];
            // SAFETY: AVX2+FMA (this function's contract); slices sized above.
            unsafe {
                tile_step::<2>(
                    &t,
                    qs,
                    &mut p2,
                    &mut mx[qi..qi + 2],
                    &mut sum[qi..qi + 2],
                    &mut acc[qi * dh..(qi + 2) * dh],
                )
            };
            qi += 2;
        }
        if qi < nqb {
            let qs = [&q[qrow(qi)..][..dh]];
            let p1: &mut [[f32; KB]; 1] = (&mut p2[..1]).try_into().expect("one row");
            // SAFETY: as above.
            unsafe {
                tile_step::<1>(
                    &t,
                    qs,
                    p1,
                    &mut mx[qi..qi + 1],
                    &mut sum[qi..qi + 1],
                    &mut acc[qi * dh..(qi + 1) * dh],
                )
            };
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

/// One key tile: the transposed K tile and where the V rows are.
struct Tile<'a> {
    kt: &'a [f32],
    kb: usize,
    nv: usize,
    vscale: __m256,
    bias: &'a [f32; KB],
    v: &'a [f32],
    vbase: usize,
    ldv: usize,
    dh: usize,
}

/// Online-softmax update of `Q` consecutive queries with one key tile:
/// scores, running max / sum (`mx`, `sum`, length `Q`) and the numerators
/// `acc` (`Q × dh`).
///
/// # Safety
/// AVX2+FMA must be available; `q[i].len() == dh`, `acc.len() == Q·dh`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_step<const Q: usize>(
    t: &Tile<'_>,
    q: [&[f32]; Q],
    p: &mut [[f32; KB]; Q],
    mx: &mut [f32],
    sum: &mut [f32],
    acc: &mut [f32],
) {
    let dh = t.dh;
    let mut tmax = [f32::NEG_INFINITY; Q];
    let mut jv = 0;
    while jv < t.nv {
        let w = if t.nv - jv >= 4 { 4 } else { 1 };
        // SAFETY: (jv + w)·8 ≤ KB for kt rows, bias and p.
        let m = unsafe {
            if w == 4 {
                score_group::<Q, 4>(&q, t, jv * 8, p)
            } else {
                score_group::<Q, 1>(&q, t, jv * 8, p)
            }
        };
        for (a, b) in tmax.iter_mut().zip(m) {
            *a = a.max(b);
        }
        jv += w;
    }
    let mut corr = [1.0f32; Q];
    for x in 0..Q {
        if tmax[x] == f32::NEG_INFINITY {
            // every key of the tile masked for this query: no change
            p[x][..t.kb].fill(0.0);
            continue;
        }
        let m_new = mx[x].max(tmax[x]);
        corr[x] = if mx[x] == f32::NEG_INFINITY {
            0.0
        } else {
            libm::expf(mx[x] - m_new)
        };
        mx[x] = m_new;
        let vmn = _mm256_set1_ps(m_new);
        let mut vs = _mm256_setzero_ps();
        for y in 0..t.nv {
            // SAFETY: y·8 + 8 ≤ KB.
            unsafe {
                let e = exp_ps(_mm256_sub_ps(
                    _mm256_loadu_ps(p[x].as_ptr().add(8 * y)),
                    vmn,
                ));
                vs = _mm256_add_ps(vs, e);
                _mm256_storeu_ps(p[x].as_mut_ptr().add(8 * y), e);
            }
        }
        sum[x] = sum[x] * corr[x] + hsum(vs);
    }
    let vcorr = corr.map(|c| _mm256_set1_ps(c));
    let mut d0 = 0;
    while d0 + 8 <= dh {
        let w = if dh - d0 >= 32 { 4 } else { 1 };
        // SAFETY: d0 + 8w ≤ dh; v rows are read through checked slices.
        unsafe {
            if w == 4 {
                pv_group::<Q, 4>(p, t, d0, &vcorr, acc);
            } else {
                pv_group::<Q, 1>(p, t, d0, &vcorr, acc);
            }
        }
        d0 += 8 * w;
    }
    for x in 0..Q {
        for d in d0..dh {
            let mut a = acc[x * dh + d] * corr[x];
            for (j, &pj) in p[x].iter().enumerate().take(t.kb) {
                a += pj * t.v[t.vbase + j * t.ldv + d];
            }
            acc[x * dh + d] = a;
        }
    }
}

/// Scores of `8·W` keys from tile column `j0` for `Q` queries:
/// `p = scale·q·kᵀ + bias`; returns each query's max over them.
///
/// # Safety
/// AVX2+FMA; `j0 + 8·W ≤ KB`, `t.kt` holds `dh` rows of `KB`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn score_group<const Q: usize, const W: usize>(
    q: &[&[f32]; Q],
    t: &Tile<'_>,
    j0: usize,
    p: &mut [[f32; KB]; Q],
) -> [f32; Q] {
    let mut a = [[_mm256_setzero_ps(); W]; Q];
    for d in 0..t.dh {
        let row = t.kt[d * KB + j0..d * KB + j0 + 8 * W].as_ptr();
        let mut kv = [_mm256_setzero_ps(); W];
        for (x, k) in kv.iter_mut().enumerate() {
            // SAFETY: 8x + 8 ≤ 8W, inside the sliced row.
            *k = unsafe { _mm256_loadu_ps(row.add(8 * x)) };
        }
        for (qa, qr) in a.iter_mut().zip(q) {
            let qb = _mm256_set1_ps(qr[d]);
            for (av, k) in qa.iter_mut().zip(&kv) {
                *av = _mm256_fmadd_ps(qb, *k, *av);
            }
        }
    }
    let mut out = [f32::NEG_INFINITY; Q];
    for ((qa, pr), o) in a.iter().zip(p.iter_mut()).zip(out.iter_mut()) {
        let mut vm = _mm256_set1_ps(f32::NEG_INFINITY);
        for (x, av) in qa.iter().enumerate() {
            let off = j0 + 8 * x;
            // SAFETY: off + 8 ≤ KB.
            unsafe {
                let sc = _mm256_fmadd_ps(*av, t.vscale, _mm256_loadu_ps(t.bias.as_ptr().add(off)));
                vm = _mm256_max_ps(vm, sc);
                _mm256_storeu_ps(pr.as_mut_ptr().add(off), sc);
            }
        }
        *o = hmax(vm);
    }
    out
}

/// `acc[x] = acc[x]·corr[x] + Σ_j p[x][j] · v_j[d0 ..][..8·W]` for `Q`
/// queries over the tile (keys whose probability is 0 for every query are
/// skipped, as masked keys are in the scalar path).
///
/// # Safety
/// AVX2+FMA; `d0 + 8·W ≤ dh`, `acc.len() == Q·dh`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn pv_group<const Q: usize, const W: usize>(
    p: &[[f32; KB]; Q],
    t: &Tile<'_>,
    d0: usize,
    vcorr: &[__m256; Q],
    acc: &mut [f32],
) {
    let dh = t.dh;
    let mut o = [[_mm256_setzero_ps(); W]; Q];
    for (x, qo) in o.iter_mut().enumerate() {
        let ar = &acc[x * dh + d0..x * dh + d0 + 8 * W];
        for (y, ov) in qo.iter_mut().enumerate() {
            // SAFETY: 8y + 8 ≤ 8W = ar.len().
            *ov = _mm256_mul_ps(vcorr[x], unsafe { _mm256_loadu_ps(ar.as_ptr().add(8 * y)) });
        }
    }
    for j in 0..t.kb {
        if p.iter().all(|r| r[j] == 0.0) {
            continue;
        }
        let base = t.vbase + j * t.ldv + d0;
        let vr = t.v[base..base + 8 * W].as_ptr();
        let mut vv = [_mm256_setzero_ps(); W];
        for (y, vy) in vv.iter_mut().enumerate() {
            // SAFETY: 8y + 8 ≤ 8W, inside the sliced row.
            *vy = unsafe { _mm256_loadu_ps(vr.add(8 * y)) };
        }
        for (qo, pr) in o.iter_mut().zip(p) {
            let pb = _mm256_set1_ps(pr[j]);
            for (ov, vy) in qo.iter_mut().zip(&vv) {
                *ov = _mm256_fmadd_ps(pb, *vy, *ov);
            }
        }
    }
    for (x, qo) in o.iter().enumerate() {
        let ar = &mut acc[x * dh + d0..x * dh + d0 + 8 * W];
        for (y, ov) in qo.iter().enumerate() {
            // SAFETY: 8y + 8 ≤ ar.len().
            unsafe { _mm256_storeu_ps(ar.as_mut_ptr().add(8 * y), *ov) };
        }
    }
}
