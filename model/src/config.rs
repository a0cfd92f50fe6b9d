//! The model configuration: official defaults, filled in from a checkpoint's
//! `args`, then from what the tensor shapes imply, then from an optional JSON
//! file in the layout of the golden `config.json` (`args`, `backbone`,
//! `tracker` sections).
//!
//! [`layout`] lists every tensor a configuration needs and validates weights
//! against it before any compute; [`summary`] counts parameters per module.

mod infer;
mod json;
pub mod layout;
pub mod summary;

use std::fmt;

pub use layout::{LayoutError, TensorSpec, expected_tensors, validate, validate_shapes};
pub use summary::{ParamSummary, summarize};

/// DINOv2 ViT settings.
#[derive(Clone, Debug, PartialEq)]
pub struct VitConfig {
    /// Token width `C` (384 for ViT-S/14).
    pub embed_dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Patch size (14).
    pub patch_size: usize,
    /// Pre-training image size (518), which fixes the stored position grid.
    pub img_size: usize,
    /// Stored position-embedding grid (rows, cols) = img_size / patch_size (37 x 37).
    pub pos_grid: [usize; 2],
    /// MLP hidden width = `mlp_ratio * embed_dim`.
    pub mlp_ratio: usize,
    /// LayerNorm epsilon.
    pub ln_eps: f32,
}

/// ViT-Adapter settings.
#[derive(Clone, Debug, PartialEq)]
pub struct AdapterConfig {
    /// ViT block ranges `[first, last]` (inclusive) of each interaction block.
    pub interaction_indexes: Vec<[usize; 2]>,
    /// Spatial-prior-module stem width (64).
    pub conv_inplane: usize,
    /// Deformable-attention heads in injector / extractor.
    pub deform_heads: usize,
    /// Sampling points per head and level.
    pub n_points: usize,
    /// ConvFFN hidden width = `cffn_ratio * embed_dim`.
    pub cffn_ratio: f64,
    /// Value-projection width = `deform_ratio * embed_dim`.
    pub deform_ratio: f64,
    /// Whether the extractor has its ConvFFN.
    pub with_cffn: bool,
    /// Extra extractors after the last interaction block (0 = none).
    pub extra_extractors: usize,
    /// Whether ViT features are added to the adapter output (off in Track-On).
    pub add_vit_feature: bool,
    /// Levels the injector reads (c2, c3, c4).
    pub injector_levels: usize,
    /// Levels the extractor reads (the ViT grid).
    pub extractor_levels: usize,
    /// LayerNorm epsilon.
    pub ln_eps: f32,
    /// BatchNorm epsilon.
    pub bn_eps: f32,
}

/// Everything needed to build Track-On v1.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    /// Model input (height, width) in pixels.
    pub input_size: [usize; 2],
    /// Feature stride `S`.
    pub stride: usize,
    /// Tracker width `D`.
    pub dim: usize,
    /// Memory slots the checkpoint was trained with (time-embedding rows - 1).
    pub memory_size: usize,
    /// Memory slots used at inference (both memories).
    pub val_memory_size: usize,
    /// Re-ranking candidates.
    pub top_k: usize,
    /// Query-decoder layers.
    pub num_layers: usize,
    /// Offset-head deformable layers.
    pub num_layers_offset_head: usize,
    /// Re-ranking deformable layers.
    pub num_layers_rerank: usize,
    /// Re-ranking fusion MHA layers.
    pub num_layers_rerank_fusion: usize,
    /// Spatial-memory writer deformable layers.
    pub num_layers_spatial_writer: usize,
    /// Spatial-memory self-attention layers.
    pub num_layers_spatial_self: usize,
    /// Spatial-memory cross-attention layers.
    pub num_layers_spatial_cross: usize,
    /// Attention heads in the tracker.
    pub nhead: usize,
    /// Deformable sampling points per head and level in the tracker.
    pub msda_points: usize,
    /// Feature levels in the tracker's deformable attention and correlation.
    pub msda_levels: usize,
    /// FFN hidden width = `ffn_mult * dim`.
    pub ffn_mult: usize,
    /// Tracker LayerNorm epsilon.
    pub ln_eps: f32,
    /// Visibility threshold tau (`sigmoid(v) > tau` is visible).
    pub visibility_threshold: f32,
    /// Whether support queries are added.
    pub extend_queries: bool,
    /// Support grid side K (K x K queries).
    pub support_grid: usize,
    /// Linear visibility head variant (not the official layout; unsupported).
    pub linear_visibility: bool,
    /// CNN correlation variant (not the official layout; unsupported).
    pub cnn_corr: bool,
    /// ViT backbone.
    pub vit: VitConfig,
    /// ViT-Adapter.
    pub adapter: AdapterConfig,
    /// ImageNet normalisation mean (RGB).
    pub mean: [f32; 3],
    /// ImageNet normalisation std (RGB).
    pub std: [f32; 3],
}

