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

use crate::layers::deform_block::DeformBlock;
use crate::layers::linear::Linear;
use crate::layers::mha::MhaBlock;
use crate::tracker::levels::{HeadDims, Pyramid, concat_rows};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::select::topk_desc;

/// Results of [`Rerank::forward`] for `n` queries.
#[derive(Clone, Debug, PartialEq)]
pub struct RerankOut {
    /// `(n, K)` patch indices, highest `c1` first.
    pub topk_idx: Vec<usize>,
    /// `(n, K, 2)` patch centres `(x, y)` in model pixels.
    pub topk_coords: Vec<f32>,
    /// `(n, K)` per-patch uncertainty logits.
    pub topk_unc: Vec<f32>,
    /// `(n, D)` re-ranked queries.
    pub q: Vec<f32>,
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
}

impl Rerank {
    /// Loads the module under `prefix` (`rerank_module` in the checkpoint).
    pub fn new(w: &Weights, prefix: &str, dims: &HeadDims) -> Result<Self, WeightError> {
        let d = dims.dim;
        let dd = dims.deform_dims();
        let encoder = (0..dims.rerank_layers)
            .map(|i| DeformBlock::new(w, &format!("{prefix}.local_patch_encoder.{i}"), &dd))
            .collect::<Result<_, _>>()?;
        let decoder = (0..dims.rerank_fusion_layers)
            .map(|i| MhaBlock::new(w, &format!("{prefix}.local_decoder.{i}"), d, dims.heads))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            encoder,
            decoder,
            sample_projection: Linear::new(w, &format!("{prefix}.sample_projection"), 2 * d, d)?,
            sample_uncertainty: Linear::new(w, &format!("{prefix}.sample_uncertainty"), d, 1)?,
            sample_query_fusion: Linear::new(w, &format!("{prefix}.sample_query_fusion"), 2 * d, d)?,
            dims: dims.clone(),
        })
    }

    /// The `K` best patches of each row of `c1 (n, P)`: `(n, K)` indices,
    /// descending (ties: lower index first).
    pub fn topk(&self, c1: &[f32], n: usize) -> Vec<usize> {
        let (p, k) = (self.dims.p(), self.dims.top_k);
        assert_eq!(c1.len(), n * p, "rerank: c1 shape");
        let mut idx = vec![0usize; n * k];
        for (row, out) in c1.chunks_exact(p).zip(idx.chunks_exact_mut(k)) {
            topk_desc(row, out);
        }
        idx
    }

    /// Full module: `q (n, D)` (= `projection1` output), `c1 (n, P)`,
    /// `h` the `h_t` pyramid.
    pub fn forward(&self, q: &[f32], n: usize, c1: &[f32], h: &Pyramid, par: Par) -> RerankOut {
        let idx = self.topk(c1, n);
        self.forward_topk(q, n, idx, h, par)
    }

    /// The module after top-k selection, from given `topk_idx (n, K)`.
    pub fn forward_topk(&self, q: &[f32], n: usize, topk_idx: Vec<usize>, h: &Pyramid, par: Par) -> RerankOut {
        let (d, k) = (self.dims.dim, self.dims.top_k);
        assert_eq!(q.len(), n * d, "rerank: query shape");
        assert_eq!(topk_idx.len(), n * k, "rerank: top-k shape");
        let nk = n * k;

        // (n·K, 2) patch centres and their (n·K, 1, 2) references
        let topk_coords: Vec<f32> = topk_idx.iter().flat_map(|&i| self.dims.patch_centre(i)).collect();
        let refs = self.dims.ref_points(&topk_coords);

        // (n·K, D) one copy of each query per patch
        let q_rep: Vec<f32> = q.chunks_exact(d).flat_map(|r| (0..k).flat_map(move |_| r.iter().copied())).collect();
        let mut local = q_rep.clone();
        for block in &self.encoder {
            let v = block.project_value(&h.tokens, h.len(), par);
            local = block.forward_projected(&local, nk, &v, &h.levels, &refs, 1, par);
        }

        // (n·K, D) s = sample_projection([q, patch])
        let s = self.sample_projection.apply(&concat_rows(&q_rep, d, &local, d, nk), nk, par);
        // (n·K) uncertainty logits
        let topk_unc = self.sample_uncertainty.apply(&s, nk, par);

        // (n, D) query attends to its K projected patches
        let mut fused = q.to_vec();
        for block in &self.decoder {
            fused = block.forward(&fused, &s, &s, n, 1, k, None, par);
        }

        // (n, D) sample_query_fusion([q, fused])
        let q_out = self.sample_query_fusion.apply(&concat_rows(q, d, &fused, d, n), n, par);
        RerankOut { topk_idx, topk_coords, topk_unc, q: q_out }
    }
}
