//! AVX-512F tiled online-softmax attention: the algorithm of
//! [`super::flash`] with 16-lane vectors.
//!
//! Keys are visited in tiles of [`KB`]; each tile of K is packed as blocks
//! of 32 keys laid out `(dh, 32)` (the last block 16 wide when 16 keys or
//! fewer remain), each tile of V as column blocks of 32 (last 16) laid out
//! `(key, w)`; masked keys and padding are zeros, with a −∞ score bias. For
//! every group of up to [`QB`] = 12 queries (balanced groups) the tile goes
//! through two 12×32 register tiles (24 zmm accumulators, 2 vector loads and
//! 12 broadcasts per step):
//! `S = q·Kᵀ` (scaled by `scale·log2 e`), one row max per query and tile,
//! `P = 2^(S − max)` (16-lane `exp2`, exactly 0 at −∞) and
//! `acc = acc·2^(max_old − max) + P·V`. Memory is `O(nq·dh + KB·dh)`.

use super::AttnShape;
use super::flash::{
    FlashScratch, KB, Lines, OutPtr, block_w_of, lines, pack_k, pack_v, prefetch_row,
};
use core::arch::x86_64::*;

/// Queries per register tile.
const QB: usize = 12;
/// Widest K / V block (keys or columns).
const BW: usize = 32;

/// Attention of queries `[i0, i1)` of batch `b`, head `h`, written to
/// `out[(b·nq + i)·ldo + h·dh ..][..dh]`.
///
/// # Safety
/// AVX-512F, AVX2 and FMA must be available; `out` must address every
/// written element (`(b·nq + i)·ldo + h·dh + dh ≤ len`) with no concurrent
/// access to them; `scratch` must come from `FlashScratch::carve(_, qb, dh)` with
/// `qb ≥ i1 − i0`; `q`, `k`, `v`, `mask` are bounds-checked slices.
#[target_feature(enable = "avx512f,avx2,fma")]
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
    let dhp = dh.next_multiple_of(16);
    let c0 = h * dh;
    let nqb = i1 - i0;
    let mx = &mut scratch.mx[..nqb];
    mx.fill(f32::NEG_INFINITY);
    let sum = &mut scratch.sum[..nqb];
    sum.fill(0.0);
    let acc = lines(scratch.acc, nqb * dhp);
    acc.fill(0.0);
    let kt = lines(scratch.kt, KB * dh);
    let vp = lines(scratch.vp, KB * dhp);
    let mut bias = Lines([0.0f32; KB]);
    let mut live = [false; KB];
    let mut p = Lines([[0.0f32; KB]; QB]);
    let c = s.scale * core::f32::consts::LOG2_E;
    for t0 in (0..s.nk).step_by(KB) {
        let kb = (s.nk - t0).min(KB);
        let kbp = kb.next_multiple_of(16);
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
        // SAFETY: AVX2 (this function's contract); kt holds KB·dh, vp KB·dhp;
        // kbp and dhp are multiples of 16 = BW / 2.
        unsafe {
            pack_k::<BW>(kt, kbp, dh, &krow);
            pack_v::<BW>(vp, kb, dh, dhp, &vrow);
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
        // prefetch the next tile's (or next job's) K, V and Q rows, as the
        // AVX2 path does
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
            // balanced groups (49 queries: 10, 10, 10, 10, 9, not 12 × 4 + 1)
            let rest = nqb - qi;
            let n = rest.div_ceil(rest.div_ceil(QB));
            (pf..pf + per_group).for_each(prefetch);
            pf += per_group;
            let (m, su) = (&mut mx[qi..qi + n], &mut sum[qi..qi + n]);
            let a = &mut acc[qi * dhp..(qi + n) * dhp];
            macro_rules! step {
                ($n:literal) => {{
                    let qs: [*const f32; $n] = core::array::from_fn(|x| qrow(qi + x).as_ptr());
                    tile_step::<$n>(&t, qs, &mut p.0, m, su, a)
                }};
            }
            // SAFETY: AVX-512F+FMA (this function's contract); every query
            // row is a slice of dh elements, m/su/a hold n rows.
            unsafe {
                match n {
                    12 => step!(12),
                    11 => step!(11),
                    10 => step!(10),
                    9 => step!(9),
                    8 => step!(8),
                    7 => step!(7),
                    6 => step!(6),
                    5 => step!(5),
                    4 => step!(4),
                    3 => step!(3),
                    2 => step!(2),
                    _ => step!(1),
                }
            }
            qi += n;
        }
    }
    for qi in 0..nqb {
        let inv = if sum[qi] > 0.0 { 1.0 / sum[qi] } else { 0.0 };
        let base = (b * s.nq + i0 + qi) * s.ldo + c0;
        let ar = &acc[qi * dhp..qi * dhp + dhp];
        let vinv = _mm512_set1_ps(inv);
        let mut d = 0;
        while d < dh {
            let m: __mmask16 = if dh - d >= 16 {
                0xffff
            } else {
                (1u16 << (dh - d)) - 1
            };
            // SAFETY: d + 16 ≤ dhp: inside ar; the mask keeps the store to
            // the dh elements of row (b, i0 + qi) the caller lets us write.
            unsafe {
                let x = _mm512_mul_ps(_mm512_loadu_ps(ar.as_ptr().add(d)), vinv);
                _mm512_mask_storeu_ps(out.0.add(base + d), m, x);
            }
            d += 16;
        }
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
    /// `kb` rounded up to 16 (score columns).
    kbp: usize,
    dh: usize,
    /// `dh` rounded up to 16 (accumulator row stride).
    dhp: usize,
    /// `scale·log2 e`.
    c: f32,
}

