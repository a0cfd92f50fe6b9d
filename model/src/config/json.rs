//! Reading a configuration from a checkpoint's `args` and from a JSON file in
//! the golden `config.json` layout, and writing it back in that layout.

use serde_json::{Map, Value, json};

use super::{ConfigError, ModelConfig};

/// Collects type errors so that one call reports all of them.
struct Reader<'a> {
    map: &'a Map<String, Value>,
    section: &'static str,
    errors: &'a mut Vec<String>,
}

impl Reader<'_> {
    fn get(&self, key: &str) -> Option<&Value> {
        self.map.get(key).filter(|v| !v.is_null())
    }

    fn bad(&mut self, key: &str, want: &str) {
        let v = self.map.get(key).map(Value::to_string).unwrap_or_default();
        self.errors
            .push(format!("{}.{key} = {v}: expected {want}", self.section));
    }

    fn usize(&mut self, key: &str, out: &mut usize) {
        if let Some(v) = self.get(key) {
            match v.as_u64().and_then(|n| usize::try_from(n).ok()) {
                Some(n) => *out = n,
                None => self.bad(key, "a non-negative integer"),
            }
        }
    }

    fn f32(&mut self, key: &str, out: &mut f32) {
        if let Some(v) = self.get(key) {
            match v.as_f64() {
                Some(x) if x.is_finite() => *out = x as f32,
                _ => self.bad(key, "a number"),
            }
        }
    }

    fn f64(&mut self, key: &str, out: &mut f64) {
        if let Some(v) = self.get(key) {
            match v.as_f64() {
                Some(x) if x.is_finite() => *out = x,
                _ => self.bad(key, "a number"),
            }
        }
    }

    fn bool(&mut self, key: &str, out: &mut bool) {
        if let Some(v) = self.get(key) {
            match v.as_bool() {
                Some(b) => *out = b,
                None => self.bad(key, "true or false"),
            }
        }
    }

    fn pair(&mut self, key: &str, out: &mut [usize; 2]) {
        if let Some(v) = self.get(key) {
            match v
                .as_array()
                .map(|a| a.iter().map(Value::as_u64).collect::<Vec<_>>())
            {
                Some(a) if a.len() == 2 && a.iter().all(Option::is_some) => {
                    *out = [a[0].unwrap_or(0) as usize, a[1].unwrap_or(0) as usize]
                }
                _ => self.bad(key, "[rows, cols]"),
            }
        }
    }

    fn triple(&mut self, key: &str, out: &mut [f32; 3]) {
        if let Some(v) = self.get(key) {
            match v
                .as_array()
                .map(|a| a.iter().map(Value::as_f64).collect::<Vec<_>>())
            {
                Some(a) if a.len() == 3 && a.iter().all(Option::is_some) => {
                    for (o, x) in out.iter_mut().zip(a) {
                        *o = x.unwrap_or(0.0) as f32;
                    }
                }
                _ => self.bad(key, "three numbers"),
            }
        }
    }

    fn section(&mut self, key: &str) -> Option<&Map<String, Value>> {
        match self.map.get(key) {
            None | Some(Value::Null) => None,
            Some(Value::Object(m)) => Some(m),
            Some(_) => {
                self.bad(key, "an object");
                None
            }
        }
    }
}

fn done(errors: Vec<String>) -> Result<(), ConfigError> {
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ConfigError::Invalid(errors))
    }
}

impl ModelConfig {
    /// Applies a training run's `args` (the official `read_args.py` names);
    /// unknown names (learning rate, paths, ...) are ignored.
    pub fn apply_args(&mut self, args: &Map<String, Value>) -> Result<(), ConfigError> {
        let mut errors = Vec::new();
        self.read_args(args, "args", &mut errors);
        done(errors)
    }

