//! AVX2+FMA tiled online-softmax ("flash") attention for one (batch, head)
//! and a range of queries.
//!
//! Keys are visited in tiles of [`KB`]. Each tile of K is packed once per
//! (batch, head) job as blocks of 16 keys laid out `(dh, 16)` (the last
//! block 8 wide when 8 keys or fewer remain), each tile of V as column
//! blocks of 16 (last 8) laid out `(key, 16)`; masked keys and padding are
//! packed as zeros. For every group of [`QB`] = 6 queries the tile then goes
//! through two GEMM-like 6×16 register tiles (12 accumulators, 2 vector
//! loads and 6 broadcasts per step): scores `S = q·Kᵀ` (scaled by
//! `scale·log2 e`, masked keys biased to −∞), one row max per query and tile,
//! `P = 2^(S − max)` (vector `exp2`), and `acc = acc·2^(max_old − max) + P·V`
//! (one rescale of the accumulator per tile). Memory is `O(nq·dh + KB·dh)`;
//! no score matrix beyond one `6 × KB` tile exists.

use super::AttnShape;
use crate::simd::avx2::{hmax, hsum};
use core::arch::x86_64::*;

/// Keys per tile (the packed K and V tiles, 2 × 128 × 32 floats, stay in L1).
pub(crate) const KB: usize = 128;
/// Queries per register tile.
const QB: usize = 6;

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

/// Width (16 or 8) of the block starting at `j0` of `n` (a multiple of 8).
#[inline]
fn block_w(n: usize, j0: usize) -> usize {
    block_w_of::<16>(n, j0)
}

