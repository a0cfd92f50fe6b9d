//! The online tracker: queries, memories and the per-frame step.
//!
//! # Cost
//!
//! Per frame [`Tracker::stage_times`] gives the wall seconds and counted
//! floating-point operations of each stage (always on). With `N` started
//! queries, `Ki` memory slots, `P = H'·W'` patches and width `D`, the
//! memory-attention blocks (3 of the query decoder, 2 of the spatial read;
//! an MHA block costs `24·s·D²` per sequence of `s` tokens) cost about
//! `N·D²·(80·Ki + 52)` and dominate the heads; the cross-attention to the
//! frame `≈ 3·(4·P·D² + 4·N·P·D)`; the official model at `N = 405`,
//! `Ki = 48` counts ≈ 293 GFLOP a frame (backbone 92).
//!
//! Work the reference does that cannot change an output is skipped: queries
//! not started; the transformed memory of the last query-decoder layer
//! (only the current token runs through that block, as the only query);
//! the value projection of pooled pyramid levels (level 0 is projected and
//! its projection pooled: linear maps commute with average pooling, up to
//! rounding); the per-level correlation maps and their upsampling (the
//! correlation is linear in the upsampled target: one fused `(P, D)`
//! target per frame, one GEMM per correlation); the `(n, P)` maps `c1`,
//! `c2` themselves unless recording (each chunk of rows is reduced to its
//! top-k / argmax as computed); the first `memory_to_query` block's value
//! projection of context slots it projected at an earlier frame (each slot
//! is projected once, when written: [`crate::layers::value_ring`]).
//! Independent queries run in chunks, chunks in parallel
//! (memory attention, deformable blocks, MSDA, correlation), which also
//! bounds the working set.
//!
//! # Memory
//!
//! Steady-state peak resident memory, in f32 (4 bytes) units, is bounded by
//!
//! ```text
//! weights                      W  (49.0 M parameters: 196 MB f32; with f16
//!                                  storage of the linear layers ≈ 115 MB)
//! + rings                      3·N·Ki·D + N·D (spatial, context, and the
//!                                  context slots' kept layer-0 values)
//! + max over the stages of
//!     query decoder            N·Ki·D (gathered context = working copy)
//!                              + 2·P·D (f_t, h_t) + 2·P·D (cross-attn K|V)
//!     correlation / re-rank    T·64·P (row chunks; 2·N·P when recording)
//!                              + 2·N·16·D (re-ranked rows in and out)
//!                              + P·D (f_t) + 2·(4/3)·P·D (the one pyramid
//!                                of h_t, its projection) + fused target P·D
//! + per thread                 16·(Ki+1)·10·D (one memory-attention chunk)
//! ```
//!
//! e.g. `N = 405`, `Ki = 48`, `P = 12288`, `D = 256`: 193 MiB of model, the
//! rest ≈ 190 MiB, measured 387 MiB peak (`trackon bench`, 2 threads; 374
//! on 1 thread; 19 MiB of it the kept values, `TRACKON_NO_OPT=value_cache`
//! drops them); 314 MiB with f16 weights (112 MiB of model). Memory grows linearly in `N`
//! (`4·(4·Ki·D + 64·D)` bytes ≈ 0.25 MiB per query at `Ki = 48`; measured
//! 0.18 from 100 to 1000 queries before the kept values) and in `N·Ki` (measured 0.86 MiB per
//! slot at `N = 405`, K from 12 to 96).
//!
//! # Allocations
//!
//! A steady-state [`Tracker::step`] makes one heap allocation: the
//! [`FrameResult`] it returns. Every working buffer of the stages and
//! kernels is a [`Buf`] from the process-wide scratch pool
//! ([`trackon_kernels::scratch`]): the first frames fill the pool with the
//! working set, and from then on a frame takes and returns the same
//! buffers. Sizes that depend on the data (the number of queries with a
//! usable memory slot) are rounded to size classes, and GEMM packing
//! scratch is sized per layer rather than per row count, so later frames
//! find what earlier ones left; a frame that sets a new maximum (more
//! active queries than ever before) adds to the pool once. With threads,
//! a step runs as one job on a worker of the rayon pool
//! ([`Par::install`](trackon_kernels::Par::install)); called from outside
//! the pool, that one job goes through rayon's shared injector queue,
//! which allocates a 1.5 KB block every 63 jobs (so, one frame in 63) —
//! call `step` from inside the pool (`ThreadPool::install`) to avoid even
//! that. Shapes depend on the data (the queries with a live memory) and,
//! with threads, pool requests on how jobs interleave, so a settled pool
//! still grows by one buffer now and then. `tests/alloc.rs` counts with a
//! global allocator (one allocation per frame once the pool has settled,
//! at most one frame in ten with one buffer more, sequential and two
//! threads), and `trackon bench` reports the count per measured frame.
//!
//! Idle pooled buffers stay allocated; on Linux the pages of large idle
//! ones beyond a budget go back to the kernel
//! ([`trackon_kernels::scratch::set_idle_budget`]), so the peak resident
//! memory stays that of the working set (formula above).

