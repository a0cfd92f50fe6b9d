//! Sizes of the tracker heads, and the multi-level token features their
//! deformable blocks attend to.
//!
//! A `(P, D)` token map on the `H'×W'` feature grid becomes a pyramid of
//! `levels` token lists: the grid itself and average pools with kernel =
//! stride `2, 4, 8, …` (floor), concatenated (reference
//! `get_deformable_inputs`). A query's deformable reference point is its
//! target position divided by `(Win, Hin)` and clamped to `[0, 1]`, the same
//! on every level.

use crate::layers::deform_block::DeformDims;
use crate::layers::linear::Linear;
use crate::weights::WeightError;
use trackon_kernels::Par;
use trackon_kernels::conv::avg_pool_hwc_on;
use trackon_kernels::sample::Level;
use trackon_kernels::scratch::Buf;

/// Every size the tracker heads (correlation, re-ranking, offset,
/// visibility, memory write) need.
#[derive(Clone, Debug, PartialEq)]
pub struct HeadDims {
    /// Tracker width `D`.
    pub dim: usize,
    /// Feature stride `S` (model pixels per grid cell).
    pub stride: usize,
    /// Model input `(Hin, Win)`.
    pub input_hw: (usize, usize),
    /// Attention heads of every MSDA / MHA in the heads (8).
    pub heads: usize,
    /// Pyramid levels of the deformable blocks and the correlation (4).
    pub levels: usize,
    /// MSDA sampling points per head and level (4).
    pub points: usize,
    /// FFN hidden width multiplier of the blocks (4).
    pub ffn_mult: usize,
    /// LayerNorm epsilon of the blocks and the offset layer (1e-5).
    pub ln_eps: f32,
    /// Re-ranked patches per query `K` (`top_k_regions`, 16).
    pub top_k: usize,
    /// Deformable blocks of the re-ranking patch encoder.
    pub rerank_layers: usize,
    /// MHA blocks fusing the query with its top-k patches.
    pub rerank_fusion_layers: usize,
    /// Deformable blocks of the offset head.
    pub offset_layers: usize,
    /// Deformable blocks of the spatial-memory writer.
    pub writer_layers: usize,
}

impl HeadDims {
    /// The official Track-On v1 heads: D = 256, stride 4, input 384x512,
    /// 8 heads, 4 levels, 4 points, top-16, 3 / 1 / 3 / 3 layers.
    pub fn official() -> Self {
        Self {
            dim: 256,
            stride: 4,
            input_hw: (384, 512),
            heads: 8,
            levels: 4,
            points: 4,
            ffn_mult: 4,
            ln_eps: 1e-5,
            top_k: 16,
            rerank_layers: 3,
            rerank_fusion_layers: 1,
            offset_layers: 3,
            writer_layers: 3,
        }
    }

    /// Checks that the sizes are usable: the input divides by the stride,
    /// the coarsest pyramid level is non-empty, `D` divides by the heads and
    /// `top_k ≤ P`.
    pub fn validate(&self) -> Result<(), WeightError> {
        let err = |m: String| Err(WeightError::Other(m));
        let (h, w) = self.input_hw;
        if self.stride == 0 || !h.is_multiple_of(self.stride) || !w.is_multiple_of(self.stride) {
            return err(format!(
                "input {h}x{w} is not a multiple of stride {}",
                self.stride
            ));
        }
        if self.levels == 0 || self.levels > 16 {
            return err(format!("unsupported level count {}", self.levels));
        }
        let k = 1usize << (self.levels - 1);
        if self.h_prime() < k || self.w_prime() < k {
            return err(format!(
                "grid {}x{} too small for {} levels",
                self.h_prime(),
                self.w_prime(),
                self.levels
            ));
        }
        if self.heads == 0 || self.dim == 0 || !self.dim.is_multiple_of(self.heads) {
            return err(format!(
                "width {} is not a multiple of {} heads",
                self.dim, self.heads
            ));
        }
        if self.top_k == 0 || self.top_k > self.p() {
            return err(format!(
                "top_k {} out of range for {} patches",
                self.top_k,
                self.p()
            ));
        }
        Ok(())
    }

    /// Grid height `H' = Hin / S`.
    pub fn h_prime(&self) -> usize {
        self.input_hw.0 / self.stride
    }

