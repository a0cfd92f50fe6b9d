//! `trackon bench`: steady-state speed, stage breakdown, operation count and
//! peak memory of the engine, on seeded random weights in the official
//! layout (or a real checkpoint) and synthetic frames.
//!
//! Protocol: build the model through [`AnyModel`] (the load peak is
//! reported apart, then the kernel's peak-RSS counter is reset), add
//! `--queries` user queries at frame 0 (plus the support grid), run frame 0
//! through [`PointTracker`], then — unless `--no-prefill` — fill every
//! memory slot of every query with random, unmasked, visible entries
//! ([`PointTracker::prefill_memory_for_benchmark`]: both memories of
//! Track-On, the point memory of Track-On2; zero-shot has none) so that
//! every memory-attention block runs at its full size `K` from the first
//! measured frame (with `--no-prefill`, give `--warmup` ≥ K+1 to get there
//! by tracking). Then `--warmup` frames, then `--frames` measured frames.
//!
//! `heap_allocations_per_frame` counts the allocations inside each measured
//! `step` (the `trackon` binary's global allocator counts; the returned
//! result is one of them, so the steady state shows 1 per frame; other
//! binaries calling [`bench()`] without the counting allocator see 0).

use crate::run::Failure;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use trackon_kernels::Par;
use trackon_kernels::alloc_count::allocations;
use trackon_model::config::ModelConfig;
use trackon_model::engine::{
    AnyModel, LoadOptions, Method, MethodChoice, Model, ModelDims, NUM_STAGES, PointTracker,
    STAGE_NAMES, Stage, TrackerOptions, random_weights,
};
use trackon_model::layers::{Precision, with_weight_precision};
use trackon_model::trackon2;
use trackon_model::zeroshot::random::random_vit_weights;
use trackon_model::zeroshot::{BackboneName, ZeroShotModel};

/// Options of `trackon bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Measured frames (after warm-up).
    #[arg(long, default_value_t = 5)]
    pub frames: usize,
    /// Warm-up frames after frame 0 (not measured).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// User queries (random positions, all starting at frame 0).
    #[arg(long, default_value_t = 5)]
    pub queries: usize,
    /// Side of the support grid (0 = none) [default: the configuration's, 20].
    #[arg(long, value_name = "G")]
    pub support_grid: Option<usize>,
    /// Memory slots K (both memories of Track-On; Track-On2's one point
    /// memory) [default: 48; Track-On2: 72; with --checkpoint: its
    /// configuration's, officially the same].
    #[arg(long, value_name = "K")]
    pub memory_size: Option<usize>,
    /// Worker threads.
    #[arg(long, value_name = "T", default_value_t = 2)]
    pub threads: usize,
    /// Real checkpoint instead of random weights (Track-On2 / Track-On-R
    /// with `--backbone-weights`).
    #[arg(long, value_name = "FILE")]
    pub checkpoint: Option<PathBuf>,
    /// Configuration JSON (golden `config.json` layout). Track-On2 with
    /// random weights: `args` (`input_size`, `D`, `M`, `M_i`, `K`, layer
    /// counts, `conv_inplane`, `deform_heads`, ...) and a `dinov3` section
    /// (a Hugging Face `config.json`) over the released configuration.
    #[arg(long, value_name = "FILE.json")]
    pub config: Option<PathBuf>,
    /// Weight storage precision: f32 (default, the parity reference) or f16.
    #[arg(long, value_name = "P", default_value = "f32", value_parser = parse_precision)]
    pub precision: Precision,
    /// Do not pre-fill the memories (reach the steady state by warm-up).
    #[arg(long)]
    pub no_prefill: bool,
    /// Raw frame size WxH [default: the model input size].
    #[arg(long, value_name = "WxH")]
    pub size: Option<String>,
    /// Seed of the weights, queries and frames.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Method, zero-shot backbone and feature grid. `--method zeroshot`
    /// without `--checkpoint` runs seeded random weights of the named
    /// backbone at its public size (S 384×12, B 768×12, L 1024×24, G
    /// 1536×40) [default backbone: dinov2_b_14]; `--method trackon2`
    /// without `--checkpoint` seeded random weights in the released
    /// checkpoint's layout with a random DINOv3 ViT-S/16+ (384×512, D = 256,
    /// memory 24 extended to 72).
    #[command(flatten)]
    pub method: crate::args::MethodArgs,
}

