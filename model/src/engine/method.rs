//! One streaming interface over every tracking method.
//!
//! The CLI (`track`, `eval`, `bench`), the evaluation protocol and the Python
//! package drive trackers only through [`PointTracker`], built from an
//! [`AnyModel`]: a method is added by a variant of [`Method`] and
//! [`AnyModel`] and an implementation of the trait, and every front end
//! serves it with the same code path.

use super::model::Model;
use super::timing::StageTimes;
use super::tracker::{EngineError, FrameResult, Tracker, TrackerOptions};
use std::fmt;
use std::sync::Arc;

/// The tracking methods trackon implements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Method {
    /// Track-On v1 (Aydemir et al., ICLR 2025).
    TrackOn,
}

impl Method {
    /// The method's name on the command line and in outputs.
    pub fn name(self) -> &'static str {
        match self {
            Method::TrackOn => "trackon",
        }
    }

    /// Whether the method predicts visibility; where it does not, every
    /// reported point is visible.
    pub fn predicts_visibility(self) -> bool {
        match self {
            Method::TrackOn => true,
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An online point tracker: queries in raw pixels, one RGB frame at a time,
/// each query's point out from its start frame on. Never looks ahead.
pub trait PointTracker: Send {
    /// The method this tracker runs.
    fn method(&self) -> Method;

    /// Adds a query starting at frame `t` (≥ [`next_frame`](Self::next_frame))
    /// at raw pixel `(x, y)`; returns its index.
    fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError>;

    /// Processes one `(height, width, 3)` RGB frame; one entry per query in
    /// the order added, `None` before its start frame.
    fn step(&mut self, rgb: &[u8], width: usize, height: usize)
    -> Result<FrameResult, EngineError>;

    /// Index of the next frame [`step`](Self::step) will process.
    fn next_frame(&self) -> usize;

    /// Number of queries added.
    fn num_queries(&self) -> usize;

    /// Seconds and counted operations per stage of the last step.
    fn stage_times(&self) -> &StageTimes;
}

impl PointTracker for Tracker<'_> {
    fn method(&self) -> Method {
        Method::TrackOn
    }
    fn add_query(&mut self, t: usize, x: f32, y: f32) -> Result<usize, EngineError> {
        Tracker::add_query(self, t, x, y)
    }
    fn step(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<FrameResult, EngineError> {
        Tracker::step(self, rgb, width, height)
    }
    fn next_frame(&self) -> usize {
        Tracker::next_frame(self)
    }
    fn num_queries(&self) -> usize {
        Tracker::num_queries(self)
    }
    fn stage_times(&self) -> &StageTimes {
        Tracker::stage_times(self)
    }
}

/// A loaded model of any method, cheap to clone (the weights are shared).
#[derive(Clone, Debug)]
#[non_exhaustive]
pub enum AnyModel {
    /// Track-On v1.
    TrackOn(Arc<Model>),
}

impl AnyModel {
    /// The method of this model.
    pub fn method(&self) -> Method {
        match self {
            AnyModel::TrackOn(_) => Method::TrackOn,
        }
    }

    /// Upper-bound estimate of the working memory of one started query, in
    /// bytes (what the CLI checks before it starts a large query set).
    pub fn bytes_per_query(&self) -> u64 {
        match self {
            AnyModel::TrackOn(m) => m.dims.bytes_per_query(),
        }
    }

    /// A fresh tracker with no query. Options a method has no use for are
    /// ignored (documented per method).
    pub fn tracker(&self, opts: TrackerOptions) -> Box<dyn PointTracker> {
        match self {
            AnyModel::TrackOn(m) => Box::new(Tracker::new_shared(Arc::clone(m), opts)),
        }
    }
}

impl From<Model> for AnyModel {
    fn from(m: Model) -> Self {
        AnyModel::TrackOn(Arc::new(m))
    }
}
