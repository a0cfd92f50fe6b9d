//! Multi-scale cosine correlation of queries with a feature map
//! (reference `TrackOn.correlation`, `cnn_corr = False`).
//!
//! `F.normalize(q)`; the map's levels (the grid and avg-pools 2, 4, 8, …)
//! are pooled *then* L2-normalised per position (eps 1e-12); one dot-product
//! map per level; each bilinearly upsampled to `H'×W'`
//! (`align_corners=False`); a 1x1 convolution without bias (one learned
//! weight per level) sums them into `(N, P)`.

use crate::layers::linear::Linear;
use crate::layers::parallel::{chunk_size, for_each_rows_mut, opt_enabled};
use crate::tracker::levels::{HeadDims, Pyramid};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, PackedWeight, linear};
use trackon_kernels::norm::l2_normalize_rows;
use trackon_kernels::resize::{add_resize_bilinear_scaled, resize_bilinear};
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::{argmax, topk_desc};

/// `F.normalize` epsilon.
const NORM_EPS: f32 = 1e-12;

/// The fused correlation target `G (P, D)` of [`Correlation::fuse`], held
/// the way the correlation products read it.
///
/// Each chunk of queries is one product against all of `G`, and a product
/// packs its B first: with the plain rows every chunk packed `G` again (at
/// the official size 12 MiB, 8 chunks in each of the two correlations of a
/// frame; 29 GFLOP/s instead of the 55 a thread reaches on packed operands).
/// Packed once, into a pooled buffer on the frame's threads, the chunks
/// read the panels they would have made: the same products, bit for bit
/// (tested). `TRACKON_NO_OPT=corr_packed` keeps the plain rows.
pub enum FusedTarget {
    /// `Gᵀ` packed as the GEMM's B: a bias-free layer `D → P`.
    Packed(Linear),
    /// The `(P, D)` rows, and `D`.
    Rows(Buf<f32>, usize),
}

impl FusedTarget {
    /// `g (P, D)` held as [`FusedTarget::Packed`] unless
    /// `TRACKON_NO_OPT=corr_packed` (or it is empty), packing on `par`'s
    /// threads.
    pub fn new(g: Buf<f32>, d: usize, par: Par) -> Self {
        assert!(
            d > 0 && g.len().is_multiple_of(d),
            "correlation: fused target shape"
        );
        if opt_enabled("corr_packed") && !g.is_empty() {
            Self::Packed(Linear::from_packed(PackedWeight::pooled(
                &g,
                g.len() / d,
                d,
                par,
            )))
        } else {
            Self::Rows(g, d)
        }
    }

    /// `(P, D)`.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            Self::Packed(l) => (l.d_out, l.d_in),
            Self::Rows(g, d) => (g.len() / d, *d),
        }
    }

    /// `out (c, P) = qn (c, D) · Gᵀ` on `par`.
    fn product(&self, qn: &[f32], c: usize, out: &mut [f32], par: Par) {
        match self {
            Self::Packed(l) => l.forward(qn, c, out, par),
            Self::Rows(g, d) => {
                let p = g.len() / d;
                crate::layers::flops::gemm(c, p, *d);
                linear(qn, c, *d, g, p, None, Act::None, out, par);
            }
        }
    }
}

/// A feature map prepared for correlation: every level pooled and
/// L2-normalised per position (compute once per frame, use for c1 and c2).
#[derive(Clone, Debug)]
pub struct CorrTarget {
    /// The normalised levels; geometry as in [`Pyramid`].
    pub pyramid: Pyramid,
    /// Full grid height `H'`.
    pub h: usize,
    /// Full grid width `W'`.
    pub w: usize,
    /// Each level's tokens packed as the correlation products' B
    /// ([`CorrTarget::packed`]; `pyramid.tokens` is then empty), or empty:
    /// the products pack `pyramid`'s tokens per chunk of queries. Level
    /// `l` as a bias-free layer `D → h_l·w_l`.
    packed: PackedLevels,
}

