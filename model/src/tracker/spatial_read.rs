//! The spatial-memory read (reference `Query_Updater.forward`): refines each
//! query's initial feature `q_init` from its spatial memory into `q_init_t`.
//!
//! With `ignore = past_mask | past_occ` over the last `Ks` slots, a query
//! whose every slot is ignored keeps `q_init` (at `t = 0` every slot is
//! empty, hence ignored, so the result is `q_init`). For the others:
//! `kvp = mem + γs[0..Ks]`; `mem' = memory_to_memory(q = kvp, k = kvp,
//! v = mem, mask = ignore)` per block; `r = query_to_memory(q = q_init +
//! γs[Ks], k = mem' + γs[0..Ks], v = mem', mask)` per block;
//! `q_init_t = q_init + query_residual(r)`.

use crate::layers::linear::Linear;
use crate::layers::mha::{MhaBlock, Values, live_rows};
use crate::layers::parallel::{chunk_size, for_each_rows_mut};
use crate::tracker::query_decoder::{
    DecoderDims, MEMORY_CHUNK, TimeEmbedding, TrainedTimeEmbedding,
};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// `sm_query_updater.{memory_to_memory, query_to_memory, query_residual,
/// time_embedding}`.
#[derive(Clone, Debug)]
pub struct SpatialRead {
    /// `sm_query_updater.memory_to_memory.{i}`: self-attention over the memory.
    memory_to_memory: Vec<MhaBlock>,
    /// `sm_query_updater.query_to_memory.{i}`: the query attends to the memory.
    query_to_memory: Vec<MhaBlock>,
    /// `sm_query_updater.query_residual`: `D → D`.
    query_residual: Linear,
    /// `γs (K_train + 1, D)` as trained.
    trained_time: TrainedTimeEmbedding,
    /// `γs` extended to the configured `Ks`: slot `j` pairs with row `j`,
    /// the query with row `Ks`.
    time_embedding: TimeEmbedding,
    /// Width `D`.
    dim: usize,
}

impl SpatialRead {
    /// Loads the blocks (`dims.spatial_self_layers` memory-to-memory,
    /// `dims.spatial_cross_layers` query-to-memory), `query_residual` and
    /// `sm_query_updater.time_embedding` extended from `dims.memory_train`
    /// to `dims.spatial_memory` slots.
    pub fn new(w: &Weights, dims: &DecoderDims) -> Result<Self, WeightError> {
        dims.validate()?;
        let (d, h) = (dims.dim, dims.heads);
        let blocks = |name: &str, count: usize| {
            (0..count)
                .map(|i| MhaBlock::new(w, &format!("sm_query_updater.{name}.{i}"), d, h))
                .collect::<Result<Vec<_>, _>>()
        };
        let trained = TrainedTimeEmbedding::load(w, "sm_query_updater.time_embedding", dims)?;
        if dims.spatial_memory == 0 {
            return Err(WeightError::Other(
                "sm_query_updater.time_embedding: memory size must be positive".into(),
            ));
        }
        Ok(Self {
            memory_to_memory: blocks("memory_to_memory", dims.spatial_self_layers)?,
            query_to_memory: blocks("query_to_memory", dims.spatial_cross_layers)?,
            query_residual: Linear::new(w, "sm_query_updater.query_residual", d, d)?,
            trained_time: trained.clone(),
            time_embedding: trained.extend(dims.spatial_memory),
            dim: d,
        })
    }

    /// The extended spatial time embedding `γs (Ks + 1, D)`.
    pub fn time_embedding(&self) -> &[f32] {
        &self.time_embedding.rows
    }

    /// `γs` extended to `k` spatial slots instead of the configured `Ks`.
    pub fn time_embedding_for(&self, k: usize) -> TimeEmbedding {
        self.trained_time.extend(k)
    }

    /// `q_init (n, D)`, spatial memory `mem (n, m, D)` and
    /// `ignore (n, m)` (`past_mask | past_occ`), oldest slot first with
    /// `m ≥ Ks` (the last `Ks` slots are read) → `q_init_t (n, D)`.
    pub fn forward(
        &self,
        q_init: &[f32],
        n: usize,
        mem: &[f32],
        ignore: &[bool],
        m: usize,
        par: Par,
    ) -> Buf<f32> {
        self.forward_with(&self.time_embedding, q_init, n, mem, ignore, m, par)
    }