/// Memory slots of Track-On v1 when `--memory-size` is not given.
const V1_MEMORY: usize = 48;

/// The benchmarked model: the checkpoint's (through the one loader,
/// [`AnyModel::load`]), or seeded random weights of `method`.
fn build_model(a: &BenchArgs, method: MethodChoice) -> Result<AnyModel, Failure> {
    let mut opts = LoadOptions::new(a.checkpoint.clone().unwrap_or_default());
    opts.precision = a.precision;
    opts.config = a.config.clone();
    a.method.apply(&mut opts).map_err(Failure::Usage)?;
    if a.checkpoint.is_some() {
        // without --memory-size: the checkpoint configuration's (v1's
        // `val_memory_size`, 48 officially; Track-On2's `M_i`, 72)
        opts.memory_size = a.memory_size;
        let m = AnyModel::load(&opts).map_err(Failure::Input)?;
        crate::run::report_model(&m);
        return Ok(m);
    }
    if a.method.backbone_weights.is_some() {
        return Err(Failure::Usage(
            "--backbone-weights belongs with --checkpoint (a Track-On2 / Track-On-R checkpoint)"
                .into(),
        ));
    }
    match method {
        MethodChoice::Force(Method::ZeroShot) => {
            let name = match opts.backbone {
                Some(n) => n,
                None => BackboneName::parse("dinov2_b_14").map_err(Failure::Usage)?,
            };
            let mut w = random_vit_weights(&name, a.seed);
            with_weight_precision(a.precision, || {
                ZeroShotModel::new(&mut w, Some(name), opts.feature_size)
            })
            .map(|m| AnyModel::ZeroShot(Arc::new(m)))
            .map_err(Failure::Input)
        }
        MethodChoice::Force(Method::TrackOn2) => {
            let json = match &a.config {
                Some(p) => Some(read_json(p)?),
                None => None,
            };
            with_weight_precision(a.precision, || {
                trackon2::layout::random_model(json.as_ref(), a.seed, a.memory_size)
            })
            .map(|m| AnyModel::TrackOn2(Arc::new(m)))
            .map_err(Failure::Input)
        }
        _ => {
            let cfg = match &a.config {
                Some(p) => {
                    ModelConfig::from_json_file(p).map_err(|e| Failure::Input(e.to_string()))?
                }
                None => ModelConfig::default(),
            };
            let dims = ModelDims::from_config(&cfg)
                .map_err(|e| Failure::Input(e.to_string()))?
                .with_memory_size(a.memory_size.unwrap_or(V1_MEMORY));
            let w = random_weights(&cfg, a.seed);
            with_weight_precision(a.precision, || Model::new(&w, dims))
                .map(AnyModel::from)
                .map_err(|e| Failure::Input(e.to_string()))
        }
    }
}

/// A JSON file.
fn read_json(p: &std::path::Path) -> Result<serde_json::Value, Failure> {
    let text = std::fs::read_to_string(p)
        .map_err(|e| Failure::Input(format!("config {}: {e}", p.display())))?;
    serde_json::from_str(&text).map_err(|e| Failure::Input(format!("config {}: {e}", p.display())))
}

/// The stages a method reports (Track-On2 has no spatial memory and no
/// feature decoder; the others report all nine).
fn stages_of(method: Method) -> Vec<usize> {
    let skip: &[Stage] = match method {
        Method::TrackOn2 => &[Stage::SpatialMemoryRead, Stage::FeatureDecoder],
        _ => &[],
    };
    (0..NUM_STAGES)
        .filter(|&i| !skip.iter().any(|&s| s as usize == i))
        .collect()
}