/// Most levels a [`CorrTarget`] packs once per frame. The packed levels sit
/// in a fixed array, so that a frame's target allocates nothing beyond the
/// scratch pool's buffers (a `Vec` of them was one heap allocation per
/// Track-On2 frame); a target with more levels keeps its rows, and the
/// products pack them per chunk (the same bits).
const MAX_PACKED_LEVELS: usize = 8;

/// The packed levels of a [`CorrTarget`], level `l` at index `l`; all
/// `None` for an unpacked target.
#[derive(Clone, Debug, Default)]
struct PackedLevels([Option<Linear>; MAX_PACKED_LEVELS]);

impl PackedLevels {
    /// Level `l`'s packed layer, if the target is packed.
    fn get(&self, l: usize) -> Option<&Linear> {
        self.0.get(l)?.as_ref()
    }

    /// How many levels are packed.
    fn len(&self) -> usize {
        self.0.iter().filter(|l| l.is_some()).count()
    }

    /// Whether the target is unpacked.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl CorrTarget {
    /// Pools `map (h·w, d)` into `n_levels` levels (on `par`'s threads) and
    /// normalises each token.
    pub fn new(map: &[f32], h: usize, w: usize, d: usize, n_levels: usize, par: Par) -> Self {
        let mut pyramid = Pyramid::new(map, h, w, d, n_levels, par);
        normalize_tokens(&mut pyramid.tokens, d, par);
        Self::unpacked(pyramid, h, w)
    }

    fn unpacked(pyramid: Pyramid, h: usize, w: usize) -> Self {
        Self {
            pyramid,
            h,
            w,
            packed: PackedLevels::default(),
        }
    }

    /// The same target with every level's `(h_l·w_l, D)` tokens packed once
    /// as the GEMM's B, on `par`'s threads, unless `TRACKON_NO_OPT` names
    /// `corr_packed` or the target has more than `MAX_PACKED_LEVELS` (8)
    /// levels (then it stays as it is). Each chunk of queries is one
    /// product per level, and a product packs its B first: Track-On2's two
    /// correlations packed the four levels (16 MiB at the released size)
    /// once per chunk of 64 queries. The same products, bit for bit
    /// ([`FusedTarget`]'s path). The packing replaces the tokens:
    /// `pyramid.tokens` is left empty (its geometry stays), so that the
    /// frame holds one copy of them.
    pub fn packed(mut self, par: Par) -> Self {
        let n_levels = self.pyramid.levels.len();
        if opt_enabled("corr_packed") && n_levels <= MAX_PACKED_LEVELS {
            let d = self.pyramid.dim;
            for l in 0..n_levels {
                let lv = &self.pyramid.levels[l];
                let w = PackedWeight::pooled(self.pyramid.level(l), lv.h * lv.w, d, par);
                self.packed.0[l] = Some(Linear::from_packed(w));
            }
            self.pyramid.tokens = Buf::default();
        }
        self
    }

    /// A target of given levels (Track-On2: `f4, f8, f16, f32`, level 0 the
    /// full `h×w` grid), each L2-normalised per position
    /// (`multiscale_correlation` of the Track-On2 `model/trackon.py`),
    /// normalised on `par`'s threads.
    pub fn from_levels(levels: &[(&[f32], usize, usize)], d: usize, par: Par) -> Self {
        let mut pyramid = Pyramid::from_levels(levels, d);
        normalize_tokens(&mut pyramid.tokens, d, par);
        let (_, h, w) = levels[0];
        Self::unpacked(pyramid, h, w)
    }

    /// The target of a `(P, D)` map on the heads' grid.
    pub fn of_map(map: &[f32], dims: &HeadDims, par: Par) -> Self {
        let mut pyramid = Pyramid::of_map(map, dims, par);
        normalize_tokens(&mut pyramid.tokens, dims.dim, par);
        let (h, w) = (dims.h_prime(), dims.w_prime());
        Self::unpacked(pyramid, h, w)
    }
}

