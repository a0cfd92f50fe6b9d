//! Track-On2 configuration: the tracker's sizes from the checkpoint's
//! shapes, the DINOv3 configuration from its `config.json` (or the weights'
//! shapes), and the official inference defaults (`config/test.yaml`,
//! `Predictor._default_args`) for what neither stores; all overridable by a
//! JSON file.

use crate::weights::Weights;
use serde::Deserialize;
use serde_json::Value;

/// The Hugging Face folder a user must obtain for the released checkpoints.
pub const DINOV3_FOLDER: &str = "facebook/dinov3-vits16plus-pretrain-lvd1689m";

/// Prefix of the DINOv3 weights inside a full Track-On2 state dict.
pub const DINOV3_PREFIX: &str = "backbone.vit_encoder.dinov3";

/// `DINOv3ViTConfig` fields the network uses.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(default)]
pub struct Dinov3Config {
    /// `model_type` (must be `dinov3_vit`).
    pub model_type: String,
    /// Width `C`.
    pub hidden_size: usize,
    /// Attention heads.
    pub num_attention_heads: usize,
    /// Layers.
    pub num_hidden_layers: usize,
    /// MLP hidden width.
    pub intermediate_size: usize,
    /// Register tokens.
    pub num_register_tokens: usize,
    /// Patch size.
    pub patch_size: usize,
    /// RoPE base θ.
    pub rope_theta: f32,
    /// LayerNorm eps.
    pub layer_norm_eps: f32,
    /// Gated (SwiGLU-style) MLP.
    pub use_gated_mlp: bool,
    /// MLP activation (`silu` or `gelu`).
    pub hidden_act: String,
    /// `q_proj` bias.
    pub query_bias: bool,
    /// `k_proj` bias.
    pub key_bias: bool,
    /// `v_proj` bias.
    pub value_bias: bool,
    /// `o_proj` bias.
    pub proj_bias: bool,
    /// MLP biases.
    pub mlp_bias: bool,
}

impl Default for Dinov3Config {
    /// ViT-S/16+ (`facebook/dinov3-vits16plus-pretrain-lvd1689m`).
    fn default() -> Self {
        Self {
            model_type: "dinov3_vit".into(),
            hidden_size: 384,
            num_attention_heads: 6,
            num_hidden_layers: 12,
            intermediate_size: 1536,
            num_register_tokens: 4,
            patch_size: 16,
            rope_theta: 100.0,
            layer_norm_eps: 1e-5,
            use_gated_mlp: true,
            hidden_act: "silu".into(),
            query_bias: true,
            key_bias: false,
            value_bias: true,
            proj_bias: true,
            mlp_bias: true,
        }
    }
}

impl Dinov3Config {
    /// Reads a Hugging Face `config.json`.
    pub fn from_json(v: &Value) -> Result<Self, String> {
        Dinov3Config::deserialize(v).map_err(|e| format!("DINOv3 config.json: {e}"))
    }

    /// Infers the configuration from the weights' shapes (a bare
    /// safetensors file). Heads are `C / 64` (every released DINOv3 ViT has
    /// 64-wide heads); θ, eps and the activation are the DINOv3 defaults.
    pub fn infer(w: &Weights, prefix: &str) -> Result<Self, String> {
        let shape = |k: &str| {
            w.tensor(&format!("{prefix}.{k}"))
                .map(|t| t.shape.clone())
                .map_err(|e| e.to_string())
        };
        let pe = shape("embeddings.patch_embeddings.weight")?;
        if pe.len() != 4 || pe[1] != 3 || pe[2] != pe[3] {
            return Err(format!("patch embedding of shape {pe:?}"));
        }
        let c = pe[0];
        let reg = shape("embeddings.register_tokens")?;
        let layers = (0..)
            .take_while(|i| w.contains(&format!("{prefix}.layer.{i}.norm1.weight")))
            .count();
        let up = shape("layer.0.mlp.up_proj.weight")?;
        let has = |k: &str| w.contains(&format!("{prefix}.layer.0.{k}"));
        let gated = has("mlp.gate_proj.weight");
        Ok(Self {
            hidden_size: c,
            num_attention_heads: (c / 64).max(1),
            num_hidden_layers: layers,
            intermediate_size: up[0],
            num_register_tokens: reg.get(1).copied().unwrap_or(0),
            patch_size: pe[2],
            use_gated_mlp: gated,
            hidden_act: if gated { "silu" } else { "gelu" }.into(),
            query_bias: has("attention.q_proj.bias"),
            key_bias: has("attention.k_proj.bias"),
            value_bias: has("attention.v_proj.bias"),
            proj_bias: has("attention.o_proj.bias"),
            mlp_bias: has("mlp.up_proj.bias"),
            ..Self::default()
        })
    }