impl Default for VitConfig {
    fn default() -> Self {
        Self {
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            patch_size: 14,
            img_size: 518,
            pos_grid: [37, 37],
            mlp_ratio: 4,
            ln_eps: 1e-6,
        }
    }
}

impl Default for AdapterConfig {
    fn default() -> Self {
        Self {
            interaction_indexes: vec![[0, 2], [3, 5], [6, 8], [9, 11]],
            conv_inplane: 64,
            deform_heads: 6,
            n_points: 4,
            cffn_ratio: 0.25,
            deform_ratio: 1.0,
            with_cffn: true,
            extra_extractors: 2,
            add_vit_feature: false,
            injector_levels: 3,
            extractor_levels: 1,
            ln_eps: 1e-6,
            bn_eps: 1e-5,
        }
    }
}

/// The official Track-On v1 configuration.
impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            input_size: [384, 512],
            stride: 4,
            dim: 256,
            memory_size: 12,
            val_memory_size: 48,
            top_k: 16,
            num_layers: 3,
            num_layers_offset_head: 3,
            num_layers_rerank: 3,
            num_layers_rerank_fusion: 1,
            num_layers_spatial_writer: 3,
            num_layers_spatial_self: 1,
            num_layers_spatial_cross: 1,
            nhead: 8,
            msda_points: 4,
            msda_levels: 4,
            ffn_mult: 4,
            ln_eps: 1e-5,
            visibility_threshold: 0.8,
            extend_queries: true,
            support_grid: 20,
            linear_visibility: false,
            cnn_corr: false,
            vit: VitConfig::default(),
            adapter: AdapterConfig::default(),
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }
}

