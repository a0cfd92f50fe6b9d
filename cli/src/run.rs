//! What each subcommand does.

use crate::args::{Cli, Command, ConvertArgs, InspectArgs, TrackArgs};
use crate::queries::QuerySpec;
use std::io::{IsTerminal, Write};
use trackon_kernels::Par;
use trackon_model::checkpoint::safetensors::{StoreDtype as SafeStore, write_file};
use trackon_model::config::summary::summarize;
use trackon_model::config::{ModelConfig, layout};
use trackon_model::engine::{AnyModel, LoadOptions, TrackerOptions, load_checkpoint};

/// How a command failed.
#[derive(Debug)]
pub enum Failure {
    /// Bad input or a runtime failure (exit 1).
    Input(String),
    /// Wrong usage (exit 2).
    Usage(String),
    /// The reader of stdout went away (exit 0).
    BrokenPipe,
}

fn io_fail(e: std::io::Error, what: &str) -> Failure {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        Failure::BrokenPipe
    } else {
        Failure::Input(format!("{what}: {e}"))
    }
}

/// Validates `--threads` (default: every core) and sizes the global rayon
/// pool once; returns the thread count.
pub fn setup_threads(requested: Option<usize>) -> Result<usize, Failure> {
    let threads =
        requested.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if threads == 0 {
        return Err(Failure::Usage("--threads needs N ≥ 1".into()));
    }
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global();
    scratch_budget_from_env()?;
    Ok(threads)
}

/// `TRACKON_SCRATCH_IDLE_MIB=M`: idle scratch kept resident per pool
/// (`trackon_kernels::scratch::set_idle_budget`; default 16 MiB above the working set, `scratch::default_idle_budget`; `max`
/// keeps every idle buffer).
fn scratch_budget_from_env() -> Result<(), Failure> {
    let Ok(v) = std::env::var("TRACKON_SCRATCH_IDLE_MIB") else {
        return Ok(());
    };
    let bytes = match v.trim() {
        "max" => usize::MAX,
        s => s.parse::<usize>().map(|m| m << 20).map_err(|_| {
            Failure::Usage(format!(
                "TRACKON_SCRATCH_IDLE_MIB={v}: expected a number of MiB or `max`"
            ))
        })?,
    };
    trackon_kernels::scratch::set_idle_budget(bytes);
    Ok(())
}

/// Says on stderr what a zero-shot model was loaded as (the family chosen
/// or checked, the sizes read from the checkpoint, the token grid).
pub fn report_model(model: &AnyModel) {
    eprintln!("trackon: method {}", model.method());
    if let Some(z) = model.as_zeroshot() {
        let (h, w) = z.input_hw();
        eprintln!(
            "trackon: zero-shot backbone {}; feature grid {}x{} (input {w}x{h}); every point is reported visible",
            z.spec.describe(),
            z.grid.w,
            z.grid.h
        );
    }
}

/// Validates a visibility threshold on `sigmoid(logit)`: finite, in `[0, 1]`.
pub fn check_threshold(t: f32) -> Result<(), Failure> {
    if t.is_finite() && (0.0..=1.0).contains(&t) {
        Ok(())
    } else {
        Err(Failure::Usage(
            "--visibility-threshold needs 0 ≤ T ≤ 1".into(),
        ))
    }
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Command::Track(a) => track(*a),
        Command::Inspect(a) => inspect(a),
        Command::Convert(a) => convert(a),
        Command::Eval(a) => crate::eval::eval(*a),
        Command::Bench(a) => crate::bench::bench(*a),
    }
}

/// Refuses `total_queries` whose working memory (`each` bytes per query,
/// [`AnyModel::bytes_per_query`] /
/// [`ModelDims::bytes_per_query`](trackon_model::engine::ModelDims::bytes_per_query))
/// exceeds half of the available memory, with a message naming the sizes.
pub fn check_query_memory(total_queries: u64, each: u64) -> Result<(), String> {
    let need = total_queries.saturating_mul(each);
    let have = mem_available();
    if need > have / 2 {
        return Err(format!(
            "{total_queries} queries would need about {} MiB of working memory ({} KiB each); {} MiB is available",
            need >> 20,
            each >> 10,
            have >> 20
        ));
    }
    Ok(())
}

fn mem_available() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemAvailable:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(8 << 30, |kb| kb * 1024)
}

/// A model loaded for `trackon track`, the queries its flags give and the
/// options of its trackers.
pub struct PreparedTrack {
    /// The queries of `--queries` and `--query` (the grid is added on the
    /// first frame).
    pub queries: Vec<QuerySpec>,
    /// The model.
    pub model: AnyModel,
    /// The options of every tracker of this run.
    pub opts: TrackerOptions,
}