    /// Checks what this implementation supports.
    pub fn validate(&self) -> Result<(), String> {
        if self.model_type != "dinov3_vit" {
            return Err(format!(
                "model_type {:?}, not a DINOv3 ViT (\"dinov3_vit\")",
                self.model_type
            ));
        }
        let c = self.hidden_size;
        let h = self.num_attention_heads;
        if c == 0 || h == 0 || !c.is_multiple_of(h) || !(c / h).is_multiple_of(4) || c / h > 512 {
            return Err(format!(
                "width {c} with {h} heads (head width must be a multiple of 4, ≤ 512)"
            ));
        }
        if self.num_hidden_layers == 0 || self.patch_size == 0 {
            return Err("no layers or zero patch size".into());
        }
        let act_ok = matches!(
            (self.use_gated_mlp, self.hidden_act.as_str()),
            (true, "silu") | (false, "gelu")
        );
        if !act_ok {
            return Err(format!(
                "MLP {} with activation {:?} (supported: gated silu, plain gelu)",
                if self.use_gated_mlp { "gated" } else { "plain" },
                self.hidden_act
            ));
        }
        Ok(())
    }
}

/// The Track-On2 settings (`args` of the official code).
#[derive(Clone, Debug, PartialEq)]
pub struct TrackOn2Config {
    /// Model input `(H, W)`.
    pub input_size: (usize, usize),
    /// Width `D`.
    pub d: usize,
    /// Trained memory size `M`.
    pub m: usize,
    /// Inference memory size `M_i` (the temporal embedding is extended).
    pub m_i: usize,
    /// Re-ranking top-K.
    pub k: usize,
    /// Query decoder layers.
    pub decoder_layers: usize,
    /// Offset transformer layers (`predicton_head_layer_num`).
    pub head_layers: usize,
    /// Re-ranking deformable layers.
    pub rerank_layers: usize,
    /// Heads of the tracker's attention blocks (`nhead`, 4).
    pub nhead: usize,
    /// ViT input scale (`vit_upsample_factor`, 1.143 in `config/test.yaml`).
    pub vit_upsample_factor: f64,
    /// Visibility threshold `delta_v` (compared with `>=`).
    pub delta_v: f32,
    /// Support grid side (`support_grid_size`).
    pub support_grid: usize,
    /// ViT layer ranges of the interaction blocks (Python slices
    /// `layer[a : b + 1]`, clipped to the layer count); default
    /// [`even_interaction_indexes`].
    pub interaction_indexes: Vec<[usize; 2]>,
    /// Deformable heads of the adapter (6, 12 for ViT-B).
    pub deform_heads: usize,
    /// Adapter width (the ViT's `C`).
    pub adapter_dim: usize,
    /// SPM stem width (`conv_inplane`).
    pub conv_inplane: usize,
    /// The ViT.
    pub dinov3: Dinov3Config,
}

