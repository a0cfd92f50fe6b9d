//! Visibility head (reference `Visibility_Head`, `linear_visibility =
//! False`): one deformable block over the `h_t` pyramid from the re-ranked
//! query `q` (not `qc`) at the final point `p`; the visibility and
//! uncertainty logits are linear in `[q, local]`.

use crate::layers::deform_block::DeformBlock;
use crate::layers::linear::Linear;
use crate::tracker::levels::{HeadDims, Pyramid, concat_rows};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// Results of [`VisibilityHead::forward`] for `n` queries.
#[derive(Clone, Debug, PartialEq)]
pub struct VisibilityOut {
    /// `(n)` visibility logits `v` (visible when `sigmoid(v) > τ`).
    pub vis: Buf<f32>,
    /// `(n)` uncertainty logits `u`.
    pub unc: Buf<f32>,
}

/// The visibility head's layers.
#[derive(Clone, Debug)]
pub struct VisibilityHead {
    /// `{prefix}.decoder_layer`.
    pub block: DeformBlock,
    /// `{prefix}.vis_layer`: `2D → 1`.
    pub vis_layer: Linear,
    /// `{prefix}.unc_layer`: `2D → 1`.
    pub unc_layer: Linear,
    /// Sizes.
    pub dims: HeadDims,
}

impl VisibilityHead {
    /// Loads the head under `prefix` (`visibility_head` in the checkpoint).
    pub fn new(w: &Weights, prefix: &str, dims: &HeadDims) -> Result<Self, WeightError> {
        let d = dims.dim;
        Ok(Self {
            block: DeformBlock::new(w, &format!("{prefix}.decoder_layer"), &dims.deform_dims())?,
            vis_layer: Linear::new(w, &format!("{prefix}.vis_layer"), 2 * d, 1)?,
            unc_layer: Linear::new(w, &format!("{prefix}.unc_layer"), 2 * d, 1)?,
            dims: dims.clone(),
        })
    }

    /// `q (n, D)` re-ranked queries, `h` the `h_t` pyramid, `p (n, 2)` final
    /// points in model pixels.
    pub fn forward(&self, q: &[f32], n: usize, h: &Pyramid, p: &[f32], par: Par) -> VisibilityOut {
        let d = self.dims.dim;
        assert_eq!(q.len(), n * d, "visibility head: query shape");
        assert_eq!(p.len(), n * 2, "visibility head: point shape");
        let refs = self.dims.ref_points(p);
        // (n, D) local feature
        let local = self.block.forward_projected(
            q,
            n,
            &h.project_value(&self.block.mha.value_proj, par),
            &h.levels,
            &refs,
            1,
            par,
        );
        // (n, 2D) [q, local]
        let qq = concat_rows(q, d, &local, d, n);
        VisibilityOut {
            vis: self.vis_layer.apply(&qq, n, par),
            unc: self.unc_layer.apply(&qq, n, par),
        }
    }
}