    /// Grid width `W' = Win / S`.
    pub fn w_prime(&self) -> usize {
        self.input_hw.1 / self.stride
    }

    /// Patches `P = H'·W'`.
    pub fn p(&self) -> usize {
        self.h_prime() * self.w_prime()
    }

    /// Sizes of one deformable block of the heads.
    pub fn deform_dims(&self) -> DeformDims {
        DeformDims {
            dim: self.dim,
            heads: self.heads,
            levels: self.levels,
            points: self.points,
            hidden: self.ffn_mult * self.dim,
            eps: self.ln_eps,
        }
    }

    /// Centre of patch `k` in model pixels:
    /// `((k mod W')·S + S/2, (k div W')·S + S/2)`.
    pub fn patch_centre(&self, k: usize) -> [f32; 2] {
        let s = self.stride as f32;
        let wp = self.w_prime();
        [(k % wp) as f32 * s + 0.5 * s, (k / wp) as f32 * s + 0.5 * s]
    }

    /// Deformable reference of a model-pixel position `p = (x, y)`:
    /// `clamp(p / (Win, Hin), 0, 1)`.
    pub fn ref_point(&self, p: [f32; 2]) -> [f32; 2] {
        let (h, w) = self.input_hw;
        [
            (p[0] / w as f32).clamp(0.0, 1.0),
            (p[1] / h as f32).clamp(0.0, 1.0),
        ]
    }

    /// Reference points `(n, 1, 2)` (one level, broadcast by MSDA) of the
    /// model-pixel positions `points (n, 2)`.
    pub fn ref_points(&self, points: &[f32]) -> Buf<f32> {
        Buf::collect(
            points.len(),
            points
                .chunks_exact(2)
                .flat_map(|p| self.ref_point([p[0], p[1]])),
        )
    }
}

/// `dst ← src` (equal lengths), in one band per thread of `par` when
/// `pyr_par` is on: a 12 MiB level-0 copy is otherwise one thread's stream
/// of page faults and stores while the other waits.
fn copy_on(dst: &mut [f32], src: &[f32], par: Par) {
    assert_eq!(dst.len(), src.len(), "pyramid: copy of unequal maps");
    let t = par.threads();
    if t <= 1 || dst.is_empty() || !crate::layers::parallel::opt_enabled("pyr_par") {
        return dst.copy_from_slice(src);
    }
    let band = dst.len().div_ceil(t);
    par.install(|| {
        trackon_kernels::par::run_bands_mut(dst, band, &|i, b| {
            b.copy_from_slice(&src[i * band..][..b.len()])
        })
    });
}

/// The pooled levels of a token map, concatenated as MSDA value tokens.
#[derive(Clone, Debug, PartialEq)]
pub struct Pyramid {
    /// `(sum_l h_l·w_l, D)` tokens, level 0 (the grid itself) first.
    pub tokens: Buf<f32>,
    /// Level geometry, finest first; `levels[l]` is pooled by `2^l`.
    pub levels: Buf<Level>,
    /// Token width `D`.
    pub dim: usize,
    /// `pooled[l]`: level `l ≥ 1` is the average pool of level 0 (false
    /// for a level built otherwise, like the re-ranker's quirky one).
    pub pooled: Buf<bool>,
}

impl Pyramid {
    /// Builds `n_levels` levels of `map (h·w, d)` on an `h×w` grid: the map
    /// and its average pools with kernel = stride `2^l` (floor), pooled on
    /// `par`'s threads.
    pub fn new(map: &[f32], h: usize, w: usize, d: usize, n_levels: usize, par: Par) -> Self {
        assert_eq!(map.len(), h * w * d, "pyramid: map shape");
        let mut levels = Buf::with_capacity(n_levels);
        let mut total = 0;
        for l in 0..n_levels {
            let k = 1usize << l;
            let lv = Level {
                h: h / k,
                w: w / k,
                start: total,
            };
            total += lv.h * lv.w;
            levels.push(lv);
        }
        // (total, d) all levels; every row written below (level 0 copied,
        // the others filled by the pool), so no zero fill first
        let mut tokens = Buf::<f32>::for_overwrite(total * d);
        copy_on(&mut tokens[..h * w * d], map, par);
        for (l, lv) in levels.iter().enumerate().skip(1) {
            let out = &mut tokens[lv.start * d..(lv.start + lv.h * lv.w) * d];
            avg_pool_hwc_on(map, h, w, d, 1 << l, out, par);
        }
        Self {
            tokens,
            levels,
            dim: d,
            pooled: (0..n_levels).map(|l| l > 0).collect(),
        }
    }