/// Online-softmax update of `Q ≤ 12` consecutive queries with one key tile
/// (see `flash::tile_step`).
///
/// # Safety
/// AVX-512F+FMA must be available; every `q[x]` must address `dh` readable
/// floats; `mx.len() == sum.len() == Q`, `acc.len() == Q·dhp`.
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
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
    let mut vmax = [_mm512_set1_ps(f32::NEG_INFINITY); Q];
    let mut j0 = 0;
    while j0 < t.kbp {
        let w = block_w_of::<BW>(t.kbp, j0);
        // SAFETY: the block [j0, j0 + w) lies inside kt, bias and p rows
        // (j0 + w ≤ kbp ≤ KB); q rows hold dh floats.
        unsafe {
            if w == 32 {
                qk::<Q, 2>(t, &q, j0, p, &mut vmax);
            } else {
                qk::<Q, 1>(t, &q, j0, p, &mut vmax);
            }
        }
        j0 += w;
    }
    let mut corr = [1.0f32; Q];
    for x in 0..Q {
        let tmax = _mm512_reduce_max_ps(vmax[x]);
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
        let vmn = _mm512_set1_ps(m_new);
        let mut vs = _mm512_setzero_ps();
        for y in 0..t.kbp / 16 {
            // SAFETY: 16y + 16 ≤ kbp ≤ KB.
            unsafe {
                let ptr = p[x].as_mut_ptr().add(16 * y);
                let e = exp2_ps(_mm512_sub_ps(_mm512_loadu_ps(ptr), vmn));
                vs = _mm512_add_ps(vs, e);
                _mm512_storeu_ps(ptr, e);
            }
        }
        sum[x] = sum[x] * corr[x] + _mm512_reduce_add_ps(vs);
    }
    let mut cb = 0;
    while cb < t.dhp {
        let w = block_w_of::<BW>(t.dhp, cb);
        // SAFETY: column block [cb, cb + w) lies inside every acc row
        // (cb + w ≤ dhp) and the vp block at cb·KB holds kb rows of w.
        unsafe {
            if w == 32 {
                pv::<Q, 2>(t, p, cb, &corr, acc);
            } else {
                pv::<Q, 1>(t, p, cb, &corr, acc);
            }
        }
        cb += w;
    }
}

/// Scores of the `16·W` keys of the K block at `j0` for `Q` queries:
/// `p[x][j] = c·q_x·k_j + bias_j`, folding each into `vmax[x]`.
///
/// # Safety
/// AVX-512F; `j0 + 16·W ≤ kbp` and the block at `j0` is `16·W` wide; every
/// `q[x]` addresses `dh` floats.
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn qk<const Q: usize, const W: usize>(
    t: &Tile<'_>,
    q: &[*const f32; Q],
    j0: usize,
    p: &mut [[f32; KB]; QB],
    vmax: &mut [__m512; Q],
) {
    let blk = t.kt[j0 * t.dh..(j0 + 16 * W) * t.dh].as_ptr();
    let mut a = [[_mm512_setzero_ps(); W]; Q];
    for d in 0..t.dh {
        let mut kv = [_mm512_setzero_ps(); W];
        for (y, kk) in kv.iter_mut().enumerate() {
            // SAFETY: d·16W + 16y + 16 ≤ 16W·dh, inside the sliced block.
            *kk = unsafe { _mm512_loadu_ps(blk.add(d * 16 * W + 16 * y)) };
        }
        for (ax, qx) in a.iter_mut().zip(q) {
            // SAFETY: d < dh, inside the query row.
            let qb = _mm512_set1_ps(unsafe { *qx.add(d) });
            for (av, kk) in ax.iter_mut().zip(&kv) {
                *av = _mm512_fmadd_ps(qb, *kk, *av);
            }
        }
    }
    let vc = _mm512_set1_ps(t.c);
    for ((ax, pr), vm) in a.iter().zip(p.iter_mut()).zip(vmax.iter_mut()) {
        for (y, av) in ax.iter().enumerate() {
            let off = j0 + 16 * y;
            // SAFETY: off + 16 ≤ kbp ≤ KB for bias and the p row.
            unsafe {
                let sc = _mm512_fmadd_ps(*av, vc, _mm512_loadu_ps(t.bias.as_ptr().add(off)));
                *vm = _mm512_max_ps(*vm, sc);
                _mm512_storeu_ps(pr.as_mut_ptr().add(off), sc);
            }
        }
    }
}

