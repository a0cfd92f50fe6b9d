//! Spatial-memory writer (reference `Query_Updater.get_augmented_memory`):
//! the entry a started query pushes into its spatial memory.
//!
//! `a = augment_layer([q, q_init])`, then the writer's deformable blocks over
//! the pyramid of **`f_t`** (not `h_t`) at the final point `p`. Queries that
//! have not started keep `q_init`; the engine leaves them out, so this runs
//! on started queries only.

use crate::layers::deform_block::DeformBlock;
use crate::layers::linear::Linear;
use crate::tracker::levels::{HeadDims, Pyramid, concat_rows};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// The memory writer's layers.
#[derive(Clone, Debug)]
pub struct MemoryWriter {
    /// `{prefix}.augment_layer`: `2D → D`.
    pub augment: Linear,
    /// `{prefix}.query_to_feature.{i}`.
    pub blocks: Vec<DeformBlock>,
    /// Sizes.
    pub dims: HeadDims,
}

impl MemoryWriter {
    /// Loads the writer under `prefix` (`sm_query_updater` in the checkpoint).
    pub fn new(w: &Weights, prefix: &str, dims: &HeadDims) -> Result<Self, WeightError> {
        let d = dims.dim;
        let dd = dims.deform_dims();
        let blocks = (0..dims.writer_layers)
            .map(|i| DeformBlock::new(w, &format!("{prefix}.query_to_feature.{i}"), &dd))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            augment: Linear::new(w, &format!("{prefix}.augment_layer"), 2 * d, d)?,
            blocks,
            dims: dims.clone(),
        })
    }

    /// `q (n, D)` re-ranked queries (before `projection2`), `q_init (n, D)`
    /// their initial features, `f` the `f_t` pyramid, `p (n, 2)` final points
    /// in model pixels; returns `q_aug (n, D)`.
    pub fn forward(
        &self,
        q: &[f32],
        q_init: &[f32],
        n: usize,
        f: &Pyramid,
        p: &[f32],
        par: Par,
    ) -> Buf<f32> {
        let d = self.dims.dim;
        assert!(
            q.len() == n * d && q_init.len() == n * d,
            "memory write: query shapes"
        );
        assert_eq!(p.len(), n * 2, "memory write: point shape");
        let refs = self.dims.ref_points(p);
        // (n, D) augment_layer([q, q_init])
        let mut a = self.augment.apply(&concat_rows(q, d, q_init, d, n), n, par);
        for block in &self.blocks {
            let v = f.project_value(&block.mha.value_proj, par);
            a = block.forward_projected(&a, n, &v, &f.levels, &refs, 1, par);
        }
        a
    }
}