/// `l2_normalize_rows` of the `(·, d)` tokens, in row chunks on `par`'s
/// threads (switch `l2_par`; each row is normalised on its own, so the bits
/// do not depend on the split).
fn normalize_tokens(tokens: &mut [f32], d: usize, par: Par) {
    if d == 0 || par.threads() <= 1 || !opt_enabled("l2_par") {
        return l2_normalize_rows(tokens, d, NORM_EPS);
    }
    let rows = tokens.len() / d;
    let per = chunk_size(par, rows, 256, 4096);
    for_each_rows_mut(par, tokens, d, per, |_, piece, _| {
        l2_normalize_rows(piece, d, NORM_EPS)
    });
}

/// The learned per-level weights of the correlation (`corr_layer`).
#[derive(Clone, Debug, PartialEq)]
pub struct Correlation {
    /// `(levels)` weights of the 1x1 convolution over the level maps.
    pub weight: Vec<f32>,
    /// Bias of that convolution: 0 in v1 (`bias=False`), learned in
    /// Track-On2 (`ms_corr_proj = nn.Conv2d(4, 1, 1)`, `model/trackon.py`).
    pub bias: f32,
}

impl Correlation {
    /// Loads `{prefix}.weight (1, levels, 1, 1)` (no bias).
    pub fn new(w: &Weights, prefix: &str, levels: usize) -> Result<Self, WeightError> {
        Ok(Self {
            weight: w
                .get(&format!("{prefix}.weight"), &[1, levels, 1, 1])?
                .to_vec(),
            bias: 0.0,
        })
    }

    /// Loads `{prefix}.weight (1, levels, 1, 1)` and `{prefix}.bias (1)`.
    pub fn with_bias(w: &Weights, prefix: &str, levels: usize) -> Result<Self, WeightError> {
        Ok(Self {
            bias: w.get(&format!("{prefix}.bias"), &[1])?[0],
            ..Self::new(w, prefix, levels)?
        })
    }

    /// `corr(q (n, D), target)` → `(n, H'·W')`.
    pub fn forward(&self, q: &[f32], n: usize, target: &CorrTarget, par: Par) -> Buf<f32> {
        let d = target.pyramid.dim;
        let p = target.h * target.w;
        assert_eq!(q.len(), n * d, "correlation: query shape");
        // (n, P) weighted sum of the upsampled level maps, computed per
        // chunk of queries (in parallel: the resizes are single-threaded).
        let mut out = Buf::<f32>::zeros(n * p);
        let chunk = chunk_size(par, n, 8, 64);
        for_each_rows_mut(par, &mut out, p, chunk, |r0, out, inner| {
            let c = out.len() / p;
            self.block(&q[r0 * d..(r0 + c) * d], c, target, out, inner);
        });
        out
    }

    /// The `k` best patches of each row of `corr(q, target)` (descending,
    /// as [`trackon_kernels::select::topk_desc`]) without keeping the
    /// `(n, P)` map: rows are computed and reduced chunk by chunk (the
    /// same values as [`Correlation::forward`]). `k = 1` is the argmax.
    pub fn topk(&self, q: &[f32], n: usize, target: &CorrTarget, k: usize, par: Par) -> Buf<usize> {
        let d = target.pyramid.dim;
        let p = target.h * target.w;
        assert_eq!(q.len(), n * d, "correlation: query shape");
        topk_by_chunks(par, n, p, k, |a0, c, out, inner| {
            self.block(&q[a0 * d..(a0 + c) * d], c, target, out, inner)
        })
    }

