//! Every size and constant of the backbone, and the grids derived from them.

use crate::weights::WeightError;

/// Sizes of the ViT-Adapter backbone and its projection to the tracker width.
///
/// Nothing in the backbone is hard-coded: the official model is
/// [`BackboneDims::official`]; other cases (the tiny golden model) come from
/// [`crate::engine::ModelDims::from_config`] or are built field by field.
#[derive(Clone, Debug, PartialEq)]
pub struct BackboneDims {
    /// Model input `(Hin, Win)`; both must be multiples of 32.
    pub input_hw: (usize, usize),
    /// ViT width `C` (also the adapter width).
    pub embed_dim: usize,
    /// Number of ViT blocks.
    pub depth: usize,
    /// ViT attention heads.
    pub num_heads: usize,
    /// MLP hidden width = `mlp_ratio · C`.
    pub mlp_ratio: usize,
    /// ViT patch size (14).
    pub patch: usize,
    /// Side of the stored square position-embedding grid (37 for 518 / 14).
    pub pos_grid: usize,
    /// SPM base width (64 official).
    pub conv_inplane: usize,
    /// MSDA heads of the injectors / extractors.
    pub deform_heads: usize,
    /// MSDA sampling points per head and level.
    pub n_points: usize,
    /// ConvFFN hidden width = `cffn_ratio · C`.
    pub cffn_ratio: f32,
    /// MSDA value width ratio (only 1.0 is supported).
    pub deform_ratio: f32,
    /// Inclusive ViT block ranges `[first, last]` per interaction block.
    pub interaction_indexes: Vec<[usize; 2]>,
    /// Extra extractors applied after the last interaction block.
    pub extra_extractors: usize,
    /// ViT LayerNorm epsilon.
    pub vit_ln_eps: f32,
    /// Adapter (injector / extractor) LayerNorm epsilon.
    pub adapter_ln_eps: f32,
    /// BatchNorm epsilon (SPM and output norms).
    pub bn_eps: f32,
    /// Per-channel RGB normalisation mean.
    pub mean: [f32; 3],
    /// Per-channel RGB normalisation standard deviation.
    pub std: [f32; 3],
    /// Tracker width `D` (output of `token_projection`).
    pub d: usize,
    /// Output stride of `f_t` (only 4 is supported: f1).
    pub stride: usize,
}

/// A `(h, w)` token grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
}

impl Grid {
    /// Number of cells `h·w`.
    pub fn len(&self) -> usize {
        self.h * self.w
    }

    /// True for an empty grid.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl BackboneDims {
    /// The official Track-On v1 backbone: DINOv2 ViT-S/14 (384 wide, 12
    /// deep, 6 heads), adapter conv_inplane 64, input 384x512, D = 256.
    pub fn official() -> Self {
        Self {
            input_hw: (384, 512),
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_ratio: 4,
            patch: 14,
            pos_grid: 37,
            conv_inplane: 64,
            deform_heads: 6,
            n_points: 4,
            cffn_ratio: 0.25,
            deform_ratio: 1.0,
            interaction_indexes: vec![[0, 2], [3, 5], [6, 8], [9, 11]],
            extra_extractors: 2,
            vit_ln_eps: 1e-6,
            adapter_ln_eps: 1e-6,
            bn_eps: 1e-5,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            d: 256,
            stride: 4,
        }
    }

    /// Checks that the sizes describe a model this implementation runs.
    pub fn validate(&self) -> Result<(), WeightError> {
        let err = |m: String| Err(WeightError::Other(format!("backbone dims: {m}")));
        let (h, w) = self.input_hw;
        if h == 0 || w == 0 || !h.is_multiple_of(32) || !w.is_multiple_of(32) {
            return err(format!("input {h}x{w} must be non-empty multiples of 32"));
        }
        if self.patch == 0 || h < self.patch || w < self.patch {
            return err(format!("input {h}x{w} smaller than patch {}", self.patch));
        }
        if self.embed_dim == 0
            || self.num_heads == 0
            || !self.embed_dim.is_multiple_of(self.num_heads)
        {
            return err(format!(
                "width {} not divisible by {} heads",
                self.embed_dim, self.num_heads
            ));
        }
        if self.deform_heads == 0 || !self.embed_dim.is_multiple_of(self.deform_heads) {
            return err(format!(
                "width {} not divisible by {} deformable heads",
                self.embed_dim, self.deform_heads
            ));
        }
        if self.deform_ratio != 1.0 {
            return err(format!(
                "deform_ratio {} (only 1.0 is supported)",
                self.deform_ratio
            ));
        }
        if self.cffn_hidden() == 0 {
            return err("ConvFFN hidden width is 0".into());
        }
        if self.stride != 4 {
            return err(format!("stride {} (only 4 is supported)", self.stride));
        }
        if self.pos_grid == 0 {
            return err("empty position-embedding grid".into());
        }
        let mut next = 0;
        for r in &self.interaction_indexes {
            if r[0] != next || r[1] < r[0] || r[1] >= self.depth {
                return err(format!(
                    "interaction indexes {:?} must tile blocks 0..{} in order",
                    self.interaction_indexes, self.depth
                ));
            }
            next = r[1] + 1;
        }
        if self.interaction_indexes.is_empty() {
            return err("no interaction blocks".into());
        }
        Ok(())
    }

    /// ConvFFN hidden width `int(C · cffn_ratio)`.
    pub fn cffn_hidden(&self) -> usize {
        (self.embed_dim as f32 * self.cffn_ratio) as usize
    }

    /// Adapter level grids c2, c3, c4: input / 8, / 16, / 32.
    pub fn c_grids(&self) -> [Grid; 3] {
        let (h, w) = self.input_hw;
        [8, 16, 32].map(|s| Grid { h: h / s, w: w / s })
    }

    /// Total adapter tokens `Nc` over c2, c3, c4.
    pub fn n_c(&self) -> usize {
        self.c_grids().iter().map(Grid::len).sum()
    }

    /// The stride-4 grid of c1, f1 and f_t: `(Hin/4, Win/4)`.
    pub fn f_grid(&self) -> Grid {
        let (h, w) = self.input_hw;
        Grid { h: h / 4, w: w / 4 }
    }

    /// Pixel size of the ViT input: floor multiples of the patch size.
    pub fn vit_input_hw(&self) -> (usize, usize) {
        let (h, w) = self.input_hw;
        (h / self.patch * self.patch, w / self.patch * self.patch)
    }

    /// ViT token grid `(Hin/14, Win/14)`.
    pub fn vit_grid(&self) -> Grid {
        let (h, w) = self.input_hw;
        Grid {
            h: h / self.patch,
            w: w / self.patch,
        }
    }
}