    /// `lin` (an MSDA `value_proj`) applied to every token, `(len, D')`.
    ///
    /// Linear maps commute with average pooling, so only level 0 is
    /// projected; the pooled levels are pooled from its projection (the
    /// same values up to rounding: about 1e-7 relative), the others
    /// projected as they are. Saves `1 − P / len` (a quarter with 4
    /// levels) of the projection.
    pub fn project_value(&self, lin: &Linear, par: Par) -> Buf<f32> {
        let (d, dout) = (self.dim, lin.d_out);
        assert_eq!(lin.d_in, d, "pyramid: projection width");
        let l0 = self.levels[0];
        let p = l0.h * l0.w;
        // every row written below: level 0 and the unpooled levels by their
        // projection, the pooled ones by avg_pool_hwc (it fills each output)
        let mut v = Buf::<f32>::for_overwrite(self.len() * dout);
        if !crate::layers::parallel::opt_enabled("pyr_proj") {
            lin.forward(&self.tokens, self.len(), &mut v, par);
            return v;
        }
        lin.forward(&self.tokens[..p * d], p, &mut v[..p * dout], par);
        let (v0, rest) = v.split_at_mut(p * dout);
        for (l, lv) in self.levels.iter().enumerate().skip(1) {
            let out = &mut rest[(lv.start - p) * dout..(lv.start - p + lv.h * lv.w) * dout];
            if self.pooled[l] && crate::layers::parallel::opt_enabled("pyr_proj") {
                avg_pool_hwc_on(v0, l0.h, l0.w, dout, 1 << l, out, par);
            } else {
                lin.forward(self.level(l), lv.h * lv.w, out, par);
            }
        }
        v
    }

    /// A pyramid of given levels `(tokens (h·w, d), h, w)`, none pooled
    /// (Track-On2's four projected backbone outputs).
    pub fn from_levels(levels: &[(&[f32], usize, usize)], d: usize) -> Self {
        let total: usize = levels.iter().map(|(_, h, w)| h * w).sum();
        let mut tokens = Buf::with_capacity(total * d);
        let mut lv = Buf::with_capacity(levels.len());
        for &(t, h, w) in levels {
            assert_eq!(t.len(), h * w * d, "pyramid: level shape");
            lv.push(Level {
                h,
                w,
                start: tokens.len() / d,
            });
            tokens.extend_from_slice(t);
        }
        Self {
            tokens,
            levels: lv,
            dim: d,
            pooled: (0..levels.len()).map(|_| false).collect(),
        }
    }

    /// The pyramid of a `(P, D)` map on the heads' `H'×W'` grid.
    pub fn of_map(map: &[f32], dims: &HeadDims, par: Par) -> Self {
        Self::new(
            map,
            dims.h_prime(),
            dims.w_prime(),
            dims.dim,
            dims.levels,
            par,
        )
    }

    /// Number of value tokens (all levels).
    pub fn len(&self) -> usize {
        self.tokens.len() / self.dim
    }

    /// True when the pyramid holds no token.
    pub fn is_empty(&self) -> bool {
        self.tokens.is_empty()
    }

    /// Tokens `(h_l·w_l, D)` of level `l`.
    pub fn level(&self, l: usize) -> &[f32] {
        let lv = self.levels[l];
        &self.tokens[lv.start * self.dim..(lv.start + lv.h * lv.w) * self.dim]
    }
}

/// Row-wise concatenation `[a | b]` of `a (n, da)` and `b (n, db)` into
/// `(n, da + db)` (PyTorch `cat(dim=-1)`).
pub fn concat_rows(a: &[f32], da: usize, b: &[f32], db: usize, n: usize) -> Buf<f32> {
    assert!(
        a.len() == n * da && b.len() == n * db,
        "concat_rows: shapes"
    );
    let mut out = Buf::with_capacity(n * (da + db));
    for i in 0..n {
        out.extend_from_slice(&a[i * da..(i + 1) * da]);
        out.extend_from_slice(&b[i * db..(i + 1) * db]);
    }
    out
}