/// `acc[x][cb..cb + 16W] = corr[x]·acc[x][..] + Σ_j p[x][j]·v_j[cb..cb + 16W]`
/// over the tile's keys, for `Q` queries.
///
/// # Safety
/// AVX-512F; `cb + 16·W ≤ dhp`, the V block at `cb` is `16·W` wide,
/// `acc.len() == Q·dhp`.
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn pv<const Q: usize, const W: usize>(
    t: &Tile<'_>,
    p: &[[f32; KB]; QB],
    cb: usize,
    corr: &[f32; Q],
    acc: &mut [f32],
) {
    let dhp = t.dhp;
    let mut o = [[_mm512_setzero_ps(); W]; Q];
    for (x, ox) in o.iter_mut().enumerate() {
        let ar = &acc[x * dhp + cb..x * dhp + cb + 16 * W];
        let vc = _mm512_set1_ps(corr[x]);
        for (y, ov) in ox.iter_mut().enumerate() {
            // SAFETY: 16y + 16 ≤ 16W = ar.len().
            *ov = _mm512_mul_ps(vc, unsafe { _mm512_loadu_ps(ar.as_ptr().add(16 * y)) });
        }
    }
    let blk = t.vp[cb * KB..cb * KB + t.kb * 16 * W].as_ptr();
    for j in 0..t.kb {
        let mut vv = [_mm512_setzero_ps(); W];
        for (y, vy) in vv.iter_mut().enumerate() {
            // SAFETY: j·16W + 16y + 16 ≤ kb·16W, inside the sliced block.
            *vy = unsafe { _mm512_loadu_ps(blk.add(j * 16 * W + 16 * y)) };
        }
        for (ox, pr) in o.iter_mut().zip(p) {
            // SAFETY: j < kb ≤ KB.
            let pb = _mm512_set1_ps(unsafe { *pr.get_unchecked(j) });
            for (ov, vy) in ox.iter_mut().zip(&vv) {
                *ov = _mm512_fmadd_ps(pb, *vy, *ov);
            }
        }
    }
    for (x, ox) in o.iter().enumerate() {
        let ar = &mut acc[x * dhp + cb..x * dhp + cb + 16 * W];
        for (y, ov) in ox.iter().enumerate() {
            // SAFETY: 16y + 16 ≤ ar.len().
            unsafe { _mm512_storeu_ps(ar.as_mut_ptr().add(16 * y), *ov) };
        }
    }
}

/// `2^x` per lane for `x ≤ 0` (the AVX2 path's Cephes polynomial, 16
/// lanes); `x ≤ −127` (including −inf) gives exactly 0.
#[inline]
#[target_feature(enable = "avx512f")]
fn exp2_ps(x: __m512) -> __m512 {
    let x = _mm512_max_ps(x, _mm512_set1_ps(-127.0));
    let magic = _mm512_set1_ps(12_582_912.0);
    let t = _mm512_add_ps(x, magic);
    let f = _mm512_sub_ps(x, _mm512_sub_ps(t, magic)); // in [-0.5, 0.5]
    let mut y = _mm512_set1_ps(1.535_336_2e-4);
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(1.339_887_4e-3));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(9.618_437e-3));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(5.550_332_5e-2));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(2.402_264_8e-1));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(6.931_472e-1));
    y = _mm512_fmadd_ps(y, f, _mm512_set1_ps(1.0));
    // 2^n for n in [-127, 0]: (n + 127) << 23; n = −127 gives +0.0
    let pow2 = _mm512_add_epi32(
        _mm512_slli_epi32::<23>(_mm512_castps_si512(t)),
        _mm512_set1_epi32(127 << 23),
    );
    _mm512_mul_ps(y, _mm512_castsi512_ps(pow2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp2_ps_matches_libm() {
        if !crate::cpu::has_avx512f() {
            return;
        }
        let mut worst = 0.0f32;
        let mut x = -130.0f32;
        while x <= 0.0 {
            let xs: [f32; 16] = core::array::from_fn(|i| x + i as f32 * 1e-3);
            let mut got = [0.0f32; 16];
            // SAFETY: AVX-512F detected above; 16-element arrays.
            unsafe { _mm512_storeu_ps(got.as_mut_ptr(), exp2_ps(_mm512_loadu_ps(xs.as_ptr()))) };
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
        let mut z = [1.0f32; 16];
        // SAFETY: as above.
        unsafe { _mm512_storeu_ps(z.as_mut_ptr(), exp2_ps(_mm512_set1_ps(f32::NEG_INFINITY))) };
        assert_eq!(z, [0.0; 16]);
    }
}