    /// The fused target `G (P, D) = Σ_l w_l · up_l(F̂_l)`: bilinear
    /// upsampling (align_corners=False) is linear along the grid, so
    /// `Σ_l w_l · up_l(q̂·F̂_lᵀ) = q̂·Gᵀ` — one GEMM per correlation instead
    /// of one per level plus the upsampling of every `(n, h_l·w_l)` map
    /// (the same values up to rounding). Build once per frame, use for
    /// `c1` and `c2` with [`Correlation::forward_fused`] /
    /// [`Correlation::topk_fused`].
    pub fn fuse(&self, target: &CorrTarget, par: Par) -> FusedTarget {
        assert!(
            target.packed.is_empty(),
            "correlation: fuse reads the tokens of an unpacked target"
        );
        let d = target.pyramid.dim;
        let (h, w) = (target.h, target.w);
        let p = h * w;
        assert_eq!(
            target.pyramid.levels.len(),
            self.weight.len(),
            "correlation: level count"
        );
        let mut g = Buf::<f32>::zeros(p * d);
        // Output rows in parallel bands; each adds every level's upsampled,
        // weighted tokens (contiguous in D).
        let band = h.div_ceil(4 * par.threads()).max(1);
        for_each_rows_mut(par, &mut g, w * d, band, |y0, out, _| {
            let rows = out.len() / (w * d);
            for (l, lv) in target.pyramid.levels.iter().enumerate() {
                let wl = self.weight[l];
                let f = target.pyramid.level(l);
                let (sh, sw) = (lv.h as f32 / h as f32, lv.w as f32 / w as f32);
                let axis = |inp: usize, scale: f32, i: usize| -> (usize, usize, f32) {
                    let s = (scale * (i as f32 + 0.5) - 0.5).max(0.0);
                    let i0 = (s as usize).min(inp - 1);
                    let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
                    (i0, i1, s - i0 as f32)
                };
                for yr in 0..rows {
                    let yo = y0 + yr;
                    let (a0, a1, ly) = if lv.h == h {
                        (yo, yo, 0.0)
                    } else {
                        axis(lv.h, sh, yo)
                    };
                    for xo in 0..w {
                        let o = &mut out[(yr * w + xo) * d..(yr * w + xo + 1) * d];
                        if lv.h == h && lv.w == w {
                            for (o, v) in o
                                .iter_mut()
                                .zip(&f[(yo * w + xo) * d..(yo * w + xo + 1) * d])
                            {
                                *o += wl * v;
                            }
                            continue;
                        }
                        let (b0, b1, lx) = axis(lv.w, sw, xo);
                        let r = |y: usize, x: usize| &f[(y * lv.w + x) * d..(y * lv.w + x + 1) * d];
                        let (p00, p01, p10, p11) = (r(a0, b0), r(a0, b1), r(a1, b0), r(a1, b1));
                        for c in 0..d {
                            let v = (1.0 - ly) * ((1.0 - lx) * p00[c] + lx * p01[c])
                                + ly * ((1.0 - lx) * p10[c] + lx * p11[c]);
                            o[c] += wl * v;
                        }
                    }
                }
            }
        });
        FusedTarget::new(g, d, par)
    }

    /// `corr(q (n, D), ·)` → `(n, P)` from the fused target `g (P, D)` of
    /// [`Correlation::fuse`].
    pub fn forward_fused(&self, q: &[f32], n: usize, g: &FusedTarget, par: Par) -> Buf<f32> {
        let p = self.fused_rows(q, n, g);
        let d = g.shape().1;
        let mut out = Buf::<f32>::zeros(n * p);
        let chunk = chunk_size(par, n, 8, 64);
        for_each_rows_mut(par, &mut out, p, chunk, |r0, out, inner| {
            let c = out.len() / p;
            Self::fused_block(&q[r0 * d..(r0 + c) * d], c, g, out, inner);
        });
        if self.bias != 0.0 {
            out.iter_mut().for_each(|v| *v += self.bias);
        }
        out
    }

    /// [`Correlation::topk`] from the fused target (the bias, a constant
    /// per row, does not change the order and is left out).
    pub fn topk_fused(
        &self,
        q: &[f32],
        n: usize,
        g: &FusedTarget,
        k: usize,
        par: Par,
    ) -> Buf<usize> {
        let p = self.fused_rows(q, n, g);
        let d = g.shape().1;
        topk_by_chunks(par, n, p, k, |a0, c, out, inner| {
            Self::fused_block(&q[a0 * d..(a0 + c) * d], c, g, out, inner)
        })
    }

    /// `P` of the fused target, after checking `q` is `(n, D)`.
    fn fused_rows(&self, q: &[f32], n: usize, g: &FusedTarget) -> usize {
        let (p, d) = g.shape();
        assert!(n > 0 && q.len() == n * d, "correlation: query shape");
        p
    }

