//! The streaming Track-On2 tracker (`Predictor.forward_frame`,
//! `model/trackon_predictor.py`) behind [`PointTracker`].
//!
//! Tracking order is start order: at a frame, the user queries starting
//! there in the order added, then (frame 0) the support grid laid out in
//! raw-frame coordinates. Only started queries are computed. After each
//! frame every started query's memory rolls left and its newest slot is
//! `projection2_out`, unmasked (the ring of [`trackon_memory`]). Memory is
//! constant in the number of frames. Visibility is
//! `sigmoid(v) >= threshold` (v1 uses `>`).

use super::TrackOn2Model;
use super::head::FrameOut;
use crate::engine::queries::StreamQueries;
use crate::engine::timing::Stopwatch;
use crate::engine::{
    EngineError, FrameResult, Method, PointTracker, Stage, StageTimes, TrackedPoint, TrackerOptions,
};
use crate::layers::value_ring::{CachedValues, ValuedRing};
use crate::tracker::query_init::support_grid;
use std::sync::Arc;
use trackon_kernels::Par;
use trackon_kernels::activation::sigmoid;
use trackon_kernels::scratch::Buf;

/// Who a tracked row belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Owner {
    User(usize),
    Grid,
}

/// What one frame computed, in tracking order (for parity tests).
#[derive(Clone, Debug)]
pub struct FrameRecord {
    /// `(n, D)` the queries' initial features.
    pub q_init: Buf<f32>,
    /// `(n, M_i, D)` memory as given to the frame.
    pub memory_in: Buf<f32>,
    /// `(n, M_i)` its mask (`true` = empty).
    pub mask_in: Buf<bool>,
    /// The head's outputs.
    pub out: FrameOut,
    /// `(n, 2)` points in raw pixels.
    pub points: Buf<f32>,
}

/// A streaming Track-On2 tracker.
pub struct Tracker2 {
    model: Arc<TrackOn2Model>,
    threshold: f32,
    grid: usize,
    par: Par,
    /// The user queries (their `row`: the tracked row) and the frame clock.
    users: StreamQueries,
    rows: Vec<Owner>,
    q_init: Vec<f32>,
    /// The point memory and the first memory-attention layer's values of
    /// its slots.
    memory: ValuedRing,
    times: StageTimes,
    record: bool,
    last: Option<FrameRecord>,
}

impl Tracker2 {
    /// A tracker with no query. `opts.memory_size` is ignored (the model's
    /// `M_i` holds; load with another memory size to change it).
    pub fn new(model: Arc<TrackOn2Model>, opts: TrackerOptions) -> Self {
        let cfg = &model.cfg;
        Self {
            threshold: opts.visibility_threshold.unwrap_or(cfg.delta_v),
            grid: opts.support_grid.unwrap_or(cfg.support_grid),
            par: opts.par,
            users: StreamQueries::new(),
            rows: Vec::new(),
            q_init: Vec::new(),
            memory: ValuedRing::new(
                model.head.memory,
                cfg.d,
                model.head.first_memory_attention(),
            ),
            times: StageTimes::default(),
            record: false,
            last: None,
            model,
        }
    }

    /// Keeps (`on`) or drops the point memory's value projections of its
    /// slots ([`crate::layers::value_ring`]; kept by default unless
    /// `TRACKON_NO_OPT=value_cache`). The results are the same bits either
    /// way: for tests and measurements. Takes effect only before the first
    /// query starts; returns whether it did.
    #[doc(hidden)]
    pub fn set_value_cache(&mut self, on: bool) -> bool {
        if !self.rows.is_empty() {
            return false;
        }
        let layer = self.model.head.first_memory_attention().filter(|_| on);
        self.memory = ValuedRing::new(self.model.head.memory, self.model.cfg.d, layer);
        true
    }

    /// Keeps the tensors of each frame for [`Tracker2::last_record`].
    pub fn record_internals(&mut self, on: bool) {
        self.record = on;
    }

    /// The last frame's tensors (when recording and something was tracked).
    pub fn last_record(&self) -> Option<&FrameRecord> {
        self.last.as_ref()
    }

    /// Number of started rows (user and support queries).
    pub fn num_active(&self) -> usize {
        self.rows.len()
    }

    /// Benchmark aid (as v1's `Tracker::prefill_memory_for_benchmark`):
    /// fills every memory slot of every started query with seeded random,
    /// unmasked entries, so that the memory attention sees a full memory
    /// from the next frame on. Results are meaningless afterwards.
    pub fn prefill_memory_for_benchmark(&mut self, seed: u64) {
        let n = self.rows.len();
        let d = self.model.cfg.d;
        let mut state = seed ^ 0x5EED_F3E3;
        let mut rnd = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let flags = Buf::filled(n, false);
        for _ in 0..self.model.head.memory {
            let e: Vec<f32> = (0..n * d).map(|_| rnd()).collect();
            let mha = self.model.head.first_memory_attention();
            self.memory.push(&e, &flags, &flags, mha, self.par);
        }
    }