use super::model::Model;
use super::queries::StreamQueries;
use super::timing::{Stage, StageTimes, Stopwatch};
use crate::layers::parallel::opt_enabled;
use crate::layers::value_ring::{CachedValues, ValuedRing};
use crate::tracker::correlation::CorrTarget;
use crate::tracker::levels::Pyramid;
use crate::tracker::query_decoder::TimeEmbedding;
use crate::tracker::query_init::{model_to_raw, raw_to_model, support_grid};
use crate::tracker::rerank::{rerank_pyramid, to_plain_levels, to_rerank_levels};
use std::fmt;
use std::num::NonZeroUsize;
use std::sync::Arc;
use trackon_kernels::Par;
use trackon_kernels::activation::sigmoid;
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::argmax;
use trackon_memory::QueryRing;

/// Run-time options of a [`Tracker`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerOptions {
    /// Visibility threshold τ: output `visible = sigmoid(v) > τ`, memory
    /// occlusion flag `sigmoid(v) < τ`. `None`: the model configuration's.
    pub visibility_threshold: Option<f32>,
    /// Side of the support grid of extra queries started at frame 0
    /// (`Some(0)` turns it off; `None`: the configuration's, 20 officially).
    /// The support queries take part in query self-attention, so changing
    /// this changes the results (the official evaluation uses 20).
    pub support_grid: Option<usize>,
    /// Memory slots `Ki` of both memories (the inference-time extension of
    /// the temporal embeddings, interpolated from the trained `K`); `None`:
    /// the model's (its configuration's, or what it was built with). One
    /// model serves trackers of different sizes.
    pub memory_size: Option<NonZeroUsize>,
    /// Threads for the kernels.
    pub par: Par,
}

impl Default for TrackerOptions {
    fn default() -> Self {
        Self {
            visibility_threshold: None,
            support_grid: None,
            memory_size: None,
            par: Par::Seq,
        }
    }
}

/// A failure of [`Tracker::step`] or [`Tracker::add_query`].
#[derive(Clone, Debug, PartialEq)]
pub enum EngineError {
    /// A frame's size differs from the first frame's.
    FrameSize {
        /// Index of the offending frame.
        frame: usize,
        /// `(width, height)` of the first frame.
        expected: (usize, usize),
        /// `(width, height)` received.
        found: (usize, usize),
    },
    /// The pixel buffer does not hold `width·height·3` bytes.
    FrameBuffer {
        /// Index of the offending frame.
        frame: usize,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        found: usize,
    },
    /// A query was added with a start frame already processed.
    QueryInPast {
        /// Requested start frame.
        t: usize,
        /// The next frame the tracker will process.
        next: usize,
    },
    /// A query coordinate is not finite.
    QueryNotFinite,
}

impl fmt::Display for EngineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EngineError::FrameSize {
                frame,
                expected,
                found,
            } => write!(
                f,
                "frame {frame} is {}x{}, but the first frame is {}x{}",
                found.0, found.1, expected.0, expected.1
            ),
            EngineError::FrameBuffer {
                frame,
                expected,
                found,
            } => {
                write!(
                    f,
                    "frame {frame}: pixel buffer holds {found} bytes, expected {expected}"
                )
            }
            EngineError::QueryInPast { t, next } => {
                write!(
                    f,
                    "query starts at frame {t}, but frame {next} is next: queries cannot start in the past"
                )
            }
            EngineError::QueryNotFinite => f.write_str("query coordinates must be finite"),
        }
    }
}