/// Everything of `trackon track` before the frames: the queries, the
/// threads, the model (validated before any compute) and the tracker
/// options. The CLI and the Python batch runner both start here.
pub fn prepare_track(a: &TrackArgs) -> Result<PreparedTrack, Failure> {
    // Queries first: a malformed query file fails before any heavy work.
    let queries = crate::session::collect_queries(a)?;
    let threads = setup_threads(a.threads)?;
    if let Some(t) = a.visibility_threshold {
        check_threshold(t)?;
    }

    // Configuration (defaults ← checkpoint args ← shapes ← --config) and
    // validation of every tensor, before any compute.
    if a.memory_size == Some(0) {
        return Err(Failure::Usage("--memory-size needs K ≥ 1".into()));
    }
    let mut load = LoadOptions::new(a.checkpoint.clone());
    load.config = a.config.clone();
    // Precedence: the flag, then the configuration, then the default (48).
    load.memory_size = a.memory_size;
    load.precision = a.precision;
    a.method.apply(&mut load).map_err(Failure::Usage)?;
    let model = AnyModel::load(&load).map_err(Failure::Input)?;
    report_model(&model);
    let support_grid = a
        .support_grid
        .or(model.defaults().support_grid)
        .unwrap_or(0);
    // Saturating: `--grid 5000000000` must be refused, not overflow.
    let squared = |n: usize| (n as u64).saturating_mul(n as u64);
    let total_queries = (queries.len() as u64)
        .saturating_add(a.grid.map_or(0, squared))
        .saturating_add(squared(support_grid));
    check_query_memory(total_queries, model.bytes_per_query()).map_err(Failure::Input)?;

    let opts = TrackerOptions {
        visibility_threshold: a.visibility_threshold,
        support_grid: Some(support_grid),
        // The memory size was applied when the model was built.
        memory_size: None,
        par: Par::Rayon(threads),
    };
    Ok(PreparedTrack {
        queries,
        model,
        opts,
    })
}

fn track(a: TrackArgs) -> Result<(), Failure> {
    let prepared = prepare_track(&a)?;
    let mut source = crate::session::open_source(&a)?;
    let progress = !a.no_progress && (a.progress || std::io::stderr().is_terminal());
    let mut tracker = prepared.model.tracker(prepared.opts);
    let summary = crate::session::track_stream(
        &mut *tracker,
        &mut *source,
        prepared.queries,
        &crate::session::SessionOptions::from_args(&a, progress),
        || -> Result<Box<dyn Write>, Failure> {
            Ok(match &a.output {
                Some(p) => Box::new(
                    std::fs::File::create(p)
                        .map_err(|e| Failure::Input(format!("output {}: {e}", p.display())))?,
                ),
                None => Box::new(std::io::stdout().lock()),
            })
        },
    )?;
    let secs = summary.seconds;
    eprintln!(
        "trackon: {} frames, {} queries, {:.2} s ({:.2} frames/s)",
        summary.frames,
        summary.queries,
        secs,
        summary.frames as f64 / secs.max(1e-9)
    );
    Ok(())
}

fn inspect(a: InspectArgs) -> Result<(), Failure> {
    let json = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| Failure::Input(format!("config {}: {e}", p.display())))?;
            Some(
                serde_json::from_str::<serde_json::Value>(&text)
                    .map_err(|e| Failure::Input(format!("config {}: {e}", p.display())))?,
            )
        }
        None => None,
    };
    let ckpt = load_checkpoint(&a.file).map_err(Failure::Input)?;
    if trackon_model::trackon2::is_trackon2(&ckpt.weights) {
        return inspect_trackon2(&a, &ckpt.weights, json.as_ref());
    }
    let config = ModelConfig::resolve(ckpt.args.as_ref(), Some(&ckpt.weights), json.as_ref())
        .map_err(|e| Failure::Input(format!("{}: {e}", a.file.display())))?;
    let summary = summarize(&ckpt.weights);
    let validation = layout::validate(&config, &ckpt.weights);
    let mut out = std::io::stdout().lock();
    let w =
        |out: &mut dyn Write, s: String| writeln!(out, "{s}").map_err(|e| io_fail(e, "writing"));
    if a.json {
        let v = serde_json::json!({
            "file": a.file.display().to_string(),
            "config": config.to_json(),
            "args": ckpt.args.clone().map(serde_json::Value::Object),
            "summary": summary.to_json(),
            "valid": validation.is_ok(),
            "problems": validation.as_ref().err().map(|e| e.to_string()),
        });
        w(
            &mut out,
            serde_json::to_string_pretty(&v).unwrap_or_default(),
        )?;
    } else {
        w(&mut out, format!("file: {}", a.file.display()))?;
        w(
            &mut out,
            format!(
                "configuration:\n{}",
                serde_json::to_string_pretty(&config.to_json()).unwrap_or_default()
            ),
        )?;
        w(&mut out, format!("parameters: {summary}"))?;
        match &validation {
            Ok(()) => w(
                &mut out,
                "layout: every tensor present with the expected shape".to_string(),
            )?,
            Err(e) => w(&mut out, format!("layout: {e}"))?,
        }
    }
    validation.map_err(|e| {
        Failure::Input(format!(
            "{}: {} missing, {} unexpected, {} mis-shaped tensors",
            a.file.display(),
            e.missing.len(),
            e.unexpected.len(),
            e.mis_shaped.len()
        ))
    })
}