    fn read_args(
        &mut self,
        args: &Map<String, Value>,
        section: &'static str,
        errors: &mut Vec<String>,
    ) {
        let mut r = Reader {
            map: args,
            section,
            errors,
        };
        r.pair("input_size", &mut self.input_size);
        r.usize("stride", &mut self.stride);
        r.usize("transformer_embedding_dim", &mut self.dim);
        r.usize("memory_size", &mut self.memory_size);
        r.usize("val_memory_size", &mut self.val_memory_size);
        r.usize("top_k_regions", &mut self.top_k);
        r.usize("num_layers", &mut self.num_layers);
        r.usize("num_layers_offset_head", &mut self.num_layers_offset_head);
        r.usize("num_layers_rerank", &mut self.num_layers_rerank);
        r.usize(
            "num_layers_rerank_fusion",
            &mut self.num_layers_rerank_fusion,
        );
        r.usize(
            "num_layers_spatial_writer",
            &mut self.num_layers_spatial_writer,
        );
        r.usize("num_layers_spatial_self", &mut self.num_layers_spatial_self);
        r.usize(
            "num_layers_spatial_cross",
            &mut self.num_layers_spatial_cross,
        );
        r.f32("val_vis_delta", &mut self.visibility_threshold);
        r.bool("linear_visibility", &mut self.linear_visibility);
        r.bool("cnn_corr", &mut self.cnn_corr);
    }

    /// Applies a JSON document in the golden `config.json` layout: its `args`,
    /// `backbone` (`vit`, `adapter`, `normalization`) and `tracker` sections,
    /// in that order, so `tracker` wins over `args`. Descriptive strings
    /// (`act`, `resize`, ...) and unknown keys are ignored; values of the wrong
    /// type are all reported in one error.
    pub fn apply_json(&mut self, doc: &Value) -> Result<(), ConfigError> {
        let Some(top) = doc.as_object() else {
            return Err(ConfigError::Invalid(vec![
                "config JSON is not an object".into(),
            ]));
        };
        let mut errors = Vec::new();
        let mut r = Reader {
            map: top,
            section: "config",
            errors: &mut errors,
        };
        let (args, backbone, tracker) = (
            r.section("args").cloned(),
            r.section("backbone").cloned(),
            r.section("tracker").cloned(),
        );
        if let Some(a) = &args {
            self.read_args(a, "args", &mut errors);
        }
        if let Some(b) = &backbone {
            self.read_backbone(b, &mut errors);
        }
        if let Some(t) = &tracker {
            self.read_tracker(t, &mut errors);
        }
        done(errors)
    }

    fn read_backbone(&mut self, b: &Map<String, Value>, errors: &mut Vec<String>) {
        let mut r = Reader {
            map: b,
            section: "backbone",
            errors,
        };
        let (vit, adapter, norm) = (
            r.section("vit").cloned(),
            r.section("adapter").cloned(),
            r.section("normalization").cloned(),
        );
        let mut encoder_dim = None;
        if r.get("encoder_dim").is_some() {
            let mut d = 0;
            r.usize("encoder_dim", &mut d);
            encoder_dim = Some(d);
        }
        if let Some(v) = &vit {
            let mut r = Reader {
                map: v,
                section: "backbone.vit",
                errors,
            };
            let c = &mut self.vit;
            r.usize("embed_dim", &mut c.embed_dim);
            r.usize("depth", &mut c.depth);
            r.usize("num_heads", &mut c.num_heads);
            r.usize("patch_size", &mut c.patch_size);
            r.usize("img_size", &mut c.img_size);
            r.usize("mlp_ratio", &mut c.mlp_ratio);
            r.f32("layer_norm_eps", &mut c.ln_eps);
            r.pair("pos_embed_grid", &mut c.pos_grid);
        }
        if let Some(d) = encoder_dim
            && d != self.vit.embed_dim
        {
            errors.push(format!(
                "backbone.encoder_dim {d} differs from backbone.vit.embed_dim {}",
                self.vit.embed_dim
            ));
        }
        if let Some(a) = &adapter {
            let mut r = Reader {
                map: a,
                section: "backbone.adapter",
                errors,
            };
            let c = &mut self.adapter;
            if let Some(v) = r.get("interaction_indexes") {
                let parsed: Option<Vec<[usize; 2]>> = v.as_array().and_then(|xs| {
                    xs.iter()
                        .map(|p| match p.as_array()?.as_slice() {
                            [a, b] => Some([a.as_u64()? as usize, b.as_u64()? as usize]),
                            _ => None,
                        })
                        .collect()
                });
                match parsed {
                    Some(p) => c.interaction_indexes = p,
                    None => r.bad("interaction_indexes", "a list of [first, last] pairs"),
                }
            }
            r.usize("conv_inplane", &mut c.conv_inplane);
            r.usize("deform_num_heads", &mut c.deform_heads);
            r.usize("n_points", &mut c.n_points);
            r.f64("cffn_ratio", &mut c.cffn_ratio);
            r.f64("deform_ratio", &mut c.deform_ratio);
            r.bool("with_cffn", &mut c.with_cffn);
            let mut use_extra = c.extra_extractors > 0;
            r.bool("use_extra_extractor", &mut use_extra);
            let mut n = if c.extra_extractors > 0 {
                c.extra_extractors
            } else {
                2
            };
            r.usize("extra_extractors_on_last_block", &mut n);
            c.extra_extractors = if use_extra { n } else { 0 };
            r.bool("add_vit_feature", &mut c.add_vit_feature);
            r.usize("injector_levels", &mut c.injector_levels);
            r.usize("extractor_levels", &mut c.extractor_levels);
            r.f32("layer_norm_eps", &mut c.ln_eps);
            r.f32("batch_norm_eps", &mut c.bn_eps);
        }
        if let Some(n) = &norm {
            let mut r = Reader {
                map: n,
                section: "backbone.normalization",
                errors,
            };
            r.triple("mean", &mut self.mean);
            r.triple("std", &mut self.std);
        }
    }

