//! The TAP-Vid evaluation protocol of the reference (`dataset/tapvid.py`
//! and `main.py: evaluate` of Track-On v1, after CoTracker and TAPNet):
//!
//! 1. the video is resized to 256×256 (`mediapy.resize_video`: Pillow
//!    Lanczos, see [`super::resize`]) and the normalised points are scaled
//!    by 256 (`target_points *= [256, 256]`: 1 maps to 256);
//! 2. queries are sampled from the ground truth
//!    ([`sample_queries`]): in `first` mode one per track that is visible
//!    somewhere, at its first visible frame; in `strided` mode one per track
//!    and frame `0, 5, 10, ...` where it is visible, frame-major; each query
//!    brings its track's ground truth along;
//! 3. the tracker runs online over the 256×256 frames, each query `(t, y, x)`
//!    handed over as `(t, x, y)` in those pixels and seen from its start
//!    frame on ([`track_video`]);
//! 4. the metrics ([`super::metrics`]) compare the outputs with the ground
//!    truth of each query's track.
//!
//! Frames before a query's start frame have no output in an online tracker.
//! They are never evaluated in `first` mode, the only mode Track-On's own
//! evaluation uses. In `strided` mode they are evaluated, and here they count
//! as predicted occluded at the query position (the reference's batch
//! inference instead reports whatever its masked computation produced there).

use super::dataset::{RgbVideo, TapVidVideo};
use super::metrics::{MetricCounts, MetricInputs, QueryMode, TapVidMetrics, count_tapvid_metrics};
use super::resize::{Filter, resize_u8};
use crate::engine::{AnyModel, EngineError, TrackerOptions};
use std::fmt;

/// The side of the square raster the protocol evaluates in.
pub const EVAL_SIZE: usize = 256;

/// The stride of the `strided` query mode.
pub const QUERY_STRIDE: usize = 5;

/// One query of the protocol.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvalQuery {
    /// The annotated track it follows.
    pub track: usize,
    /// Start frame.
    pub t: usize,
    /// Column in the 256×256 raster.
    pub x: f32,
    /// Row in the 256×256 raster.
    pub y: f32,
}

/// Samples the queries of a video from its `(N, T)` occlusion flags and
/// `(N, T)` positions (`sample_queries_first` / `sample_queries_strided`).
pub fn sample_queries(
    occluded: &[bool],
    points: &[[f32; 2]],
    num_tracks: usize,
    num_frames: usize,
    mode: QueryMode,
) -> Vec<EvalQuery> {
    let (n, t) = (num_tracks, num_frames);
    let at = |i: usize, f: usize| EvalQuery {
        track: i,
        t: f,
        x: points[i * t + f][0],
        y: points[i * t + f][1],
    };
    match mode {
        QueryMode::First => (0..n)
            .filter_map(|i| (0..t).find(|&f| !occluded[i * t + f]).map(|f| at(i, f)))
            .collect(),
        QueryMode::Strided => (0..t)
            .step_by(QUERY_STRIDE)
            .flat_map(|f| {
                (0..n)
                    .filter(move |&i| !occluded[i * t + f])
                    .map(move |i| (i, f))
            })
            .map(|(i, f)| at(i, f))
            .collect(),
    }
}

/// A video ready for the tracker: resized frames, queries and the ground
/// truth of each query, `(Nq, T)` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct PreparedVideo {
    /// The video's name.
    pub name: String,
    /// Frames at 256×256.
    pub frames: RgbVideo,
    /// Annotated tracks `N` before sampling.
    pub num_tracks: usize,
    /// Queries, in the reference's order.
    pub queries: Vec<EvalQuery>,
    /// `(Nq, T)` ground-truth positions in the 256×256 raster.
    pub gt_tracks: Vec<[f32; 2]>,
    /// `(Nq, T)` ground-truth occlusion.
    pub gt_occluded: Vec<bool>,
}

impl PreparedVideo {
    /// Frames `T`.
    pub fn num_frames(&self) -> usize {
        self.frames.num_frames
    }
}