/// Four interaction blocks over `layers` ViT layers in equal contiguous
/// runs: `[[0, 2], [3, 5], [6, 8], [9, 11]]` for the 12 layers of every
/// released DINOv3 ViT (the `ViTAdapter` default of
/// `dinov3_vit_adapter.py`), one layer each for a 4-layer ViT (the golden
/// case). Boundaries `⌊i·L/4⌋`.
pub fn even_interaction_indexes(layers: usize) -> Vec<[usize; 2]> {
    (0..4)
        .map(|i| {
            let (a, b) = (i * layers / 4, (i + 1) * layers / 4);
            [a, b.max(a + 1) - 1] // (validate refuses fewer than 4 layers)
        })
        .collect()
}

/// Whether these weights are a Track-On2 / Track-On-R checkpoint.
pub fn is_trackon2(w: &Weights) -> bool {
    w.contains("fpn.output.0.weight") && w.contains("ms_corr_proj.weight")
}

fn count(w: &Weights, f: impl Fn(usize) -> String) -> usize {
    (0..).take_while(|&i| w.contains(&f(i))).count()
}

impl TrackOn2Config {
    /// Sizes from the checkpoint's shapes, defaults for the rest.
    pub fn from_weights(w: &Weights, dinov3: Dinov3Config) -> Result<Self, String> {
        let shape = |k: &str| {
            w.tensor(k)
                .map(|t| t.shape.clone())
                .map_err(|e| e.to_string())
        };
        let te = shape("t_embedding")?;
        let pe = shape("backbone.pos_embedding")?;
        let le = shape("backbone.vit_encoder.level_embed")?;
        let stem = shape("backbone.vit_encoder.spm.stem.0.weight")?;
        let inj =
            shape("backbone.vit_encoder.interactions.0.injector.attn.attention_weights.weight")?;
        if te.len() != 3 || pe.len() != 4 || le.len() != 2 || stem.is_empty() || inj.is_empty() {
            return Err("unexpected shapes of t_embedding / pos_embedding / level_embed".into());
        }
        let m = te[1].checked_sub(1).ok_or("empty t_embedding")?;
        Ok(Self {
            input_size: (4 * pe[2], 4 * pe[3]),
            d: te[2],
            m,
            m_i: 72,
            k: 16,
            decoder_layers: count(w, |i| format!("feature_attention.{i}.norm1.weight")),
            head_layers: count(w, |i| {
                format!("prediction_head.offset_transformer.{i}.norm1.weight")
            }),
            rerank_layers: count(w, |i| {
                format!("reranking_head.local_decoder.{i}.norm1.weight")
            }),
            nhead: 4,
            vit_upsample_factor: 1.143,
            delta_v: 0.8,
            support_grid: 20,
            interaction_indexes: even_interaction_indexes(dinov3.num_hidden_layers),
            // attention_weights: heads · 3 levels · 4 points rows
            deform_heads: inj[0] / 12,
            adapter_dim: le[1],
            conv_inplane: stem[0],
            dinov3,
        })
    }