/// `inspect` of a Track-On2 / Track-On-R checkpoint: its configuration
/// (sizes from the shapes, the official defaults, `--config` on top), the
/// parameter summary and whether it holds the DINOv3 weights.
fn inspect_trackon2(
    a: &InspectArgs,
    w: &trackon_model::Weights,
    json: Option<&serde_json::Value>,
) -> Result<(), Failure> {
    use trackon_model::trackon2::{DINOV3_FOLDER, Dinov3Config, TrackOn2Config};
    let prefix = "backbone.vit_encoder.dinov3";
    let has_vit = w.contains(&format!("{prefix}.embeddings.patch_embeddings.weight"));
    let vit = if has_vit {
        Dinov3Config::infer(w, prefix).map_err(Failure::Input)?
    } else {
        Dinov3Config::default()
    };
    let mut cfg = TrackOn2Config::from_weights(w, vit)
        .map_err(|e| Failure::Input(format!("{}: {e}", a.file.display())))?;
    if let Some(v) = json {
        cfg.apply_json(v).map_err(Failure::Input)?;
    }
    let summary = summarize(w);
    let config = serde_json::json!({
        "method": "trackon2",
        "input_size": [cfg.input_size.0, cfg.input_size.1],
        "D": cfg.d,
        "M": cfg.m,
        "M_i": cfg.m_i,
        "K": cfg.k,
        "decoder_layer_num": cfg.decoder_layers,
        "predicton_head_layer_num": cfg.head_layers,
        "rerank_layer_num": cfg.rerank_layers,
        "vit_upsample_factor": cfg.vit_upsample_factor,
        "delta_v": cfg.delta_v,
        "support_grid": cfg.support_grid,
        "adapter_dim": cfg.adapter_dim,
        "deform_heads": cfg.deform_heads,
        "dinov3_included": has_vit,
    });
    let vit_note = if has_vit {
        "DINOv3 weights: included".to_string()
    } else {
        format!("DINOv3 weights: not included (track needs --backbone-weights {DINOV3_FOLDER})")
    };
    let mut out = std::io::stdout().lock();
    let text = if a.json {
        serde_json::to_string_pretty(&serde_json::json!({
            "file": a.file.display().to_string(),
            "config": config,
            "summary": summary.to_json(),
        }))
        .unwrap_or_default()
    } else {
        format!(
            "file: {}\nmethod: Track-On2 / Track-On-R\nconfiguration:\n{}\nparameters: {summary}\n{vit_note}",
            a.file.display(),
            serde_json::to_string_pretty(&config).unwrap_or_default()
        )
    };
    writeln!(out, "{text}").map_err(|e| io_fail(e, "writing"))
}

fn convert(a: ConvertArgs) -> Result<(), Failure> {
    let ckpt = load_checkpoint(&a.input).map_err(Failure::Input)?;
    let store = match a.dtype {
        crate::args::StoreDtype::F32 => SafeStore::F32,
        crate::args::StoreDtype::F16 => SafeStore::F16,
    };
    let mut meta = std::collections::HashMap::new();
    meta.insert("format".to_string(), "trackon".to_string());
    if let Some(args) = &ckpt.args {
        meta.insert(
            "trackon.args".to_string(),
            serde_json::Value::Object(args.clone()).to_string(),
        );
    }
    write_file(&ckpt.weights, &a.output, store, Some(meta))
        .map_err(|e| Failure::Input(format!("writing {}: {e}", a.output.display())))?;
    eprintln!(
        "trackon: wrote {} tensors to {}",
        ckpt.weights.len(),
        a.output.display()
    );
    Ok(())
}
