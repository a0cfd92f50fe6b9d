//! Every size of the network, per component.

use crate::backbone::BackboneDims;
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

    /// Reads a golden-case `config.json` (`args`, `backbone`, `tracker`).
    pub fn from_config_json(text: &str) -> Result<Self, WeightError> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| WeightError::Other(format!("config JSON: {e}")))?;
        let t = v.get("tracker");
        let thr = t
            .and_then(|t| t.get("visibility_threshold"))
            .and_then(|x| x.as_f64())
            .unwrap_or(0.8) as f32;
        let grid = match t
            .and_then(|t| t.get("extend_queries"))
            .and_then(|x| x.as_bool())
        {
            Some(false) => 0,
            _ => t
                .and_then(|t| t.get("extend_queries_K"))
                .and_then(|x| x.as_u64())
                .unwrap_or(20) as usize,
        };
        Ok(Self {
            backbone: BackboneDims::from_config_json(text)?,
            decoder: DecoderDims::from_config_json(text)?,
            heads: HeadDims::from_config_json(text)?,
            visibility_threshold: thr,
            support_grid: grid,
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
