//! The query decoder (reference `Query_Decoder`) and `projection1`, plus the
//! sizes shared by the query-side stages ([`DecoderDims`]).
//!
//! Per layer `i`, starting from `q_init_t`:
//! 1. `token_to_query.{i}`: cross-attention block of the queries to all `P`
//!    frame tokens `f_t` (no mask);
//! 2. `query_to_query.{i}`: self-attention block among the queries, keys of
//!    queries not started yet masked;
//! 3. `memory_to_query.{i}` (context memory): for every query whose last
//!    `Kc` context slots are not all masked by `past_mask`, the sequence
//!    `[mem_1 … mem_Kc, q]` plus `γc` (q and k sides only) runs through the
//!    block as self-attention with mask `[past_mask…, false]`; the query
//!    takes the last output token and the first `Kc` outputs replace the
//!    memory for the next layer (this frame only).
//!
//! Then `q = projection1(q)`.

use crate::layers::linear::Linear;
use crate::layers::memory_attention::{MemorySeqs, memory_layer};
use crate::layers::mha::{MhaBlock, MultiheadAttention};
use crate::layers::parallel::{chunk_size, opt_enabled};
use crate::layers::value_ring::CachedValues;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;
use trackon_memory::extend_time_embedding;

/// Queries per chunk of the memory-attention blocks (bounds their working
/// set: about `chunk·(K+1)·9·D` floats per thread).
pub const MEMORY_CHUNK: usize = 16;

/// Sizes of the query-side stages: feature decoder, query initialisation,
/// spatial-memory read and query decoder.
#[derive(Clone, Debug, PartialEq)]
pub struct DecoderDims {
    /// Tracker width `D`.
    pub dim: usize,
    /// Attention heads of every MHA block (8).
    pub heads: usize,
    /// Feature stride `S` (model pixels per grid cell).
    pub stride: usize,
    /// Model input `(Hin, Win)`.
    pub input_hw: (usize, usize),
    /// Query-decoder layers (3).
    pub layers: usize,
    /// Memory size the checkpoint's time embeddings were trained with
    /// (`K_train`; they hold `K_train + 1` rows).
    pub memory_train: usize,
    /// Context-memory slots `Kc` read by the query decoder (after the
    /// inference-time extension).
    pub context_memory: usize,
    /// Spatial-memory slots `Ks` read by the spatial-memory read.
    pub spatial_memory: usize,
    /// Memory self-attention blocks of the spatial-memory read (1).
    pub spatial_self_layers: usize,
    /// Query-to-memory blocks of the spatial-memory read (1).
    pub spatial_cross_layers: usize,
}

impl DecoderDims {
    /// The official Track-On v1 sizes: D = 256, 8 heads, stride 4, input
    /// 384x512, 3 layers, trained with 12 slots, run with `memory` slots for
    /// both memories (48 for DAVIS), 1 / 1 spatial-read blocks.
    pub fn official(memory: usize) -> Self {
        Self {
            dim: 256,
            heads: 8,
            stride: 4,
            input_hw: (384, 512),
            layers: 3,
            memory_train: 12,
            context_memory: memory,
            spatial_memory: memory,
            spatial_self_layers: 1,
            spatial_cross_layers: 1,
        }
    }

    /// Checks that the sizes are usable: `D` a positive multiple of the
    /// heads, the input a multiple of the stride, every memory non-empty.
    pub fn validate(&self) -> Result<(), WeightError> {
        let err = |m: String| Err(WeightError::Other(m));
        if self.heads == 0 || self.dim == 0 || !self.dim.is_multiple_of(self.heads) {
            return err(format!(
                "width {} is not a positive multiple of {} heads",
                self.dim, self.heads
            ));
        }
        let (h, w) = self.input_hw;
        if self.stride == 0
            || !h.is_multiple_of(self.stride)
            || !w.is_multiple_of(self.stride)
            || h == 0
            || w == 0
        {
            return err(format!(
                "input {h}x{w} is not a positive multiple of stride {}",
                self.stride
            ));
        }
        if self.memory_train == 0 || self.context_memory == 0 || self.spatial_memory == 0 {
            return err(format!(
                "memory sizes must be positive (trained {}, context {}, spatial {})",
                self.memory_train, self.context_memory, self.spatial_memory
            ));
        }
        Ok(())
    }