impl std::error::Error for EngineError {}

impl EngineError {
    /// The checks every method's `add_query` makes: the start frame `t` not
    /// before `next`, finite coordinates.
    pub(crate) fn check_query(t: usize, next: usize, x: f32, y: f32) -> Result<(), EngineError> {
        if t < next {
            return Err(EngineError::QueryInPast { t, next });
        }
        if !(x.is_finite() && y.is_finite()) {
            return Err(EngineError::QueryNotFinite);
        }
        Ok(())
    }

    /// The checks every method's `step` makes on frame `frame`: a buffer of
    /// `width·height·3` bytes, the size of the first frame (recorded in
    /// `first` when this is it).
    pub(crate) fn check_frame(
        frame: usize,
        first: &mut Option<(usize, usize)>,
        len: usize,
        width: usize,
        height: usize,
    ) -> Result<(), EngineError> {
        if len != width * height * 3 {
            return Err(EngineError::FrameBuffer {
                frame,
                expected: width * height * 3,
                found: len,
            });
        }
        match *first {
            Some(wh) if wh != (width, height) => Err(EngineError::FrameSize {
                frame,
                expected: wh,
                found: (width, height),
            }),
            _ => {
                *first = Some((width, height));
                Ok(())
            }
        }
    }
}

/// One query's output in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackedPoint {
    /// Column in raw pixels.
    pub x: f32,
    /// Row in raw pixels.
    pub y: f32,
    /// `sigmoid(vis_logit) > τ`.
    pub visible: bool,
    /// The visibility logit `v`.
    pub vis_logit: f32,
}

/// Result of one [`Tracker::step`].
#[derive(Clone, Debug, PartialEq)]
pub struct FrameResult {
    /// Frame index (0-based).
    pub frame: usize,
    /// One entry per user query in the order added; `None` before its start.
    pub points: Vec<Option<TrackedPoint>>,
}

/// Per-stage tensors of one frame for the started queries, in the
/// reference's query order (user queries, then the support grid): for
/// parity tests and debugging. `n` rows each; `golden_index[i]` is the
/// reference's query index of row `i`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameInternals {
    /// Reference index of each row (`user index`, or `N_user + grid index`).
    pub golden_index: Vec<usize>,
    /// `(P, D)` frame tokens.
    pub f_t: Vec<f32>,
    /// `(P, D)` feature-decoder output.
    pub h_t: Vec<f32>,
    /// `(n, D)` initial queries.
    pub q_init: Vec<f32>,
    /// `(n, D)` spatial-memory read.
    pub q_init_t: Vec<f32>,
    /// `(n, D)` query decoder output before projection1.
    pub qdec_out: Vec<f32>,
    /// `(n, D)` after projection1.
    pub q_proj1: Vec<f32>,
    /// `(n, P)` first correlation.
    pub c1: Vec<f32>,
    /// `(n, K)` top-k patch indices.
    pub topk_idx: Vec<usize>,
    /// `(n, D)` re-ranked queries.
    pub q_rerank: Vec<f32>,
    /// `(n, P)` second correlation.
    pub c2: Vec<f32>,
    /// `(n)` argmax of c2.
    pub c2_argmax: Vec<usize>,
    /// `(n, 2)` final points in model pixels.
    pub p_head: Vec<f32>,
    /// `(n)` visibility logits.
    pub vis_logit: Vec<f32>,
    /// `(n, D)` spatial-memory entries written.
    pub q_aug: Vec<f32>,
}

/// How a [`Tracker`] holds its model: borrowed, or shared.
#[derive(Clone)]
enum ModelRef<'m> {
    Borrowed(&'m Model),
    Shared(Arc<Model>),
}

impl std::ops::Deref for ModelRef<'_> {
    type Target = Model;
    fn deref(&self) -> &Model {
        match self {
            ModelRef::Borrowed(m) => m,
            ModelRef::Shared(m) => m,
        }
    }
}

/// Who a started query is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Owner {
    User(usize),
    Grid(usize),
}