/// Why a video could not be evaluated.
#[derive(Clone, Debug, PartialEq)]
pub enum ProtocolError {
    /// The frames do not match the annotations, or have no pixel.
    Video(String),
    /// The tracker refused a query or a frame.
    Engine(EngineError),
}

impl fmt::Display for ProtocolError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ProtocolError::Video(m) => f.write_str(m),
            ProtocolError::Engine(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ProtocolError {}

impl From<EngineError> for ProtocolError {
    fn from(e: EngineError) -> Self {
        ProtocolError::Engine(e)
    }
}

/// Resizes every frame to `size × size` with Pillow's `filter`
/// (`mediapy.resize_video(video, (size, size))` for [`Filter::Lanczos`]).
pub fn resize_video(
    video: &RgbVideo,
    size: usize,
    filter: Filter,
) -> Result<RgbVideo, ProtocolError> {
    let mut data = Vec::with_capacity(video.num_frames * size * size * 3);
    for t in 0..video.num_frames {
        let out = resize_u8(
            video.frame(t),
            video.width,
            video.height,
            3,
            size,
            size,
            filter,
        )
        .ok_or_else(|| {
            ProtocolError::Video(format!(
                "frame {t}: cannot resize a {}x{} frame",
                video.width, video.height
            ))
        })?;
        data.extend_from_slice(&out);
    }
    Ok(RgbVideo {
        num_frames: video.num_frames,
        height: size,
        width: size,
        data,
    })
}

/// Steps 1 and 2 of the protocol for one video whose frames are decoded
/// (`rgb`; the annotations come from `video`, whose own frames are ignored).
pub fn prepare_video(
    video: &TapVidVideo,
    rgb: &RgbVideo,
    mode: QueryMode,
    filter: Filter,
) -> Result<PreparedVideo, ProtocolError> {
    let t = video.num_frames;
    if rgb.num_frames != t {
        return Err(ProtocolError::Video(format!(
            "video `{}` has {} frames, but its tracks have {t}",
            video.name, rgb.num_frames
        )));
    }
    if rgb.width == 0 || rgb.height == 0 || rgb.data.len() != t * rgb.width * rgb.height * 3 {
        return Err(ProtocolError::Video(format!(
            "video `{}`: {} bytes do not make {t} frames of {}x{} RGB",
            video.name,
            rgb.data.len(),
            rgb.width,
            rgb.height
        )));
    }
    let frames = resize_video(rgb, EVAL_SIZE, filter)?;
    let scale = EVAL_SIZE as f32;
    let points: Vec<[f32; 2]> = video
        .points
        .iter()
        .map(|p| [p[0] * scale, p[1] * scale])
        .collect();
    let queries = sample_queries(&video.occluded, &points, video.num_tracks, t, mode);
    let mut gt_tracks = Vec::with_capacity(queries.len() * t);
    let mut gt_occluded = Vec::with_capacity(queries.len() * t);
    for q in &queries {
        gt_tracks.extend_from_slice(&points[q.track * t..(q.track + 1) * t]);
        gt_occluded.extend_from_slice(&video.occluded[q.track * t..(q.track + 1) * t]);
    }
    Ok(PreparedVideo {
        name: video.name.clone(),
        frames,
        num_tracks: video.num_tracks,
        queries,
        gt_tracks,
        gt_occluded,
    })
}

/// The tracker's outputs for every query and frame, `(Nq, T)` row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Predictions {
    /// Positions in the 256×256 raster.
    pub tracks: Vec<[f32; 2]>,
    /// `!visible`.
    pub occluded: Vec<bool>,
    /// Whether the tracker produced the entry (false before a query's start
    /// frame: occluded at the query position).
    pub produced: Vec<bool>,
}

