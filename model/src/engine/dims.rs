//! Every size of the network, per component.

use crate::backbone::BackboneDims;
use crate::config::ModelConfig;
use crate::tracker::HeadDims;
use crate::tracker::query_decoder::DecoderDims;
use crate::weights::WeightError;

/// The sizes of the backbone, the decoders and the heads, plus the
/// inference defaults of the run (threshold, support grid).
#[derive(Clone, Debug, PartialEq)]
pub struct ModelDims {
    /// ViT-Adapter backbone.
    pub backbone: BackboneDims,
    /// Query decoder, spatial-memory read (memory sizes live here).
    pub decoder: DecoderDims,
    /// Correlation, re-ranking, offset, visibility, memory-write heads.
    pub heads: HeadDims,
    /// Visibility threshold τ of the run's configuration.
    pub visibility_threshold: f32,
    /// Support grid side of the run's configuration (0: none).
    pub support_grid: usize,
}

impl ModelDims {
    /// Bytes of working memory per started query, an upper-bound estimate:
    /// both rings (`2·K·D`), the correlation maps (`2·P`), the re-ranking
    /// tokens (`top_k·6·D`) and the memory-attention working set (`8·K·D`),
    /// in f32.
    pub fn bytes_per_query(&self) -> u64 {
        let d = self.dim() as u64;
        let k = self.decoder.context_memory.max(self.decoder.spatial_memory) as u64;
        let p = (self.heads.h_prime() * self.heads.w_prime()) as u64;
        let top = self.heads.top_k as u64;
        4 * (2 * k * d + 2 * p + top * 6 * d + 8 * k * d)
    }

    /// The official Track-On v1 model run with `memory` slots.
    pub fn official(memory: usize) -> Self {
        Self {
            backbone: BackboneDims::official(),
            decoder: DecoderDims::official(memory),
            heads: HeadDims::official(),
            visibility_threshold: 0.8,
            support_grid: 20,
        }
    }

    /// Reads a golden-case `config.json` (`args`, `backbone`, `tracker`) over
    /// the official defaults, through [`ModelConfig::apply_json`].
    pub fn from_config_json(text: &str) -> Result<Self, WeightError> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| WeightError::Other(format!("config JSON: {e}")))?;
        let mut c = ModelConfig::default();
        c.apply_json(&v)
            .and_then(|()| c.check())
            .map_err(|e| WeightError::Other(e.to_string()))?;
        Self::from_config(&c)
    }

    /// The sizes of a resolved [`ModelConfig`] (defaults ← checkpoint
    /// `args` ← tensor shapes ← JSON), run with its `val_memory_size` slots.
    pub fn from_config(c: &ModelConfig) -> Result<Self, WeightError> {
        let (h, w) = (c.input_size[0], c.input_size[1]);
        let backbone = BackboneDims {
            input_hw: (h, w),
            embed_dim: c.vit.embed_dim,
            depth: c.vit.depth,
            num_heads: c.vit.num_heads,
            mlp_ratio: c.vit.mlp_ratio,
            patch: c.vit.patch_size,
            pos_grid: c.vit.pos_grid[0],
            conv_inplane: c.adapter.conv_inplane,
            deform_heads: c.adapter.deform_heads,
            n_points: c.adapter.n_points,
            cffn_ratio: c.adapter.cffn_ratio as f32,
            deform_ratio: c.adapter.deform_ratio as f32,
            interaction_indexes: c.adapter.interaction_indexes.clone(),
            extra_extractors: c.adapter.extra_extractors,
            vit_ln_eps: c.vit.ln_eps,
            adapter_ln_eps: c.adapter.ln_eps,
            bn_eps: c.adapter.bn_eps,
            mean: c.mean,
            std: c.std,
            d: c.dim,
            stride: c.stride,
        };
        if c.vit.pos_grid[0] != c.vit.pos_grid[1] {
            return Err(WeightError::Other(format!(
                "non-square position grid {:?} is not supported",
                c.vit.pos_grid
            )));
        }
        let decoder = DecoderDims {
            dim: c.dim,
            heads: c.nhead,
            stride: c.stride,
            input_hw: (h, w),
            layers: c.num_layers,
            memory_train: c.memory_size,
            context_memory: c.val_memory_size,
            spatial_memory: c.val_memory_size,
            spatial_self_layers: c.num_layers_spatial_self,
            spatial_cross_layers: c.num_layers_spatial_cross,
        };
        let heads = HeadDims {
            dim: c.dim,
            stride: c.stride,
            input_hw: (h, w),
            heads: c.nhead,
            levels: c.msda_levels,
            points: c.msda_points,
            ffn_mult: c.ffn_mult,
            ln_eps: c.ln_eps,
            top_k: c.top_k,
            rerank_layers: c.num_layers_rerank,
            rerank_fusion_layers: c.num_layers_rerank_fusion,
            offset_layers: c.num_layers_offset_head,
            writer_layers: c.num_layers_spatial_writer,
        };
        backbone.validate()?;
        decoder.validate()?;
        heads.validate()?;
        Ok(Self {
            backbone,
            decoder,
            heads,
            visibility_threshold: c.visibility_threshold,
            support_grid: if c.extend_queries { c.support_grid } else { 0 },
        })
    }

    /// The same model run with `memory` context and spatial slots.
    pub fn with_memory_size(mut self, memory: usize) -> Self {
        self.decoder.context_memory = memory;
        self.decoder.spatial_memory = memory;
        self
    }

    /// Model input `(Hin, Win)`.
    pub fn input_hw(&self) -> (usize, usize) {
        self.heads.input_hw
    }

    /// Tracker width `D`.
    pub fn dim(&self) -> usize {
        self.heads.dim
    }
}
