//! AVX2+FMA tiled online-softmax ("flash") attention for one (batch, head)
//! and a range of queries, and the tile machinery every width shares.
//!
//! Keys are visited in tiles of [`KB`]. Each tile of K is packed once per
//! (batch, head) job as blocks of `BW` keys laid out `(dh, BW)` (the last
//! block `BW / 2` wide when that few keys remain), each tile of V as column
//! blocks of `BW` (last `BW / 2`) laid out `(key, BW)`; masked keys and
//! padding are packed as zeros ([`pack_k`], [`pack_v`]). For every group of
//! up to `QB` queries the tile then goes through two GEMM-like register
//! tiles: scores `S = q·Kᵀ` (scaled by `scale·log2 e`, masked keys biased to
//! −∞), one row max per query and tile, `P = 2^(S − max)` (vector `exp2`),
//! and `acc = acc·2^(max_old − max) + P·V` (one rescale of the accumulator
//! per tile). Memory is `O(nq·dh + KB·dh)`; no score matrix beyond one
//! `QB × KB` tile exists.
//!
//! That algorithm is written once, in [`super::flash_body`]; this module is
//! its AVX2 instance (8 lanes, `BW` = 16, 6-query × 16-key tiles: 12
//! accumulators, 2 vector loads and 6 broadcasts per step) and `flash512`
//! its AVX-512 one (16 lanes, `BW` = 32, 12-query tiles).

use super::AttnShape;
use core::arch::x86_64::*;

/// Keys per tile (the packed K and V tiles, 2 × 128 × 32 floats, stay in L1).
pub(crate) const KB: usize = 128;

/// Raw output pointer for the disjoint row/column blocks the jobs write.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(pub *mut f32);
// SAFETY: jobs receiving an OutPtr write pairwise disjoint elements (checked
// by the dispatcher: one (batch, head, query range) each, ldo ≥ heads·dh).
unsafe impl Send for OutPtr {}
// SAFETY: as above.
unsafe impl Sync for OutPtr {}

/// Working memory of [`head_block`]: one worker's slice of a pooled
/// buffer taken once per call on the calling thread (so the pool sees the
/// same request whatever the threads' timing), reused by every (sequence,
/// head, query block) job the worker runs.
pub(crate) struct FlashScratch<'s> {
    pub(super) mx: &'s mut [f32],
    pub(super) sum: &'s mut [f32],
    pub(super) acc: &'s mut [f32],
    pub(super) kt: &'s mut [f32],
    pub(super) vp: &'s mut [f32],
}

impl<'s> FlashScratch<'s> {
    /// The parts' lengths for query blocks of up to `qb` rows of head width
    /// `dh`: `[mx, sum, acc, kt, vp]`. (Accumulator and V rows are padded to
    /// 16 columns, enough for both the AVX2 path and the AVX-512 one in
    /// `flash512`; 16 spare floats each: the vector-loaded buffers are used
    /// from their first 64-byte boundary (`lines`), so that no vector load
    /// straddles two cache lines.)
    fn parts(qb: usize, dh: usize) -> [usize; 5] {
        let dhp = dh.next_multiple_of(16);
        [qb, qb, qb * dhp + LINE, KB * dh + LINE, KB * dhp + LINE]
    }

    /// Floats one worker's scratch needs ([`FlashScratch::carve`]).
    pub(crate) fn len(qb: usize, dh: usize) -> usize {
        Self::parts(qb, dh).iter().sum()
    }

    /// One worker's scratch carved from `buf` (at least
    /// [`FlashScratch::len`] floats, any contents), zeroed as fresh buffers
    /// would be.
    pub(crate) fn carve(buf: &'s mut [f32], qb: usize, dh: usize) -> Self {
        let [l0, l1, l2, l3, _] = Self::parts(qb, dh);
        let buf = &mut buf[..Self::len(qb, dh)];
        buf.fill(0.0);
        let (mx, rest) = buf.split_at_mut(l0);
        let (sum, rest) = rest.split_at_mut(l1);
        let (acc, rest) = rest.split_at_mut(l2);
        let (kt, vp) = rest.split_at_mut(l3);
        Self {
            mx,
            sum,
            acc,
            kt,
            vp,
        }
    }
}

/// A value starting on a 64-byte boundary (stack arrays that are loaded
/// as vectors).
#[repr(C, align(64))]
pub(super) struct Lines<T>(pub(super) T);

/// Floats in a 64-byte cache line.
const LINE: usize = 16;

/// `x` from its first 64-byte aligned element on, `len` floats (`x` must
/// hold `len + 15`).
pub(super) fn lines(x: &mut [f32], len: usize) -> &mut [f32] {
    let off = ((x.as_ptr() as usize).wrapping_neg() & 63) / 4;
    &mut x[off..off + len]
}

/// Width (`BW` or `BW / 2`) of the block starting at `j0` of `n` (a multiple
/// of `BW / 2`).
#[inline]
pub(super) fn block_w_of<const BW: usize>(n: usize, j0: usize) -> usize {
    if n - j0 >= BW { BW } else { BW / 2 }
}

