//! The one body of the tiled online-softmax ("flash") attention kernel,
//! written once for every vector width (the way `matrixmultiply` writes its
//! kernels once over a macro): [`flash_kernel!`] expands into a module's
//! `head_block`, its tile steps and its `exp2`, with the vector type, the
//! lane count, the query-tile height and the intrinsics taken from the
//! names in scope where it is invoked. `flash` (AVX2+FMA, 8 lanes, 6-query
//! tiles) and `flash512` (AVX-512F, 16 lanes, 12-query tiles) are its two
//! instances; a third width (a packed-bf16 or AMX tile, say) is one more
//! such module.
//!
//! Each instance expands to the code its module held before this body was
//! shared (the same operations in the same order, so the same bits); the
//! query tiles of both are balanced (49 queries with 6-row tiles: 6, 6, 6,
//! 6, 5, 5, 5, 5, 5, not 6 × 8 + 1), which changes which registers a query
//! uses, not its arithmetic.

/// Expands into the tiled attention of one vector width. The invoking
/// module must have in scope:
///
/// * `V` (the vector type), `LANES` (its `f32` lanes, 8 or 16) and `QB` (the
///   query-tile height; `$q` lists `QB, QB − 1, …, 2`, the heights besides 1
///   that a tile can have);
/// * the `ps` intrinsics `setzero`, `set1`, `loadu`, `storeu`, `fmadd`, `max`,
///   `add`, `sub`, `mul`, and `bcast(&f32) -> V`; the integer ones
///   `set1_epi32`, `add_epi32`, `slli_epi32::<N>`, `cast_ps_si`,
///   `cast_si_ps` (for `exp2_ps`); the reductions `hmax` and `hsum`;
/// * `detected() -> bool` (whether the CPU has the features, for the tests);
/// * the shared tile machinery of `super::flash`: `AttnShape`,
///   `FlashScratch`, `KB`, `Lines`, `OutPtr`, `block_w_of`, `lines`,
///   `pack_k`, `pack_v`, `prefetch_row`.
///
/// `$feature` is the `target_feature` list every generated function
/// enables.
macro_rules! flash_kernel {
    ($feature:literal, [$($q:literal),+]) => {
        /// Widest K / V block (keys or columns): two vectors.
        const BW: usize = 2 * LANES;

        /// Attention of queries `[i0, i1)` of batch `b`, head `h`, written to
        /// `out[(b·nq + i)·ldo + h·dh ..][..dh]`.
        ///
        /// # Safety
        /// The CPU must have this module's target features (which include
        /// AVX2 and FMA); `out` must address every written element
        /// (`(b·nq + i)·ldo + h·dh + dh ≤ len`) with no concurrent access to
        /// them; `scratch` must come from `FlashScratch::carve(_, qb, dh)`
        /// with `qb ≥ i1 − i0`; `q`, `k`, `v` and `mask` must hold the rows
        /// `s` describes (they are bounds-checked slices, so a violation
        /// panics instead).
        #[target_feature(enable = $feature)]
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
            let dhp = dh.next_multiple_of(LANES);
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
                let kbp = kb.next_multiple_of(LANES); // score columns computed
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
                let krow =
                    |j: usize| live[j].then(|| &k[(b * s.nk + t0 + j) * s.ldk + c0..][..dh]);
                let vrow =
                    |j: usize| live[j].then(|| &v[(b * s.nk + t0 + j) * s.ldv + c0..][..dh]);
                // SAFETY: AVX2 (this function's contract); kt holds KB·dh, vp
                // KB·dhp; kbp and dhp are multiples of LANES = BW / 2.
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
                // The next tile's K and V rows (strided, usually not cached)
                // are prefetched into L2 a few rows per query group,
                // overlapping the loads with this tile's arithmetic. After the
                // last tile, the next job's are (the first tile of the next
                // head or sequence, and its query rows, as the dispatcher runs
                // jobs in that order).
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
                    // balanced groups (49 queries, QB = 12: 10, 10, 10, 10, 9,
                    // not 12 × 4 + 1)
                    let rest = nqb - qi;
                    let n = rest.div_ceil(rest.div_ceil(QB));
                    (pf..pf + per_group).for_each(prefetch);
                    pf += per_group;
                    let (m, su) = (&mut mx[qi..qi + n], &mut sum[qi..qi + n]);
                    let a = &mut acc[qi * dhp..(qi + n) * dhp];
                    // SAFETY: this function's target features (its contract);
                    // every query row is a slice of dh elements, m/su/a hold n
                    // rows.
                    unsafe {
                        match n {
                            $($q => {
                                let qs: [*const f32; $q] =
                                    core::array::from_fn(|x| qrow(qi + x).as_ptr());
                                tile_step::<$q>(&t, qs, &mut p.0, m, su, a)
                            })+
                            _ => tile_step::<1>(&t, [qrow(qi).as_ptr()], &mut p.0, m, su, a),
                        }
                    }
                    qi += n;
                }
            }
            for qi in 0..nqb {
                let inv = if sum[qi] > 0.0 { 1.0 / sum[qi] } else { 0.0 };
                let base = (b * s.nq + i0 + qi) * s.ldo + c0;
                let ar = &acc[qi * dhp..qi * dhp + dh];
                let vinv = set1(inv);
                let mut d = 0;
                while d + LANES <= dh {
                    // SAFETY: d + LANES ≤ dh: inside ar, and inside the dh
                    // elements of row (b, i0 + qi) the caller lets us write.
                    unsafe {
                        let x = mul(loadu(ar.as_ptr().add(d)), vinv);
                        storeu(out.0.add(base + d), x);
                    }
                    d += LANES;
                }
                for (dd, &a) in ar.iter().enumerate().skip(d) {
                    // SAFETY: as above, dd < dh.
                    unsafe { *out.0.add(base + dd) = a * inv };
                }
            }
        }

        /// One packed key tile.
        struct Tile<'a> {
            /// K blocks (see `super::flash`), `KB·dh`.
            kt: &'a [f32],
            /// V column blocks, `KB·dhp`; block at column `cb` starts at `cb·KB`.
            vp: &'a [f32],
            /// 0 for live keys, −inf for masked keys and padding.
            bias: &'a [f32; KB],
            /// Keys in the tile.
            kb: usize,
            /// `kb` rounded up to `LANES` (score columns).
            kbp: usize,
            dh: usize,
            /// `dh` rounded up to `LANES` (accumulator row stride).
            dhp: usize,
            /// `scale·log2 e`.
            c: f32,
        }

        /// Online-softmax update of `Q ≤ QB` consecutive queries (row
        /// pointers `q`, `dh` elements each) with one key tile: running max
        /// / sum (`mx`, `sum`, length `Q`) and numerators `acc` (`Q × dhp`).
        ///
        /// # Safety
        /// This module's target features; every `q[x]` must address `dh`
        /// readable floats; `mx.len() == sum.len() == Q`,
        /// `acc.len() == Q·dhp`.
        #[inline]
        #[target_feature(enable = $feature)]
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
            let mut vmax = [set1(f32::NEG_INFINITY); Q];
            let mut j0 = 0;
            while j0 < t.kbp {
                let w = block_w_of::<BW>(t.kbp, j0);
                // SAFETY: the block [j0, j0 + w) lies inside kt, bias and p
                // rows (j0 + w ≤ kbp ≤ KB); q rows hold dh floats.
                unsafe {
                    if w == BW {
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
                let vmn = set1(m_new);
                let mut vs = setzero();
                for y in 0..t.kbp / LANES {
                    // SAFETY: LANES·y + LANES ≤ kbp ≤ KB.
                    unsafe {
                        let ptr = p[x].as_mut_ptr().add(LANES * y);
                        let e = exp2_ps(sub(loadu(ptr), vmn));
                        vs = add(vs, e);
                        storeu(ptr, e);
                    }
                }
                sum[x] = sum[x] * corr[x] + hsum(vs);
            }
            let mut cb = 0;
            while cb < t.dhp {
                let w = block_w_of::<BW>(t.dhp, cb);
                // SAFETY: column block [cb, cb + w) lies inside every acc row
                // (cb + w ≤ dhp) and the vp block at cb·KB holds kb rows of w.
                unsafe {
                    if w == BW {
                        pv::<Q, 2>(t, p, cb, &corr, acc);
                    } else {
                        pv::<Q, 1>(t, p, cb, &corr, acc);
                    }
                }
                cb += w;
            }
        }

        /// Scores of the `LANES·W` keys of the K block at `j0` for `Q`
        /// queries: `p[x][j] = c·q_x·k_j + bias_j`, folding each into
        /// `vmax[x]` (a `Q × W` register tile, `W` vector loads and `Q`
        /// broadcasts per step).
        ///
        /// # Safety
        /// This module's target features; `j0 + LANES·W ≤ kbp` and the block
        /// at `j0` is `LANES·W` wide; every `q[x]` addresses `dh` floats.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn qk<const Q: usize, const W: usize>(
            t: &Tile<'_>,
            q: &[*const f32; Q],
            j0: usize,
            p: &mut [[f32; KB]; QB],
            vmax: &mut [V; Q],
        ) {
            let blk = t.kt[j0 * t.dh..(j0 + LANES * W) * t.dh].as_ptr();
            let mut a = [[setzero(); W]; Q];
            for d in 0..t.dh {
                let mut kv = [setzero(); W];
                for (y, kk) in kv.iter_mut().enumerate() {
                    // SAFETY: d·LANES·W + LANES·y + LANES ≤ LANES·W·dh, inside
                    // the sliced block.
                    *kk = unsafe { loadu(blk.add(d * LANES * W + LANES * y)) };
                }
                for (ax, qx) in a.iter_mut().zip(q) {
                    // SAFETY: d < dh, inside the query row.
                    let qb = unsafe { bcast(&*qx.add(d)) };
                    for (av, kk) in ax.iter_mut().zip(&kv) {
                        *av = fmadd(qb, *kk, *av);
                    }
                }
            }
            let vc = set1(t.c);
            for ((ax, pr), vm) in a.iter().zip(p.iter_mut()).zip(vmax.iter_mut()) {
                for (y, av) in ax.iter().enumerate() {
                    let off = j0 + LANES * y;
                    // SAFETY: off + LANES ≤ kbp ≤ KB for bias and the p row.
                    unsafe {
                        let sc = fmadd(*av, vc, loadu(t.bias.as_ptr().add(off)));
                        *vm = max(*vm, sc);
                        storeu(pr.as_mut_ptr().add(off), sc);
                    }
                }
            }
        }

        /// `acc[x][cb..cb + LANES·W] = corr[x]·acc[x][..] + Σ_j p[x][j]·v_j[cb..]`
        /// over the tile's keys, for `Q` queries (a `Q × W` register tile).
        ///
        /// # Safety
        /// This module's target features; `cb + LANES·W ≤ dhp`, the V block
        /// at `cb` is `LANES·W` wide, `acc.len() == Q·dhp`.
        #[inline]
        #[target_feature(enable = $feature)]
        unsafe fn pv<const Q: usize, const W: usize>(
            t: &Tile<'_>,
            p: &[[f32; KB]; QB],
            cb: usize,
            corr: &[f32; Q],
            acc: &mut [f32],
        ) {
            let dhp = t.dhp;
            let mut o = [[setzero(); W]; Q];
            for (x, ox) in o.iter_mut().enumerate() {
                let ar = &acc[x * dhp + cb..x * dhp + cb + LANES * W];
                let vc = set1(corr[x]);
                for (y, ov) in ox.iter_mut().enumerate() {
                    // SAFETY: LANES·y + LANES ≤ LANES·W = ar.len().
                    *ov = mul(vc, unsafe { loadu(ar.as_ptr().add(LANES * y)) });
                }
            }
            let blk = t.vp[cb * KB..cb * KB + t.kb * LANES * W].as_ptr();
            for j in 0..t.kb {
                let mut vv = [setzero(); W];
                for (y, vy) in vv.iter_mut().enumerate() {
                    // SAFETY: j·LANES·W + LANES·y + LANES ≤ kb·LANES·W, inside
                    // the sliced block.
                    *vy = unsafe { loadu(blk.add(j * LANES * W + LANES * y)) };
                }
                for (ox, pr) in o.iter_mut().zip(p) {
                    // SAFETY: j < kb ≤ KB.
                    let pb = unsafe { bcast(pr.get_unchecked(j)) };
                    for (ov, vy) in ox.iter_mut().zip(&vv) {
                        *ov = fmadd(pb, *vy, *ov);
                    }
                }
            }
            for (x, ox) in o.iter().enumerate() {
                let ar = &mut acc[x * dhp + cb..x * dhp + cb + LANES * W];
                for (y, ov) in ox.iter().enumerate() {
                    // SAFETY: LANES·y + LANES ≤ ar.len().
                    unsafe { storeu(ar.as_mut_ptr().add(LANES * y), *ov) };
                }
            }
        }

        /// `2^x` per lane for `x ≤ 0` (Cephes `exp2f` polynomial on the
        /// fraction, about 2 ulp); `x ≤ −127` (including −inf) gives exactly 0.
        #[inline]
        #[target_feature(enable = $feature)]
        fn exp2_ps(x: V) -> V {
            let x = max(x, set1(-127.0));
            // round to nearest through the 1.5·2²³ shifter: t's low bits hold n
            let magic = set1(12_582_912.0);
            let t = add(x, magic);
            let f = sub(x, sub(t, magic)); // in [-0.5, 0.5]
            let mut y = set1(1.535_336_2e-4);
            y = fmadd(y, f, set1(1.339_887_4e-3));
            y = fmadd(y, f, set1(9.618_437e-3));
            y = fmadd(y, f, set1(5.550_332_5e-2));
            y = fmadd(y, f, set1(2.402_264_8e-1));
            y = fmadd(y, f, set1(6.931_472e-1));
            y = fmadd(y, f, set1(1.0));
            // 2^n for n in [-127, 0]: (n + 127) << 23; n = −127 gives +0.0
            let pow2 = add_epi32(slli_epi32::<23>(cast_ps_si(t)), set1_epi32(127 << 23));
            mul(y, cast_si_ps(pow2))
        }

        #[cfg(test)]
        mod tests {
            use super::*;

            #[test]
            fn exp2_ps_matches_libm() {
                if !detected() {
                    return;
                }
                let mut worst = 0.0f32;
                let mut x = -130.0f32;
                while x <= 0.0 {
                    let xs: [f32; LANES] = core::array::from_fn(|i| x + i as f32 * 1e-3);
                    let mut got = [0.0f32; LANES];
                    // SAFETY: the features were detected above; LANES-element
                    // arrays.
                    unsafe { storeu(got.as_mut_ptr(), exp2_ps(loadu(xs.as_ptr()))) };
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
                let mut z = [1.0f32; LANES];
                // SAFETY: as above.
                unsafe { storeu(z.as_mut_ptr(), exp2_ps(set1(f32::NEG_INFINITY))) };
                assert_eq!(z, [0.0; LANES]);
            }
        }
    };
}

pub(super) use flash_kernel;
