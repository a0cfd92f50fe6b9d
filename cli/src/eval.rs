//! `trackon eval`: the TAP-Vid metrics of a checkpoint on a benchmark file,
//! with the reference protocol (see `trackon_model::eval`).

use crate::run::{Failure, check_query_memory};
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Instant;
use trackon_kernels::Par;
use trackon_model::engine::{AnyModel, LoadOptions, TrackerOptions};
use trackon_model::eval::{
    DatasetKind, Filter, QueryMode, TapVidMetrics, VideoReport, load_dataset, prepare_video,
    score_video, track_video,
};
use trackon_model::layers::linear::Precision;

/// `trackon eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Checkpoint: a `torch.save` file (.pt/.pth) or safetensors (Track-On
    /// v1, or Track-On2 / Track-On-R with --backbone-weights).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: PathBuf,
    /// Method, zero-shot backbone and feature grid. For `zeroshot` the
    /// reported figure is δavg (every point is predicted visible, so AJ and
    /// OA say nothing about the method).
    #[command(flatten)]
    pub method: crate::args::MethodArgs,
    /// TAP-Vid pickle (`tapvid_davis.pkl`, ...), or a directory of the
    /// split Kinetics (`*_of_0010.pkl`) or RoboTAP (`robotap_split*.pkl`)
    /// files.
    #[arg(long, value_name = "FILE.pkl")]
    pub dataset: PathBuf,
    /// Configuration JSON (the layout of the golden `config.json`).
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Benchmark layout and preset (K, τ) [default: guessed from the
    /// dataset's name, else davis].
    #[arg(long, value_name = "KIND", value_parser = parse_kind)]
    pub kind: Option<DatasetKind>,
    /// How queries are sampled: `first` (Track-On's protocol) or `strided`.
    #[arg(long, value_name = "MODE", default_value = "first", value_parser = parse_mode)]
    pub query_mode: QueryMode,
    /// Memory slots at inference [default: the kind's preset: 48 DAVIS and
    /// RoboTAP, 96 Kinetics, 80 RGB-Stacking; Track-On2: its M_i, 72].
    #[arg(long, value_name = "K")]
    pub memory_size: Option<usize>,
    /// Visibility threshold on sigmoid(logit) [default: the kind's preset:
    /// 0.8, 0.5 for RGB-Stacking].
    #[arg(long, value_name = "T")]
    pub visibility_threshold: Option<f32>,
    /// Side of the support grid of extra queries, 0 = off [default: the
    /// config file's, else 20].
    #[arg(long, value_name = "N")]
    pub support_grid: Option<usize>,
    /// Evaluate only the first N videos (in the reference's order).
    #[arg(long, value_name = "N")]
    pub max_videos: Option<usize>,
    /// Write the per-video and average metrics (fractions) as JSON here.
    #[arg(long, value_name = "OUT")]
    pub json: Option<PathBuf>,
    /// Also write every query and the tracker's outputs into the JSON.
    #[arg(long, requires = "json")]
    pub with_predictions: bool,
    /// Filter of the resize to 256×256: `lanczos` is the reference's
    /// (`mediapy.resize_video`); the others are for measuring its effect.
    #[arg(long, value_name = "FILTER", default_value = "lanczos", value_parser = parse_filter)]
    pub resize_filter: Filter,
    /// Worker threads (default: all cores).
    #[arg(long, value_name = "N")]
    pub threads: Option<usize>,
    /// Never show the per-frame progress line (shown on a terminal).
    #[arg(long)]
    pub no_progress: bool,
}

fn parse_kind(s: &str) -> Result<DatasetKind, String> {
    s.parse()
}

fn parse_mode(s: &str) -> Result<QueryMode, String> {
    s.parse()
}

fn parse_filter(s: &str) -> Result<Filter, String> {
    s.parse()
}

/// Decodes one encoded frame of a dataset (JPEG, PNG, PPM) to RGB with the
/// frame loader's [`decode_image`](crate::frames::decode_image) (JPEG
/// bit-identical to Pillow's): `(rgb, width, height)`.
pub fn decode_frame(bytes: &[u8]) -> Result<(Vec<u8>, usize, usize), String> {
    let f = crate::frames::decode_image(bytes)?;
    Ok((f.rgb, f.width, f.height))
}