/// `f32` / `f16`.
pub fn parse_precision(s: &str) -> Result<Precision, String> {
    match s.to_ascii_lowercase().as_str() {
        "f32" | "fp32" | "float32" => Ok(Precision::F32),
        "f16" | "fp16" | "half" | "float16" => Ok(Precision::F16),
        _ => Err(format!("unknown precision `{s}` (f32 or f16)")),
    }
}

/// `VmHWM` / `VmRSS` of this process in MiB (0 where /proc is missing).
fn proc_status_mib(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// CPU seconds (user + system, all threads) this process has used.
fn cpu_seconds() -> f64 {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            // fields 14 and 15 of stat (utime, stime) are 12 and 13 after ")"
            Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
        })
        .unwrap_or(0.0)
}

/// Resets the kernel's peak-RSS counter (`VmHWM`) to the current RSS.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A smooth synthetic RGB frame (a drifting pattern plus noise).
fn frame(w: usize, h: usize, t: usize, rng: &mut Lcg) -> Vec<u8> {
    let mut out = Vec::with_capacity(w * h * 3);
    let dx = 2.0 * t as f32;
    for y in 0..h {
        for x in 0..w {
            let (fx, fy) = (x as f32 + dx, y as f32 + 0.5 * dx);
            let r = 128.0 + 100.0 * (fx * 0.05).sin() * (fy * 0.03).cos();
            let g = 128.0 + 100.0 * (fx * 0.021 + fy * 0.017).sin();
            let b = 128.0 + 100.0 * ((fx - fy) * 0.04).cos();
            for v in [r, g, b] {
                out.push((v + 20.0 * (rng.next() - 0.5)).clamp(0.0, 255.0) as u8);
            }
        }
    }
    out
}

/// The 1-minute load average (other work on the machine skews timings).
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_default()
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    if s.is_empty() {
        0.0
    } else if s.len() % 2 == 1 {
        s[s.len() / 2]
    } else {
        0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2])
    }
}