/// Follows queries through a stream of frames, one [`step`](Self::step) per
/// frame. Memory is fixed per started query: the rings hold
/// `max(Kc, Ks)` slots of `D` floats.
pub struct Tracker<'m> {
    model: ModelRef<'m>,
    par: Par,
    threshold: f32,
    grid: usize,
    /// The user queries (their `row`: the ring row) and the frame clock.
    users: StreamQueries,
    /// Owner of each ring row, in the order rows were added.
    rows: Vec<Owner>,
    /// Ring rows in the reference's order (users by index, then the grid).
    order: Vec<usize>,
    /// `(rows, D)` initial query features.
    q_init: Vec<f32>,
    /// `(rows, 2)` model-pixel start positions (only for the record).
    spatial: QueryRing,
    /// The context memory and the first `memory_to_query` block's values
    /// of its slots.
    context: ValuedRing,
    /// `γc` extended to this tracker's `Kc`.
    context_time: TimeEmbedding,
    /// `γs` extended to this tracker's `Ks`.
    spatial_time: TimeEmbedding,
    record: bool,
    last_internals: Option<FrameInternals>,
    /// Per-stage seconds and operations of the last processed frame.
    last_times: StageTimes,
}

impl<'m> Tracker<'m> {
    /// A tracker over `model` with no query yet.
    pub fn new(model: &'m Model, opts: TrackerOptions) -> Self {
        Self::with_model(ModelRef::Borrowed(model), opts)
    }

