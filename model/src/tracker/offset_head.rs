//! Offset head (reference `Offset_Head`): sub-patch refinement of the
//! argmax patch centre.
//!
//! From `qc = projection2(q)` (computed by the caller), the deformable
//! blocks attend to the `h_t` pyramid at the FIXED `p_patch` reference;
//! after each block the shared offset layer gives
//! `o = tanh(Linear(LN(q)))·S`; the last one counts: `p = p_patch + o`.

use crate::layers::deform_block::DeformBlock;
use crate::layers::linear::Linear;
use crate::layers::norm::LayerNorm;
use crate::tracker::levels::{HeadDims, Pyramid};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::tanh;
use trackon_kernels::scratch::Buf;

/// Results of [`OffsetHead::forward`] for `n` queries.
#[derive(Clone, Debug, PartialEq)]
pub struct OffsetOut {
    /// `(layers, n, 2)` offsets `(x, y)` in model pixels, one per block.
    pub offsets: Buf<f32>,
    /// `(n, 2)` final points `p_patch + offsets[last]` in model pixels.
    pub p: Buf<f32>,
}

/// The offset head's layers.
#[derive(Clone, Debug)]
pub struct OffsetHead {
    /// `{prefix}.local_transformer.{i}`.
    pub blocks: Vec<DeformBlock>,
    /// `{prefix}.offset_layer.0` (LayerNorm).
    pub norm: LayerNorm,
    /// `{prefix}.offset_layer.1`: `D → 2`.
    pub linear: Linear,
    /// Sizes.
    pub dims: HeadDims,
}

impl OffsetHead {
    /// Loads the head under `prefix` (`offset_head` in the checkpoint).
    pub fn new(w: &Weights, prefix: &str, dims: &HeadDims) -> Result<Self, WeightError> {
        Self::with_blocks_key(w, prefix, "local_transformer", dims)
    }

    /// As [`OffsetHead::new`] with the deformable blocks under
    /// `{prefix}.{blocks}.{i}` (Track-On2's `Prediction_Head` names them
    /// `offset_transformer`, `model/prediction_head.py`; the computation is
    /// the same).
    pub fn with_blocks_key(
        w: &Weights,
        prefix: &str,
        blocks: &str,
        dims: &HeadDims,
    ) -> Result<Self, WeightError> {
        let dd = dims.deform_dims();
        let blocks = (0..dims.offset_layers)
            .map(|i| DeformBlock::new(w, &format!("{prefix}.{blocks}.{i}"), &dd))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            blocks,
            norm: LayerNorm::new(
                w,
                &format!("{prefix}.offset_layer.0"),
                dims.dim,
                dims.ln_eps,
            )?,
            linear: Linear::new(w, &format!("{prefix}.offset_layer.1"), dims.dim, 2)?,
            dims: dims.clone(),
        })
    }

    /// `qc (n, D)` projected queries, `h` the `h_t` pyramid, `p_patch (n, 2)`
    /// patch centres in model pixels.
    pub fn forward(
        &self,
        qc: &[f32],
        n: usize,
        h: &Pyramid,
        p_patch: &[f32],
        par: Par,
    ) -> OffsetOut {
        let d = self.dims.dim;
        assert_eq!(qc.len(), n * d, "offset head: query shape");
        assert_eq!(p_patch.len(), n * 2, "offset head: point shape");
        // (n, 1, 2) fixed references
        let refs = self.dims.ref_points(p_patch);
        let stride = self.dims.stride as f32;
        let mut q = Buf::from_slice(qc);
        let mut offsets = Buf::with_capacity(self.blocks.len() * n * 2);
        for block in &self.blocks {
            let v = h.project_value(&block.mha.value_proj, par);
            q = block.forward_projected(&q, n, &v, &h.levels, &refs, 1, par);
            // (n, 2) tanh(Linear(LN(q))) · S
            let mut o = self.linear.apply(&self.norm.apply(&q), n, par);
            tanh(&mut o);
            offsets.extend(o.iter().map(|x| x * stride));
        }
        // (n, 2) p_patch + last offset (no block: the patch centre)
        let p = match offsets.len().checked_sub(n * 2) {
            Some(s) if !self.blocks.is_empty() => p_patch
                .iter()
                .zip(&offsets[s..])
                .map(|(a, b)| a + b)
                .collect(),
            _ => Buf::from_slice(p_patch),
        };
        OffsetOut { offsets, p }
    }
}