/// Runs the benchmark.
pub fn bench(a: BenchArgs) -> Result<(), Failure> {
    if a.threads == 0 {
        return Err(Failure::Usage("--threads needs T ≥ 1".into()));
    }
    if a.memory_size == Some(0) {
        return Err(Failure::Usage("--memory-size needs K ≥ 1".into()));
    }
    if a.frames == 0 {
        return Err(Failure::Usage("--frames needs F ≥ 1".into()));
    }
    crate::run::setup_threads(Some(a.threads))?;
    let par = Par::Rayon(a.threads);

    let choice = a.method.check().map_err(Failure::Usage)?;
    if choice == MethodChoice::Force(Method::TrackOn2)
        && (a.method.backbone.0.is_some() || a.method.feature_size.is_some())
    {
        return Err(Failure::Usage(
            "--backbone and --feature-size belong to --method zeroshot".into(),
        ));
    }
    let t_load = Instant::now();
    let model = build_model(&a, choice)?;
    let method = model.method();
    let load_seconds = t_load.elapsed().as_secs_f64();
    let load_peak = proc_status_mib("VmHWM:");
    reset_peak_rss();
    let rss_model = proc_status_mib("VmRSS:");

    let (hin, win) = match &model {
        AnyModel::TrackOn(m) => m.dims.input_hw(),
        AnyModel::ZeroShot(m) => m.input_hw(),
        AnyModel::TrackOn2(m) => m.cfg.input_size,
        _ => return Err(Failure::Usage(format!("bench: method {method}"))),
    };
    // zero-shot has no memory: the v1 default is reported, as before
    let memory_size = model
        .defaults()
        .memory_size
        .unwrap_or(a.memory_size.unwrap_or(V1_MEMORY));
    let (w, h) = match &a.size {
        Some(s) => {
            let (x, y) = s
                .split_once(['x', 'X'])
                .ok_or_else(|| Failure::Usage(format!("--size {s}: expected WxH")))?;
            let p = |v: &str| {
                v.parse::<usize>()
                    .map_err(|_| Failure::Usage(format!("--size {s}: expected WxH")))
            };
            (p(x)?, p(y)?)
        }
        None => (win, hin),
    };
    let opts = TrackerOptions {
        visibility_threshold: None,
        support_grid: a.support_grid,
        // The memory size was applied when the model was built.
        memory_size: None,
        par,
    };
    let mut rng = Lcg(a.seed ^ 0xB37C);
    let queries: Vec<(f32, f32)> = (0..a.queries)
        .map(|_| (rng.next() * w as f32, rng.next() * h as f32))
        .collect();
    let total_frames = 1 + a.warmup + a.frames;
    let frames: Vec<Vec<u8>> = (0..total_frames.min(4))
        .map(|t| frame(w, h, t, &mut rng))
        .collect();
    let fr = |t: usize| &frames[t % frames.len()];
    // Frame 0, then (methods with a memory) the pre-fill; every frame
    // through the common interface.
    let mut tracker: Box<dyn PointTracker> = model.tracker(opts);
    for &(x, y) in &queries {
        tracker
            .add_query(0, x, y)
            .map_err(|e| Failure::Input(e.to_string()))?;
    }
    tracker
        .step(fr(0), w, h)
        .map_err(|e| Failure::Input(e.to_string()))?;
    let first_frame = tracker.stage_times().total_seconds();
    if !a.no_prefill {
        tracker.prefill_memory_for_benchmark(a.seed);
    }
    let n_active = tracker.num_active();
    for t in 1..=a.warmup {
        tracker
            .step(fr(t), w, h)
            .map_err(|e| Failure::Input(e.to_string()))?;
    }
    let mut frame_s = Vec::with_capacity(a.frames);
    let mut cpu_s = Vec::with_capacity(a.frames);
    // Heap allocations inside each measured `step` (counted by the binary's
    // global allocator; the returned result is one of them).
    let mut allocs: Vec<u64> = Vec::with_capacity(a.frames);
    let shown = stages_of(method);
    let mut stage_s = [0.0f64; NUM_STAGES];
    let mut stage_f = [0u64; NUM_STAGES];
    // Measured frames run inside the rayon pool, as a library user's frame
    // loop would under `pool.install`: a step called from outside is one
    // job on rayon's shared injector queue, which allocates a block every
    // 63 jobs (the step itself does not).
    par.install(|| -> Result<(), Failure> {
        for t in 1 + a.warmup..total_frames {
            let (t0, c0) = (Instant::now(), cpu_seconds());
            let a0 = allocations().0;
            let result = tracker.step(fr(t), w, h);
            let a1 = allocations().0;
            result.map_err(|e| Failure::Input(e.to_string()))?;
            frame_s.push(t0.elapsed().as_secs_f64());
            allocs.push(a1 - a0);
            cpu_s.push(cpu_seconds() - c0);
            let st = tracker.stage_times();
            for i in 0..NUM_STAGES {
                stage_s[i] += st.seconds[i] / a.frames as f64;
                stage_f[i] += st.flops[i] / a.frames as u64;
            }
        }
        Ok(())
    })?;
    let med = median(&frame_s);
    let gflop: f64 = stage_f.iter().sum::<u64>() as f64 * 1e-9;
    let peak = proc_status_mib("VmHWM:");
    let precision = match a.precision {
        Precision::F32 => "f32",
        Precision::F16 => "f16",
    };

    if a.json {
        let stages: serde_json::Map<String, serde_json::Value> = shown
            .iter()
            .map(|&i| (STAGE_NAMES[i].to_string(), serde_json::json!(stage_s[i])))
            .collect();
        let stage_gflop: serde_json::Map<String, serde_json::Value> = shown
            .iter()
            .map(|&i| {
                (
                    STAGE_NAMES[i].to_string(),
                    serde_json::json!(stage_f[i] as f64 * 1e-9),
                )
            })
            .collect();
        let stage_rate: serde_json::Map<String, serde_json::Value> = shown
            .iter()
            .map(|&i| {
                let r = if stage_s[i] > 0.0 {
                    stage_f[i] as f64 * 1e-9 / stage_s[i]
                } else {
                    0.0
                };
                (STAGE_NAMES[i].to_string(), serde_json::json!(r))
            })
            .collect();
        let doc = serde_json::json!({
            "method": method.name(),
            "backbone": backbone_name(&model),
            "weights": if a.checkpoint.is_some() { "checkpoint" } else { "random" },
            "precision": precision,
            "threads": a.threads,
            "user_queries": a.queries,
            "active_queries": n_active,
            "memory_size": memory_size,
            "prefilled_memory": !a.no_prefill,
            "frame_size": [w, h],
            "warmup_frames": a.warmup,
            "measured_frames": a.frames,
            "median_frame_seconds": med,
            "mean_frame_seconds": frame_s.iter().sum::<f64>() / frame_s.len() as f64,
            "frame_seconds": frame_s,
            "median_frame_cpu_seconds": median(&cpu_s),
            "load_average": load_average(),
            "first_frame_seconds": first_frame,
            "stages": stages,
            "stage_gflop": stage_gflop,
            "stage_gflop_per_second": stage_rate,
            "gflop_per_frame": gflop,
            "gflop_per_second": gflop / med,
            "peak_rss_mib": peak,
            "heap_allocations_per_frame": allocs,
            "model_rss_mib": rss_model,
            "load_peak_rss_mib": load_peak,
            "load_seconds": load_seconds,
        });
        println!("{doc}");
    } else {
        if let Some(m) = model.as_zeroshot() {
            println!(
                "trackon bench: method zeroshot, backbone {}, feature grid {}x{} (input {win}x{hin})",
                m.spec.describe(),
                m.grid.w,
                m.grid.h
            );
        }
        if let Some(m) = model.as_trackon2() {
            let c = &m.cfg;
            let (vh, vw) = c.vit_input_hw();
            println!(
                "trackon bench: method trackon2, {}, D = {}, input {win}x{hin} (ViT {vw}x{vh}), memory {} extended to {}",
                backbone_name(&model).unwrap_or_default(),
                c.d,
                c.m,
                m.head.memory
            );
        }
        println!(
            "trackon bench: {} weights ({precision}), {} user + {} active queries, K = {}, {} thread(s), {}x{} frames, memory {}",
            if a.checkpoint.is_some() {
                "checkpoint"
            } else {
                "random"
            },
            a.queries,
            n_active,
            memory_size,
            a.threads,
            w,
            h,
            if a.no_prefill {
                "by warm-up"
            } else {
                "pre-filled"
            }
        );
        println!(
            "{:<22} {:>10} {:>10} {:>10}",
            "stage", "s/frame", "GFLOP", "GFLOP/s"
        );
        for &i in &shown {
            let g = stage_f[i] as f64 * 1e-9;
            let r = if stage_s[i] > 0.0 {
                g / stage_s[i]
            } else {
                0.0
            };
            println!(
                "{:<22} {:>10.3} {:>10.2} {:>10.1}",
                STAGE_NAMES[i], stage_s[i], g, r
            );
        }
        println!(
            "{:<22} {:>10.3} {:>10.2} {:>10.1}",
            "frame (median)",
            med,
            gflop,
            gflop / med
        );
        println!(
            "CPU {:.3} s/frame (all threads); load average {}",
            median(&cpu_s),
            load_average()
        );
        println!(
            "peak RSS {peak:.0} MiB steady state (model {rss_model:.0} MiB; {load_peak:.0} MiB while loading, {load_seconds:.1} s)"
        );
        println!("heap allocations per measured frame: {allocs:?}");
    }
    Ok(())
}

/// The backbone named in reports: the zero-shot family, Track-On2's DINOv3
/// size (Track-On v1: none, its ViT-S/14 is fixed).
fn backbone_name(model: &AnyModel) -> Option<String> {
    if let Some(m) = model.as_zeroshot() {
        return Some(m.spec.name.clone());
    }
    model.as_trackon2().map(|m| {
        let v = &m.cfg.dinov3;
        format!(
            "dinov3_vit C={} L={} heads={} p{} registers={}",
            v.hidden_size,
            v.num_hidden_layers,
            v.num_attention_heads,
            v.patch_size,
            v.num_register_tokens
        )
    })
}
