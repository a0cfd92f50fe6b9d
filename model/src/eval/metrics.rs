//! The TAP-Vid metrics, with the exact definitions of the reference
//! `compute_tapvid_metrics` (TAP-Vid paper code, as shipped with Track-On v1
//! in `utils/eval_utils.py`).
//!
//! For one video with `N` query tracks over `T` frames:
//!
//! - **evaluation points**: a `(N, T)` mask from each track's query frame
//!   `tq` (rounded half to even, as `np.round`): in [`QueryMode::First`] the
//!   frames `t > tq`, in [`QueryMode::Strided`] every frame `t != tq`;
//! - **occlusion accuracy**: evaluated points whose predicted occlusion
//!   equals the ground truth, over all evaluated points;
//! - for each threshold `δ ∈ {1, 2, 4, 8, 16}` pixels, with
//!   `within = |pred − gt|² < δ²`:
//!   - **`pts_within_δ`**: evaluated, ground-truth-visible points that are
//!     `within`, over evaluated ground-truth-visible points (predicted
//!     visibility ignored);
//!   - **`jaccard_δ`**: `TP / (gt_positives + FP)` with
//!     `TP` = evaluated points visible in both and `within`,
//!     `gt_positives` = evaluated ground-truth-visible points and
//!     `FP` = evaluated points predicted visible that are occluded in the
//!     ground truth or not `within`;
//! - **`average_jaccard`**, **`average_pts_within_thresh`**: the mean over
//!   the five thresholds (summed in threshold order, then divided by 5).
//!
//! Counts are exact integers and every ratio and mean is taken in f64. The
//! squared distance is computed in f32 because the reference computes it in
//! numpy on the float32 arrays it is given (`gt_tracks` and `pred_tracks`
//! are float32 tensors in Track-On's evaluator); for decisions this only
//! matters for a distance within an f32 rounding of a threshold, and
//! [`squared_distance_f64`] lets a caller compare. A ratio with a zero
//! denominator is NaN, as numpy's `0 / 0`.

use std::fmt;

/// The five pixel thresholds of the TAP-Vid metrics.
pub const THRESHOLDS: [u32; 5] = [1, 2, 4, 8, 16];

/// How the queries were sampled, which decides the evaluated frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum QueryMode {
    /// One query per track at its first visible frame; only the frames after
    /// the query frame are evaluated.
    First,
    /// Queries every 5 frames where the track is visible; every frame except
    /// the query frame is evaluated.
    Strided,
}

impl QueryMode {
    /// `first` or `strided`, as the reference spells it.
    pub fn name(self) -> &'static str {
        match self {
            QueryMode::First => "first",
            QueryMode::Strided => "strided",
        }
    }

    /// Whether frame `t` is evaluated for a track queried at frame `tq`.
    pub fn evaluates(self, tq: usize, t: usize) -> bool {
        match self {
            QueryMode::First => t > tq,
            QueryMode::Strided => t != tq,
        }
    }
}

impl fmt::Display for QueryMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for QueryMode {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "first" => Ok(QueryMode::First),
            "strided" => Ok(QueryMode::Strided),
            _ => Err(format!("unknown query mode `{s}` (first or strided)")),
        }
    }
}

/// The metrics of one video (fractions in `[0, 1]`, not percentages).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TapVidMetrics {
    /// Fraction of evaluated points whose occlusion is predicted right.
    pub occlusion_accuracy: f64,
    /// `pts_within_δ` for each of [`THRESHOLDS`].
    pub pts_within: [f64; 5],
    /// `jaccard_δ` for each of [`THRESHOLDS`].
    pub jaccard: [f64; 5],
    /// Mean of [`Self::jaccard`] (AJ).
    pub average_jaccard: f64,
    /// Mean of [`Self::pts_within`] (`δ_avg`).
    pub average_pts_within_thresh: f64,
}

impl TapVidMetrics {
    /// Every metric with the reference's key, in a fixed order:
    /// `occlusion_accuracy`, `pts_within_{1..16}`, `jaccard_{1..16}`,
    /// `average_jaccard`, `average_pts_within_thresh`.
    pub fn entries(&self) -> Vec<(String, f64)> {
        let mut v = vec![("occlusion_accuracy".to_string(), self.occlusion_accuracy)];
        for (d, x) in THRESHOLDS.iter().zip(self.pts_within) {
            v.push((format!("pts_within_{d}"), x));
        }
        for (d, x) in THRESHOLDS.iter().zip(self.jaccard) {
            v.push((format!("jaccard_{d}"), x));
        }
        v.push(("average_jaccard".to_string(), self.average_jaccard));
        v.push((
            "average_pts_within_thresh".to_string(),
            self.average_pts_within_thresh,
        ));
        v
    }

