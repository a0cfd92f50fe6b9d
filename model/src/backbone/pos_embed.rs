//! The ViT class token and position embedding, resized to the token grid.

use super::dims::{BackboneDims, Grid};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::layout::transpose;
use trackon_kernels::resize::resize_bicubic;
use trackon_kernels::scratch::Buf;

/// Position embedding resized once for the configured input.
#[derive(Clone, Debug)]
pub struct PosEmbed {
    /// `(Hv·Wv, C)` grid embedding, bicubic-resized from the stored grid.
    pub grid: Vec<f32>,
    /// `(C)` class token plus `pos_embed[0]`: the class token entering
    /// interaction block 0.
    pub cls: Vec<f32>,
}

impl PosEmbed {
    /// Loads `{prefix}.pos_embed (1, 1 + G², C)` and `{prefix}.cls_token
    /// (1, 1, C)` and resizes the `G x G` grid bicubically (A = −0.75,
    /// `align_corners=False`, by target size) to `vit`.
    pub fn new(
        w: &Weights,
        prefix: &str,
        dims: &BackboneDims,
        vit: Grid,
    ) -> Result<Self, WeightError> {
        let c = dims.embed_dim;
        let g = dims.pos_grid;
        let pos = w.get(&format!("{prefix}.pos_embed"), &[1, 1 + g * g, c])?;
        let cls_token = w.get(&format!("{prefix}.cls_token"), &[1, 1, c])?;
        let cls = cls_token
            .iter()
            .zip(&pos[..c])
            .map(|(a, b)| a + b)
            .collect();
        Ok(Self {
            grid: resize_tokens_bicubic(&pos[c..], g, g, c, vit),
            cls,
        })
    }
}

/// Bicubic resize of a token grid `(h·w, c)` to `(to.h·to.w, c)`.
pub fn resize_tokens_bicubic(tokens: &[f32], h: usize, w: usize, c: usize, to: Grid) -> Vec<f32> {
    // (c, h, w)
    let chw = transpose(tokens, h * w, c, Par::Seq);
    // (c, Hv, Wv)
    let mut out = Buf::<f32>::zeros(c * to.len());
    resize_bicubic(&chw, c, h, w, to.h, to.w, &mut out);
    // (Hv·Wv, c)
    transpose(&out, c, to.len(), Par::Seq).into_vec()
}
