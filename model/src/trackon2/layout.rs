//! The Track-On2 state-dict layout (every tensor by name and shape, in the
//! released checkpoint's order, `golden/trackon2_official/manifest.json`),
//! the DINOv3 ViT's Hugging Face layout, the released configuration, and
//! seeded random weights in both layouts (for `trackon bench --method
//! trackon2` without a checkpoint; never for results).
//!
//! The adapter's modules are v1's (`crate::config::layout::adapter_specs`);
//! the rest follows `model/trackon.py`, `model/backbone.py`,
//! `model/modules.py` (`SimpleFPN`, `MHA_Block`, `DMSMHA_Block`),
//! `model/reranking.py` and `model/prediction_head.py` of the reference.

use super::config::{DINOV3_PREFIX, Dinov3Config, TrackOn2Config, even_interaction_indexes};
use crate::config::layout::{Specs, adapter_specs};
use crate::config::{AdapterConfig, TensorSpec};
use crate::weights::Weights;
use serde_json::Value;

impl TrackOn2Config {
    /// The released configuration (`config/test.yaml`, `Predictor._default_args`):
    /// input 384×512, D = 256, trained memory 24 extended to 72, K = 16,
    /// 3 decoder / head / re-ranking layers, 4 heads, DINOv3 ViT-S/16+
    /// adapter (6 deformable heads, SPM stem 64), threshold 0.8, grid 20.
    pub fn released() -> Self {
        let dinov3 = Dinov3Config::default();
        Self {
            input_size: (384, 512),
            d: 256,
            m: 24,
            m_i: 72,
            k: 16,
            decoder_layers: 3,
            head_layers: 3,
            rerank_layers: 3,
            nhead: 4,
            vit_upsample_factor: 1.143,
            delta_v: 0.8,
            support_grid: 20,
            interaction_indexes: even_interaction_indexes(dinov3.num_hidden_layers),
            deform_heads: 6,
            adapter_dim: dinov3.hidden_size,
            conv_inplane: 64,
            dinov3,
        }
    }

    /// A configuration for random weights: [`released`](Self::released),
    /// then a JSON file in the golden `config.json` layout (an optional
    /// `dinov3` section, a Hugging Face `config.json`, sets the ViT and the
    /// adapter width; `args` may also give `conv_inplane` and
    /// `deform_heads`, which a checkpoint's shapes would otherwise say; the
    /// rest as [`apply_json`](Self::apply_json)).
    pub fn for_random_weights(json: Option<&Value>) -> Result<Self, String> {
        let mut c = Self::released();
        if let Some(v) = json {
            if let Some(d) = v.get("dinov3") {
                c.dinov3 = Dinov3Config::from_json(d)?;
                c.adapter_dim = c.dinov3.hidden_size;
                c.interaction_indexes = even_interaction_indexes(c.dinov3.num_hidden_layers);
            }
            let args = v.get("args").unwrap_or(v);
            for (k, slot) in [
                ("conv_inplane", &mut c.conv_inplane),
                ("deform_heads", &mut c.deform_heads),
            ] {
                if let Some(x) = args.get(k) {
                    *slot = x
                        .as_u64()
                        .ok_or_else(|| format!("config: {k} must be a non-negative integer"))?
                        as usize;
                }
            }
            c.apply_json(v)?;
        }
        c.validate()?;
        Ok(c)
    }
}

/// `DMSMHA_Block`: deformable attention over the four levels + FFN + norms.
fn dmsmha_block(s: &mut Specs, pre: &str, c: &TrackOn2Config) {
    let d = c.d;
    s.msda(&format!("{pre}.mha"), d, c.nhead, 4, 4, d);
    s.ffn_norms(pre, d, 4 * d);
}

