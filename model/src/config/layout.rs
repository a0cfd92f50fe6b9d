//! Every tensor a configuration needs, by name and shape, in state-dict order
//! (the official key layout), and validation of a checkpoint against it.

use std::collections::BTreeMap;
use std::fmt;

use super::ModelConfig;
use crate::Weights;
use crate::checkpoint::DType;

/// One tensor the model needs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorSpec {
    /// Full name (official key, no `module.`).
    pub name: String,
    /// Exact shape.
    pub shape: Vec<usize>,
    /// Dtype in an official checkpoint (int64 for `num_batches_tracked`).
    pub dtype: DType,
    /// True for BatchNorm running statistics (not learned parameters).
    pub buffer: bool,
}

/// Collects specs under a growing name prefix (shared with the Track-On2
/// layout, [`crate::trackon2::layout`]).
pub(crate) struct Specs(pub(crate) Vec<TensorSpec>);

impl Specs {
    pub(crate) fn p(&mut self, name: String, shape: &[usize]) {
        self.0.push(TensorSpec {
            name,
            shape: shape.to_vec(),
            dtype: DType::F32,
            buffer: false,
        });
    }

    pub(crate) fn wb(&mut self, pre: &str, w: &[usize], b: &[usize]) {
        self.p(format!("{pre}.weight"), w);
        self.p(format!("{pre}.bias"), b);
    }

    pub(crate) fn linear(&mut self, pre: &str, out: usize, inp: usize) {
        self.wb(pre, &[out, inp], &[out]);
    }

    pub(crate) fn norm(&mut self, pre: &str, n: usize) {
        self.wb(pre, &[n], &[n]);
    }

    pub(crate) fn batchnorm(&mut self, pre: &str, n: usize) {
        self.norm(pre, n);
        for s in ["running_mean", "running_var"] {
            self.0.push(TensorSpec {
                name: format!("{pre}.{s}"),
                shape: vec![n],
                dtype: DType::F32,
                buffer: true,
            });
        }
        self.0.push(TensorSpec {
            name: format!("{pre}.num_batches_tracked"),
            shape: vec![],
            dtype: DType::I64,
            buffer: true,
        });
    }

    /// mmcv / ViT-Adapter multi-scale deformable attention.
    pub(crate) fn msda(
        &mut self,
        pre: &str,
        dim: usize,
        heads: usize,
        levels: usize,
        points: usize,
        vdim: usize,
    ) {
        let hlp = heads * levels * points;
        self.linear(&format!("{pre}.sampling_offsets"), hlp * 2, dim);
        self.linear(&format!("{pre}.attention_weights"), hlp, dim);
        self.linear(&format!("{pre}.value_proj"), vdim, dim);
        self.linear(&format!("{pre}.output_proj"), dim, vdim);
    }

    /// FFN + two LayerNorms shared by both tracker block kinds.
    pub(crate) fn ffn_norms(&mut self, pre: &str, d: usize, f: usize) {
        self.linear(&format!("{pre}.linear1"), f, d);
        self.linear(&format!("{pre}.linear2"), d, f);
        self.norm(&format!("{pre}.norm1"), d);
        self.norm(&format!("{pre}.norm2"), d);
    }

    /// Post-norm `nn.MultiheadAttention` block.
    pub(crate) fn mha_block(&mut self, pre: &str, d: usize, f: usize) {
        self.p(format!("{pre}.mha.in_proj_weight"), &[3 * d, d]);
        self.p(format!("{pre}.mha.in_proj_bias"), &[3 * d]);
        self.linear(&format!("{pre}.mha.out_proj"), d, d);
        self.ffn_norms(pre, d, f);
    }

    /// Deformable-attention block of the tracker.
    fn dmsmha_block(&mut self, pre: &str, c: &ModelConfig) {
        let d = c.dim;
        self.msda(
            &format!("{pre}.mha"),
            d,
            c.nhead,
            c.msda_levels,
            c.msda_points,
            d,
        );
        self.ffn_norms(pre, d, c.ffn_dim());
    }
}