    /// The metric with the reference's key (`jaccard_4`, ...), if it is one.
    pub fn get(&self, key: &str) -> Option<f64> {
        self.entries()
            .into_iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v)
    }

    /// A JSON object keyed as the reference's dict (NaN becomes `null`).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::Value::Object(
            self.entries()
                .into_iter()
                .map(|(k, v)| {
                    let n = serde_json::Number::from_f64(v)
                        .map_or(serde_json::Value::Null, serde_json::Value::Number);
                    (k, n)
                })
                .collect(),
        )
    }

    /// The benchmark average: the plain mean over videos of each metric, as
    /// the reference's evaluator takes it (NaN in any video propagates).
    /// `None` for no video.
    pub fn mean(all: &[TapVidMetrics]) -> Option<TapVidMetrics> {
        if all.is_empty() {
            return None;
        }
        let n = all.len() as f64;
        let avg = |f: &dyn Fn(&TapVidMetrics) -> f64| all.iter().map(f).sum::<f64>() / n;
        let mut pts = [0.0; 5];
        let mut jac = [0.0; 5];
        for i in 0..5 {
            pts[i] = avg(&|m| m.pts_within[i]);
            jac[i] = avg(&|m| m.jaccard[i]);
        }
        Some(TapVidMetrics {
            occlusion_accuracy: avg(&|m| m.occlusion_accuracy),
            pts_within: pts,
            jaccard: jac,
            average_jaccard: avg(&|m| m.average_jaccard),
            average_pts_within_thresh: avg(&|m| m.average_pts_within_thresh),
        })
    }
}

/// The raw counts behind [`TapVidMetrics`] (for reports and checks).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MetricCounts {
    /// Evaluated points.
    pub evaluated: u64,
    /// Evaluated points with the occlusion predicted right.
    pub occlusion_correct: u64,
    /// Evaluated points visible in the ground truth (`gt_positives`).
    pub gt_visible: u64,
    /// Per threshold: evaluated, ground-truth-visible and within.
    pub within_visible: [u64; 5],
    /// Per threshold: true positives.
    pub true_positives: [u64; 5],
    /// Per threshold: false positives.
    pub false_positives: [u64; 5],
}

impl MetricCounts {
    /// The metrics these counts give.
    pub fn metrics(&self) -> TapVidMetrics {
        let ratio = |a: u64, b: u64| a as f64 / b as f64;
        let mut pts = [0.0; 5];
        let mut jac = [0.0; 5];
        for i in 0..5 {
            pts[i] = ratio(self.within_visible[i], self.gt_visible);
            jac[i] = ratio(
                self.true_positives[i],
                self.gt_visible + self.false_positives[i],
            );
        }
        TapVidMetrics {
            occlusion_accuracy: ratio(self.occlusion_correct, self.evaluated),
            pts_within: pts,
            jaccard: jac,
            average_jaccard: mean5(&jac),
            average_pts_within_thresh: mean5(&pts),
        }
    }
}

/// `np.mean` of five values: summed in order, then divided.
fn mean5(v: &[f64; 5]) -> f64 {
    v.iter().fold(0.0, |a, &b| a + b) / 5.0
}

/// One video's ground truth and predictions, all `(N, T)` row-major
/// (track-major), positions `(x, y)` in the 256×256 raster.
#[derive(Clone, Copy, Debug)]
pub struct MetricInputs<'a> {
    /// Number of query tracks `N`.
    pub num_tracks: usize,
    /// Number of frames `T`.
    pub num_frames: usize,
    /// Query frame of each track (`N`).
    pub query_frames: &'a [usize],
    /// Ground-truth occlusion (`N·T`).
    pub gt_occluded: &'a [bool],
    /// Ground-truth positions (`N·T`).
    pub gt_tracks: &'a [[f32; 2]],
    /// Predicted occlusion (`N·T`).
    pub pred_occluded: &'a [bool],
    /// Predicted positions (`N·T`).
    pub pred_tracks: &'a [[f32; 2]],
}

/// Why the metrics could not be computed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum MetricsError {
    /// An array does not hold `N` or `N·T` elements.
    Shape {
        /// Which array.
        what: &'static str,
        /// Elements expected.
        expected: usize,
        /// Elements given.
        found: usize,
    },
    /// A query frame is not inside the video (the reference would fail
    /// indexing its `(T, T)` table).
    QueryFrame {
        /// The track.
        track: usize,
        /// Its query frame.
        frame: usize,
        /// Frames in the video.
        num_frames: usize,
    },
}

impl fmt::Display for MetricsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MetricsError::Shape {
                what,
                expected,
                found,
            } => {
                write!(
                    f,
                    "metrics: {what} holds {found} elements, expected {expected}"
                )
            }
            MetricsError::QueryFrame {
                track,
                frame,
                num_frames,
            } => {
                write!(
                    f,
                    "metrics: track {track} is queried at frame {frame}, but the video has {num_frames} frames"
                )
            }
        }
    }
}

impl std::error::Error for MetricsError {}

/// `|p − g|²` as the reference computes it on float32 arrays.
pub fn squared_distance_f32(p: [f32; 2], g: [f32; 2]) -> f32 {
    let dx = p[0] - g[0];
    let dy = p[1] - g[1];
    dx * dx + dy * dy
}

