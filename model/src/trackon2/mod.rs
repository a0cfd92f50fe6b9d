//! Track-On2 and Track-On-R (Aydemir et al., the successors of Track-On in
//! `gorkaydemir/track_on`): one architecture, two released checkpoints.
//!
//! Stages (each a method, so the parity tests check one at a time):
//! [`TrackOn2Model::preprocess`] → [`Backbone2::adapter_with`] (DINOv3 ViT
//! with RoPE and registers inside v1's interaction blocks) →
//! [`Backbone2::project`] (four levels) → [`SimpleFpn::forward`]
//! (`f_fused`) → [`TrackOn2Model::sample_queries`] → [`Head2::decode`] →
//! [`Head2::predict`]. The streaming tracker is [`tracker::Tracker2`].

pub mod backbone;
pub mod config;
pub mod dinov3;
pub mod fpn;
pub mod head;
pub mod layout;
pub mod tracker;

pub use backbone::{Backbone2, Levels};
pub use config::{DINOV3_FOLDER, Dinov3Config, TrackOn2Config, is_trackon2};
pub use fpn::SimpleFpn;
pub use head::{FrameFeatures, FrameOut, Head2};
pub use tracker::Tracker2;

use crate::backbone::StageTimer;
use crate::tracker::query_init::QueryInit;
use crate::weights::Weights;
use config::DINOV3_PREFIX;
use std::path::Path;
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// Module prefixes a Track-On2 state dict may hold (anything else is an
/// unexpected tensor).
const KNOWN_PREFIXES: &[&str] = &[
    "t_embedding",
    "backbone.pos_embedding",
    "backbone.projections.",
    "backbone.vit_encoder.level_embed",
    "backbone.vit_encoder.spm.",
    "backbone.vit_encoder.interactions.",
    "backbone.vit_encoder.up.",
    "backbone.vit_encoder.norm1.",
    "backbone.vit_encoder.norm2.",
    "backbone.vit_encoder.norm3.",
    "backbone.vit_encoder.norm4.",
    "backbone.vit_encoder.dinov3.",
    "fpn.",
    "feature_attention.",
    "query_attention.",
    "memory_attention.",
    "projection1.",
    "projection2.",
    "ms_corr_proj.",
    "reranking_head.",
    "prediction_head.",
];

/// A loaded Track-On2 / Track-On-R model.
#[derive(Clone, Debug)]
pub struct TrackOn2Model {
    /// The configuration it was built with.
    pub cfg: TrackOn2Config,
    /// Frame encoder.
    pub backbone: Backbone2,
    /// Feature pyramid fusion.
    pub fpn: SimpleFpn,
    /// Tracking head.
    pub head: Head2,
}

fn missing_backbone(detail: &str) -> String {
    format!(
        "{detail}. Track-On2 / Track-On-R checkpoints do not contain the DINOv3 weights: \
         pass --backbone-weights DIR with the Hugging Face folder {DINOV3_FOLDER} \
         (its config.json + model.safetensors, obtained after accepting its licence), \
         or that model.safetensors file alone"
    )
}

/// Reads the DINOv3 weights (a Hugging Face folder with `config.json` +
/// `model.safetensors`, or a bare safetensors file) into `w` under
/// `backbone.vit_encoder.dinov3.`; returns the folder's `config.json` if
/// it has one.
pub fn merge_backbone_weights(
    w: &mut Weights,
    path: &Path,
) -> Result<Option<serde_json::Value>, String> {
    let (file, config) = if path.is_dir() {
        let cfg = path.join("config.json");
        let text = std::fs::read_to_string(&cfg).map_err(|e| {
            missing_backbone(&format!(
                "backbone weights {}: config.json: {e}",
                path.display()
            ))
        })?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| format!("backbone weights {}: {e}", cfg.display()))?;
        (path.join("model.safetensors"), Some(v))
    } else {
        (path.to_path_buf(), None)
    };
    if !file.is_file() {
        return Err(missing_backbone(&format!(
            "backbone weights {}: no such file",
            file.display()
        )));
    }
    let bb = crate::engine::load_checkpoint(&file).map_err(|e| format!("backbone weights {e}"))?;
    let mut n = 0;
    for (name, t) in bb.weights.iter() {
        let rel = name
            .strip_prefix(&format!("{DINOV3_PREFIX}."))
            .or_else(|| name.strip_prefix("dinov3."))
            .unwrap_or(name);
        if rel.starts_with("embeddings.") || rel.starts_with("layer.") || rel.starts_with("norm.") {
            w.insert(format!("{DINOV3_PREFIX}.{rel}"), t.clone());
            n += 1;
        }
    }
    if n == 0 || !w.contains(&format!("{DINOV3_PREFIX}.embeddings.register_tokens")) {
        return Err(missing_backbone(&format!(
            "backbone weights {}: not DINOv3 ViT weights (no embeddings.register_tokens / layer.N.* tensors)",
            file.display()
        )));
    }
    Ok(config)
}

