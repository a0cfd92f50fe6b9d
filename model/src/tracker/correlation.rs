//! Multi-scale cosine correlation of queries with a feature map
//! (reference `TrackOn.correlation`, `cnn_corr = False`).
//!
//! `F.normalize(q)`; the map's levels (the grid and avg-pools 2, 4, 8, …)
//! are pooled *then* L2-normalised per position (eps 1e-12); one dot-product
//! map per level; each bilinearly upsampled to `H'×W'`
//! (`align_corners=False`); a 1x1 convolution without bias (one learned
//! weight per level) sums them into `(N, P)`.

use crate::layers::parallel::{chunk_size, for_each_rows_mut, map_chunks};
use crate::tracker::levels::{HeadDims, Pyramid};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, linear};
use trackon_kernels::norm::l2_normalize_rows;
use trackon_kernels::resize::resize_bilinear;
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
    /// Pools `map (h·w, d)` into `n_levels` levels and normalises each token.
    pub fn new(map: &[f32], h: usize, w: usize, d: usize, n_levels: usize) -> Self {
        let mut pyramid = Pyramid::new(map, h, w, d, n_levels);
        l2_normalize_rows(&mut pyramid.tokens, d, NORM_EPS);
        Self { pyramid, h, w }
    }

    /// The target of a `(P, D)` map on the heads' grid.
    pub fn of_map(map: &[f32], dims: &HeadDims) -> Self {
        Self::new(map, dims.h_prime(), dims.w_prime(), dims.dim, dims.levels)
    }
}

/// The learned per-level weights of the correlation (`corr_layer`).
#[derive(Clone, Debug, PartialEq)]
pub struct Correlation {
    /// `(levels)` weights of the 1x1 convolution over the level maps.
    pub weight: Vec<f32>,
}

impl Correlation {
    /// Loads `{prefix}.weight (1, levels, 1, 1)` (no bias).
    pub fn new(w: &Weights, prefix: &str, levels: usize) -> Result<Self, WeightError> {
        Ok(Self {
            weight: w
                .get(&format!("{prefix}.weight"), &[1, levels, 1, 1])?
                .to_vec(),
        })
    }

    /// `corr(q (n, D), target)` → `(n, H'·W')`.
    pub fn forward(&self, q: &[f32], n: usize, target: &CorrTarget, par: Par) -> Vec<f32> {
        let d = target.pyramid.dim;
        let p = target.h * target.w;
        assert_eq!(q.len(), n * d, "correlation: query shape");
        // (n, P) weighted sum of the upsampled level maps, computed per
        // chunk of queries (in parallel: the resizes are single-threaded).
        let mut out = vec![0.0; n * p];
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
    pub fn topk(&self, q: &[f32], n: usize, target: &CorrTarget, k: usize, par: Par) -> Vec<usize> {
        let d = target.pyramid.dim;
        let p = target.h * target.w;
        assert_eq!(q.len(), n * d, "correlation: query shape");
        let chunk = chunk_size(par, n, 8, 64);
        map_chunks(par, n, chunk, |a0, a1, inner| {
            let c = a1 - a0;
            let mut out = vec![0.0; c * p];
            self.block(&q[a0 * d..a1 * d], c, target, &mut out, inner);
            let mut idx = vec![0usize; c * k];
            for (row, o) in out.chunks_exact(p).zip(idx.chunks_exact_mut(k)) {
                if k == 1 {
                    o[0] = argmax(row);
                } else {
                    topk_desc(row, o);
                }
            }
            idx
        })
        .concat()
    }

    /// `out (c, P) = corr(q (c, D), target)`.
    fn block(&self, q: &[f32], c: usize, target: &CorrTarget, out: &mut [f32], par: Par) {
        let d = target.pyramid.dim;
        let (h, w) = (target.h, target.w);
        let p = h * w;
        assert_eq!(target.pyramid.levels.len(), self.weight.len(), "correlation: level count");
        // (c, D) unit queries
        let mut qn = q.to_vec();
        l2_normalize_rows(&mut qn, d, NORM_EPS);
        let mut up = vec![0.0; c * p];
        let mut cl = Vec::new();
        out.fill(0.0);
        for (l, lv) in target.pyramid.levels.iter().enumerate() {
            let pl = lv.h * lv.w;
            // (c, h_l·w_l) cosine map of level l
            cl.clear();
            cl.resize(c * pl, 0.0);
            crate::layers::flops::gemm(c, pl, d);
            linear(&qn, c, d, target.pyramid.level(l), pl, None, Act::None, &mut cl, par);
            let wl = self.weight[l];
            let src: &[f32] = if lv.h == h && lv.w == w {
                &cl
            } else {
                // (c, H', W') upsampled
                resize_bilinear(&cl, c, lv.h, lv.w, h, w, false, &mut up);
                &up
            };
            for (o, v) in out.iter_mut().zip(src) {
                *o += wl * v;
            }
        }
    }
}
