//! Steady-state behaviour of `Tracker::step` on the golden tiny case:
//! heap allocations per frame (a counting global allocator), the
//! multi-threaded paths against the sequential one, and the accuracy of
//! f16 weight storage against the reference.
//!
//! The tests of this file share the process-wide allocation counter, so
//! they take a lock and run one at a time.

mod common;

use common::{golden_dir, load};
use std::sync::Mutex;
use trackon_kernels::Par;
use trackon_kernels::alloc_count::{CountingAlloc, allocations};
use trackon_model::Weights;
use trackon_model::engine::{FrameResult, Model, ModelDims, TrackedPoint, Tracker, TrackerOptions};
use trackon_model::layers::{Precision, with_weight_precision};

/// The kernels' counting wrapper of the system allocator (no `unsafe`
/// outside the kernels crate).
#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

static LOCK: Mutex<()> = Mutex::new(());

struct Tiny {
    model: Model,
    frames: Vec<Vec<u8>>,
    wh: (usize, usize),
    queries: Vec<[f32; 3]>,
}

fn tiny(precision: Precision) -> Tiny {
    let dir = golden_dir().join("tiny");
    let w = Weights::from_safetensors_file(&dir.join("weights.safetensors")).expect("weights");
    let cfg = std::fs::read_to_string(dir.join("config.json")).expect("config");
    let dims = ModelDims::from_config_json(&cfg).expect("dims");
    let model = with_weight_precision(precision, || Model::new(&w, dims)).expect("model");
    let inputs = load("tiny/inputs.safetensors");
    let video = &inputs["video"];
    let (t_len, h, wd) = (video.shape[0], video.shape[1], video.shape[2]);
    let bytes: Vec<u8> = video.ints.iter().map(|&v| v as u8).collect();
    let fb = h * wd * 3;
    Tiny {
        model,
        frames: (0..t_len)
            .map(|t| bytes[t * fb..(t + 1) * fb].to_vec())
            .collect(),
        wh: (wd, h),
        queries: inputs["queries"]
            .data
            .chunks_exact(3)
            .map(|q| [q[0], q[1], q[2]])
            .collect(),
    }
}

/// A tracker over the tiny model with the golden queries added.
fn tracker(t: &Tiny, par: Par) -> Tracker<'_> {
    let mut tr = Tracker::new(
        &t.model,
        TrackerOptions {
            par,
            ..TrackerOptions::default()
        },
    );
    for q in &t.queries {
        tr.add_query(q[0] as usize, q[1], q[2]).expect("query");
    }
    tr
}

fn run(t: &Tiny, par: Par) -> Vec<FrameResult> {
    let mut tr = tracker(t, par);
    t.frames
        .iter()
        .map(|f| tr.step(f, t.wh.0, t.wh.1).expect("step"))
        .collect()
}