    fn fused_block(q: &[f32], c: usize, g: &FusedTarget, out: &mut [f32], par: Par) {
        let mut qn = Buf::from_slice(q);
        l2_normalize_rows(&mut qn, g.shape().1, NORM_EPS);
        g.product(&qn, c, out, par);
    }

    /// `out (c, P) = corr(q (c, D), target)`.
    fn block(&self, q: &[f32], c: usize, target: &CorrTarget, out: &mut [f32], par: Par) {
        let d = target.pyramid.dim;
        let (h, w) = (target.h, target.w);
        let p = h * w;
        assert_eq!(
            target.pyramid.levels.len(),
            self.weight.len(),
            "correlation: level count"
        );
        // (c, D) unit queries
        let mut qn = Buf::from_slice(q);
        l2_normalize_rows(&mut qn, d, NORM_EPS);
        // (c, h, w) upsampled level, only with `TRACKON_NO_OPT=corr_resize`
        let fused = opt_enabled("corr_resize");
        let mut up = Buf::<f32>::zeros(if fused { 0 } else { c * p });
        let mut cl = Buf::<f32>::with_capacity(c * p);
        out.fill(0.0);
        for (l, lv) in target.pyramid.levels.iter().enumerate() {
            let pl = lv.h * lv.w;
            // (c, h_l·w_l) cosine map of level l
            cl.clear();
            cl.resize(c * pl, 0.0);
            match target.packed.get(l) {
                Some(lin) => lin.forward(&qn, c, &mut cl, par),
                None => {
                    crate::layers::flops::gemm(c, pl, d);
                    let f = target.pyramid.level(l);
                    linear(&qn, c, d, f, pl, None, Act::None, &mut cl, par);
                }
            }
            let wl = self.weight[l];
            let src: &[f32] = if lv.h == h && lv.w == w {
                &cl
            } else if fused {
                // out += wl · upsampled level, without the upsampled map
                // (the same bits as the two steps below)
                add_resize_bilinear_scaled(&cl, c, lv.h, lv.w, h, w, false, wl, out);
                continue;
            } else {
                // (c, H', W') upsampled
                resize_bilinear(&cl, c, lv.h, lv.w, h, w, false, &mut up);
                &up
            };
            for (o, v) in out.iter_mut().zip(src) {
                *o += wl * v;
            }
        }
        if self.bias != 0.0 {
            out.iter_mut().for_each(|v| *v += self.bias);
        }
    }
}