/// Width (`BW` or `BW / 2`) of the block starting at `j0` of `n` (a multiple
/// of `BW / 2`).
#[inline]
pub(super) fn block_w_of<const BW: usize>(n: usize, j0: usize) -> usize {
    if n - j0 >= BW { BW } else { BW / 2 }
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
    scratch: &mut FlashScratch<'_>,
) {
    let dh = s.dh;
    let dhp = dh.next_multiple_of(8);
    let c0 = h * dh;
    let nqb = i1 - i0;
    // Reused scratch, reset to exactly what fresh buffers would hold.
    let mx = &mut scratch.mx[..nqb]; // running max of log2-scaled scores
    mx.fill(f32::NEG_INFINITY);
    let sum = &mut scratch.sum[..nqb];
    sum.fill(0.0);
    let acc = lines(scratch.acc, nqb * dhp); // (nqb, dhp) running numerators
    acc.fill(0.0);
    let kt = lines(scratch.kt, KB * dh);
    let vp = lines(scratch.vp, KB * dhp);
    let mut bias = Lines([0.0f32; KB]); // 0 or −inf per key of the tile
    let mut live = [false; KB];
    let mut p = Lines([[0.0f32; KB]; QB]); // scores, then probabilities
    let c = s.scale * core::f32::consts::LOG2_E;
    for t0 in (0..s.nk).step_by(KB) {
        let kb = (s.nk - t0).min(KB);
        let kbp = kb.next_multiple_of(8); // score columns computed
        let mut nlive = 0usize;
        for j in 0..kbp {
            let l = j < kb && !mask.is_some_and(|m| m[b * s.nk + t0 + j]);
            live[j] = l;
            bias.0[j] = if l { 0.0 } else { f32::NEG_INFINITY };
            nlive += usize::from(l);
        }
        if nlive == 0 {
            continue;
        }
        let krow = |j: usize| live[j].then(|| &k[(b * s.nk + t0 + j) * s.ldk + c0..][..dh]);
        let vrow = |j: usize| live[j].then(|| &v[(b * s.nk + t0 + j) * s.ldv + c0..][..dh]);
        // SAFETY: AVX2 (this function's contract); kt holds KB·dh, vp KB·dhp.
        unsafe {
            pack_k::<16>(kt, kbp, dh, &krow);
            pack_v::<16>(vp, kb, dh, dhp, &vrow);
        }
        let t = Tile {
            kt,
            vp,
            bias: &bias.0,
            kb,
            kbp,
            dh,
            dhp,
            c,
        };
        let qrow = |qi: usize| &q[(b * s.nq + i0 + qi) * s.ldq + c0..][..dh];
        // The next tile's K and V rows (strided, usually not cached) are
        // prefetched into L2 a few rows per query group, overlapping the
        // loads with this tile's arithmetic. After the last tile, the next
        // job's are (the first tile of the next head or sequence, and its
        // query rows, as the dispatcher runs jobs in that order).
        let (pb, pc, pt0, pq) = if t0 + KB < s.nk {
            (b, c0, t0 + KB, 0)
        } else if h + 1 < s.heads {
            (b, c0 + dh, 0, nqb)
        } else if b + 1 < s.batch {
            (b + 1, 0, 0, nqb)
        } else {
            (b, c0, s.nk, 0)
        };
        let pkb = (s.nk - pt0).min(KB);
        let per_group = (2 * pkb + pq).div_ceil(nqb.div_ceil(QB));
        let prefetch = |r: usize| {
            if r < 2 * pkb {
                let (x, ld) = if r.is_multiple_of(2) {
                    (k, s.ldk)
                } else {
                    (v, s.ldv)
                };
                prefetch_row(x, (pb * s.nk + pt0 + r / 2) * ld + pc, dh);
            } else if r < 2 * pkb + pq {
                let i = i0 + r - 2 * pkb;
                prefetch_row(q, (pb * s.nq + i) * s.ldq + pc, dh);
            }
        };
        let mut pf = 0;
        let mut qi = 0;
        while qi < nqb {
            let n = (nqb - qi).min(QB);
            (pf..pf + per_group).for_each(prefetch);
            pf += per_group;
            let (m, su) = (&mut mx[qi..qi + n], &mut sum[qi..qi + n]);
            let a = &mut acc[qi * dhp..(qi + n) * dhp];
            // SAFETY: AVX2+FMA (this function's contract); every query row
            // is a slice of dh elements, m/su/a hold n rows.
            unsafe {
                match n {
                    6 => {
                        let qs = core::array::from_fn(|x| qrow(qi + x).as_ptr());
                        tile_step::<6>(&t, qs, &mut p.0, m, su, a)
                    }
                    5 => {
                        let qs = core::array::from_fn(|x| qrow(qi + x).as_ptr());
                        tile_step::<5>(&t, qs, &mut p.0, m, su, a)
                    }
                    4 => {
                        let qs = core::array::from_fn(|x| qrow(qi + x).as_ptr());
                        tile_step::<4>(&t, qs, &mut p.0, m, su, a)
                    }
                    3 => {
                        let qs = core::array::from_fn(|x| qrow(qi + x).as_ptr());
                        tile_step::<3>(&t, qs, &mut p.0, m, su, a)
                    }
                    2 => {
                        let qs = core::array::from_fn(|x| qrow(qi + x).as_ptr());
                        tile_step::<2>(&t, qs, &mut p.0, m, su, a)
                    }
                    _ => {
                        let qs = [qrow(qi).as_ptr()];
                        tile_step::<1>(&t, qs, &mut p.0, m, su, a)
                    }
                }
            }
            qi += n;
        }
    }
    for qi in 0..nqb {
        let inv = if sum[qi] > 0.0 { 1.0 / sum[qi] } else { 0.0 };
        let base = (b * s.nq + i0 + qi) * s.ldo + c0;
        let ar = &acc[qi * dhp..qi * dhp + dh];
        let vinv = _mm256_set1_ps(inv);
        let mut d = 0;
        while d + 8 <= dh {
            // SAFETY: d + 8 ≤ dh: inside ar, and inside the dh elements of
            // row (b, i0 + qi) the caller lets us write exclusively.
            unsafe {
                let x = _mm256_mul_ps(_mm256_loadu_ps(ar.as_ptr().add(d)), vinv);
                _mm256_storeu_ps(out.0.add(base + d), x);
            }
            d += 8;
        }
        for (dd, &a) in ar.iter().enumerate().skip(d) {
            // SAFETY: as above, dd < dh.
            unsafe { *out.0.add(base + dd) = a * inv };
        }
    }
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

/// One packed key tile.
struct Tile<'a> {
    /// K blocks (see the module doc), `KB·dh`.
    kt: &'a [f32],
    /// V column blocks, `KB·dhp`; block at column `cb` starts at `cb·KB`.
    vp: &'a [f32],
    /// 0 for live keys, −inf for masked keys and padding.
    bias: &'a [f32; KB],
    /// Keys in the tile.
    kb: usize,
    /// `kb` rounded up to 8 (score columns).
    kbp: usize,
    dh: usize,
    /// `dh` rounded up to 8 (accumulator row stride).
    dhp: usize,
    /// `scale·log2 e`.
    c: f32,
}