    fn read_tracker(&mut self, t: &Map<String, Value>, errors: &mut Vec<String>) {
        let mut r = Reader {
            map: t,
            section: "tracker",
            errors,
        };
        r.pair("input_size", &mut self.input_size);
        r.usize("stride", &mut self.stride);
        r.usize("embedding_dim", &mut self.dim);
        r.usize("nhead", &mut self.nhead);
        r.usize("msda_num_points", &mut self.msda_points);
        r.usize("msda_num_levels", &mut self.msda_levels);
        r.usize("mha_ffn_mult", &mut self.ffn_mult);
        r.f32("layer_norm_eps", &mut self.ln_eps);
        r.usize("num_layers", &mut self.num_layers);
        r.usize("num_layers_offset_head", &mut self.num_layers_offset_head);
        r.usize("num_layers_rerank", &mut self.num_layers_rerank);
        r.usize(
            "num_layers_rerank_fusion",
            &mut self.num_layers_rerank_fusion,
        );
        r.usize("top_k_regions", &mut self.top_k);
        r.usize(
            "num_layers_spatial_writer",
            &mut self.num_layers_spatial_writer,
        );
        r.usize("num_layers_spatial_self", &mut self.num_layers_spatial_self);
        r.usize(
            "num_layers_spatial_cross",
            &mut self.num_layers_spatial_cross,
        );
        r.usize("memory_size_train", &mut self.memory_size);
        let (mut ctx, mut sp) = (self.val_memory_size, self.val_memory_size);
        r.usize("memory_size_context", &mut ctx);
        r.usize("memory_size_spatial", &mut sp);
        if ctx != sp {
            r.errors.push(format!(
                "tracker.memory_size_context {ctx} != memory_size_spatial {sp}: one inference size for both memories is supported"
            ));
        }
        self.val_memory_size = ctx;
        r.f32("visibility_threshold", &mut self.visibility_threshold);
        r.bool("extend_queries", &mut self.extend_queries);
        r.usize("extend_queries_K", &mut self.support_grid);
        r.bool("linear_visibility", &mut self.linear_visibility);
        r.bool("cnn_corr", &mut self.cnn_corr);
        // Derived sizes, when given, must agree.
        let derived = [
            ("H_prime", self.h_prime()),
            ("W_prime", self.w_prime()),
            ("P", self.num_patches()),
        ];
        for (k, want) in derived {
            let mut got = want;
            r.usize(k, &mut got);
            if got != want {
                r.errors.push(format!(
                    "tracker.{k} = {got} but input_size / stride give {want}"
                ));
            }
        }
    }