/// `(n, k)` indices of the `k` best of each of `n` rows of `P` scores
/// (descending, as [`topk_desc`]; `k = 1` is the argmax), with the rows
/// written chunk by chunk by `rows(a0, c, out (c, P), inner)` into a
/// `(chunk, P)` scratch map that is reduced at once: the `(n, P)` map is
/// never held.
fn topk_by_chunks(
    par: Par,
    n: usize,
    p: usize,
    k: usize,
    rows: impl Fn(usize, usize, &mut [f32], Par) + Sync + Send,
) -> Buf<usize> {
    let chunk = chunk_size(par, n, 8, 64);
    let mut idx = Buf::<usize>::zeros(n * k);
    for_each_rows_mut(par, &mut idx, k, chunk, |a0, idx, inner| {
        let c = idx.len() / k.max(1);
        let mut out = Buf::<f32>::zeros(c * p);
        rows(a0, c, &mut out, inner);
        for (row, o) in out.chunks_exact(p).zip(idx.chunks_exact_mut(k)) {
            if k == 1 {
                o[0] = argmax(row);
            } else {
                topk_desc(row, o);
            }
        }
    });
    idx
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Threaded normalisation gives the one-thread bits, over row counts
    /// that split unevenly into chunks, a zero row and a NaN row.
    #[test]
    fn threaded_normalisation_gives_the_one_thread_bits() {
        for (rows, d) in [(1usize, 8usize), (257, 16), (3000, 32), (12288 + 3, 4)] {
            let mut x: Vec<f32> = (0..rows * d)
                .map(|i| ((i * 2654435761usize) % 1000) as f32 / 250.0 - 2.0)
                .collect();
            x[..d].fill(0.0);
            if rows > 1 {
                x[d] = f32::NAN;
            }
            let mut want = x.clone();
            l2_normalize_rows(&mut want, d, NORM_EPS);
            for par in [Par::Rayon(2), Par::Rayon(3)] {
                let mut got = x.clone();
                normalize_tokens(&mut got, d, par);
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{rows} x {d} on {par:?}");
            }
        }
    }

    /// The packed fused target gives the plain rows' products bit for bit
    /// (chunks of 51 and 3 queries of an uneven 40 × 37 grid, one and two
    /// threads), and the chunked top-k reads them the same way.
    #[test]
    fn packed_fused_target_gives_the_rows_products() {
        let (p, d) = (40 * 37, 48);
        let val = |i: usize, s: usize| ((i * 2654435761usize + s) % 1000) as f32 / 250.0 - 2.0;
        let g: Vec<f32> = (0..p * d).map(|i| val(i, 7)).collect();
        let rows = FusedTarget::Rows(Buf::from_slice(&g), d);
        for par in [Par::Seq, Par::Rayon(2)] {
            let packed =
                FusedTarget::Packed(Linear::from_packed(PackedWeight::pooled(&g, p, d, par)));
            assert_eq!(packed.shape(), (p, d));
            for c in [51usize, 3] {
                let q: Vec<f32> = (0..c * d).map(|i| val(i, 11)).collect();
                let mut want = vec![0.0f32; c * p];
                let mut got = vec![f32::NAN; c * p];
                rows.product(&q, c, &mut want, Par::Seq);
                packed.product(&q, c, &mut got, par);
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{c} queries on {par:?}");
                let topk = |t: &FusedTarget| {
                    topk_by_chunks(par, c, p, 4, |a0, n, out, inner| {
                        Correlation::fused_block(&q[a0 * d..(a0 + n) * d], n, t, out, inner)
                    })
                };
                assert_eq!(&*topk(&packed), &*topk(&rows), "{c} queries on {par:?}");
            }
        }
    }

    /// A target whose levels are packed once gives the per-chunk packing's
    /// correlation maps and top-k bit for bit (Track-On2's four levels of
    /// an uneven grid, 130 queries: chunks of 64, 64 and 2; one and two
    /// threads).
    #[test]
    fn packed_levels_give_the_per_chunk_products() {
        let d = 24;
        let val = |i: usize, s: usize| ((i * 2654435761usize + s) % 1000) as f32 / 250.0 - 2.0;
        let grids = [(22usize, 30usize), (11, 15), (6, 8), (3, 4)];
        let maps: Vec<Vec<f32>> = grids
            .iter()
            .enumerate()
            .map(|(l, &(h, w))| (0..h * w * d).map(|i| val(i, l)).collect())
            .collect();
        let lv: Vec<(&[f32], usize, usize)> = maps
            .iter()
            .zip(grids)
            .map(|(m, (h, w))| (&m[..], h, w))
            .collect();
        let corr = Correlation {
            weight: vec![0.7, -0.3, 0.25, 1.1],
            bias: 0.125,
        };
        let n = 130;
        let q: Vec<f32> = (0..n * d).map(|i| val(i, 9)).collect();
        let plain = CorrTarget::from_levels(&lv, d, Par::Seq);
        assert!(plain.packed.is_empty());
        let want = corr.forward(&q, n, &plain, Par::Seq);
        let want_k = corr.topk(&q, n, &plain, 3, Par::Seq);
        for par in [Par::Seq, Par::Rayon(2)] {
            let packed = CorrTarget::from_levels(&lv, d, par).packed(par);
            // (none with TRACKON_NO_OPT=corr_packed)
            assert_eq!(
                packed.packed.len(),
                if opt_enabled("corr_packed") { 4 } else { 0 }
            );
            let got = corr.forward(&q, n, &packed, par);
            let same = got
                .iter()
                .zip(&*want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same && got.len() == want.len(), "maps on {par:?}");
            assert_eq!(
                &*corr.topk(&q, n, &packed, 3, par),
                &*want_k,
                "top-k on {par:?}"
            );
        }
    }
}
