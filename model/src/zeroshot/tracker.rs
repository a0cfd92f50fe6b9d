//! The zero-shot tracker: each query's feature sampled from its start
//! frame's tokens, then per frame the first argmax of the cosine
//! similarity to every token, reported at the patch centre.

use super::model::{ZeroShotInternals, ZeroShotModel};
use crate::engine::queries::StreamQueries;
use crate::engine::{
    EngineError, FrameResult, Method, PointTracker, Stage, StageTimes, TrackedPoint,
};
use std::sync::Arc;
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, linear};
use trackon_kernels::norm::l2_normalize_rows;
use trackon_kernels::sample::{Padding, grid_sample_hwc};
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::argmax;

/// `F.normalize`'s epsilon.
const NORMALIZE_EPS: f32 = 1e-12;

/// What one frame computed, for parity tests.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ZeroShotFrame {
    /// `(Hf·Wf, D)` final tokens.
    pub tokens: Vec<f32>,
    /// Intermediates of the encoder (when asked for).
    pub encoder: ZeroShotInternals,
    /// `(n, D)` un-normalised query features of the queries started on
    /// this frame, in the order added.
    pub new_query_features: Vec<f32>,
    /// `(N_started, Hf·Wf)` cosine similarities, rows in start order.
    pub cost: Vec<f32>,
    /// User index of each cost row.
    pub rows: Vec<usize>,
}

/// Streaming zero-shot tracker over a shared [`ZeroShotModel`].
pub struct ZeroShotTracker {
    model: Arc<ZeroShotModel>,
    par: Par,
    /// The user queries (their `row`: the feature row) and the frame clock.
    queries: StreamQueries,
    /// `(started, D)` L2-normalised query features, in start order.
    features: Vec<f32>,
    /// User index of each feature row.
    owners: Vec<usize>,
    times: StageTimes,
    capture: bool,
    last: Option<ZeroShotFrame>,
}

impl ZeroShotTracker {
    /// A tracker with no query.
    pub fn new(model: Arc<ZeroShotModel>, par: Par) -> Self {
        Self {
            model,
            par,
            queries: StreamQueries::new(),
            features: Vec::new(),
            owners: Vec::new(),
            times: StageTimes::default(),
            capture: false,
            last: None,
        }
    }

    /// Keep the intermediate tensors of every frame (see
    /// [`ZeroShotTracker::last_frame`]).
    pub fn capture_internals(&mut self, on: bool) {
        self.capture = on;
    }

    /// The tensors of the last step when capturing (`None` when the frame
    /// computed nothing).
    pub fn last_frame(&self) -> Option<&ZeroShotFrame> {
        self.last.as_ref()
    }

    /// The model.
    pub fn model(&self) -> &ZeroShotModel {
        &self.model
    }

    fn step_here(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        let (t, starting) = self.queries.begin_frame(rgb.len(), width, height)?;
        self.last = None;
        if self.owners.is_empty() && starting.is_empty() {
            self.times = StageTimes::default();
            return Ok(FrameResult {
                frame: t,
                points: self.queries.no_points(),
            });
        }
        let model = Arc::clone(&self.model);
        let (d, par) = (model.dim(), self.par);
        let (hf, wf) = (model.grid.h, model.grid.w);
        let p = hf * wf;
        let (hin, win) = model.input_hw();
        let mut frame = ZeroShotFrame::default();
        let mut sw = crate::engine::Stopwatch::start();
        // (P, D) final tokens
        let mut tokens = model.encode(
            rgb,
            height,
            width,
            par,
            self.capture.then_some(&mut frame.encoder),
        );
        // Start queries: bilinear, border padding, align_corners=False, at
        // the raw point scaled to the input.
        if !starting.is_empty() {
            let mut grid = Vec::with_capacity(2 * starting.len());
            for &i in &starting {
                let [x, y] = self.queries.get(i).xy;
                let x_in = x / width as f32 * win as f32;
                let y_in = y / height as f32 * hin as f32;
                grid.push(x_in / win as f32 * 2.0 - 1.0);
                grid.push(y_in / hin as f32 * 2.0 - 1.0);
            }
            // (n, D) sampled features
            let mut f = vec![0.0f32; starting.len() * d];
            grid_sample_hwc(&tokens, hf, wf, d, &grid, Padding::Border, &mut f);
            if self.capture {
                frame.new_query_features = f.clone();
            }
            l2_normalize_rows(&mut f, d, NORMALIZE_EPS);
            for &i in &starting {
                self.queries.start(i, self.owners.len());
                self.owners.push(i);
            }
            self.features.extend_from_slice(&f);
        }
        if self.capture {
            frame.tokens = tokens.to_vec();
        }
        sw.lap(Stage::Backbone);
        l2_normalize_rows(&mut tokens, d, NORMALIZE_EPS);
        let n = self.owners.len();
        // (N, P) cosine similarities
        let mut cost = Buf::<f32>::zeros(n * p);
        crate::layers::flops::gemm(n, p, d);
        linear(
            &self.features,
            n,
            d,
            &tokens,
            p,
            None,
            Act::None,
            &mut cost,
            par,
        );
        let mut points = self.queries.no_points();
        for (row, &owner) in cost.chunks_exact(p).zip(&self.owners) {
            let k = argmax(row);
            let (r, c) = (k / wf, k % wf);
            points[owner] = Some(TrackedPoint {
                x: (c as f32 + 0.5) * width as f32 / wf as f32,
                y: (r as f32 + 0.5) * height as f32 / hf as f32,
                visible: true,
                vis_logit: f32::INFINITY,
            });
        }
        sw.lap(Stage::Correlation);
        self.times = sw.times;
        if self.capture {
            frame.cost = cost.to_vec();
            frame.rows = self.owners.clone();
            self.last = Some(frame);
        }
        Ok(FrameResult { frame: t, points })
    }
}

impl PointTracker for ZeroShotTracker {
    fn method(&self) -> Method {
        Method::ZeroShot
    }

    fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError> {
        self.queries.add(t, x, y)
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
        self.queries.next_frame()
    }

    fn num_queries(&self) -> usize {
        self.queries.len()
    }

    fn stage_times(&self) -> &StageTimes {
        &self.times
    }
}
