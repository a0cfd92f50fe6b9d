//! Filling a configuration from what a checkpoint's tensor shapes imply.

use std::collections::BTreeMap;

use super::ModelConfig;
use crate::Weights;

/// Name -> shape lookup over a checkpoint.
struct Shapes<'a>(BTreeMap<&'a str, &'a [usize]>);

impl<'a> Shapes<'a> {
    fn get(&self, name: &str) -> Option<&'a [usize]> {
        self.0.get(name).copied()
    }

    /// `1 + max N` over names `{prefix}N.…` (0 when there are none).
    fn count(&self, prefix: &str) -> Option<usize> {
        let mut n = None;
        for k in self
            .0
            .range(prefix..)
            .map(|(k, _)| *k)
            .take_while(|k| k.starts_with(prefix))
        {
            let idx = k[prefix.len()..]
                .split('.')
                .next()
                .and_then(|s| s.parse::<usize>().ok());
            if let Some(i) = idx {
                n = Some(n.unwrap_or(0).max(i + 1));
            }
        }
        n
    }
}

/// Sets `field` to `v` (when non-zero and different) and notes the change.
fn set(notes: &mut Vec<String>, field: &mut usize, v: usize, what: &str, src: &str) {
    if v != 0 && *field != v {
        notes.push(format!("{what}: {} -> {v} (from {src})", *field));
        *field = v;
    }
}

impl ModelConfig {
    /// Overrides what the tensor shapes of `w` determine (widths, ViT depth
    /// and grid, memory size from the time embedding, layer counts, ...);
    /// returns one line per changed setting, naming the tensor that implied it.
    pub fn infer_from_weights(&mut self, w: &Weights) -> Vec<String> {
        self.infer_from_shapes(w.iter().map(|(n, t)| (n, t.shape.as_slice())))
    }