impl TrackOn2Model {
    /// Builds the model from a full state dict (tracker + DINOv3 under
    /// `backbone.vit_encoder.dinov3.`), the DINOv3 `config.json` if known,
    /// a JSON override and the inference memory size (`None`: `M_i`).
    /// Every tensor is checked (missing, mis-shaped, unexpected) before any
    /// compute.
    pub fn from_weights(
        w: &Weights,
        dinov3_json: Option<&serde_json::Value>,
        override_json: Option<&serde_json::Value>,
        memory_size: Option<usize>,
    ) -> Result<Self, String> {
        if !w.contains(&format!(
            "{DINOV3_PREFIX}.embeddings.patch_embeddings.weight"
        )) {
            return Err(missing_backbone("the checkpoint has no DINOv3 weights"));
        }
        let dinov3 = match dinov3_json {
            Some(v) => Dinov3Config::from_json(v)?,
            None => Dinov3Config::infer(w, DINOV3_PREFIX)?,
        };
        let mut cfg = TrackOn2Config::from_weights(w, dinov3)?;
        if let Some(v) = override_json {
            cfg.apply_json(v)?;
        }
        if let Some(m) = memory_size {
            cfg.m_i = m;
        }
        cfg.validate()?;
        let unexpected: Vec<&str> = w
            .iter()
            .map(|(k, _)| k)
            .filter(|k| !KNOWN_PREFIXES.iter().any(|p| k.starts_with(p)))
            .collect();
        if !unexpected.is_empty() {
            return Err(format!(
                "{} unexpected tensor(s) for Track-On2: {}",
                unexpected.len(),
                unexpected
                    .iter()
                    .take(8)
                    .copied()
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        let backbone = Backbone2::new(w, &cfg).map_err(|e| {
            let s = e.to_string();
            if s.contains(DINOV3_PREFIX) {
                missing_backbone(&format!("DINOv3 weights do not fit: {s}"))
            } else {
                s
            }
        })?;
        let fpn = SimpleFpn::new(w, cfg.d).map_err(|e| e.to_string())?;
        let head = Head2::new(w, &cfg, cfg.m_i).map_err(|e| e.to_string())?;
        Ok(Self {
            cfg,
            backbone,
            fpn,
            head,
        })
    }

    /// Raw RGB `(hraw, wraw, 3)` → normalised `(3, H, W)`.
    pub fn preprocess(&self, raw: &[u8], hraw: usize, wraw: usize) -> Buf<f32> {
        self.backbone.preprocess(raw, hraw, wraw)
    }

    /// Raw RGB frame → its features (`extract_frame_features`).
    pub fn encode(&self, raw: &[u8], hraw: usize, wraw: usize, par: Par) -> FrameFeatures {
        let mut timer = StageTimer::start("encode2");
        let frame = self.preprocess(raw, hraw, wraw);
        timer.mark("preprocess");
        let levels = self.backbone.encode_frame(&frame, par);
        timer.mark("adapter + projections");
        let f_fused = self.fpn.forward(&levels, par);
        timer.finish("fpn");
        FrameFeatures::new(levels, f_fused, self.cfg.d, par)
    }

    /// `q_init (n, D)` sampled from `f_fused` at raw-pixel `points (n, 2)`
    /// `(x, y)`: `(x / W_raw, y / H_raw)·2 − 1`, bilinear, border
    /// (`Predictor.init_queries`, `model/trackon_predictor.py`).
    pub fn sample_queries(
        &self,
        f: &FrameFeatures,
        points: &[f32],
        raw_hw: (usize, usize),
    ) -> Buf<f32> {
        let g = f.levels.grids[0];
        QueryInit::with_extent(self.cfg.d, (g.h, g.w), raw_hw).sample(&f.f_fused, points)
    }

    /// Model-pixel points → raw pixels (`p / (W, H) · (W_raw, H_raw)`).
    pub fn to_raw(&self, p: [f32; 2], raw_hw: (usize, usize)) -> [f32; 2] {
        let (h, w) = self.cfg.input_size;
        [
            p[0] / w as f32 * raw_hw.1 as f32,
            p[1] / h as f32 * raw_hw.0 as f32,
        ]
    }
}