    /// Applies a JSON override: either the `args` object itself or an
    /// object with `args` (and optionally `support_grid`), as in the golden
    /// `config.json`. Keys: `input_size`, `D`, `M`, `M_i`, `K`,
    /// `decoder_layer_num`, `predicton_head_layer_num`, `rerank_layer_num`,
    /// `vit_upsample_factor`, `delta_v`, `support_grid`, `nhead`,
    /// `interaction_indexes`.
    pub fn apply_json(&mut self, v: &Value) -> Result<(), String> {
        let args = v.get("args").unwrap_or(v);
        let uint = |o: &Value, k: &str| -> Result<Option<usize>, String> {
            match o.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(x) => x
                    .as_u64()
                    .map(|u| Some(u as usize))
                    .ok_or_else(|| format!("config: {k} must be a non-negative integer")),
            }
        };
        let float = |o: &Value, k: &str| -> Result<Option<f64>, String> {
            match o.get(k) {
                None | Some(Value::Null) => Ok(None),
                Some(x) => x
                    .as_f64()
                    .map(Some)
                    .ok_or_else(|| format!("config: {k} must be a number")),
            }
        };
        if let Some(s) = args.get("input_size") {
            let hw: Vec<usize> = serde_json::from_value(s.clone())
                .map_err(|e| format!("config: input_size: {e}"))?;
            if hw.len() != 2 {
                return Err("config: input_size must be [H, W]".into());
            }
            self.input_size = (hw[0], hw[1]);
        }
        for (k, slot) in [
            ("D", &mut self.d),
            ("M", &mut self.m),
            ("M_i", &mut self.m_i),
            ("K", &mut self.k),
            ("decoder_layer_num", &mut self.decoder_layers),
            ("predicton_head_layer_num", &mut self.head_layers),
            ("rerank_layer_num", &mut self.rerank_layers),
            ("nhead", &mut self.nhead),
        ] {
            if let Some(u) = uint(args, k)? {
                *slot = u;
            }
        }
        if let Some(f) = float(args, "vit_upsample_factor")? {
            self.vit_upsample_factor = f;
        }
        if let Some(f) = float(args, "delta_v")? {
            self.delta_v = f as f32;
        }
        for o in [args, v] {
            if let Some(u) = uint(o, "support_grid")? {
                self.support_grid = u;
            }
        }
        if let Some(s) = args.get("interaction_indexes") {
            self.interaction_indexes = serde_json::from_value(s.clone())
                .map_err(|e| format!("config: interaction_indexes: {e}"))?;
        }
        Ok(())
    }

    /// The ViT input size: `⌊⌊H·f⌋/p⌋·p × ⌊⌊W·f⌋/p⌋·p`
    /// (`ViTAdapter.forward`, `dinov3_vit_adapter.py`; `int()` truncates
    /// the Python float product).
    pub fn vit_input_hw(&self) -> (usize, usize) {
        let p = self.dinov3.patch_size;
        let f = self.vit_upsample_factor;
        let (h, w) = self.input_size;
        let scale = |n: usize| {
            let s = if f != 1.0 { (n as f64 * f) as usize } else { n };
            s / p * p
        };
        (scale(h), scale(w))
    }

    /// The layer range `[start, end)` interaction block `i` runs (Python
    /// slicing of `dinov3.layer[a : b + 1]`).
    pub fn layer_range(&self, i: usize) -> (usize, usize) {
        let l = self.dinov3.num_hidden_layers;
        let [a, b] = self.interaction_indexes[i];
        let end = (b + 1).min(l);
        (a.min(end), end)
    }

    /// Checks the sizes this implementation supports.
    pub fn validate(&self) -> Result<(), String> {
        self.dinov3.validate()?;
        let (h, w) = self.input_size;
        if h == 0 || w == 0 || !h.is_multiple_of(32) || !w.is_multiple_of(32) {
            return Err(format!("input {h}x{w} must be non-empty multiples of 32"));
        }
        if self.d == 0 || !self.d.is_multiple_of(32) || !self.d.is_multiple_of(self.nhead.max(1)) {
            return Err(format!(
                "D = {} must be a multiple of 32 (GroupNorm(32)) and of {} heads",
                self.d, self.nhead
            ));
        }
        if self.m == 0 || self.m_i == 0 {
            return Err("memory size must be at least 1".into());
        }
        if self.adapter_dim != self.dinov3.hidden_size {
            return Err(format!(
                "the checkpoint's adapter is {} wide but the DINOv3 weights are {} wide: \
                 wrong backbone weights (Track-On2 needs {DINOV3_FOLDER})",
                self.adapter_dim, self.dinov3.hidden_size
            ));
        }
        let (vh, vw) = self.vit_input_hw();
        if vh < self.dinov3.patch_size || vw < self.dinov3.patch_size {
            return Err(format!("ViT input {vh}x{vw} smaller than a patch"));
        }
        if self.interaction_indexes.is_empty() || self.dinov3.num_hidden_layers < 4 {
            return Err("no interaction blocks, or a ViT of fewer than 4 layers".into());
        }
        let k_max = (h / 4) * (w / 4);
        if self.k == 0 || self.k > k_max {
            return Err(format!("K = {} out of range", self.k));
        }
        Ok(())
    }
}
