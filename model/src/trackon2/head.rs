//! One frame of Track-On2 tracking (`Track_On2.track_frame`,
//! `model/trackon.py`): the query decoder with ONE point memory, the two
//! multi-scale correlations around re-ranking, and the prediction head.
//! The MHA blocks, deformable blocks, re-ranking, offset head and
//! correlation are v1's modules ([`crate::layers`], [`crate::tracker`]);
//! what differs is here.

use super::backbone::Levels;
use super::config::TrackOn2Config;
use crate::engine::{Stage, Stopwatch};
use crate::layers::linear::Linear;
use crate::layers::memory_attention::{MemorySeqs, memory_layer};
use crate::layers::mha::{MhaBlock, MultiheadAttention};
use crate::layers::parallel::{chunk_size, opt_enabled};
use crate::layers::value_ring::CachedValues;
use crate::tracker::correlation::{CorrTarget, Correlation};
use crate::tracker::levels::{HeadDims, Pyramid};
use crate::tracker::offset_head::OffsetHead;
use crate::tracker::query_decoder::MEMORY_CHUNK;
use crate::tracker::rerank::{Rerank, RerankLayout};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::gemm::Act;
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::argmax;

/// A frame's features as the tracking head uses them.
#[derive(Clone, Debug)]
pub struct FrameFeatures {
    /// The four projected levels.
    pub levels: Levels,
    /// `f_fused (P, D)`.
    pub f_fused: Buf<f32>,
    /// The levels as one deformable-attention pyramid.
    pub pyramid: Pyramid,
    /// The levels L2-normalised for the correlations.
    pub corr: CorrTarget,
}

impl FrameFeatures {
    /// Bundles the levels and `f_fused` (the correlation target normalised
    /// on `par`'s threads).
    pub fn new(levels: Levels, f_fused: Buf<f32>, d: usize, par: Par) -> Self {
        // an array, not a `Vec`: no heap allocation per frame
        let lv: [(&[f32], usize, usize); 4] =
            std::array::from_fn(|l| (&levels.f[l][..], levels.grids[l].h, levels.grids[l].w));
        let pyramid = Pyramid::from_levels(&lv, d);
        let corr = CorrTarget::from_levels(&lv, d, par).packed(par);
        Self {
            levels,
            f_fused,
            pyramid,
            corr,
        }
    }
}

/// Everything one frame computes for `n` started queries.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameOut {
    /// `(n, D)` after `projection1`.
    pub projection1_out: Buf<f32>,
    /// `(n, D)` the re-ranking module's output.
    pub rerank_q: Buf<f32>,
    /// `(n, D)` after `projection2`: also the new memory entry.
    pub projection2_out: Buf<f32>,
    /// `(n, P)` correlation of `projection1_out`.
    pub c1: Buf<f32>,
    /// `(n, P)` correlation of `projection2_out`.
    pub c2: Buf<f32>,
    /// `(n)` argmax of `c2`.
    pub c2_argmax: Buf<usize>,
    /// `(layers, n, 2)` offsets in model pixels.
    pub offsets: Buf<f32>,
    /// `(n)` visibility logits.
    pub vis_logit: Buf<f32>,
    /// `(n)` uncertainty logits.
    pub unc_logit: Buf<f32>,
    /// `(n, 2)` points in model pixels.
    pub points_model: Buf<f32>,
}

/// `Linear(D, D) → ReLU → Linear(D, 1)`.
#[derive(Clone, Debug)]
struct Mlp2 {
    l0: Linear,
    l2: Linear,
}

impl Mlp2 {
    fn new(w: &Weights, prefix: &str, d: usize) -> Result<Self, WeightError> {
        Ok(Self {
            l0: Linear::new(w, &format!("{prefix}.0"), d, d)?,
            l2: Linear::new(w, &format!("{prefix}.2"), d, 1)?,
        })
    }

    fn forward(&self, x: &[f32], n: usize, par: Par) -> Buf<f32> {
        let mut h = Buf::<f32>::for_overwrite(n * self.l0.d_out);
        self.l0.forward_act(x, n, Act::Relu, &mut h, par);
        self.l2.apply(&h, n, par)
    }
}