/// Every tensor the model needs for `c`, in the official state-dict order.
pub fn expected_tensors(c: &ModelConfig) -> Vec<TensorSpec> {
    let mut s = Specs(Vec::new());
    let (d, f) = (c.dim, c.ffn_dim());
    let e = c.vit.embed_dim;
    let a = &c.adapter;
    let v = "backbone.vit_encoder";

    s.p(
        "backbone.frame_pos_embedding".into(),
        &[1, d, c.h_prime(), c.w_prime()],
    );
    s.p(format!("{v}.cls_token"), &[1, 1, e]);
    s.p(
        format!("{v}.pos_embed"),
        &[1, c.vit.pos_grid[0] * c.vit.pos_grid[1] + 1, e],
    );
    s.p(format!("{v}.level_embed"), &[a.injector_levels, e]);
    let p = c.vit.patch_size;
    s.wb(&format!("{v}.patch_embed.proj"), &[e, 3, p, p], &[e]);
    let hid = e * c.vit.mlp_ratio;
    for i in 0..c.vit.depth {
        let b = format!("{v}.blocks.{i}");
        s.norm(&format!("{b}.norm1"), e);
        s.linear(&format!("{b}.attn.qkv"), 3 * e, e);
        s.linear(&format!("{b}.attn.proj"), e, e);
        s.p(format!("{b}.ls1.gamma"), &[e]);
        s.norm(&format!("{b}.norm2"), e);
        s.linear(&format!("{b}.mlp.fc1"), hid, e);
        s.linear(&format!("{b}.mlp.fc2"), e, hid);
        s.p(format!("{b}.ls2.gamma"), &[e]);
    }
    s.norm(&format!("{v}.norm"), e);

    adapter_specs(&mut s, v, e, a);
    s.wb("backbone.token_projection", &[d, e, 1, 1], &[d]);

    // Spatial memory.
    let m1 = c.memory_size + 1;
    s.p("sm_query_updater.time_embedding".into(), &[1, m1, d]);
    for i in 0..c.num_layers_spatial_writer {
        s.dmsmha_block(&format!("sm_query_updater.query_to_feature.{i}"), c);
    }
    for i in 0..c.num_layers_spatial_self {
        s.mha_block(&format!("sm_query_updater.memory_to_memory.{i}"), d, f);
    }
    for i in 0..c.num_layers_spatial_cross {
        s.mha_block(&format!("sm_query_updater.query_to_memory.{i}"), d, f);
    }
    s.linear("sm_query_updater.augment_layer", d, 2 * d);
    s.linear("sm_query_updater.query_residual", d, d);

    // Query decoder.
    s.p("query_decoder.time_embedding".into(), &[1, m1, d]);
    for part in ["token_to_query", "query_to_query", "memory_to_query"] {
        for i in 0..c.num_layers {
            s.mha_block(&format!("query_decoder.{part}.{i}"), d, f);
        }
    }
    for k in 1..=4 {
        s.linear(&format!("feature_decoder.linear{k}"), d, d);
    }

    // Heads.
    s.norm("offset_head.offset_layer.0", d);
    s.linear("offset_head.offset_layer.1", 2, d);
    for i in 0..c.num_layers_offset_head {
        s.dmsmha_block(&format!("offset_head.local_transformer.{i}"), c);
    }
    s.linear("rerank_module.sample_query_fusion", d, 2 * d);
    s.linear("rerank_module.sample_projection", d, 2 * d);
    s.linear("rerank_module.sample_uncertainty", 1, d);
    for i in 0..c.num_layers_rerank {
        s.dmsmha_block(&format!("rerank_module.local_patch_encoder.{i}"), c);
    }
    for i in 0..c.num_layers_rerank_fusion {
        s.mha_block(&format!("rerank_module.local_decoder.{i}"), d, f);
    }
    s.linear("visibility_head.vis_layer", 1, 2 * d);
    s.linear("visibility_head.unc_layer", 1, 2 * d);
    s.dmsmha_block("visibility_head.decoder_layer", c);
    s.linear("projection1", d, d);
    s.linear("projection2", d, d);
    s.p("corr_layer.weight".into(), &[1, c.msda_levels, 1, 1]);
    s.0
}

