//! Re-ranking module (reference `Rerank_Module`): refine each query with
//! its `K` best-correlated patches.
//!
//! The `K` highest raw entries of `c1` per query (`torch.topk`, not NMS)
//! give patch centres; every (query, patch) pair runs the deformable patch
//! encoder over the `h_t` pyramid at its centre, starting from a copy of the
//! query; `s = sample_projection([q, patch])`, per-patch uncertainty logits
//! `sample_uncertainty(s)`; the fusion MHA blocks attend from the query (one
//! token) to its `K` projected patches (no mask); finally
//! `q = sample_query_fusion([q, fused])`.
//!
//! Reference quirk (kept: checkpoints were trained with it): the module
//! builds its own 4-level value pyramid, and its coarsest level is pooled
//! *after* the level-0 map was reshaped to tokens, i.e. `avg_pool2d(8)`
//! runs over the `(P, D)` token matrix itself and the `(P/8, D/8)` result
//! is reinterpreted as `(D, P/64)` and transposed. See [`rerank_pyramid`].

use crate::layers::deform_block::DeformBlock;
use crate::layers::linear::Linear;
use crate::layers::mha::MhaBlock;
use crate::tracker::levels::{HeadDims, Pyramid, concat_rows};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::sample::Level;
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::topk_desc;

/// Levels of the re-ranking pyramid in the reference (`num_level = 4`);
/// its coarsest one carries the token-matrix pooling quirk.
const QUIRK_LEVELS: usize = 4;

/// Whether the reference's coarsest re-ranking level exists for these
/// sizes: `(P/k)·(D/k) == D·(H'/k)·(W'/k)` with `k = 2^(levels−1)`, else the
/// reference's `view` fails.
fn quirk_level_fits(dims: &HeadDims) -> bool {
    let k = 1usize << (dims.levels - 1);
    (dims.p() / k) * (dims.dim / k) == dims.dim * (dims.h_prime() / k) * (dims.w_prime() / k)
}

/// The value pyramid the re-ranking module samples from `h_t (P, D)`.
///
/// Levels `0..L−1` are the usual grid and avg-pools (2, 4); with the
/// reference's 4 levels the last one reproduces its quirk: the `(P, D)`
/// token matrix `X` is average-pooled in `k×k` blocks (`k = 8`,
/// `Y[i][j] = mean X[k·i + a][k·j + b]`, `(P/k, D/k)` row-major), that
/// buffer is read as `(D, P_L)` (`P_L` = cells of the coarsest grid) and
/// transposed into `P_L` tokens of width `D`. The usual levels are pooled
/// on `par`'s threads.
pub fn rerank_pyramid(h_t: &[f32], dims: &HeadDims, par: Par) -> Pyramid {
    let mut pyr = Pyramid::of_map(h_t, dims, par);
    if dims.levels != QUIRK_LEVELS {
        return pyr;
    }
    assert!(
        quirk_level_fits(dims),
        "rerank pyramid: sizes the reference cannot reshape"
    );
    let (p, d) = (dims.p(), dims.dim);
    let k = 1usize << (dims.levels - 1);
    let (rows, cols) = (p / k, d / k);
    let inv = (k * k) as f32;
    // (P/k · D/k) block means of the token matrix, row-major
    let mut y = Buf::<f32>::zeros(rows * cols);
    for i in 0..rows {
        for j in 0..cols {
            let mut s = 0.0f32;
            for a in 0..k {
                for b in 0..k {
                    s += h_t[(k * i + a) * d + k * j + b];
                }
            }
            y[i * cols + j] = s / inv;
        }
    }
    let last: Level = pyr.levels[dims.levels - 1];
    let pl = last.h * last.w;
    // (P_L, D) tokens: token q, channel c = y[c·P_L + q]
    pyr.pooled[dims.levels - 1] = false;
    let out = &mut pyr.tokens[last.start * d..(last.start + pl) * d];
    for q in 0..pl {
        for c in 0..d {
            out[q * d + c] = y[c * pl + q];
        }
    }
    pyr
}

/// Results of [`Rerank::forward`] for `n` queries.
#[derive(Clone, Debug, PartialEq)]
pub struct RerankOut {
    /// `(n, K)` patch indices, highest `c1` first.
    pub topk_idx: Buf<usize>,
    /// `(n, K, 2)` patch centres `(x, y)` in model pixels.
    pub topk_coords: Buf<f32>,
    /// `(n, K)` per-patch uncertainty logits.
    pub topk_unc: Buf<f32>,
    /// `(n, D)` re-ranked queries.
    pub q: Buf<f32>,
}