    /// Grid height `H' = Hin / S`.
    pub fn h_prime(&self) -> usize {
        self.input_hw.0 / self.stride
    }

    /// Grid width `W' = Win / S`.
    pub fn w_prime(&self) -> usize {
        self.input_hw.1 / self.stride
    }

    /// Patches `P = H'·W'`.
    pub fn p(&self) -> usize {
        self.h_prime() * self.w_prime()
    }
}

/// A temporal embedding extended to `slots` memory slots: `(slots + 1, D)`
/// rows, slot `j` paired with row `j`, the current token with row `slots`.
#[derive(Clone, Debug, PartialEq)]
pub struct TimeEmbedding {
    /// `(slots + 1, D)` rows.
    pub rows: Vec<f32>,
    /// Memory slots `K` the rows cover.
    pub slots: usize,
}

/// A trained temporal embedding `(K_train + 1, D)`, extensible to any
/// number of slots at inference.
#[derive(Clone, Debug)]
pub struct TrainedTimeEmbedding {
    /// `(K_train + 1, D)` as stored in the checkpoint.
    trained: Vec<f32>,
    /// `K_train`.
    train_slots: usize,
    /// Width `D`.
    dim: usize,
}

impl TrainedTimeEmbedding {
    /// Loads `{name} (1, K_train + 1, D)`.
    pub fn load(w: &Weights, name: &str, dims: &DecoderDims) -> Result<Self, WeightError> {
        let kt = dims.memory_train;
        Ok(Self {
            trained: w.get(name, &[1, kt + 1, dims.dim])?.to_vec(),
            train_slots: kt,
            dim: dims.dim,
        })
    }

    /// Extended to `k ≥ 1` slots (past rows linearly interpolated,
    /// align_corners=True; the "now" row kept).
    pub fn extend(&self, k: usize) -> TimeEmbedding {
        assert!(k > 0, "time embedding: memory size must be positive");
        TimeEmbedding {
            rows: extend_time_embedding(&self.trained, self.train_slots, self.dim, k),
            slots: k,
        }
    }
}

/// The context memory handed to the decoder.
enum Memory<'a> {
    Borrowed(&'a [f32]),
    Owned(Buf<f32>),
}

impl Memory<'_> {
    fn as_slice(&self) -> &[f32] {
        match self {
            Memory::Borrowed(s) => s,
            Memory::Owned(v) => v,
        }
    }
}

/// Outputs of [`QueryDecoder::forward`].
#[derive(Clone, Debug, PartialEq)]
pub struct QueryDecoderOutput {
    /// `(n, D)` decoder output before `projection1` (the reference's
    /// `query_decoder(...)` return).
    pub decoded: Buf<f32>,
    /// `(n, D)` `projection1(decoded)`, the query fed to correlation 1.
    pub projected: Buf<f32>,
}

/// `query_decoder.*` (3 layers of cross-, self- and memory-attention
/// blocks, `time_embedding` extended to `Kc`) and `projection1`.
#[derive(Clone, Debug)]
pub struct QueryDecoder {
    /// `query_decoder.token_to_query.{i}`.
    token_to_query: Vec<MhaBlock>,
    /// `query_decoder.query_to_query.{i}`.
    query_to_query: Vec<MhaBlock>,
    /// `query_decoder.memory_to_query.{i}`.
    memory_to_query: Vec<MhaBlock>,
    /// `γc (K_train + 1, D)` as trained.
    trained_time: TrainedTimeEmbedding,
    /// `γc` extended to the configured `Kc`: slot `j` pairs with row `j`,
    /// the current query with row `Kc`.
    time_embedding: TimeEmbedding,
    /// `projection1`: `D → D`.
    projection1: Linear,
    /// Width `D`.
    dim: usize,
}