/// Online-softmax update of `Q ≤ 6` consecutive queries (row pointers `q`,
/// `dh` elements each) with one key tile: running max / sum (`mx`, `sum`,
/// length `Q`) and numerators `acc` (`Q × dhp`).
///
/// # Safety
/// AVX2+FMA must be available; every `q[x]` must address `dh` readable
/// floats; `mx.len() == sum.len() == Q`, `acc.len() == Q·dhp`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_step<const Q: usize>(
    t: &Tile<'_>,
    q: [*const f32; Q],
    p: &mut [[f32; KB]; QB],
    mx: &mut [f32],
    sum: &mut [f32],
    acc: &mut [f32],
) {
    debug_assert!(Q <= QB && mx.len() == Q && sum.len() == Q);
    debug_assert_eq!(acc.len(), Q * t.dhp);
    let mut vmax = [_mm256_set1_ps(f32::NEG_INFINITY); Q];
    let mut j0 = 0;
    while j0 < t.kbp {
        let w = block_w(t.kbp, j0);
        // SAFETY: the block [j0, j0 + w) lies inside kt, bias and p rows
        // (j0 + w ≤ kbp ≤ KB); q rows hold dh floats.
        unsafe {
            if w == 16 {
                qk::<Q, 2>(t, &q, j0, p, &mut vmax);
            } else {
                qk::<Q, 1>(t, &q, j0, p, &mut vmax);
            }
        }
        j0 += w;
    }
    let mut corr = [1.0f32; Q];
    for x in 0..Q {
        let tmax = hmax(vmax[x]);
        if tmax == f32::NEG_INFINITY {
            // every key of the tile masked: probabilities 0, no rescale
            p[x][..t.kbp].fill(0.0);
            continue;
        }
        let m_new = mx[x].max(tmax);
        corr[x] = if mx[x] == f32::NEG_INFINITY {
            0.0
        } else {
            libm::exp2f(mx[x] - m_new)
        };
        mx[x] = m_new;
        let vmn = _mm256_set1_ps(m_new);
        let mut vs = _mm256_setzero_ps();
        for y in 0..t.kbp / 8 {
            // SAFETY: 8y + 8 ≤ kbp ≤ KB.
            unsafe {
                let ptr = p[x].as_mut_ptr().add(8 * y);
                let e = exp2_ps(_mm256_sub_ps(_mm256_loadu_ps(ptr), vmn));
                vs = _mm256_add_ps(vs, e);
                _mm256_storeu_ps(ptr, e);
            }
        }
        sum[x] = sum[x] * corr[x] + hsum(vs);
    }
    let mut cb = 0;
    while cb < t.dhp {
        let w = block_w(t.dhp, cb);
        // SAFETY: column block [cb, cb + w) lies inside every acc row
        // (cb + w ≤ dhp) and the vp block at cb·KB holds kb rows of w.
        unsafe {
            if w == 16 {
                pv::<Q, 2>(t, p, cb, &corr, acc);
            } else {
                pv::<Q, 1>(t, p, cb, &corr, acc);
            }
        }
        cb += w;
    }
}

/// Scores of the `8·W` keys of the K block at `j0` for `Q` queries:
/// `p[x][j] = c·q_x·k_j + bias_j`, folding each into `vmax[x]`.
///
/// # Safety
/// AVX2+FMA; `j0 + 8·W ≤ kbp` and the block at `j0` is `8·W` wide; every
/// `q[x]` addresses `dh` floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn qk<const Q: usize, const W: usize>(
    t: &Tile<'_>,
    q: &[*const f32; Q],
    j0: usize,
    p: &mut [[f32; KB]; QB],
    vmax: &mut [__m256; Q],
) {
    let blk = t.kt[j0 * t.dh..(j0 + 8 * W) * t.dh].as_ptr();
    let mut a = [[_mm256_setzero_ps(); W]; Q];
    for d in 0..t.dh {
        let mut kv = [_mm256_setzero_ps(); W];
        for (y, kk) in kv.iter_mut().enumerate() {
            // SAFETY: d·8W + 8y + 8 ≤ 8W·dh, inside the sliced block.
            *kk = unsafe { _mm256_loadu_ps(blk.add(d * 8 * W + 8 * y)) };
        }
        for (ax, qx) in a.iter_mut().zip(q) {
            // SAFETY: d < dh, inside the query row.
            let qb = unsafe { _mm256_broadcast_ss(&*qx.add(d)) };
            for (av, kk) in ax.iter_mut().zip(&kv) {
                *av = _mm256_fmadd_ps(qb, *kk, *av);
            }
        }
    }
    let vc = _mm256_set1_ps(t.c);
    for ((ax, pr), vm) in a.iter().zip(p.iter_mut()).zip(vmax.iter_mut()) {
        for (y, av) in ax.iter().enumerate() {
            let off = j0 + 8 * y;
            // SAFETY: off + 8 ≤ kbp ≤ KB for bias and the p row.
            unsafe {
                let sc = _mm256_fmadd_ps(*av, vc, _mm256_loadu_ps(t.bias.as_ptr().add(off)));
                *vm = _mm256_max_ps(*vm, sc);
                _mm256_storeu_ps(pr.as_mut_ptr().add(off), sc);
            }
        }
    }
}

