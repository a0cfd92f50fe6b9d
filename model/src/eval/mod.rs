//! TAP-Vid evaluation: the benchmark files, the reference protocol and the
//! metrics.
//!
//! - [`metrics`]: `compute_tapvid_metrics` of the TAP-Vid reference code
//!   (occlusion accuracy, `pts_within_δ`, `jaccard_δ`, their averages).
//! - [`dataset`]: the DAVIS / Kinetics / RGB-Stacking / RoboTAP pickles,
//!   read with the inert pickle reader.
//! - [`resize`]: Pillow's Lanczos resampling (what `mediapy.resize_video`
//!   does), bit for bit.
//! - [`protocol`]: resize to 256×256, query sampling, online tracking and
//!   scoring of one video.

pub mod dataset;
pub mod metrics;
pub mod protocol;
pub mod resize;

pub use dataset::{
    DatasetError, DatasetKind, Frames, Preset, RgbVideo, TapVidVideo, load_dataset, parse_dataset,
};
pub use metrics::{
    MetricCounts, MetricInputs, MetricsError, QueryMode, THRESHOLDS, TapVidMetrics,
    compute_tapvid_metrics,
};
pub use protocol::{
    EvalQuery, Predictions, PreparedVideo, ProtocolError, VideoReport, prepare_video,
    sample_queries, score_video, track_video,
};
pub use resize::Filter;