impl QueryDecoder {
    /// Loads the decoder layers, `query_decoder.time_embedding` (extended
    /// from `dims.memory_train` to `dims.context_memory` slots) and
    /// `projection1`.
    pub fn new(w: &Weights, dims: &DecoderDims) -> Result<Self, WeightError> {
        dims.validate()?;
        let (d, h) = (dims.dim, dims.heads);
        let blocks = |name: &str| {
            (0..dims.layers)
                .map(|i| MhaBlock::new(w, &format!("query_decoder.{name}.{i}"), d, h))
                .collect::<Result<Vec<_>, _>>()
        };
        let trained = TrainedTimeEmbedding::load(w, "query_decoder.time_embedding", dims)?;
        if dims.context_memory == 0 {
            return Err(WeightError::Other(
                "query_decoder.time_embedding: memory size must be positive".into(),
            ));
        }
        Ok(Self {
            token_to_query: blocks("token_to_query")?,
            query_to_query: blocks("query_to_query")?,
            memory_to_query: blocks("memory_to_query")?,
            trained_time: trained.clone(),
            time_embedding: trained.extend(dims.context_memory),
            projection1: Linear::new(w, "projection1", d, d)?,
            dim: d,
        })
    }

    /// The attention of the first `memory_to_query` block, whose values
    /// are the context memory's slots themselves (`None` without layers).
    pub fn first_memory_attention(&self) -> Option<&MultiheadAttention> {
        self.memory_to_query.first().map(MhaBlock::mha)
    }

    /// The extended context time embedding `γc (Kc + 1, D)`.
    pub fn time_embedding(&self) -> &[f32] {
        &self.time_embedding.rows
    }

    /// `γc` extended to `k` context slots instead of the configured `Kc`.
    pub fn time_embedding_for(&self, k: usize) -> TimeEmbedding {
        self.trained_time.extend(k)
    }