/// The settings an evaluation runs with, after presets and flags.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalSettings {
    /// Benchmark layout.
    pub kind: DatasetKind,
    /// Query sampling.
    pub query_mode: QueryMode,
    /// Memory slots.
    pub memory_size: usize,
    /// Visibility threshold τ.
    pub visibility_threshold: f32,
    /// Support grid side.
    pub support_grid: usize,
    /// Resize filter.
    pub resize_filter: Filter,
}

fn percent(x: f64) -> String {
    if x.is_nan() {
        "nan".to_string()
    } else {
        format!("{:.2}", 100.0 * x)
    }
}

/// What the table says after a metric that is meaningless for a method
/// that predicts no visibility (everything is predicted visible).
const MEANINGLESS: &str = "  (meaningless here: every point predicted visible)";

/// Whether `key` depends on the predicted visibility (AJ, Jaccard, OA).
fn uses_visibility(key: &str) -> bool {
    key.contains("jaccard") || key == "occlusion_accuracy"
}

fn video_line(r: &VideoReport, predicts_visibility: bool) -> String {
    if !predicts_visibility {
        return format!(
            "{:<24} frames {:>4}  tracks {:>4}  queries {:>5}  d_avg {:>6}  (AJ {}, OA {}: meaningless, all predicted visible)",
            r.name,
            r.num_frames,
            r.num_tracks,
            r.num_queries,
            percent(r.metrics.average_pts_within_thresh),
            percent(r.metrics.average_jaccard),
            percent(r.metrics.occlusion_accuracy)
        );
    }
    format!(
        "{:<24} frames {:>4}  tracks {:>4}  queries {:>5}  AJ {:>6}  d_avg {:>6}  OA {:>6}",
        r.name,
        r.num_frames,
        r.num_tracks,
        r.num_queries,
        percent(r.metrics.average_jaccard),
        percent(r.metrics.average_pts_within_thresh),
        percent(r.metrics.occlusion_accuracy)
    )
}

/// The final table: every metric of the average, in percent. Without
/// visibility predictions δavg (`average_pts_within_thresh`) comes first
/// and the visibility-dependent metrics are labelled meaningless.
pub fn table(avg: &TapVidMetrics, n: usize, predicts_visibility: bool) -> String {
    let mut s = format!(
        "{:<28}{:>10}\n",
        format!("metric (mean of {n} videos)"),
        "%"
    );
    let mut entries = avg.entries();
    if !predicts_visibility {
        // δavg first: the figure the zero-shot method is reported by.
        entries.sort_by_key(|(k, _)| k != "average_pts_within_thresh");
    }
    for (k, v) in entries {
        let note = if !predicts_visibility && uses_visibility(&k) {
            MEANINGLESS
        } else {
            ""
        };
        s.push_str(&format!("{k:<28}{:>10}{note}\n", percent(v)));
    }
    s
}

fn json_number(x: f64) -> serde_json::Value {
    serde_json::Number::from_f64(x).map_or(serde_json::Value::Null, serde_json::Value::Number)
}

/// Runs `trackon eval`: the report on stdout, the JSON document where
/// `--json` asks.
pub fn eval(a: EvalArgs) -> Result<(), Failure> {
    let progress = !a.no_progress && std::io::stderr().is_terminal();
    let stdout = std::io::stdout();
    let doc = evaluate(&a, &mut stdout.lock(), progress)?;
    if let Some(path) = &a.json {
        write_json(path, &doc)?;
    }
    Ok(())
}

/// Writes the `--json` document of [`evaluate`] to `path` (pretty-printed).
pub fn write_json(path: &std::path::Path, doc: &serde_json::Value) -> Result<(), Failure> {
    let text =
        serde_json::to_string_pretty(doc).map_err(|e| Failure::Input(format!("json: {e}")))?;
    std::fs::write(path, text + "\n")
        .map_err(|e| Failure::Input(format!("json {}: {e}", path.display())))
}