/// The tracking head of Track-On2 with its weights.
#[derive(Clone, Debug)]
pub struct Head2 {
    /// Sizes shared with v1's heads.
    pub dims: HeadDims,
    feature_attention: Vec<MhaBlock>,
    query_attention: Vec<MhaBlock>,
    memory_attention: Vec<MhaBlock>,
    projection1: Linear,
    projection2: Linear,
    /// `ms_corr_proj`: per-level weights + bias.
    pub correlation: Correlation,
    rerank: Rerank,
    offset: OffsetHead,
    vis: Mlp2,
    unc: Mlp2,
    /// `(M_i + 1, D)` temporal embedding after the memory extension.
    pub t_embedding: Vec<f32>,
    /// Memory slots `M_i`.
    pub memory: usize,
}

impl Head2 {
    /// Loads the tracker weights; the temporal embedding is extended from
    /// `M` to `memory` slots (`Track_On2.memory_extension`).
    pub fn new(w: &Weights, cfg: &TrackOn2Config, memory: usize) -> Result<Self, WeightError> {
        let d = cfg.d;
        let dims = HeadDims {
            dim: d,
            stride: 4,
            input_hw: cfg.input_size,
            heads: cfg.nhead,
            levels: 4,
            points: 4,
            ffn_mult: 4,
            ln_eps: 1e-5,
            top_k: cfg.k,
            rerank_layers: cfg.rerank_layers,
            rerank_fusion_layers: 1,
            offset_layers: cfg.head_layers,
            writer_layers: 0,
        };
        dims.validate()?;
        let blocks = |name: &str| {
            (0..cfg.decoder_layers)
                .map(|i| MhaBlock::new(w, &format!("{name}.{i}"), d, cfg.nhead))
                .collect::<Result<Vec<_>, _>>()
        };
        let te = w.get("t_embedding", &[1, cfg.m + 1, d])?;
        let t_embedding = if memory == cfg.m {
            te.to_vec()
        } else {
            trackon_memory::extend_time_embedding(te, cfg.m, d, memory)
        };
        Ok(Self {
            feature_attention: blocks("feature_attention")?,
            query_attention: blocks("query_attention")?,
            memory_attention: blocks("memory_attention")?,
            projection1: Linear::new(w, "projection1", d, d)?,
            projection2: Linear::new(w, "projection2", d, d)?,
            correlation: Correlation::with_bias(w, "ms_corr_proj", 4)?,
            rerank: Rerank::with_layout(w, "reranking_head", &dims, &RerankLayout::trackon2())?,
            offset: OffsetHead::with_blocks_key(w, "prediction_head", "offset_transformer", &dims)?,
            vis: Mlp2::new(w, "prediction_head.vis_layer", d)?,
            unc: Mlp2::new(w, "prediction_head.unc_layer", d)?,
            t_embedding,
            memory,
            dims,
        })
    }