/// Every tracker tensor of `c` (the DINOv3 weights excluded, as in the
/// released checkpoints), in the released state-dict order.
pub fn expected_tensors(c: &TrackOn2Config) -> Vec<TensorSpec> {
    let mut s = Specs(Vec::new());
    let (d, e) = (c.d, c.adapter_dim);
    let (h, w) = c.input_size;
    let v = "backbone.vit_encoder";
    s.p("t_embedding".into(), &[1, c.m + 1, d]);
    s.p("backbone.pos_embedding".into(), &[1, d, h / 4, w / 4]);
    s.p(format!("{v}.level_embed"), &[3, e]);
    let adapter = AdapterConfig {
        interaction_indexes: c.interaction_indexes.clone(),
        conv_inplane: c.conv_inplane,
        deform_heads: c.deform_heads,
        extra_extractors: 2,
        ..AdapterConfig::default()
    };
    adapter_specs(&mut s, v, e, &adapter);
    for i in 0..4 {
        s.linear(&format!("backbone.projections.{i}.0"), d, e);
    }
    // SimpleFPN: 1×1 conv + GroupNorm laterals, 3×3 conv, GroupNorm, 3×3 conv
    for l in ["lateral32", "lateral16", "lateral8"] {
        s.wb(&format!("fpn.{l}.0"), &[d, d, 1, 1], &[d]);
        s.norm(&format!("fpn.{l}.1"), d);
    }
    s.wb("fpn.output.0", &[d, d, 3, 3], &[d]);
    s.norm("fpn.output.1", d);
    s.wb("fpn.output.3", &[d, d, 3, 3], &[d]);
    for i in 0..c.rerank_layers {
        dmsmha_block(&mut s, &format!("reranking_head.local_decoder.{i}"), c);
    }
    s.mha_block("reranking_head.fusion", d, 4 * d);
    s.linear("reranking_head.fusion_layer", d, 2 * d);
    s.linear("reranking_head.final_projection_layer", d, 2 * d);
    s.linear("reranking_head.certainty_layer", 1, d);
    s.linear("reranking_head.score_layer", 1, d);
    for i in 0..c.head_layers {
        dmsmha_block(
            &mut s,
            &format!("prediction_head.offset_transformer.{i}"),
            c,
        );
    }
    s.norm("prediction_head.offset_layer.0", d);
    s.linear("prediction_head.offset_layer.1", 2, d);
    for head in ["vis_layer", "unc_layer"] {
        s.linear(&format!("prediction_head.{head}.0"), d, d);
        s.linear(&format!("prediction_head.{head}.2"), 1, d);
    }
    for block in ["feature_attention", "query_attention", "memory_attention"] {
        for i in 0..c.decoder_layers {
            s.mha_block(&format!("{block}.{i}"), d, 4 * d);
        }
    }
    s.linear("projection1", d, d);
    s.linear("projection2", d, d);
    s.wb("ms_corr_proj", &[1, 4, 1, 1], &[1]);
    s.0
}

/// Every tensor of a DINOv3 ViT of configuration `c` in the Hugging Face
/// layout (`DINOv3ViTModel.state_dict()`), each name after `prefix` + `.`
/// (`""`: the bare names of its `model.safetensors`).
pub fn dinov3_tensors(c: &Dinov3Config, prefix: &str) -> Vec<TensorSpec> {
    let mut s = Specs(Vec::new());
    let n = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    let (e, i, p) = (c.hidden_size, c.intermediate_size, c.patch_size);
    s.p(n("embeddings.cls_token"), &[1, 1, e]);
    s.p(n("embeddings.mask_token"), &[1, 1, e]);
    s.wb(&n("embeddings.patch_embeddings"), &[e, 3, p, p], &[e]);
    s.p(
        n("embeddings.register_tokens"),
        &[1, c.num_register_tokens, e],
    );
    let lin = |s: &mut Specs, pre: &str, out: usize, inp: usize, bias: bool| {
        s.p(format!("{pre}.weight"), &[out, inp]);
        if bias {
            s.p(format!("{pre}.bias"), &[out]);
        }
    };
    for l in 0..c.num_hidden_layers {
        let b = n(&format!("layer.{l}"));
        s.norm(&format!("{b}.norm1"), e);
        for (proj, bias) in [
            ("q_proj", c.query_bias),
            ("k_proj", c.key_bias),
            ("v_proj", c.value_bias),
            ("o_proj", c.proj_bias),
        ] {
            lin(&mut s, &format!("{b}.attention.{proj}"), e, e, bias);
        }
        s.p(format!("{b}.layer_scale1.lambda1"), &[e]);
        s.norm(&format!("{b}.norm2"), e);
        if c.use_gated_mlp {
            lin(&mut s, &format!("{b}.mlp.gate_proj"), i, e, c.mlp_bias);
        }
        lin(&mut s, &format!("{b}.mlp.up_proj"), i, e, c.mlp_bias);
        lin(&mut s, &format!("{b}.mlp.down_proj"), e, i, c.mlp_bias);
        s.p(format!("{b}.layer_scale2.lambda1"), &[e]);
    }
    s.norm(&n("norm"), e);
    s.0
}