/// The re-ranking module's layers.
#[derive(Clone, Debug)]
pub struct Rerank {
    /// `{prefix}.local_patch_encoder.{i}`.
    pub encoder: Vec<DeformBlock>,
    /// `{prefix}.local_decoder.{i}`.
    pub decoder: Vec<MhaBlock>,
    /// `{prefix}.sample_projection`: `2D → D`.
    pub sample_projection: Linear,
    /// `{prefix}.sample_uncertainty`: `D → 1`.
    pub sample_uncertainty: Linear,
    /// `{prefix}.sample_query_fusion`: `2D → D`.
    pub sample_query_fusion: Linear,
    /// Sizes.
    pub dims: HeadDims,
    /// Whether the concatenations put the query first (`[q, patch]`,
    /// `[q, fused]`: v1) or second (`[patch, q]`, `[fused, q]`: Track-On2).
    pub query_first: bool,
}

/// Checkpoint names and concatenation order of a re-ranking module: the
/// computation of v1's `Rerank_Module` and Track-On2's (`model/reranking.py`)
/// is the same up to these.
#[derive(Clone, Debug, PartialEq)]
pub struct RerankLayout {
    /// Deformable patch encoder blocks: `{prefix}.{encoder}.{i}`.
    pub encoder: &'static str,
    /// Fusion MHA blocks, names under `{prefix}`.
    pub decoders: Vec<String>,
    /// `Linear(2D, D)` on the (query, patch) pairs.
    pub projection: &'static str,
    /// `Linear(D, 1)` per-patch uncertainty.
    pub uncertainty: &'static str,
    /// `Linear(2D, D)` on the (query, fused) pair.
    pub fusion: &'static str,
    /// See [`Rerank::query_first`].
    pub query_first: bool,
    /// Whether the v1 re-ranking pyramid quirk applies ([`rerank_pyramid`]).
    pub pyramid_quirk: bool,
}

impl RerankLayout {
    /// Track-On v1 (`rerank_module`).
    pub fn trackon(dims: &HeadDims) -> Self {
        Self {
            encoder: "local_patch_encoder",
            decoders: (0..dims.rerank_fusion_layers)
                .map(|i| format!("local_decoder.{i}"))
                .collect(),
            projection: "sample_projection",
            uncertainty: "sample_uncertainty",
            fusion: "sample_query_fusion",
            query_first: true,
            pyramid_quirk: true,
        }
    }

    /// Track-On2 (`reranking_head`, `model/reranking.py`): encoder
    /// `local_decoder`, one fusion block `fusion`, `fusion_layer([patch, q])`,
    /// `certainty_layer`, `final_projection_layer([fused, q])`; its
    /// `score_layer` is unused at inference. The pyramid is the four
    /// backbone levels themselves.
    pub fn trackon2() -> Self {
        Self {
            encoder: "local_decoder",
            decoders: vec!["fusion".into()],
            projection: "fusion_layer",
            uncertainty: "certainty_layer",
            fusion: "final_projection_layer",
            query_first: false,
            pyramid_quirk: false,
        }
    }
}

impl Rerank {
    /// Loads the module under `prefix` (`rerank_module` in the checkpoint).
    ///
    /// Fails when the sizes do not allow the reference's re-ranking pyramid
    /// (see [`rerank_pyramid`]).
    pub fn new(w: &Weights, prefix: &str, dims: &HeadDims) -> Result<Self, WeightError> {
        Self::with_layout(w, prefix, dims, &RerankLayout::trackon(dims))
    }

