//! `trackon eval`: the TAP-Vid metrics of a checkpoint on a benchmark file,
//! with the reference protocol (see `trackon_model::eval`).

use crate::frames::{MAX_PIXELS, MAX_SIDE};
use crate::run::{Failure, check_query_memory};
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Instant;
use trackon_kernels::Par;
use trackon_model::engine::{AnyModel, LoadOptions, MethodChoice, TrackerOptions};
use trackon_model::eval::{
    DatasetKind, Filter, QueryMode, TapVidMetrics, VideoReport, load_dataset, prepare_video,
    score_video, track_video,
};
use trackon_model::layers::linear::Precision;

/// `trackon eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Checkpoint: a `torch.save` file (.pt/.pth) or safetensors.
    #[arg(long, value_name = "FILE")]
    pub checkpoint: PathBuf,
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
    /// RoboTAP, 96 Kinetics, 80 RGB-Stacking].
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

/// Decodes one encoded frame (JPEG, PNG, ...) to RGB with the `image`
/// crate: `(rgb, width, height)`. Grey or RGBA images become RGB.
pub fn decode_frame(bytes: &[u8]) -> Result<(Vec<u8>, usize, usize), String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE as u32);
    limits.max_image_height = Some(MAX_SIDE as u32);
    limits.max_alloc = Some((MAX_PIXELS * 4) as u64);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| e.to_string())?.to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok((img.into_raw(), w, h))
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

fn video_line(r: &VideoReport) -> String {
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

/// The final table: every metric of the average, in percent.
pub fn table(avg: &TapVidMetrics, n: usize) -> String {
    let mut s = format!(
        "{:<28}{:>10}\n",
        format!("metric (mean of {n} videos)"),
        "%"
    );
    for (k, v) in avg.entries() {
        s.push_str(&format!("{k:<28}{:>10}\n", percent(v)));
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
    let memory_size = a.memory_size.unwrap_or(preset.memory_size);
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
    let model = AnyModel::load(&LoadOptions {
        checkpoint: a.checkpoint.clone(),
        config: a.config.clone(),
        memory_size: Some(memory_size),
        precision: Precision::F32,
        method: MethodChoice::Auto,
    })
    .map_err(Failure::Input)?;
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
        // The memory size was applied when the model was built.
        memory_size: None,
        par: Par::Rayon(threads),
    };

    let io = |e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            Failure::BrokenPipe
        } else {
            Failure::Input(format!("writing output: {e}"))
        }
    };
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
        writeln!(out, "{}", video_line(&report)).map_err(io)?;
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
    write!(out, "{}", table(&avg, reports.len())).map_err(io)?;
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
        "num_videos": reports.len(),
        "videos": json_videos,
        "average": avg.to_json(),
    }))
}
