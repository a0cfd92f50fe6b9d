//! The streaming engine: a loaded [`Model`] and a [`Tracker`] that takes one
//! frame at a time and returns every started query's position and
//! visibility.
//!
//! Per frame (TRACKON_V1.md §5): encode the frame (`f_t`), start the queries
//! whose start frame it is (`q_init` sampled from `f_t`), spatial-memory
//! read, feature decoder (`h_t`), query decoder with context memory,
//! correlation + re-ranking, `projection2` + correlation + argmax, offset
//! head, visibility head, memory write. Only started queries are computed:
//! a query that has not started is masked everywhere in the reference, so
//! leaving it out changes nothing for the others.
//!
//! Cost per stage, the peak-memory formula and the allocation bound: see
//! the `tracker` module ([`Tracker`], [`StageTimes`]).

mod dims;
mod load;
mod method;
mod model;
pub(crate) mod queries;
mod random_weights;
pub(crate) mod timing;
mod tracker;

pub use dims::ModelDims;
pub use load::{LoadedCheckpoint, ResolvedCheckpoint, load_checkpoint, resolve_checkpoint};
pub use method::{AnyModel, LoadOptions, Method, MethodChoice, ModelDefaults, PointTracker};
pub use model::Model;
pub(crate) use random_weights::random_from_specs;
pub use random_weights::random_weights;
pub(crate) use timing::Stopwatch;
pub use timing::{NUM_STAGES, STAGE_NAMES, Stage, StageTimes};
pub use tracker::{
    EngineError, FrameInternals, FrameResult, TrackedPoint, Tracker, TrackerOptions,
};