/// Packs keys `0..kbp` of a tile into `kt`: blocks of `BW` keys (the last
/// one `BW / 2` wide, see [`block_w_of`]) laid out `(dh, w)`; `row(j)` is
/// key `j`'s `dh` values, or `None` (masked, padding) for zeros.
///
/// # Safety
/// AVX2 must be available; `kt.len() ≥ kbp·dh`, `kbp` a multiple of
/// `BW / 2`, which is a multiple of 8.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_k<'a, const BW: usize>(
    kt: &mut [f32],
    kbp: usize,
    dh: usize,
    row: &impl Fn(usize) -> Option<&'a [f32]>,
) {
    let mut j0 = 0;
    while j0 < kbp {
        let w = block_w_of::<BW>(kbp, j0);
        let blk = &mut kt[j0 * dh..(j0 + w) * dh];
        for l0 in (0..w).step_by(8) {
            let rows: [Option<&[f32]>; 8] = core::array::from_fn(|l| row(j0 + l0 + l));
            let mut d0 = 0;
            // 8 keys × 8 dims at a time through an 8×8 register transpose
            while d0 + 8 <= dh {
                let r = rows.map(|r| match r {
                    // SAFETY: d0 + 8 ≤ dh = r.len().
                    Some(r) => unsafe { _mm256_loadu_ps(r.as_ptr().add(d0)) },
                    None => _mm256_setzero_ps(),
                });
                let t = crate::simd::avx2::transpose8(&r);
                for (i, ti) in t.iter().enumerate() {
                    let o = &mut blk[(d0 + i) * w + l0..][..8];
                    // SAFETY: o has 8 elements.
                    unsafe { _mm256_storeu_ps(o.as_mut_ptr(), *ti) };
                }
                d0 += 8;
            }
            for d in d0..dh {
                for (l, r) in rows.iter().enumerate() {
                    blk[d * w + l0 + l] = r.map_or(0.0, |r| r[d]);
                }
            }
        }
        j0 += w;
    }
}

/// Packs the V rows of keys `0..kb` into `vp`: column blocks of `BW` (last
/// `BW / 2`) at `cb·KB`, laid out `(key, w)`; columns `dh..dhp` and keys
/// with `row(j) == None` are zeros.
///
/// # Safety
/// AVX2 must be available; `vp.len() ≥ KB·dhp`, `kb ≤ KB`, `dhp` a
/// multiple of `BW / 2`, which is a multiple of 8.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_v<'a, const BW: usize>(
    vp: &mut [f32],
    kb: usize,
    dh: usize,
    dhp: usize,
    row: &impl Fn(usize) -> Option<&'a [f32]>,
) {
    for j in 0..kb {
        let r = row(j);
        let mut cb = 0;
        while cb < dhp {
            let w = block_w_of::<BW>(dhp, cb);
            let dst = &mut vp[cb * KB + j * w..][..w];
            match r {
                Some(r) if cb + w <= dh => {
                    for y in (0..w).step_by(8) {
                        // SAFETY: cb + y + 8 ≤ dh = r.len(); y + 8 ≤ w.
                        unsafe {
                            let x = _mm256_loadu_ps(r.as_ptr().add(cb + y));
                            _mm256_storeu_ps(dst.as_mut_ptr().add(y), x);
                        }
                    }
                }
                Some(r) => {
                    for (l, o) in dst.iter_mut().enumerate() {
                        *o = r.get(cb + l).copied().unwrap_or(0.0);
                    }
                }
                None => dst.fill(0.0),
            }
            cb += w;
        }
    }
}

/// Hints the cache lines of `x[at..at + n]` into L2 (addresses past the end
/// of `x` are not touched).
#[inline]
pub(super) fn prefetch_row(x: &[f32], at: usize, n: usize) {
    let end = (at + n).min(x.len());
    let mut i = at;
    while i < end {
        // SAFETY: i < x.len(); a prefetch has no architectural effect.
        unsafe { _mm_prefetch::<_MM_HINT_T1>(x.as_ptr().add(i).cast()) };
        i += 16;
    }
    if end > at {
        // SAFETY: as above (the last element, whose line may be a further one).
        unsafe { _mm_prefetch::<_MM_HINT_T1>(x.as_ptr().add(end - 1).cast()) };
    }
}

// The AVX2+FMA instance of the shared body (`super::flash_body`): 8 lanes,
// 6-query × 16-key / 16-column register tiles (12 accumulators, 2 vector
// loads and 6 broadcasts per step).
#[cfg(test)]
use crate::cpu::avx2 as detected;
use crate::simd::avx2::{hmax, hsum};
use core::arch::x86_64::{
    __m256 as V, _mm256_add_epi32 as add_epi32, _mm256_add_ps as add, _mm256_broadcast_ss as bcast,
    _mm256_castps_si256 as cast_ps_si, _mm256_castsi256_ps as cast_si_ps, _mm256_fmadd_ps as fmadd,
    _mm256_loadu_ps as loadu, _mm256_max_ps as max, _mm256_mul_ps as mul,
    _mm256_set1_epi32 as set1_epi32, _mm256_set1_ps as set1, _mm256_setzero_ps as setzero,
    _mm256_slli_epi32 as slli_epi32, _mm256_storeu_ps as storeu, _mm256_sub_ps as sub,
};

/// `f32` lanes of [`V`].
const LANES: usize = 8;
/// Queries per register tile.
const QB: usize = 6;

super::flash_body::flash_kernel!("avx2,fma", [6, 5, 4, 3, 2]);
