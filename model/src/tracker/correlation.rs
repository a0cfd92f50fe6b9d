//! Multi-scale cosine correlation of queries with a feature map
//! (reference `TrackOn.correlation`, `cnn_corr = False`).
//!
//! `F.normalize(q)`; the map's levels (the grid and avg-pools 2, 4, 8, …)
//! are pooled *then* L2-normalised per position (eps 1e-12); one dot-product
//! map per level; each bilinearly upsampled to `H'×W'`
//! (`align_corners=False`); a 1x1 convolution without bias (one learned
//! weight per level) sums them into `(N, P)`.

use crate::layers::parallel::{chunk_size, for_each_rows_mut, opt_enabled};
use crate::tracker::levels::{HeadDims, Pyramid};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, linear};
use trackon_kernels::norm::l2_normalize_rows;
use trackon_kernels::resize::{add_resize_bilinear_scaled, resize_bilinear};
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::{argmax, topk_desc};

/// `F.normalize` epsilon.
const NORM_EPS: f32 = 1e-12;

/// A feature map prepared for correlation: every level pooled and
/// L2-normalised per position (compute once per frame, use for c1 and c2).
#[derive(Clone, Debug, PartialEq)]
pub struct CorrTarget {
    /// The normalised levels; geometry as in [`Pyramid`].
    pub pyramid: Pyramid,
    /// Full grid height `H'`.
    pub h: usize,
    /// Full grid width `W'`.
    pub w: usize,
}

impl CorrTarget {
    /// Pools `map (h·w, d)` into `n_levels` levels (on `par`'s threads) and
    /// normalises each token.
    pub fn new(map: &[f32], h: usize, w: usize, d: usize, n_levels: usize, par: Par) -> Self {
        let mut pyramid = Pyramid::new(map, h, w, d, n_levels, par);
        normalize_tokens(&mut pyramid.tokens, d, par);
        Self { pyramid, h, w }
    }

    /// A target of given levels (Track-On2: `f4, f8, f16, f32`, level 0 the
    /// full `h×w` grid), each L2-normalised per position
    /// (`multiscale_correlation` of the Track-On2 `model/trackon.py`),
    /// normalised on `par`'s threads.
    pub fn from_levels(levels: &[(&[f32], usize, usize)], d: usize, par: Par) -> Self {
        let mut pyramid = Pyramid::from_levels(levels, d);
        normalize_tokens(&mut pyramid.tokens, d, par);
        let (_, h, w) = levels[0];
        Self { pyramid, h, w }
    }

    /// The target of a `(P, D)` map on the heads' grid.
    pub fn of_map(map: &[f32], dims: &HeadDims, par: Par) -> Self {
        let mut pyramid = Pyramid::of_map(map, dims, par);
        normalize_tokens(&mut pyramid.tokens, dims.dim, par);
        let (h, w) = (dims.h_prime(), dims.w_prime());
        Self { pyramid, h, w }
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
    pub fn fuse(&self, target: &CorrTarget, par: Par) -> Buf<f32> {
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
        g
    }

    /// `corr(q (n, D), ·)` → `(n, P)` from the fused target `g (P, D)` of
    /// [`Correlation::fuse`].
    pub fn forward_fused(&self, q: &[f32], n: usize, g: &[f32], par: Par) -> Buf<f32> {
        let d = self.fused_dim(q, n, g);
        let p = g.len() / d;
        let mut out = Buf::<f32>::zeros(n * p);
        let chunk = chunk_size(par, n, 8, 64);
        for_each_rows_mut(par, &mut out, p, chunk, |r0, out, inner| {
            let c = out.len() / p;
            Self::fused_block(&q[r0 * d..(r0 + c) * d], c, d, g, out, inner);
        });
        if self.bias != 0.0 {
            out.iter_mut().for_each(|v| *v += self.bias);
        }
        out
    }

    /// [`Correlation::topk`] from the fused target (the bias, a constant
    /// per row, does not change the order and is left out).
    pub fn topk_fused(&self, q: &[f32], n: usize, g: &[f32], k: usize, par: Par) -> Buf<usize> {
        let d = self.fused_dim(q, n, g);
        let p = g.len() / d;
        topk_by_chunks(par, n, p, k, |a0, c, out, inner| {
            Self::fused_block(&q[a0 * d..(a0 + c) * d], c, d, g, out, inner)
        })
    }

    fn fused_dim(&self, q: &[f32], n: usize, g: &[f32]) -> usize {
        assert!(
            n > 0 && q.len().is_multiple_of(n),
            "correlation: query shape"
        );
        let d = q.len() / n;
        assert!(
            d > 0 && g.len().is_multiple_of(d),
            "correlation: fused target shape"
        );
        d
    }

    fn fused_block(q: &[f32], c: usize, d: usize, g: &[f32], out: &mut [f32], par: Par) {
        let p = g.len() / d;
        let mut qn = Buf::from_slice(q);
        l2_normalize_rows(&mut qn, d, NORM_EPS);
        crate::layers::flops::gemm(c, p, d);
        linear(&qn, c, d, g, p, None, Act::None, out, par);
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
            crate::layers::flops::gemm(c, pl, d);
            linear(
                &qn,
                c,
                d,
                target.pyramid.level(l),
                pl,
                None,
                Act::None,
                &mut cl,
                par,
            );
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
}