    /// Like [`ModelConfig::infer_from_weights`] over `(name, shape)` pairs
    /// (e.g. a manifest).
    pub fn infer_from_shapes<'a>(
        &mut self,
        shapes: impl IntoIterator<Item = (&'a str, &'a [usize])>,
    ) -> Vec<String> {
        let s = Shapes(shapes.into_iter().collect());
        let mut notes = Vec::new();
        let n = &mut notes;
        let vit = "backbone.vit_encoder.";

        if let Some(&[d, _]) = s.get("projection1.weight") {
            set(n, &mut self.dim, d, "dim", "projection1.weight");
        }
        if let Some(&[1, d, h, w]) = s.get("backbone.frame_pos_embedding") {
            set(n, &mut self.dim, d, "dim", "backbone.frame_pos_embedding");
            let st = self.stride.max(1);
            set(
                n,
                &mut self.input_size[0],
                h * st,
                "input height",
                "backbone.frame_pos_embedding",
            );
            set(
                n,
                &mut self.input_size[1],
                w * st,
                "input width",
                "backbone.frame_pos_embedding",
            );
        }
        for te in [
            "query_decoder.time_embedding",
            "sm_query_updater.time_embedding",
        ] {
            if let Some(&[1, m, _]) = s.get(te) {
                set(
                    n,
                    &mut self.memory_size,
                    m.saturating_sub(1),
                    "memory_size",
                    te,
                );
                break;
            }
        }
        if let Some(&[f, d]) = s.get("query_decoder.token_to_query.0.linear1.weight")
            && d != 0
            && f.is_multiple_of(d)
        {
            set(
                n,
                &mut self.ffn_mult,
                f / d,
                "ffn_mult",
                "query_decoder.token_to_query.0.linear1.weight",
            );
        }
        let counts = [
            (
                "query_decoder.token_to_query.",
                &mut self.num_layers,
                "num_layers",
            ),
            (
                "offset_head.local_transformer.",
                &mut self.num_layers_offset_head,
                "num_layers_offset_head",
            ),
            (
                "rerank_module.local_patch_encoder.",
                &mut self.num_layers_rerank,
                "num_layers_rerank",
            ),
            (
                "rerank_module.local_decoder.",
                &mut self.num_layers_rerank_fusion,
                "num_layers_rerank_fusion",
            ),
            (
                "sm_query_updater.query_to_feature.",
                &mut self.num_layers_spatial_writer,
                "num_layers_spatial_writer",
            ),
            (
                "sm_query_updater.memory_to_memory.",
                &mut self.num_layers_spatial_self,
                "num_layers_spatial_self",
            ),
            (
                "sm_query_updater.query_to_memory.",
                &mut self.num_layers_spatial_cross,
                "num_layers_spatial_cross",
            ),
        ];
        for (prefix, field, what) in counts {
            if let Some(count) = s.count(prefix) {
                set(n, field, count, what, &format!("{prefix}N"));
            }
        }

        // ViT.
        if let Some(&[1, 1, e]) = s.get(&format!("{vit}cls_token")) {
            set(n, &mut self.vit.embed_dim, e, "vit.embed_dim", "cls_token");
        }
        if let Some(&[_, _, p, q]) = s.get(&format!("{vit}patch_embed.proj.weight"))
            && p == q
        {
            set(
                n,
                &mut self.vit.patch_size,
                p,
                "vit.patch_size",
                "patch_embed.proj.weight",
            );
        }
        if let Some(&[1, rows, _]) = s.get(&format!("{vit}pos_embed")) {
            let g = (rows.saturating_sub(1) as f64).sqrt().round() as usize;
            if g * g + 1 == rows && self.vit.pos_grid != [g, g] {
                n.push(format!(
                    "vit.pos_grid: {:?} -> [{g}, {g}] (from pos_embed)",
                    self.vit.pos_grid
                ));
                self.vit.pos_grid = [g, g];
                self.vit.img_size = g * self.vit.patch_size;
            }
        }
        if let Some(count) = s.count(&format!("{vit}blocks.")) {
            set(n, &mut self.vit.depth, count, "vit.depth", "blocks.N");
        }
        if let Some(&[f, e]) = s.get(&format!("{vit}blocks.0.mlp.fc1.weight"))
            && e != 0
            && f.is_multiple_of(e)
        {
            set(
                n,
                &mut self.vit.mlp_ratio,
                f / e,
                "vit.mlp_ratio",
                "blocks.0.mlp.fc1.weight",
            );
        }

        // Adapter.
        if let Some(&[c, ..]) = s.get(&format!("{vit}spm.stem.0.weight")) {
            set(
                n,
                &mut self.adapter.conv_inplane,
                c,
                "adapter.conv_inplane",
                "spm.stem.0.weight",
            );
        }
        if let Some(&[h, e]) = s.get(&format!("{vit}interactions.0.extractor.ffn.fc1.weight")) {
            let r = h as f64 / e.max(1) as f64;
            if (r - self.adapter.cffn_ratio).abs() > 1e-12 && e != 0 {
                n.push(format!(
                    "adapter.cffn_ratio: {} -> {r} (from extractor.ffn.fc1.weight)",
                    self.adapter.cffn_ratio
                ));
                self.adapter.cffn_ratio = r;
            }
        }
        if let Some(k) = s.count(&format!("{vit}interactions.")) {
            let depth = self.vit.depth;
            let idx = &self.adapter.interaction_indexes;
            let fits = idx.len() == k && idx.last().is_some_and(|l| l[1] + 1 == depth);
            if !fits && k > 0 && depth >= k {
                let even: Vec<[usize; 2]> = (0..k)
                    .map(|i| [i * depth / k, (i + 1) * depth / k - 1])
                    .collect();
                n.push(format!(
                    "adapter.interaction_indexes: {idx:?} -> {even:?} ({k} interaction blocks over {depth} ViT blocks)"
                ));
                self.adapter.interaction_indexes = even;
            }
            let extra = s
                .count(&format!("{vit}interactions.{}.extra_extractors.", k - 1))
                .unwrap_or(0);
            if extra != self.adapter.extra_extractors {
                n.push(format!(
                    "adapter.extra_extractors: {} -> {extra} (from extra_extractors.N)",
                    self.adapter.extra_extractors
                ));
                self.adapter.extra_extractors = extra;
            }
        }
        notes
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Tensor;

    #[test]
    fn widths_and_counts_from_shapes() {
        let mut w = Weights::new();
        let mut add = |n: &str, shape: Vec<usize>| {
            let len = shape.iter().product();
            w.insert(n, Tensor::new(shape, vec![0.0; len]));
        };
        add("projection1.weight", vec![32, 32]);
        add("backbone.frame_pos_embedding", vec![1, 32, 8, 16]);
        add("query_decoder.time_embedding", vec![1, 5, 32]);
        add(
            "query_decoder.token_to_query.0.linear1.weight",
            vec![64, 32],
        );
        add(
            "query_decoder.token_to_query.1.linear1.weight",
            vec![64, 32],
        );
        add("backbone.vit_encoder.blocks.10.norm1.weight", vec![8]);
        add(
            "backbone.vit_encoder.interactions.0.injector.gamma",
            vec![8],
        );
        add(
            "backbone.vit_encoder.interactions.1.injector.gamma",
            vec![8],
        );
        let mut c = ModelConfig::default();
        let notes = c.infer_from_weights(&w);
        assert_eq!(c.dim, 32);
        assert_eq!(c.input_size, [32, 64]);
        assert_eq!(c.memory_size, 4);
        assert_eq!(c.ffn_mult, 2);
        assert_eq!(c.num_layers, 2);
        assert_eq!(c.vit.depth, 11);
        assert_eq!(c.adapter.interaction_indexes, vec![[0, 4], [5, 10]]);
        assert_eq!(c.adapter.extra_extractors, 0);
        assert!(
            notes.iter().any(|n| n.starts_with("memory_size: 12 -> 4")),
            "{notes:?}"
        );
        // Untouched settings keep their defaults.
        assert_eq!(c.num_layers_rerank, 3);
    }
}