/// `acc[x][cb..cb + 8W] = corr[x]·acc[x][..] + Σ_j p[x][j]·v_j[cb..cb + 8W]`
/// over the tile's keys, for `Q` queries.
///
/// # Safety
/// AVX2+FMA; `cb + 8·W ≤ dhp`, the V block at `cb` is `8·W` wide,
/// `acc.len() == Q·dhp`.
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn pv<const Q: usize, const W: usize>(
    t: &Tile<'_>,
    p: &[[f32; KB]; QB],
    cb: usize,
    corr: &[f32; Q],
    acc: &mut [f32],
) {
    let dhp = t.dhp;
    let mut o = [[_mm256_setzero_ps(); W]; Q];
    for (x, ox) in o.iter_mut().enumerate() {
        let ar = &acc[x * dhp + cb..x * dhp + cb + 8 * W];
        let vc = _mm256_set1_ps(corr[x]);
        for (y, ov) in ox.iter_mut().enumerate() {
            // SAFETY: 8y + 8 ≤ 8W = ar.len().
            *ov = _mm256_mul_ps(vc, unsafe { _mm256_loadu_ps(ar.as_ptr().add(8 * y)) });
        }
    }
    let blk = t.vp[cb * KB..cb * KB + t.kb * 8 * W].as_ptr();
    for j in 0..t.kb {
        let mut vv = [_mm256_setzero_ps(); W];
        for (y, vy) in vv.iter_mut().enumerate() {
            // SAFETY: j·8W + 8y + 8 ≤ kb·8W, inside the sliced block.
            *vy = unsafe { _mm256_loadu_ps(blk.add(j * 8 * W + 8 * y)) };
        }
        for (ox, pr) in o.iter_mut().zip(p) {
            // SAFETY: j < kb ≤ KB.
            let pb = unsafe { _mm256_broadcast_ss(pr.get_unchecked(j)) };
            for (ov, vy) in ox.iter_mut().zip(&vv) {
                *ov = _mm256_fmadd_ps(pb, *vy, *ov);
            }
        }
    }
    for (x, ox) in o.iter().enumerate() {
        let ar = &mut acc[x * dhp + cb..x * dhp + cb + 8 * W];
        for (y, ov) in ox.iter().enumerate() {
            // SAFETY: 8y + 8 ≤ ar.len().
            unsafe { _mm256_storeu_ps(ar.as_mut_ptr().add(8 * y), *ov) };
        }
    }
}

/// `2^x` per lane for `x ≤ 0` (Cephes `exp2f` polynomial on the fraction,
/// about 2 ulp); `x ≤ −127` (including −inf) gives exactly 0.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn exp2_ps(x: __m256) -> __m256 {
    let x = _mm256_max_ps(x, _mm256_set1_ps(-127.0));
    // round to nearest through the 1.5·2²³ shifter: t's low bits hold n
    let magic = _mm256_set1_ps(12_582_912.0);
    let t = _mm256_add_ps(x, magic);
    let f = _mm256_sub_ps(x, _mm256_sub_ps(t, magic)); // in [-0.5, 0.5]
    let mut y = _mm256_set1_ps(1.535_336_2e-4);
    y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(1.339_887_4e-3));
    y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(9.618_437e-3));
    y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(5.550_332_5e-2));
    y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(2.402_264_8e-1));
    y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(6.931_472e-1));
    y = _mm256_fmadd_ps(y, f, _mm256_set1_ps(1.0));
    // 2^n for n in [-127, 0]: (n + 127) << 23; n = −127 gives +0.0
    let pow2 = _mm256_add_epi32(
        _mm256_slli_epi32::<23>(_mm256_castps_si256(t)),
        _mm256_set1_epi32(127 << 23),
    );
    _mm256_mul_ps(y, _mm256_castsi256_ps(pow2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp2_ps_matches_libm() {
        if !crate::cpu::avx2() {
            return;
        }
        let mut worst = 0.0f32;
        let mut x = -130.0f32;
        while x <= 0.0 {
            let xs: [f32; 8] = core::array::from_fn(|i| x + i as f32 * 1e-3);
            let mut got = [0.0f32; 8];
            // SAFETY: AVX2+FMA detected above; 8-element arrays.
            unsafe { _mm256_storeu_ps(got.as_mut_ptr(), exp2_ps(_mm256_loadu_ps(xs.as_ptr()))) };
            for (g, &xi) in got.iter().zip(&xs) {
                let w = libm::exp2f(xi);
                if xi > -126.0 {
                    worst = worst.max((g - w).abs() / w);
                } else {
                    assert!(*g <= w.max(1.2e-38), "x {xi}: {g} vs {w}");
                }
            }
            x += 0.0137;
        }
        assert!(worst < 5e-7, "relative error {worst:e}");
        let mut z = [1.0f32; 8];
        // SAFETY: as above.
        unsafe { _mm256_storeu_ps(z.as_mut_ptr(), exp2_ps(_mm256_set1_ps(f32::NEG_INFINITY))) };
        assert_eq!(z, [0.0; 8]);
    }
}