    /// The query decoder: `q_init (n, D)`, `memory (n, M_i, D)` and its
    /// `mask (n, M_i)` (`true` = empty) → `(n, D)` after `projection1`.
    /// `memory` is taken by value: it is the working copy that each layer
    /// but the last transforms.
    ///
    /// Per layer: attention to `f_fused`, to the other queries (unmasked),
    /// then to `[memory, q] + t_embedding` (q and k; the values without it)
    /// with the memory mask; the memory rows that layer outputs feed the next
    /// layer (`track_frame`, `model/trackon.py`).
    ///
    /// `cached`, if given, holds the first `memory_attention` layer's value
    /// projections of every query's `M_i` slots
    /// ([`Head2::first_memory_attention`],
    /// [`crate::layers::value_ring`]): that layer projects only the current
    /// tokens' values. The same bits.
    #[allow(clippy::too_many_arguments)]
    pub fn decode(
        &self,
        q_init: &[f32],
        n: usize,
        mut memory: Buf<f32>,
        mask: &[bool],
        f: &FrameFeatures,
        cached: Option<CachedValues<'_>>,
        par: Par,
    ) -> Buf<f32> {
        let d = self.dims.dim;
        let m = self.memory;
        let p = f.f_fused.len() / d;
        assert_eq!(q_init.len(), n * d, "decode: q_init shape");
        assert_eq!(memory.len(), n * m * d, "decode: memory shape");
        assert_eq!(mask.len(), n * m, "decode: mask shape");
        // (n, M_i + 1) the mask of [memory, q]
        let mut full_mask = Buf::with_capacity(n * (m + 1));
        for i in 0..n {
            full_mask.extend_from_slice(&mask[i * m..(i + 1) * m]);
            full_mask.push(false);
        }
        // The sequences run per chunk of queries, as v1's memory blocks
        // (`layers::memory_attention`).
        let seqs = MemorySeqs {
            time: &self.t_embedding,
            mask: &full_mask,
            rows: None,
            slots: m,
            dim: d,
            chunk: chunk_size(par, n, 2, MEMORY_CHUNK),
        };
        let mut q = Buf::from_slice(q_init);
        let layers = self
            .feature_attention
            .iter()
            .zip(&self.query_attention)
            .zip(&self.memory_attention);
        let n_layers = self.memory_attention.len();
        for (layer, ((feature_attention, query_attention), memory_attention)) in layers.enumerate()
        {
            q = feature_attention.forward(&q, &f.f_fused, &f.f_fused, 1, n, p, None, par);
            q = query_attention.forward(&q, &q, &q, 1, n, n, None, par);
            // The last layer's memory rows are never read (the reference
            // keeps only the query row, `model/trackon.py` track_frame):
            // only the query rows run through the block
            // (`TRACKON_NO_OPT=last_layer`: all M_i + 1 rows).
            let last = layer + 1 == n_layers && opt_enabled("last_layer");
            let kept = cached.as_ref().filter(|_| layer == 0);
            q = memory_layer(memory_attention, &seqs, &mut memory, &q, last, kept, par);
        }
        self.projection1.apply(&q, n, par)
    }

    /// The attention of the first `memory_attention` layer, whose values
    /// are the point memory's slots themselves (`None` without layers).
    pub fn first_memory_attention(&self) -> Option<&MultiheadAttention> {
        self.memory_attention.first().map(MhaBlock::mha)
    }

    /// Correlation, re-ranking, the second correlation and the prediction
    /// head for the decoded queries `q1 (n, D)` (after `projection1`).
    pub fn predict(&self, q1: Buf<f32>, n: usize, f: &FrameFeatures, par: Par) -> FrameOut {
        self.predict_timed(q1, n, f, par, &mut Stopwatch::start())
    }

    /// [`predict`](Self::predict), charging its parts to the stages of
    /// `sw`: both correlations (and the argmax) to `correlation`,
    /// re-ranking + `projection2` to `rerank`, the offset head to
    /// `offset_head`, the visibility and uncertainty MLPs to `visibility`.
    pub(crate) fn predict_timed(
        &self,
        q1: Buf<f32>,
        n: usize,
        f: &FrameFeatures,
        par: Par,
        sw: &mut Stopwatch,
    ) -> FrameOut {
        let p = self.dims.p();
        let c1 = self.correlation.forward(&q1, n, &f.corr, par);
        sw.lap(Stage::Correlation);
        let rr = self.rerank.forward(&q1, n, &c1, &f.pyramid, par);
        let q2 = self.projection2.apply(&rr.q, n, par);
        sw.lap(Stage::Rerank);
        let c2 = self.correlation.forward(&q2, n, &f.corr, par);
        let c2_argmax: Buf<usize> = c2.chunks_exact(p).map(argmax).collect();
        sw.lap(Stage::Correlation);
        // (n, 2) patch centres of the argmax (`indices_to_coords`)
        let p_patch = Buf::collect(
            n * 2,
            c2_argmax.iter().flat_map(|&k| self.dims.patch_centre(k)),
        );
        let off = self.offset.forward(&q2, n, &f.pyramid, &p_patch, par);
        sw.lap(Stage::OffsetHead);
        let vis_logit = self.vis.forward(&q2, n, par);
        let unc_logit = self.unc.forward(&q2, n, par);
        sw.lap(Stage::Visibility);
        FrameOut {
            projection1_out: q1,
            rerank_q: rr.q,
            projection2_out: q2,
            c1,
            c2,
            c2_argmax,
            offsets: off.offsets,
            vis_logit,
            unc_logit,
            points_model: off.p,
        }
    }
}