/// The evaluation behind `trackon eval` (and `trackon.eval` in Python):
/// checks the flags, loads the dataset and the model, tracks and scores
/// every video, writes the per-video lines and the final table onto `out`
/// (a per-frame progress line on stderr when `progress`) and returns the
/// JSON document of `--json` (per-video and average metrics as fractions;
/// predictions included under `--with-predictions`).
pub fn evaluate(
    a: &EvalArgs,
    out: &mut dyn Write,
    progress: bool,
) -> Result<serde_json::Value, Failure> {
    let kind = a
        .kind
        .or_else(|| DatasetKind::from_path(&a.dataset))
        .unwrap_or(DatasetKind::Davis);
    let preset = kind.preset();
    let mut memory_size = a.memory_size.unwrap_or(preset.memory_size);
    if memory_size == 0 {
        return Err(Failure::Usage("--memory-size needs K ≥ 1".into()));
    }
    let visibility_threshold = a
        .visibility_threshold
        .unwrap_or(preset.visibility_threshold);
    crate::run::check_threshold(visibility_threshold)?;
    if a.max_videos == Some(0) {
        return Err(Failure::Usage("--max-videos needs N ≥ 1".into()));
    }
    let threads = crate::run::setup_threads(a.threads)?;

    // The dataset first: a malformed file fails before the model loads.
    let mut videos = load_dataset(&a.dataset, kind)
        .map_err(|e| Failure::Input(format!("dataset {}: {e}", a.dataset.display())))?;
    if videos.is_empty() {
        return Err(Failure::Input(format!(
            "dataset {}: no video",
            a.dataset.display()
        )));
    }
    if let Some(n) = a.max_videos {
        videos.truncate(n);
    }

    // Configuration (defaults ← checkpoint args ← shapes ← --config),
    // validated against every tensor.
    if std::fs::metadata(&a.checkpoint).is_ok_and(|m| m.is_file() && m.len() == 0) {
        return Err(Failure::Input(format!(
            "checkpoint {}: the file is empty (0 bytes)",
            a.checkpoint.display()
        )));
    }
    let mut load = LoadOptions::new(a.checkpoint.clone());
    load.config = a.config.clone();
    // The flag, else the model's own: v1 then takes the kind's preset per
    // tracker (below), Track-On2 its official `M_i` (72).
    load.memory_size = a.memory_size;
    load.precision = Precision::F32;
    a.method.apply(&mut load).map_err(Failure::Usage)?;
    let model = AnyModel::load(&load).map_err(Failure::Input)?;
    crate::run::report_model(&model);
    let tracker_memory = match (a.memory_size, model.as_trackon2()) {
        (None, Some(m2)) => {
            memory_size = m2.cfg.m_i;
            None
        }
        (None, None) => std::num::NonZeroUsize::new(memory_size),
        (Some(_), _) => None,
    };
    let support_grid = a
        .support_grid
        .or(model.defaults().support_grid)
        .unwrap_or(0);
    let settings = EvalSettings {
        kind,
        query_mode: a.query_mode,
        memory_size,
        visibility_threshold,
        support_grid,
        resize_filter: a.resize_filter,
    };
    let opts = TrackerOptions {
        visibility_threshold: Some(visibility_threshold),
        support_grid: Some(support_grid),
        // A given --memory-size was applied when the model was built.
        memory_size: tracker_memory,
        par: Par::Rayon(threads),
    };

    let io = |e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            Failure::BrokenPipe
        } else {
            Failure::Input(format!("writing output: {e}"))
        }
    };
    let with_visibility = model.method().predicts_visibility();
    if let Some(z) = model.as_zeroshot() {
        writeln!(
            out,
            "trackon eval: {} ({}), {} videos, query mode {}, method zeroshot, backbone {}, feature grid {}x{}, resize {}",
            a.dataset.display(),
            kind,
            videos.len(),
            settings.query_mode,
            z.spec.name,
            z.grid.w,
            z.grid.h,
            settings.resize_filter.name()
        )
        .map_err(io)?;
    } else {
        writeln!(
            out,
            "trackon eval: {} ({}), {} videos, query mode {}, K={}, τ={}, support grid {}, resize {}",
            a.dataset.display(),
            kind,
            videos.len(),
            settings.query_mode,
            memory_size,
            visibility_threshold,
            support_grid,
            settings.resize_filter.name()
        )
        .map_err(io)?;
    }
    let start = Instant::now();
    let mut reports: Vec<VideoReport> = Vec::new();
    let mut json_videos: Vec<serde_json::Value> = Vec::new();
    let total = videos.len();
    for (vi, mut video) in videos.into_iter().enumerate() {
        let what = |m: String| {
            Failure::Input(format!(
                "dataset {}: video `{}`: {m}",
                a.dataset.display(),
                video.name
            ))
        };
        let frames = std::mem::replace(
            &mut video.frames,
            trackon_model::eval::Frames::Encoded(Vec::new()),
        );
        let rgb = frames
            .decode(decode_frame)
            .map_err(|e| what(e.to_string()))?;
        let prepared = prepare_video(&video, &rgb, settings.query_mode, settings.resize_filter)
            .map_err(|e| what(e.to_string()))?;
        drop(rgb);
        let total_queries = (prepared.queries.len() + support_grid * support_grid) as u64;
        check_query_memory(total_queries, model.bytes_per_query()).map_err(&what)?;
        let mut on_frame = |t: usize, n: usize| {
            if progress {
                eprint!("\rvideo {}/{total} frame {t}/{n} ", vi + 1);
            }
        };
        let pred =
            track_video(&model, opts, &prepared, &mut on_frame).map_err(|e| what(e.to_string()))?;
        if progress {
            eprint!("\r\x1b[K");
        }
        let report =
            score_video(&prepared, &pred, settings.query_mode).map_err(|e| what(e.to_string()))?;
        writeln!(out, "{}", video_line(&report, with_visibility)).map_err(io)?;
        {
            let mut j = report.to_json();
            if a.with_predictions {
                let t = prepared.num_frames();
                let queries: Vec<serde_json::Value> = prepared
                    .queries
                    .iter()
                    .map(|q| serde_json::json!([q.t, q.x, q.y, q.track]))
                    .collect();
                let tracks: Vec<Vec<[f32; 2]>> =
                    pred.tracks.chunks(t.max(1)).map(|c| c.to_vec()).collect();
                let occluded: Vec<Vec<bool>> =
                    pred.occluded.chunks(t.max(1)).map(|c| c.to_vec()).collect();
                j["queries_t_x_y_track"] = serde_json::json!(queries);
                j["pred_tracks_xy"] = serde_json::json!(tracks);
                j["pred_occluded"] = serde_json::json!(occluded);
            }
            json_videos.push(j);
        }
        reports.push(report);
    }
    let metrics: Vec<TapVidMetrics> = reports.iter().map(|r| r.metrics).collect();
    let avg = TapVidMetrics::mean(&metrics).expect("at least one video");
    let secs = start.elapsed().as_secs_f64();
    writeln!(out).map_err(io)?;
    write!(out, "{}", table(&avg, reports.len(), with_visibility)).map_err(io)?;
    out.flush().map_err(io)?;
    eprintln!("trackon eval: {} videos in {:.1} s", reports.len(), secs);

    Ok(serde_json::json!({
        "dataset": a.dataset.display().to_string(),
        "kind": kind.name(),
        "query_mode": settings.query_mode.name(),
        "settings": {
            "checkpoint": a.checkpoint.display().to_string(),
            "config": a.config.as_ref().map(|p| p.display().to_string()),
            "memory_size": memory_size,
            "visibility_threshold": json_number(visibility_threshold as f64),
            "support_grid": support_grid,
            "resize_filter": settings.resize_filter.name(),
            "eval_size": trackon_model::eval::protocol::EVAL_SIZE,
        },
        "method": model.method().name(),
        "backbone": model.as_zeroshot().map(|z| z.spec.name.clone()),
        "feature_size": model.as_zeroshot().map(|z| [z.grid.w, z.grid.h]),
        "num_videos": reports.len(),
        "videos": json_videos,
        "average": avg.to_json(),
    }))
}