/// `|p − g|²` in f64 (for comparison with [`squared_distance_f32`]).
pub fn squared_distance_f64(p: [f32; 2], g: [f32; 2]) -> f64 {
    let dx = p[0] as f64 - g[0] as f64;
    let dy = p[1] as f64 - g[1] as f64;
    dx * dx + dy * dy
}

/// The query frame the reference uses for a query time `t`:
/// `np.round(t).astype(int32)` (half to even); `None` when negative or not
/// finite.
pub fn round_query_frame(t: f64) -> Option<usize> {
    let r = t.round_ties_even();
    (r.is_finite() && r >= 0.0 && r <= usize::MAX as f64).then_some(r as usize)
}

/// Counts the metric events of one video.
pub fn count_tapvid_metrics(
    inp: &MetricInputs<'_>,
    mode: QueryMode,
) -> Result<MetricCounts, MetricsError> {
    let (n, t) = (inp.num_tracks, inp.num_frames);
    let nt = n.saturating_mul(t);
    let check = |what, expected: usize, found: usize| {
        if expected == found {
            Ok(())
        } else {
            Err(MetricsError::Shape {
                what,
                expected,
                found,
            })
        }
    };
    check("query_frames", n, inp.query_frames.len())?;
    check("gt_occluded", nt, inp.gt_occluded.len())?;
    check("gt_tracks", nt, inp.gt_tracks.len())?;
    check("pred_occluded", nt, inp.pred_occluded.len())?;
    check("pred_tracks", nt, inp.pred_tracks.len())?;
    if let Some((track, &frame)) = inp.query_frames.iter().enumerate().find(|(_, f)| **f >= t) {
        return Err(MetricsError::QueryFrame {
            track,
            frame,
            num_frames: t,
        });
    }
    let thresh2: [f32; 5] = THRESHOLDS.map(|d| (d * d) as f32);
    let mut c = MetricCounts::default();
    for i in 0..n {
        let tq = inp.query_frames[i];
        for f in (0..t).filter(|&f| mode.evaluates(tq, f)) {
            let k = i * t + f;
            let visible = !inp.gt_occluded[k];
            let pred_visible = !inp.pred_occluded[k];
            c.evaluated += 1;
            c.occlusion_correct += u64::from(inp.gt_occluded[k] == inp.pred_occluded[k]);
            c.gt_visible += u64::from(visible);
            let d2 = squared_distance_f32(inp.pred_tracks[k], inp.gt_tracks[k]);
            for (j, &th) in thresh2.iter().enumerate() {
                let within = d2 < th;
                let correct = within && visible;
                c.within_visible[j] += u64::from(correct);
                c.true_positives[j] += u64::from(correct && pred_visible);
                c.false_positives[j] += u64::from(pred_visible && (!visible || !within));
            }
        }
    }
    Ok(c)
}

/// The TAP-Vid metrics of one video (see the module documentation).
pub fn compute_tapvid_metrics(
    inp: &MetricInputs<'_>,
    mode: QueryMode,
) -> Result<TapVidMetrics, MetricsError> {
    Ok(count_tapvid_metrics(inp, mode)?.metrics())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_by_mode() {
        assert!(!QueryMode::First.evaluates(3, 3));
        assert!(!QueryMode::First.evaluates(3, 2));
        assert!(QueryMode::First.evaluates(3, 4));
        assert!(QueryMode::Strided.evaluates(3, 2));
        assert!(!QueryMode::Strided.evaluates(3, 3));
    }

    #[test]
    fn rounding_is_half_even() {
        assert_eq!(round_query_frame(2.5), Some(2));
        assert_eq!(round_query_frame(3.5), Some(4));
        assert_eq!(round_query_frame(-0.2), Some(0));
        assert_eq!(round_query_frame(-1.0), None);
        assert_eq!(round_query_frame(f64::NAN), None);
    }

    #[test]
    fn hand_case() {
        // One track, 3 frames, queried at 0: frames 1 and 2 evaluated.
        let gt = [[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]];
        let pred = [[0.0, 0.0], [10.0, 11.5], [20.0, 20.0]];
        let inp = MetricInputs {
            num_tracks: 1,
            num_frames: 3,
            query_frames: &[0],
            gt_occluded: &[false, false, true],
            gt_tracks: &gt,
            pred_occluded: &[false, false, false],
            pred_tracks: &pred,
        };
        let m = compute_tapvid_metrics(&inp, QueryMode::First).unwrap();
        assert_eq!(m.occlusion_accuracy, 0.5);
        // Frame 1 is 1.5 px off: within 2 and above, not within 1.
        assert_eq!(m.pts_within, [0.0, 1.0, 1.0, 1.0, 1.0]);
        // Frame 2 predicted visible but occluded: always a false positive.
        assert_eq!(m.jaccard, [0.0, 0.5, 0.5, 0.5, 0.5]);
        assert_eq!(m.average_jaccard, 0.4);
        let bad = MetricInputs {
            query_frames: &[3],
            ..inp
        };
        assert!(matches!(
            compute_tapvid_metrics(&bad, QueryMode::First),
            Err(MetricsError::QueryFrame { .. })
        ));
    }
}