/// A configuration that cannot be used.
#[derive(Clone, Debug, PartialEq)]
pub enum ConfigError {
    /// The JSON file could not be read or parsed.
    Read(String),
    /// Values of the wrong type or out of range, or inconsistent settings: all of them.
    Invalid(Vec<String>),
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfigError::Read(m) => f.write_str(m),
            ConfigError::Invalid(list) => {
                write!(f, "invalid model configuration:")?;
                for m in list {
                    write!(f, "\n  {m}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::error::Error for ConfigError {}

impl ModelConfig {
    /// Feature grid height `H' = H_in / S`.
    pub fn h_prime(&self) -> usize {
        self.input_size[0] / self.stride.max(1)
    }

    /// Feature grid width `W' = W_in / S`.
    pub fn w_prime(&self) -> usize {
        self.input_size[1] / self.stride.max(1)
    }

    /// Number of patches `P = H' * W'`.
    pub fn num_patches(&self) -> usize {
        self.h_prime() * self.w_prime()
    }

    /// ViT token grid (rows, cols) for the model input: `floor(H / patch)`.
    pub fn vit_grid(&self) -> [usize; 2] {
        let p = self.vit.patch_size.max(1);
        [self.input_size[0] / p, self.input_size[1] / p]
    }

    /// FFN hidden width of the tracker's blocks.
    pub fn ffn_dim(&self) -> usize {
        self.dim * self.ffn_mult
    }

    /// Builds a configuration the documented way: official defaults, then the
    /// checkpoint's `args`, then what the weights' shapes imply, then a JSON
    /// file in the golden `config.json` layout; finally [`ModelConfig::check`].
    pub fn resolve(
        args: Option<&serde_json::Map<String, serde_json::Value>>,
        weights: Option<&crate::Weights>,
        json: Option<&serde_json::Value>,
    ) -> Result<Self, ConfigError> {
        let mut c = Self::default();
        if let Some(a) = args {
            c.apply_args(a)?;
        }
        if let Some(w) = weights {
            c.infer_from_weights(w);
        }
        if let Some(j) = json {
            c.apply_json(j)?;
        }
        c.check()?;
        Ok(c)
    }

    /// Defaults overridden by a JSON file in the golden `config.json` layout.
    pub fn from_json_file(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::Read(format!("{}: {e}", path.display())))?;
        let j: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| ConfigError::Read(format!("{}: {e}", path.display())))?;
        let mut c = Self::default();
        c.apply_json(&j)?;
        c.check()?;
        Ok(c)
    }

    /// Sanity checks that would otherwise fail deep inside the model: sizes
    /// divisible as the architecture needs, non-zero counts, supported variants.
    pub fn check(&self) -> Result<(), ConfigError> {
        let mut e = Vec::new();
        let [h, w] = self.input_size;
        let nz = [
            ("stride", self.stride),
            ("dim", self.dim),
            ("nhead", self.nhead),
            ("memory_size", self.memory_size),
            ("val_memory_size", self.val_memory_size),
            ("top_k", self.top_k),
            ("msda_points", self.msda_points),
            ("msda_levels", self.msda_levels),
            ("ffn_mult", self.ffn_mult),
            ("vit.embed_dim", self.vit.embed_dim),
            ("vit.depth", self.vit.depth),
            ("vit.num_heads", self.vit.num_heads),
            ("vit.patch_size", self.vit.patch_size),
            ("adapter.conv_inplane", self.adapter.conv_inplane),
            ("adapter.deform_heads", self.adapter.deform_heads),
            ("adapter.n_points", self.adapter.n_points),
        ];
        for (n, v) in nz {
            if v == 0 {
                e.push(format!("{n} must be positive"));
            }
        }
        if h == 0 || w == 0 || h % 32 != 0 || w % 32 != 0 {
            e.push(format!(
                "input_size {h}x{w} must be positive multiples of 32 (adapter strides)"
            ));
        }
        if self.stride != 0 && (h % self.stride != 0 || w % self.stride != 0) {
            e.push(format!(
                "input_size {h}x{w} is not divisible by stride {}",
                self.stride
            ));
        }
        if self.nhead != 0 && !self.dim.is_multiple_of(self.nhead) {
            e.push(format!(
                "dim {} is not divisible by nhead {}",
                self.dim, self.nhead
            ));
        }
        let ed = self.vit.embed_dim;
        if self.vit.num_heads != 0 && !ed.is_multiple_of(self.vit.num_heads) {
            e.push(format!(
                "vit.embed_dim {ed} is not divisible by vit.num_heads {}",
                self.vit.num_heads
            ));
        }
        if self.adapter.deform_heads != 0 && !ed.is_multiple_of(self.adapter.deform_heads) {
            e.push(format!(
                "vit.embed_dim {ed} is not divisible by adapter.deform_heads {}",
                self.adapter.deform_heads
            ));
        }
        let [vh, vw] = self.vit_grid();
        if vh == 0 || vw == 0 {
            e.push(format!("input_size {h}x{w} is smaller than one ViT patch"));
        }
        let mut next = 0usize;
        for (i, [a, b]) in self.adapter.interaction_indexes.iter().copied().enumerate() {
            if a != next || b < a || b >= self.vit.depth {
                e.push(format!(
                    "adapter.interaction_indexes[{i}] = [{a}, {b}] must continue at block {next} \
                     and stay below vit.depth {}",
                    self.vit.depth
                ));
            }
            next = b + 1;
        }
        if self.adapter.interaction_indexes.is_empty() {
            e.push("adapter.interaction_indexes is empty".into());
        } else if next != self.vit.depth {
            e.push(format!(
                "adapter.interaction_indexes cover {next} of {} ViT blocks",
                self.vit.depth
            ));
        }
        if self.linear_visibility {
            e.push("linear_visibility = true is not supported (official layout only)".into());
        }
        if self.cnn_corr {
            e.push("cnn_corr = true is not supported (official layout only)".into());
        }
        if self.adapter.add_vit_feature {
            e.push("adapter.add_vit_feature = true is not supported".into());
        }
        if !(self.visibility_threshold > 0.0 && self.visibility_threshold < 1.0) {
            e.push(format!(
                "visibility_threshold {} must lie in (0, 1)",
                self.visibility_threshold
            ));
        }
        if e.is_empty() {
            Ok(())
        } else {
            Err(ConfigError::Invalid(e))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_defaults() {
        let c = ModelConfig::default();
        assert!(c.check().is_ok());
        assert_eq!(
            (c.h_prime(), c.w_prime(), c.num_patches()),
            (96, 128, 12288)
        );
        assert_eq!(c.vit_grid(), [27, 36]);
        assert_eq!(c.ffn_dim(), 1024);
    }

    #[test]
    fn check_reports_everything() {
        let mut c = ModelConfig {
            dim: 250,
            input_size: [100, 512],
            ..ModelConfig::default()
        };
        c.adapter.interaction_indexes = vec![[0, 2], [4, 11]];
        let ConfigError::Invalid(list) = c.check().unwrap_err() else {
            panic!()
        };
        assert_eq!(list.len(), 3, "{list:?}");
    }
}