/// Heap allocations per steady-state frame: exactly one, the returned
/// `FrameResult`'s point vector, once the scratch pool holds the working
/// set (engine module docs) — sequentially, and with two threads (where one
/// late pool miss in the ten counted frames is tolerated). The tiny video
/// runs through one tracker again and again: the first pass starts every
/// query and fills both memories and the pool, further passes settle the
/// pool, the last is counted (from inside the rayon pool, see below).
#[test]
fn steady_state_frames_allocate_only_their_result() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let t = tiny(Precision::F32);
    for par in [Par::Seq, Par::Rayon(2)] {
        let mut tr = tracker(&t, par);
        // The loop runs inside the pool (as `Par::install` would put each
        // step): a step called from outside is one job on rayon's shared
        // injector queue, which allocates a block every 63 jobs.
        let counts = par.install(|| {
            let warm = if par == Par::Seq { 2 } else { 4 };
            for _ in 0..warm {
                for f in &t.frames {
                    tr.step(f, t.wh.0, t.wh.1).expect("step");
                }
            }
            let mut counts = Vec::with_capacity(t.frames.len());
            for f in &t.frames {
                let (a0, b0) = allocations();
                let r = tr.step(f, t.wh.0, t.wh.1).expect("step");
                let (a1, b1) = allocations();
                counts.push((a1 - a0, b1 - b0));
                drop(r);
            }
            counts
        });
        eprintln!("{par:?}: steady-state allocations per frame (count, bytes): {counts:?}");
        let result_bytes = (t.queries.len() * std::mem::size_of::<Option<TrackedPoint>>()) as u64;
        let exact = counts.iter().filter(|&&c| c == (1, result_bytes)).count();
        // Sequential: every frame exactly. Two threads: a rare pool miss is
        // possible when an interleaving sets a new concurrent maximum of
        // one buffer size (then the pool keeps it); at most one frame of
        // ten may show it (measured: 1 small buffer in 68 frames).
        let allowed = if par == Par::Seq { 0 } else { 1 };
        assert!(
            counts.len() - exact <= allowed && counts.iter().all(|&(c, _)| c >= 1),
            "{par:?}: a steady-state frame allocates more than its result \
             ({result_bytes} bytes): {counts:?}"
        );
    }
}

/// The chunked multi-threaded paths (memory attention, deformable heads,
/// correlation) give the sequential results.
#[test]
fn threads_match_sequential() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let t = tiny(Precision::F32);
    let a = run(&t, Par::Seq);
    let b = run(&t, Par::Rayon(2));
    let mut worst = 0.0f32;
    for (fa, fb) in a.iter().zip(&b) {
        for (pa, pb) in fa.points.iter().zip(&fb.points) {
            match (pa, pb) {
                (Some(x), Some(y)) => {
                    worst = worst.max((x.x - y.x).abs()).max((x.y - y.y).abs());
                    assert_eq!(x.visible, y.visible, "visibility differs with threads");
                    assert!((x.vis_logit - y.vis_logit).abs() < 1e-3);
                }
                (None, None) => {}
                _ => panic!("started state differs with threads"),
            }
        }
    }
    assert!(worst < 1e-2, "threads move points by {worst} px");
}

/// f16 weight storage against the reference outputs: prints the max point
/// error (raw pixels) and the visibility flips over all frames and user
/// queries; asserts only loose bounds (the figures are documented).
#[test]
fn f16_weights_accuracy_on_tiny() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let out = load("tiny/outputs.safetensors");
    let gp = &out["points"];
    let gv = &out["visibility"];
    let nu = gp.shape[1];
    for (name, prec) in [("f32", Precision::F32), ("f16", Precision::F16)] {
        let t = tiny(prec);
        let r = run(&t, Par::Seq);
        let (mut worst, mut sum, mut cnt, mut flips, mut total) =
            (0.0f32, 0.0f64, 0usize, 0usize, 0usize);
        let mut errs = Vec::new();
        for (ti, fr) in r.iter().enumerate() {
            for (q, p) in fr.points.iter().enumerate() {
                let Some(p) = p else { continue };
                let i = ti * nu + q;
                let e =
                    ((p.x - gp.data[2 * i]).powi(2) + (p.y - gp.data[2 * i + 1]).powi(2)).sqrt();
                worst = worst.max(e);
                sum += e as f64;
                cnt += 1;
                errs.push(e);
                total += 1;
                if p.visible != (gv.data[i] > 0.5) {
                    flips += 1;
                }
            }
        }
        errs.sort_by(|a, b| a.total_cmp(b));
        eprintln!(
            "{name} weights vs reference: point error max {worst:.4} px, mean {:.4} px, median {:.4} px; visibility flips {flips} of {total}",
            sum / cnt.max(1) as f64,
            errs.get(errs.len() / 2).copied().unwrap_or(0.0)
        );
        assert!(worst.is_finite());
        if prec == Precision::F32 {
            assert!(worst < 2e-2 && flips == 0, "f32 must match the reference");
        }
    }
}