/// The ViT-Adapter around the ViT under `v` (the same modules in Track-On v1
/// and Track-On2): spatial prior module, interaction blocks (injector,
/// extractor, the last block's extra extractors), `up` and `norm1..4`.
pub(crate) fn adapter_specs(s: &mut Specs, v: &str, e: usize, a: &super::AdapterConfig) {
    // Spatial prior module.
    let ci = a.conv_inplane;
    let spm = format!("{v}.spm");
    s.p(format!("{spm}.stem.0.weight"), &[ci, 3, 3, 3]);
    s.batchnorm(&format!("{spm}.stem.1"), ci);
    s.p(format!("{spm}.stem.3.weight"), &[ci, ci, 3, 3]);
    s.batchnorm(&format!("{spm}.stem.4"), ci);
    s.p(format!("{spm}.stem.6.weight"), &[ci, ci, 3, 3]);
    s.batchnorm(&format!("{spm}.stem.7"), ci);
    for (name, out, inp) in [
        ("conv2", 2 * ci, ci),
        ("conv3", 4 * ci, 2 * ci),
        ("conv4", 4 * ci, 4 * ci),
    ] {
        s.p(format!("{spm}.{name}.0.weight"), &[out, inp, 3, 3]);
        s.batchnorm(&format!("{spm}.{name}.1"), out);
    }
    for (name, inp) in [
        ("fc1", ci),
        ("fc2", 2 * ci),
        ("fc3", 4 * ci),
        ("fc4", 4 * ci),
    ] {
        s.wb(&format!("{spm}.{name}"), &[e, inp, 1, 1], &[e]);
    }

    // Interaction blocks.
    let vdim = (e as f64 * a.deform_ratio) as usize;
    let chid = (e as f64 * a.cffn_ratio) as usize;
    let extractor = |s: &mut Specs, pre: &str| {
        s.norm(&format!("{pre}.query_norm"), e);
        s.norm(&format!("{pre}.feat_norm"), e);
        s.msda(
            &format!("{pre}.attn"),
            e,
            a.deform_heads,
            a.extractor_levels,
            a.n_points,
            vdim,
        );
        if a.with_cffn {
            s.linear(&format!("{pre}.ffn.fc1"), chid, e);
            s.wb(
                &format!("{pre}.ffn.dwconv.dwconv"),
                &[chid, 1, 3, 3],
                &[chid],
            );
            s.linear(&format!("{pre}.ffn.fc2"), e, chid);
            s.norm(&format!("{pre}.ffn_norm"), e);
        }
    };
    let n_inter = a.interaction_indexes.len();
    for i in 0..n_inter {
        let pre = format!("{v}.interactions.{i}");
        s.p(format!("{pre}.injector.gamma"), &[e]);
        s.norm(&format!("{pre}.injector.query_norm"), e);
        s.norm(&format!("{pre}.injector.feat_norm"), e);
        s.msda(
            &format!("{pre}.injector.attn"),
            e,
            a.deform_heads,
            a.injector_levels,
            a.n_points,
            vdim,
        );
        extractor(s, &format!("{pre}.extractor"));
        if i + 1 == n_inter {
            for j in 0..a.extra_extractors {
                extractor(s, &format!("{pre}.extra_extractors.{j}"));
            }
        }
    }
    s.wb(&format!("{v}.up"), &[e, e, 2, 2], &[e]);
    for k in 1..=4 {
        s.batchnorm(&format!("{v}.norm{k}"), e);
    }
}

/// Everything wrong between a checkpoint and a configuration, all at once.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct LayoutError {
    /// Needed but absent: name and the shape it should have.
    pub missing: Vec<(String, Vec<usize>)>,
    /// Present but not part of the model: name and shape.
    pub unexpected: Vec<(String, Vec<usize>)>,
    /// Present with the wrong shape: name, expected, found.
    pub mis_shaped: Vec<(String, Vec<usize>, Vec<usize>)>,
}

impl LayoutError {
    /// True when nothing is wrong.
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.mis_shaped.is_empty()
    }
}

impl fmt::Display for LayoutError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "weights do not match the model configuration: {} missing, {} unexpected, {} mis-shaped",
            self.missing.len(),
            self.unexpected.len(),
            self.mis_shaped.len()
        )?;
        for (n, s) in &self.missing {
            write!(f, "\n  missing     {n} {s:?}")?;
        }
        for (n, e, g) in &self.mis_shaped {
            write!(f, "\n  mis-shaped  {n}: expected {e:?}, found {g:?}")?;
        }
        for (n, s) in &self.unexpected {
            write!(f, "\n  unexpected  {n} {s:?}")?;
        }
        Ok(())
    }
}

impl std::error::Error for LayoutError {}

/// Checks `(name, shape)` pairs against what `c` needs.
pub fn validate_shapes<'a>(
    c: &ModelConfig,
    found: impl IntoIterator<Item = (&'a str, &'a [usize])>,
) -> Result<(), LayoutError> {
    let mut have: BTreeMap<&str, &[usize]> = found.into_iter().collect();
    let mut err = LayoutError::default();
    for spec in expected_tensors(c) {
        match have.remove(spec.name.as_str()) {
            None => err.missing.push((spec.name, spec.shape)),
            Some(s) if s != spec.shape.as_slice() => {
                err.mis_shaped.push((spec.name, spec.shape, s.to_vec()))
            }
            Some(_) => {}
        }
    }
    err.unexpected = have
        .into_iter()
        .map(|(n, s)| (n.to_string(), s.to_vec()))
        .collect();
    if err.is_empty() { Ok(()) } else { Err(err) }
}

/// Checks a loaded checkpoint against what `c` needs.
pub fn validate(c: &ModelConfig, w: &Weights) -> Result<(), LayoutError> {
    validate_shapes(c, w.iter().map(|(n, t)| (n, t.shape.as_slice())))
}