    fn step_here(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        let (t, starting) = self.users.begin_frame(rgb.len(), width, height)?;
        let grid_starts = t == 0 && self.grid > 0;
        self.last = None;
        if self.rows.is_empty() && starting.is_empty() && !grid_starts {
            self.times = StageTimes::default();
            return Ok(FrameResult {
                frame: t,
                points: self.users.no_points(),
            });
        }
        let model = Arc::clone(&self.model);
        let (d, par, raw_hw) = (model.cfg.d, self.par, (height, width));
        let mut sw = Stopwatch::start();
        let f = model.encode(rgb, height, width, par);
        // start new queries: sampled from f_fused at their raw position
        let mut pts = Vec::new();
        for &i in &starting {
            pts.extend_from_slice(&self.users.get(i).xy);
            self.users.start(i, self.rows.len());
            self.rows.push(Owner::User(i));
        }
        if grid_starts {
            let g = support_grid(self.grid, raw_hw);
            pts.extend_from_slice(&g);
            self.rows
                .extend(std::iter::repeat_n(Owner::Grid, g.len() / 2));
        }
        if !pts.is_empty() {
            let q0 = model.sample_queries(&f, &pts, raw_hw);
            self.q_init.extend_from_slice(&q0);
            let mha = model.head.first_memory_attention();
            self.memory.add_queries(pts.len() / 2, mha);
        }
        sw.lap(Stage::Backbone);
        let n = self.rows.len();
        let m = model.head.memory;
        // (n, M_i, D) memory oldest first and its mask
        // every slot of every row written by the gather
        let mut mem = Buf::<f32>::for_overwrite(n * m * d);
        let mut mask = Buf::filled(n * m, true);
        let rows = Buf::collect(n, 0..n);
        self.memory
            .memory()
            .view(m)
            .gather_rows(&rows, false, &mut mem, &mut mask, par);
        // the decoder transforms its memory in place: a recorded frame keeps
        // a copy of what went in
        let memory_in = self.record.then(|| Buf::from_slice(&mem));
        let cached = self
            .memory
            .values(m)
            .map(|view| CachedValues { view, rows: &rows });
        let q1 = model
            .head
            .decode(&self.q_init, n, mem, &mask, &f, cached, par);
        sw.lap(Stage::QueryDecoder);
        let out = model.head.predict_timed(q1, n, &f, par, &mut sw);
        let flags = Buf::filled(n, false);
        let mha = model.head.first_memory_attention();
        self.memory
            .push(&out.projection2_out, &flags, &flags, mha, par);
        sw.lap(Stage::MemoryWrite);
        self.times = sw.times;
        let mut points = self.users.no_points();
        let mut raw = Buf::with_capacity(2 * n);
        for (r, owner) in self.rows.iter().enumerate() {
            let p = [out.points_model[2 * r], out.points_model[2 * r + 1]];
            let [x, y] = model.to_raw(p, raw_hw);
            raw.extend_from_slice(&[x, y]);
            if let Owner::User(i) = *owner {
                let v = out.vis_logit[r];
                points[i] = Some(TrackedPoint {
                    x,
                    y,
                    // `v_logit.sigmoid() >= delta_v` (trackon_predictor.py)
                    visible: sigmoid(v) >= self.threshold,
                    vis_logit: v,
                });
            }
        }
        if let Some(memory_in) = memory_in {
            self.last = Some(FrameRecord {
                q_init: Buf::from_slice(&self.q_init),
                memory_in,
                mask_in: mask,
                out,
                points: raw,
            });
        }
        Ok(FrameResult { frame: t, points })
    }
}

impl PointTracker for Tracker2 {
    fn method(&self) -> Method {
        Method::TrackOn2
    }

    fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError> {
        self.users.add(t, x, y)
    }

    fn step(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        let par = self.par;
        par.install(|| self.step_here(rgb, width, height))
    }

    fn next_frame(&self) -> usize {
        self.users.next_frame()
    }

    fn num_queries(&self) -> usize {
        self.users.len()
    }

    fn stage_times(&self) -> &StageTimes {
        &self.times
    }

    fn num_active(&self) -> usize {
        Tracker2::num_active(self)
    }

    fn prefill_memory_for_benchmark(&mut self, seed: u64) -> bool {
        Tracker2::prefill_memory_for_benchmark(self, seed);
        true
    }
}