/// Step 3: runs a fresh tracker over the prepared frames with every query
/// added up front at its start frame. `on_frame(t, T)` is called after
/// each frame (for progress reports).
pub fn track_video(
    model: &AnyModel,
    opts: TrackerOptions,
    video: &PreparedVideo,
    on_frame: &mut dyn FnMut(usize, usize),
) -> Result<Predictions, ProtocolError> {
    let t_len = video.num_frames();
    let nq = video.queries.len();
    let mut tracker = model.tracker(opts);
    for q in &video.queries {
        tracker.add_query(q.t, q.x, q.y)?;
    }
    let mut p = Predictions {
        tracks: vec![[0.0; 2]; nq * t_len],
        occluded: vec![true; nq * t_len],
        produced: vec![false; nq * t_len],
    };
    for (i, q) in video.queries.iter().enumerate() {
        for f in 0..t_len {
            p.tracks[i * t_len + f] = [q.x, q.y];
        }
    }
    let (w, h) = (video.frames.width, video.frames.height);
    for f in 0..t_len {
        let r = tracker.step(video.frames.frame(f), w, h)?;
        for (i, pt) in r.points.iter().enumerate() {
            if let Some(pt) = pt {
                let k = i * t_len + f;
                p.tracks[k] = [pt.x, pt.y];
                p.occluded[k] = !pt.visible;
                p.produced[k] = true;
            }
        }
        on_frame(f + 1, t_len);
    }
    Ok(p)
}

/// The metrics of one evaluated video.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoReport {
    /// The video's name.
    pub name: String,
    /// Frames `T`.
    pub num_frames: usize,
    /// Annotated tracks before sampling.
    pub num_tracks: usize,
    /// Queries evaluated.
    pub num_queries: usize,
    /// The counts behind the metrics.
    pub counts: MetricCounts,
    /// The metrics.
    pub metrics: TapVidMetrics,
}

impl VideoReport {
    /// A JSON object: name, sizes, the metrics under their reference keys.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "name": self.name,
            "frames": self.num_frames,
            "tracks": self.num_tracks,
            "queries": self.num_queries,
            "evaluated_points": self.counts.evaluated,
            "metrics": self.metrics.to_json(),
        })
    }
}

/// Step 4: the metrics of the predictions against the prepared ground truth.
pub fn score_video(
    video: &PreparedVideo,
    pred: &Predictions,
    mode: QueryMode,
) -> Result<VideoReport, ProtocolError> {
    let query_frames: Vec<usize> = video.queries.iter().map(|q| q.t).collect();
    let inp = MetricInputs {
        num_tracks: video.queries.len(),
        num_frames: video.num_frames(),
        query_frames: &query_frames,
        gt_occluded: &video.gt_occluded,
        gt_tracks: &video.gt_tracks,
        pred_occluded: &pred.occluded,
        pred_tracks: &pred.tracks,
    };
    let counts =
        count_tapvid_metrics(&inp, mode).map_err(|e| ProtocolError::Video(e.to_string()))?;
    Ok(VideoReport {
        name: video.name.clone(),
        num_frames: video.num_frames(),
        num_tracks: video.num_tracks,
        num_queries: video.queries.len(),
        counts,
        metrics: counts.metrics(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_sampling() {
        // 2 tracks x 7 frames; track 0 visible from frame 2, track 1 never
        // visible before frame 5, then visible.
        let t = 7;
        let mut occ = vec![true; 2 * t];
        occ[2..t].fill(false);
        occ[t + 5] = false;
        let pts: Vec<[f32; 2]> = (0..2 * t).map(|k| [k as f32, 100.0 + k as f32]).collect();
        let first = sample_queries(&occ, &pts, 2, t, QueryMode::First);
        assert_eq!(
            first,
            vec![
                EvalQuery {
                    track: 0,
                    t: 2,
                    x: 2.0,
                    y: 102.0
                },
                EvalQuery {
                    track: 1,
                    t: 5,
                    x: 12.0,
                    y: 112.0
                }
            ]
        );
        let strided = sample_queries(&occ, &pts, 2, t, QueryMode::Strided);
        // Frame 0: nobody visible; frame 5: both, track order.
        assert_eq!(
            strided.iter().map(|q| (q.t, q.track)).collect::<Vec<_>>(),
            vec![(5, 0), (5, 1)]
        );
        // A never-visible track gives no query.
        let none = vec![true; t];
        assert!(sample_queries(&none, &pts[..t], 1, t, QueryMode::First).is_empty());
    }
}