    /// The configuration as JSON in the golden `config.json` layout
    /// (`args`, `backbone`, `tracker`), readable back by [`ModelConfig::apply_json`].
    pub fn to_json(&self) -> Value {
        let a = &self.adapter;
        let v = &self.vit;
        json!({
            "args": {
                "input_size": self.input_size,
                "stride": self.stride,
                "transformer_embedding_dim": self.dim,
                "memory_size": self.memory_size,
                "val_memory_size": self.val_memory_size,
                "top_k_regions": self.top_k,
                "num_layers": self.num_layers,
                "num_layers_offset_head": self.num_layers_offset_head,
                "num_layers_rerank": self.num_layers_rerank,
                "num_layers_rerank_fusion": self.num_layers_rerank_fusion,
                "num_layers_spatial_writer": self.num_layers_spatial_writer,
                "num_layers_spatial_self": self.num_layers_spatial_self,
                "num_layers_spatial_cross": self.num_layers_spatial_cross,
                "val_vis_delta": self.visibility_threshold,
                "linear_visibility": self.linear_visibility,
                "cnn_corr": self.cnn_corr,
            },
            "backbone": {
                "vit": {
                    "embed_dim": v.embed_dim,
                    "depth": v.depth,
                    "num_heads": v.num_heads,
                    "patch_size": v.patch_size,
                    "img_size": v.img_size,
                    "mlp_ratio": v.mlp_ratio,
                    "layer_norm_eps": v.ln_eps,
                    "pos_embed_grid": v.pos_grid,
                },
                "adapter": {
                    "interaction_indexes": a.interaction_indexes,
                    "conv_inplane": a.conv_inplane,
                    "deform_num_heads": a.deform_heads,
                    "n_points": a.n_points,
                    "cffn_ratio": a.cffn_ratio,
                    "deform_ratio": a.deform_ratio,
                    "with_cffn": a.with_cffn,
                    "use_extra_extractor": a.extra_extractors > 0,
                    "extra_extractors_on_last_block": a.extra_extractors,
                    "add_vit_feature": a.add_vit_feature,
                    "injector_levels": a.injector_levels,
                    "extractor_levels": a.extractor_levels,
                    "layer_norm_eps": a.ln_eps,
                    "batch_norm_eps": a.bn_eps,
                },
                "encoder_dim": v.embed_dim,
                "normalization": { "mean": self.mean, "std": self.std },
            },
            "tracker": {
                "input_size": self.input_size,
                "stride": self.stride,
                "H_prime": self.h_prime(),
                "W_prime": self.w_prime(),
                "P": self.num_patches(),
                "embedding_dim": self.dim,
                "nhead": self.nhead,
                "msda_num_points": self.msda_points,
                "msda_num_levels": self.msda_levels,
                "mha_ffn_mult": self.ffn_mult,
                "layer_norm_eps": self.ln_eps,
                "num_layers": self.num_layers,
                "num_layers_offset_head": self.num_layers_offset_head,
                "num_layers_rerank": self.num_layers_rerank,
                "num_layers_rerank_fusion": self.num_layers_rerank_fusion,
                "top_k_regions": self.top_k,
                "num_layers_spatial_writer": self.num_layers_spatial_writer,
                "num_layers_spatial_self": self.num_layers_spatial_self,
                "num_layers_spatial_cross": self.num_layers_spatial_cross,
                "memory_size_train": self.memory_size,
                "memory_size_context": self.val_memory_size,
                "memory_size_spatial": self.val_memory_size,
                "visibility_threshold": self.visibility_threshold,
                "extend_queries": self.extend_queries,
                "extend_queries_K": self.support_grid,
                "linear_visibility": self.linear_visibility,
                "cnn_corr": self.cnn_corr,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_round_trip() {
        let mut c = ModelConfig {
            dim: 64,
            input_size: [96, 128],
            ..ModelConfig::default()
        };
        c.vit.depth = 4;
        c.adapter.interaction_indexes = vec![[0, 0], [1, 1], [2, 2], [3, 3]];
        c.adapter.extra_extractors = 0;
        let mut back = ModelConfig::default();
        back.apply_json(&c.to_json()).unwrap();
        // f32 eps survive as f64 JSON numbers and back.
        assert_eq!(back, c);
    }

    #[test]
    fn type_errors_are_all_reported() {
        let doc = json!({
            "args": { "stride": "four", "input_size": [1, 2, 3] },
            "tracker": { "nhead": -1, "H_prime": 7 },
        });
        let mut c = ModelConfig::default();
        let ConfigError::Invalid(list) = c.apply_json(&doc).unwrap_err() else {
            panic!()
        };
        assert_eq!(list.len(), 4, "{list:?}");
        assert!(list.iter().any(|m| m.contains("args.stride")));
        assert!(list.iter().any(|m| m.contains("tracker.H_prime")));
    }
}