/// Seeded random weights of `c`: the tracker's tensors and the DINOv3 ViT's
/// under `backbone.vit_encoder.dinov3.` (what a released checkpoint merged
/// with `--backbone-weights` holds), by the rules of
/// [`crate::engine::random_weights`].
pub fn random_weights(c: &TrackOn2Config, seed: u64) -> Weights {
    let mut specs = expected_tensors(c);
    specs.extend(dinov3_tensors(&c.dinov3, DINOV3_PREFIX));
    crate::engine::random_from_specs(&specs, seed)
}

/// A model of [`random_weights`] (seed `seed`) in the layout `json` gives
/// ([`TrackOn2Config::for_random_weights`]; `None`: the released one),
/// with `memory_size` slots (`None`: the configuration's). What `trackon
/// bench --method trackon2` runs without a checkpoint.
pub fn random_model(
    json: Option<&Value>,
    seed: u64,
    memory_size: Option<usize>,
) -> Result<super::TrackOn2Model, String> {
    let c = TrackOn2Config::for_random_weights(json)?;
    let w = random_weights(&c, seed);
    let dinov3 = json.and_then(|v| v.get("dinov3"));
    super::TrackOn2Model::from_weights(&w, dinov3, json, memory_size)
}

/// A small configuration for [`random_model`] (64×64 input, D = 32, point
/// memory 3, a 4-layer DINOv3 of width 48): a model that builds and runs a
/// frame in well under a second, for tests.
pub fn small_config_json() -> Value {
    serde_json::json!({
        "args": {"input_size": [64, 64], "D": 32, "M": 2, "M_i": 3, "K": 4,
                  "decoder_layer_num": 1, "predicton_head_layer_num": 1,
                  "rerank_layer_num": 1, "conv_inplane": 8},
        "dinov3": {"model_type": "dinov3_vit", "hidden_size": 48,
                   "num_attention_heads": 2, "num_hidden_layers": 4,
                   "intermediate_size": 64, "num_register_tokens": 4, "patch_size": 16}
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_layout_counts() {
        let c = TrackOn2Config::released();
        let t = expected_tensors(&c);
        assert_eq!(t.len(), 509);
        let floats: usize = t
            .iter()
            .filter(|s| s.dtype == crate::checkpoint::DType::F32)
            .map(|s| s.shape.iter().product::<usize>())
            .sum();
        // the manifest's 23 431 461 parameters count the int64 buffers too
        let ints = t.len()
            - t.iter()
                .filter(|s| s.dtype == crate::checkpoint::DType::F32)
                .count();
        assert_eq!(floats + ints, 23_431_461);
    }

    #[test]
    fn random_weights_build_a_model() {
        let v = small_config_json();
        let c = TrackOn2Config::for_random_weights(Some(&v)).unwrap();
        let m = random_model(Some(&v), 3, None).unwrap();
        assert_eq!(m.cfg, c);
        assert_eq!(m.head.memory, 3);
    }
}