    /// Decodes `n` queries.
    ///
    /// * `q_init_t (n, D)`: spatial-memory-updated initial queries;
    /// * `f_t (p, D)`: frame tokens;
    /// * `context (n, m, D)` and `past_mask (n, m)`: context memory, oldest
    ///   slot first, `m ≥ Kc` (the last `Kc` slots are read);
    /// * `not_started (n)`: key padding mask of the query self-attention
    ///   (`true` = query not started; an engine passing only started
    ///   queries gives `None`).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        q_init_t: &[f32],
        n: usize,
        f_t: &[f32],
        p: usize,
        context: &[f32],
        past_mask: &[bool],
        m: usize,
        not_started: Option<&[bool]>,
        par: Par,
    ) -> QueryDecoderOutput {
        self.forward_impl(
            &self.time_embedding,
            q_init_t,
            n,
            f_t,
            p,
            Memory::Borrowed(context),
            past_mask,
            m,
            not_started,
            None,
            par,
        )
    }

    /// [`QueryDecoder::forward`] with the time embedding `time` (its
    /// `slots` are the `Kc` read; [`QueryDecoder::time_embedding_for`]),
    /// taking the context memory by value: when every query is active and
    /// `m = Kc` it becomes the working copy itself (saves one `(n, Kc, D)`
    /// buffer). `cached`, if given, holds the first `memory_to_query`
    /// block's value projections of the last `Kc` slots of every query row
    /// ([`QueryDecoder::first_memory_attention`],
    /// [`crate::layers::value_ring`]): that block projects only the current
    /// tokens' values. The same bits.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_owned(
        &self,
        time: &TimeEmbedding,
        q_init_t: &[f32],
        n: usize,
        f_t: &[f32],
        p: usize,
        context: Buf<f32>,
        past_mask: &[bool],
        m: usize,
        not_started: Option<&[bool]>,
        cached: Option<CachedValues<'_>>,
        par: Par,
    ) -> QueryDecoderOutput {
        self.forward_impl(
            time,
            q_init_t,
            n,
            f_t,
            p,
            Memory::Owned(context),
            past_mask,
            m,
            not_started,
            cached,
            par,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_impl(
        &self,
        time: &TimeEmbedding,
        q_init_t: &[f32],
        n: usize,
        f_t: &[f32],
        p: usize,
        context: Memory<'_>,
        past_mask: &[bool],
        m: usize,
        not_started: Option<&[bool]>,
        cached: Option<CachedValues<'_>>,
        par: Par,
    ) -> QueryDecoderOutput {
        let (d, kc) = (self.dim, time.slots);
        assert!(m >= kc, "query decoder: {m} memory slots, need {kc}");
        assert_eq!(
            time.rows.len(),
            (kc + 1) * d,
            "query decoder: time embedding"
        );
        assert!(
            q_init_t.len() >= n * d && f_t.len() >= p * d,
            "query decoder: input shape"
        );
        assert!(
            context.as_slice().len() >= n * m * d && past_mask.len() >= n * m,
            "query decoder: memory shape"
        );
        // Queries with at least one unmasked context slot among the last Kc.
        let active: Buf<usize> = (0..n)
            .filter(|&i| past_mask[i * m + m - kc..(i + 1) * m].iter().any(|&b| !b))
            .collect();
        let u = active.len();
        let s = kc + 1;
        // (u, Kc + 1) attention mask [past_mask…, false]
        let mut mask = Buf::with_capacity(u * s);
        for &i in &active {
            mask.extend_from_slice(&past_mask[i * m + m - kc..(i + 1) * m]);
            mask.push(false);
        }
        // (u, Kc, D) working copy of the active queries' memory
        let mut memory = match context {
            Memory::Owned(v) if u == n && m == kc && v.len() == n * kc * d => v,
            ctx => {
                let context = ctx.as_slice();
                let mut memory = Buf::with_capacity(u * kc * d);
                for &i in &active {
                    memory.extend_from_slice(&context[(i * m + m - kc) * d..(i + 1) * m * d]);
                }
                memory
            }
        };
        let f_t = &f_t[..p * d];
        let layers = self.token_to_query.len();
        // Memory blocks run per chunk of active queries, chunks in parallel
        // (each sequence is independent): the working set stays
        // `O(chunk·(Kc+1)·4D)` whatever the number of queries.
        let seqs = MemorySeqs {
            time: &time.rows,
            mask: &mask,
            rows: Some(&active),
            slots: kc,
            dim: d,
            chunk: chunk_size(par, u, 2, MEMORY_CHUNK),
        };
        // (n, D) running queries
        let mut q = Buf::from_slice(&q_init_t[..n * d]);
        for layer in 0..layers {
            q = self.token_to_query[layer].forward(&q, f_t, f_t, 1, n, p, None, par);
            q = self.query_to_query[layer].forward(&q, &q, &q, 1, n, n, not_started, par);
            if u == 0 {
                continue;
            }
            // The last layer's transformed memory is never read: only the
            // current token runs through the block (as the only query).
            let last = layer + 1 == layers && opt_enabled("last_layer");
            // (u, D) the active queries' new current tokens
            let q_act = memory_layer(
                &self.memory_to_query[layer],
                &seqs,
                &mut memory[..u * kc * d],
                &q,
                last,
                cached.as_ref().filter(|_| layer == 0),
                par,
            );
            for (a, &i) in active.iter().enumerate() {
                q[i * d..(i + 1) * d].copy_from_slice(&q_act[a * d..(a + 1) * d]);
            }
        }
        let projected = self.projection1.apply(&q, n, par);
        QueryDecoderOutput {
            decoded: q,
            projected,
        }
    }
}