    /// A tracker that shares ownership of `model` (for trackers that must
    /// outlive the caller's borrow: boxed trait objects, Python objects).
    pub fn new_shared(model: Arc<Model>, opts: TrackerOptions) -> Tracker<'static> {
        Tracker::with_model(ModelRef::Shared(model), opts)
    }

    fn with_model(model: ModelRef<'m>, opts: TrackerOptions) -> Self {
        let (kc, ks) = match opts.memory_size {
            Some(k) => (k.get(), k.get()),
            None => model.memory_sizes(),
        };
        let d = model.dims.dim();
        let threshold = opts
            .visibility_threshold
            .unwrap_or(model.dims.visibility_threshold);
        let grid = opts.support_grid.unwrap_or(model.dims.support_grid);
        let context_time = model.query_decoder.time_embedding_for(kc);
        let spatial_time = model.spatial_read.time_embedding_for(ks);
        let c_mha = model.query_decoder.first_memory_attention();
        let context = ValuedRing::new(kc.max(ks), d, c_mha);
        Self {
            model,
            par: opts.par,
            threshold,
            grid,
            users: StreamQueries::new(),
            rows: Vec::new(),
            order: Vec::new(),
            q_init: Vec::new(),
            spatial: QueryRing::new(kc.max(ks), d),
            context,
            context_time,
            spatial_time,
            record: false,
            last_internals: None,
            last_times: StageTimes::default(),
        }
    }

    /// Keeps (`on`) or drops the context ring's value projections of its
    /// slots ([`crate::layers::value_ring`]; kept by default unless
    /// `TRACKON_NO_OPT=value_cache`). The results are the same bits either
    /// way: for tests and measurements. Takes effect only before the first
    /// query starts; returns whether it did.
    #[doc(hidden)]
    pub fn set_value_cache(&mut self, on: bool) -> bool {
        if !self.rows.is_empty() {
            return false;
        }
        let layer = self.model.query_decoder.first_memory_attention();
        let (cap, d) = (
            self.context.memory().capacity(),
            self.context.memory().dim(),
        );
        self.context = ValuedRing::new(cap, d, layer.filter(|_| on));
        true
    }

    /// Keeps the per-stage tensors of each frame for [`Self::internals`].
    pub fn record_internals(&mut self, on: bool) {
        self.record = on;
    }

    /// The stage tensors of the last frame, when recording.
    pub fn internals(&self) -> Option<&FrameInternals> {
        self.last_internals.as_ref()
    }

    /// Seconds and counted floating-point operations per stage of the last
    /// [`step`](Self::step) (zero for a frame without any started query).
    pub fn stage_times(&self) -> &StageTimes {
        &self.last_times
    }

    /// Number of started queries (user and support-grid rows) computed per
    /// frame.
    pub fn num_active(&self) -> usize {
        self.rows.len()
    }

    /// Fills every slot of both memories of every started query with
    /// seeded random entries, neither masked nor occluded, as after a long
    /// fully visible run: for benchmarks that need the memory attention at
    /// full size from the first measured frame. Changes the results.
    pub fn prefill_memory_for_benchmark(&mut self, seed: u64) {
        let n = self.rows.len();
        let d = self.model.dims.dim();
        let mut state = seed ^ 0x5EED_F3E3;
        let mut rnd = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let cap = self.spatial.capacity();
        let (par, m) = (self.par, self.model.clone());
        let c_mha = m.query_decoder.first_memory_attention();
        let flags = Buf::filled(n, false);
        for _ in 0..cap {
            let s: Vec<f32> = (0..n * d).map(|_| rnd()).collect();
            let c: Vec<f32> = (0..n * d).map(|_| rnd()).collect();
            self.spatial.push(&s, &flags, &flags);
            self.context.push(&c, &flags, &flags, c_mha, par);
        }
    }

    /// Index of the next frame [`step`](Self::step) will process.
    pub fn next_frame(&self) -> usize {
        self.users.next_frame()
    }

    /// Number of user queries added.
    pub fn num_queries(&self) -> usize {
        self.users.len()
    }

    /// Adds a query starting at frame `t` (≥ the next frame) at raw pixel
    /// `(x, y)`; returns its index. Positions outside the frame are accepted
    /// (sampling clamps to the border, as the reference does).
    pub fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError> {
        self.users.add(t, x, y)
    }

    /// Adds queries that start at the next frame; returns their indices.
    pub fn add_queries(&mut self, points: &[(f32, f32)]) -> Result<Vec<usize>, EngineError> {
        let t = self.users.next_frame();
        points
            .iter()
            .map(|&(x, y)| self.add_query(t, x, y))
            .collect()
    }

    /// Processes one RGB frame `(height, width, 3)` and returns every user
    /// query's point (`None` before its start frame).
    pub fn step(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        // The whole frame runs on one worker of the pool (Par::install).
        let par = self.par;
        par.install(|| self.step_here(rgb, width, height))
    }

    /// [`Tracker::step`] on the calling thread.
    fn step_here(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        let (t, starting_users) = self.users.begin_frame(rgb.len(), width, height)?;
        let grid_starts = t == 0 && self.grid > 0;
        if self.rows.is_empty() && starting_users.is_empty() && !grid_starts {
            // Nothing started: no compute at all.
            self.last_internals = None;
            self.last_times = StageTimes::default();
            return Ok(FrameResult {
                frame: t,
                points: self.users.no_points(),
            });
        }
        // A copy of the handle (a reference or an `Arc` clone, no
        // allocation) so that `m` does not borrow `self`.
        let model = self.model.clone();
        let m: &Model = &model;
        let (d, par) = (m.dims.dim(), self.par);
        let raw_hw = (height, width);
        let input_hw = m.dims.input_hw();

        let mut sw = Stopwatch::start();
        // (P, D) frame tokens
        let f_t = m.backbone.encode(rgb, height, width, par);
        let p = f_t.len() / d;

        // Start new queries: q_init sampled from f_t at their model position.
        let mut new_pts: Vec<f32> = Vec::new();
        let mut new_owners: Vec<Owner> = Vec::new();
        for &i in &starting_users {
            let xy = raw_to_model(self.users.get(i).xy, raw_hw, input_hw);
            new_pts.extend_from_slice(&xy);
            new_owners.push(Owner::User(i));
        }
        if grid_starts {
            let g = support_grid(self.grid, input_hw);
            for (j, xy) in g.chunks_exact(2).enumerate() {
                new_pts.extend_from_slice(xy);
                new_owners.push(Owner::Grid(j));
            }
        }
        if !new_owners.is_empty() {
            let q0 = m.query_init.sample(&f_t, &new_pts);
            self.q_init.extend_from_slice(&q0);
            for owner in new_owners.iter().copied() {
                if let Owner::User(i) = owner {
                    self.users.start(i, self.rows.len());
                }
                self.rows.push(owner);
            }
            self.spatial.add_queries(new_owners.len());
            let c_mha = m.query_decoder.first_memory_attention();
            self.context.add_queries(new_owners.len(), c_mha);
            let mut order: Vec<usize> = (0..self.rows.len()).collect();
            order.sort_by_key(|&r| self.rows[r]);
            self.order = order;
        }

        sw.lap(Stage::Backbone);
        let n = self.rows.len();
        let (kc, ks) = (self.context_time.slots, self.spatial_time.slots);
        // Gather in reference order: (n, D) q_init, then (n, Ks, D) spatial
        // memory + ignore flags for the read (dropped right after it), then
        // (n, Kc, D) context memory + mask for the query decoder.
        let mut q_init = Buf::with_capacity(n * d);
        for &r in &self.order {
            q_init.extend_from_slice(&self.q_init[r * d..(r + 1) * d]);
        }
        // (n, D) spatial-memory read (q_init at t = 0 or with no usable slot)
        let q_init_t = if t == 0 {
            q_init.clone()
        } else {
            // every slot of every row written by the gather
            let mut smem = Buf::<f32>::for_overwrite(n * ks * d);
            let mut ignore = Buf::filled(n * ks, true);
            let sv = self.spatial.view(ks);
            sv.gather_rows(&self.order, true, &mut smem, &mut ignore, par);
            m.spatial_read
                .forward_with(&self.spatial_time, &q_init, n, &smem, &ignore, ks, par)
        };
        sw.lap(Stage::SpatialMemoryRead);
        // (P, D) feature decoder
        let h_t = m.feature_decoder.forward(&f_t, p, par);
        sw.lap(Stage::FeatureDecoder);
        // Query decoder with the context memory, then projection1.
        let qd = {
            // every slot of every row written by the gather
            let mut cmem = Buf::<f32>::for_overwrite(n * kc * d);
            let mut cmask = Buf::filled(n * kc, true);
            let cv = self.context.memory().view(kc);
            cv.gather_rows(&self.order, false, &mut cmem, &mut cmask, par);
            m.query_decoder.forward_owned(
                &self.context_time,
                &q_init_t,
                n,
                &f_t,
                p,
                cmem,
                &cmask,
                kc,
                None,
                self.context.values(kc).map(|view| CachedValues {
                    view,
                    rows: &self.order,
                }),
                par,
            )
        };
        sw.lap(Stage::QueryDecoder);
        // Correlation on h_t and re-ranking.
        let heads = &m.dims.heads;
        // (P, D) fused correlation target of h_t, shared by c1 and c2
        let fused = m
            .correlation
            .fuse(&CorrTarget::of_map(&h_t, heads, par), par);
        // The (n, P) maps are kept only when recording; otherwise each chunk
        // of rows is reduced to its top-k / argmax as it is computed.
        let (c1, topk) = if self.record {
            let c1 = m.correlation.forward_fused(&qd.projected, n, &fused, par);
            let topk = m.rerank.topk(&c1, n);
            (c1, topk)
        } else {
            (
                Buf::default(),
                m.correlation
                    .topk_fused(&qd.projected, n, &fused, heads.top_k, par),
            )
        };
        sw.lap(Stage::Correlation);
        // The re-ranker's pyramid has the reference's quirky coarsest level.
        // One pyramid of h_t serves the re-ranker (that level swapped in)
        // and then the offset and visibility heads, and h_t itself is kept
        // only when recording (`TRACKON_NO_OPT=shared_pyr`: a pyramid for
        // each beside h_t, 29 MiB more at the re-ranker).
        let (rr, h_pyr, h_t) = if opt_enabled("shared_pyr") {
            let mut pyr = Pyramid::of_map(&h_t, heads, par);
            let h_t = self.record.then_some(h_t);
            let plain = to_rerank_levels(&mut pyr, heads);
            let rr = m.rerank.forward_topk(&qd.projected, n, topk, &pyr, par);
            to_plain_levels(&mut pyr, plain);
            (rr, pyr, h_t)
        } else {
            let rr_pyr = rerank_pyramid(&h_t, heads, par);
            let rr = m.rerank.forward_topk(&qd.projected, n, topk, &rr_pyr, par);
            drop(rr_pyr);
            (rr, Pyramid::of_map(&h_t, heads, par), Some(h_t))
        };
        sw.lap(Stage::Rerank);
        // (n, D) projection2, second correlation, argmax patch centre
        let qc = m.projection2.apply(&rr.q, n, par);
        let (c2, c2_argmax) = if self.record {
            let c2 = m.correlation.forward_fused(&qc, n, &fused, par);
            let am: Buf<usize> = c2.chunks_exact(p).map(argmax).collect();
            (c2, am)
        } else {
            (
                Buf::default(),
                m.correlation.topk_fused(&qc, n, &fused, 1, par),
            )
        };
        drop(fused);
        let p_patch = Buf::collect(n * 2, c2_argmax.iter().flat_map(|&k| heads.patch_centre(k)));
        sw.lap(Stage::Correlation);
        // Offset head → final points (n, 2) in model pixels.
        let off = m.offset_head.forward(&qc, n, &h_pyr, &p_patch, par);
        sw.lap(Stage::OffsetHead);
        // Visibility from the re-ranked query at the final point.
        let vis = m.visibility_head.forward(&rr.q, n, &h_pyr, &off.p, par);
        sw.lap(Stage::Visibility);
        drop(h_pyr);
        // Memory write over f_t's pyramid.
        let f_pyr = Pyramid::of_map(&f_t, heads, par);
        let q_aug = m
            .memory_writer
            .forward(&rr.q, &q_init, n, &f_pyr, &off.p, par);

        // Push in ring-row order.
        let mut s_rows = Buf::<f32>::zeros(n * d);
        let mut c_rows = Buf::<f32>::zeros(n * d);
        let mut occ = Buf::filled(n, false);
        for (a, &r) in self.order.iter().enumerate() {
            s_rows[r * d..(r + 1) * d].copy_from_slice(&q_aug[a * d..(a + 1) * d]);
            c_rows[r * d..(r + 1) * d].copy_from_slice(&rr.q[a * d..(a + 1) * d]);
            occ[r] = sigmoid(vis.vis[a]) < self.threshold;
        }
        let started = Buf::filled(n, false);
        let c_mha = m.query_decoder.first_memory_attention();
        self.spatial.push(&s_rows, &started, &occ);
        self.context.push(&c_rows, &started, &occ, c_mha, par);
        sw.lap(Stage::MemoryWrite);
        self.last_times = sw.times;

        // Outputs for user queries.
        let mut pos_of_row = Buf::<usize>::zeros(n);
        for (a, &r) in self.order.iter().enumerate() {
            pos_of_row[r] = a;
        }
        let points = self
            .users
            .iter()
            .map(|u| {
                u.row.map(|r| {
                    let a = pos_of_row[r];
                    let [x, y] = model_to_raw([off.p[2 * a], off.p[2 * a + 1]], raw_hw, input_hw);
                    let v = vis.vis[a];
                    TrackedPoint {
                        x,
                        y,
                        visible: sigmoid(v) > self.threshold,
                        vis_logit: v,
                    }
                })
            })
            .collect();

        self.last_internals = self.record.then(|| {
            let n_user = self.users.len();
            FrameInternals {
                golden_index: self
                    .order
                    .iter()
                    .map(|&r| match self.rows[r] {
                        Owner::User(i) => i,
                        Owner::Grid(j) => n_user + j,
                    })
                    .collect(),
                f_t: f_t.into_vec(),
                h_t: h_t.map(Buf::into_vec).unwrap_or_default(),
                q_init: q_init.into_vec(),
                q_init_t: q_init_t.into_vec(),
                qdec_out: qd.decoded.into_vec(),
                q_proj1: qd.projected.into_vec(),
                c1: c1.into_vec(),
                topk_idx: rr.topk_idx.into_vec(),
                q_rerank: rr.q.into_vec(),
                c2: c2.into_vec(),
                c2_argmax: c2_argmax.into_vec(),
                p_head: off.p.into_vec(),
                vis_logit: vis.vis.into_vec(),
                q_aug: q_aug.into_vec(),
            }
        });
        Ok(FrameResult { frame: t, points })
    }
}