    /// Loads a re-ranking module of the given layout.
    pub fn with_layout(
        w: &Weights,
        prefix: &str,
        dims: &HeadDims,
        layout: &RerankLayout,
    ) -> Result<Self, WeightError> {
        if layout.pyramid_quirk && dims.levels == QUIRK_LEVELS && !quirk_level_fits(dims) {
            return Err(WeightError::Other(format!(
                "{prefix}: D = {} and a {}x{} grid do not fit the reference's re-ranking pyramid",
                dims.dim,
                dims.h_prime(),
                dims.w_prime()
            )));
        }
        let d = dims.dim;
        let dd = dims.deform_dims();
        let encoder = (0..dims.rerank_layers)
            .map(|i| DeformBlock::new(w, &format!("{prefix}.{}.{i}", layout.encoder), &dd))
            .collect::<Result<_, _>>()?;
        let decoder = layout
            .decoders
            .iter()
            .map(|name| MhaBlock::new(w, &format!("{prefix}.{name}"), d, dims.heads))
            .collect::<Result<_, _>>()?;
        let lin = |name: &str, din: usize, dout: usize| {
            Linear::new(w, &format!("{prefix}.{name}"), din, dout)
        };
        Ok(Self {
            encoder,
            decoder,
            sample_projection: lin(layout.projection, 2 * d, d)?,
            sample_uncertainty: lin(layout.uncertainty, d, 1)?,
            sample_query_fusion: lin(layout.fusion, 2 * d, d)?,
            dims: dims.clone(),
            query_first: layout.query_first,
        })
    }

    /// The `K` best patches of each row of `c1 (n, P)`: `(n, K)` indices,
    /// descending (ties: lower index first).
    pub fn topk(&self, c1: &[f32], n: usize) -> Buf<usize> {
        let (p, k) = (self.dims.p(), self.dims.top_k);
        assert_eq!(c1.len(), n * p, "rerank: c1 shape");
        let mut idx = Buf::<usize>::zeros(n * k);
        for (row, out) in c1.chunks_exact(p).zip(idx.chunks_exact_mut(k)) {
            topk_desc(row, out);
        }
        idx
    }

    /// Full module: `q (n, D)` (= `projection1` output), `c1 (n, P)`,
    /// `h` the re-ranking pyramid of `h_t` from [`rerank_pyramid`] (not the
    /// plain [`Pyramid`] the other heads use).
    pub fn forward(&self, q: &[f32], n: usize, c1: &[f32], h: &Pyramid, par: Par) -> RerankOut {
        let idx = self.topk(c1, n);
        self.forward_topk(q, n, idx, h, par)
    }

    /// The module after top-k selection, from given `topk_idx (n, K)`;
    /// `h` from [`rerank_pyramid`].
    pub fn forward_topk(
        &self,
        q: &[f32],
        n: usize,
        topk_idx: Buf<usize>,
        h: &Pyramid,
        par: Par,
    ) -> RerankOut {
        let (d, k) = (self.dims.dim, self.dims.top_k);
        assert_eq!(q.len(), n * d, "rerank: query shape");
        assert_eq!(topk_idx.len(), n * k, "rerank: top-k shape");
        let nk = n * k;

        // (n·K, 2) patch centres and their (n·K, 1, 2) references
        let topk_coords = Buf::collect(
            nk * 2,
            topk_idx.iter().flat_map(|&i| self.dims.patch_centre(i)),
        );
        let refs = self.dims.ref_points(&topk_coords);

        // (n·K, D) one copy of each query per patch
        let q_rep = Buf::collect(
            nk * d,
            q.chunks_exact(d)
                .flat_map(|r| (0..k).flat_map(move |_| r.iter().copied())),
        );
        let mut local = q_rep.clone();
        for block in &self.encoder {
            let v = h.project_value(&block.mha.value_proj, par);
            local = block.forward_projected(&local, nk, &v, &h.levels, &refs, 1, par);
        }

        // (n·K, D) s = sample_projection([q, patch])
        let pairs = if self.query_first {
            concat_rows(&q_rep, d, &local, d, nk)
        } else {
            concat_rows(&local, d, &q_rep, d, nk)
        };
        let s = self.sample_projection.apply(&pairs, nk, par);
        drop((q_rep, local));
        // (n·K) uncertainty logits
        let topk_unc = self.sample_uncertainty.apply(&s, nk, par);

        // (n, D) query attends to its K projected patches
        let mut fused = Buf::from_slice(q);
        for block in &self.decoder {
            fused = block.forward(&fused, &s, &s, n, 1, k, None, par);
        }

        // (n, D) sample_query_fusion([q, fused])
        let pair = if self.query_first {
            concat_rows(q, d, &fused, d, n)
        } else {
            concat_rows(&fused, d, q, d, n)
        };
        let q_out = self.sample_query_fusion.apply(&pair, n, par);
        RerankOut {
            topk_idx,
            topk_coords,
            topk_unc,
            q: q_out,
        }
    }
}