    /// [`SpatialRead::forward`] with the time embedding `time` (its `slots`
    /// are the `Ks` read; [`SpatialRead::time_embedding_for`]).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_with(
        &self,
        time: &TimeEmbedding,
        q_init: &[f32],
        n: usize,
        mem: &[f32],
        ignore: &[bool],
        m: usize,
        par: Par,
    ) -> Buf<f32> {
        let (d, ks) = (self.dim, time.slots);
        assert!(m >= ks, "spatial read: {m} memory slots, need {ks}");
        assert_eq!(
            time.rows.len(),
            (ks + 1) * d,
            "spatial read: time embedding"
        );
        assert!(
            q_init.len() >= n * d && mem.len() >= n * m * d && ignore.len() >= n * m,
            "spatial read: input shape"
        );
        let mut out = Buf::from_slice(&q_init[..n * d]);
        // Queries with at least one usable slot among the last Ks.
        let active: Buf<usize> = (0..n)
            .filter(|&i| ignore[i * m + m - ks..(i + 1) * m].iter().any(|&b| !b))
            .collect();
        let u = active.len();
        if u == 0 {
            return out;
        }
        let now = &time.rows[ks * d..];
        let past = &time.rows[..ks * d];
        let with_time = |x: &[f32]| -> Buf<f32> {
            let mut y = Buf::from_slice(x);
            for row in y.chunks_exact_mut(ks * d) {
                for (a, b) in row.iter_mut().zip(past) {
                    *a += b;
                }
            }
            y
        };
        // Each query's read is independent: chunks of queries, in parallel,
        // bound the working set to `O(chunk·Ks·4D)`.
        let chunk = chunk_size(par, u, 2, MEMORY_CHUNK);
        // (u, D) residuals of the active queries
        let mut rs = Buf::<f32>::zeros(u * d);
        for_each_rows_mut(par, &mut rs, d, chunk, |a0, r_out, inner| {
            let c = r_out.len() / d;
            let a1 = a0 + c;
            // (c, Ks, D) memory, (c, Ks) mask, (c, D) queries + γs[Ks]
            let mut kv = Buf::with_capacity(c * ks * d);
            let mut mask = Buf::with_capacity(c * ks);
            let mut q = Buf::with_capacity(c * d);
            for &i in &active[a0..a1] {
                kv.extend_from_slice(&mem[(i * m + m - ks) * d..(i + 1) * m * d]);
                mask.extend_from_slice(&ignore[i * m + m - ks..(i + 1) * m]);
                q.extend(
                    q_init[i * d..(i + 1) * d]
                        .iter()
                        .zip(now)
                        .map(|(a, b)| a + b),
                );
            }
            // Only the unmasked slots run through the blocks: an ignored slot
            // is a masked key in every block, so no other row reads its
            // output; it keeps its input (finite, never read) instead.
            let live = live_rows(&mask);
            for block in &self.memory_to_memory {
                let kvp = with_time(&kv);
                let out = block.forward_live(
                    &kvp,
                    &kvp,
                    Values::Raw(&kv),
                    c,
                    ks,
                    ks,
                    &mask,
                    &live,
                    inner,
                );
                if live.len() == c * ks {
                    kv = out;
                } else {
                    for (&r, o) in live.iter().zip(out.chunks_exact(d)) {
                        kv[r * d..(r + 1) * d].copy_from_slice(o);
                    }
                }
            }
            let k = with_time(&kv);
            let rows: Buf<usize> = (0..c).collect();
            for block in &self.query_to_memory {
                q = block.forward_live(&q, &k, Values::Raw(&kv), c, 1, ks, &mask, &rows, inner);
            }
            // (c, D) residual
            self.query_residual.forward(&q, c, r_out, inner);
        });
        for (a, &i) in active.iter().enumerate() {
            let r = &rs[a * d..(a + 1) * d];
            for (o, x) in out[i * d..(i + 1) * d].iter_mut().zip(r) {
                *o += x;
            }
        }
        out
    }
}
