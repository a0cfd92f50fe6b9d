//! Steady-state behaviour of `Tracker::step` on the tiny case
//! (`testdata/tiny`, in the repository): heap allocations per frame (a
//! counting global allocator; Track-On2 too, on seeded random weights
//! over the tiny frames), the multi-threaded paths against the
//! sequential one, that f16 storage really holds the weights in half
//! precision, and (with golden data) the accuracy of f32 and f16 storage
//! against the reference.
//!
//! The tests of this file share the process-wide allocation counter, so
//! they take a lock and run one at a time.

mod common;

use common::{have_golden, load, tiny};
use std::sync::{Arc, Mutex};
use trackon_kernels::Par;
use trackon_kernels::alloc_count::{
    CountingAlloc, live_bytes, tag_rayon_workers, tag_thread, tagged_allocations,
};
use trackon_model::Weights;
use trackon_model::engine::{
    AnyModel, FrameResult, Model, ModelDims, TrackedPoint, Tracker, TrackerOptions,
};
use trackon_model::layers::{Precision, with_weight_precision};
use trackon_model::trackon2;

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

/// Six queries inside the 160×120 tiny frames, starting at frames 0, 0, 0,
/// 2, 3 and 5 as the golden case's do (any in-frame queries serve the
/// allocation and thread tests; the accuracy test uses the golden ones).
const QUERIES: [[f32; 3]; 6] = [
    [0.0, 80.0, 60.0],
    [0.0, 20.5, 30.0],
    [0.0, 150.0, 100.0],
    [2.0, 40.0, 90.0],
    [3.0, 100.0, 20.0],
    [5.0, 60.0, 110.0],
];

/// The tiny frames of `testdata/tiny/frames` as RGB bytes, and `(w, h)`.
fn tiny_frames() -> (Vec<Vec<u8>>, (usize, usize)) {
    let mut wh = (0, 0);
    let frames = (0..10)
        .map(|t| {
            let img = image::open(tiny(&format!("frames/{t:06}.png")))
                .expect("tiny frame")
                .to_rgb8();
            wh = (img.width() as usize, img.height() as usize);
            img.into_raw()
        })
        .collect();
    (frames, wh)
}

/// The tiny model (the repository's `checkpoint.pt`) stored in `precision`.
fn tiny_model(precision: Precision) -> Model {
    let w = Weights::from_file(&tiny("checkpoint.pt")).expect("weights");
    let cfg = std::fs::read_to_string(tiny("config.json")).expect("config");
    let dims = ModelDims::from_config_json(&cfg).expect("dims");
    with_weight_precision(precision, || Model::new(&w, dims)).expect("model")
}

fn tiny_case(precision: Precision, queries: Vec<[f32; 3]>) -> Tiny {
    let (frames, wh) = tiny_frames();
    Tiny {
        model: tiny_model(precision),
        frames,
        wh,
        queries,
    }
}

/// The golden user queries (`tiny/inputs.safetensors`), `(t, x, y)`.
fn golden_queries() -> Vec<[f32; 3]> {
    load("tiny/inputs.safetensors")["queries"]
        .data
        .chunks_exact(3)
        .map(|q| [q[0], q[1], q[2]])
        .collect()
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

/// Passes over the tiny video allowed for the pool to settle.
const SETTLE_PASSES_MAX: usize = 12;

/// Passes counted frame by frame once the pool has settled.
const COUNTED_PASSES: usize = 3;

/// Heap allocations per steady-state frame: one, the returned
/// `FrameResult`'s point vector, once the scratch pool holds the working
/// set (engine module docs), sequentially and with two threads. The tiny
/// video runs through one tracker again and again (from inside the rayon
/// pool, see below). First the pool must settle: within
/// [`SETTLE_PASSES_MAX`] passes, one whole pass allocates nothing but its
/// results. Then [`COUNTED_PASSES`] passes are counted frame by frame:
/// every frame allocates its result; a frame may allocate up to one buffer
/// more per thread, and over the counted frames there is at most one such
/// buffer per ten frames. A later miss is possible because shapes depend
/// on the data (the queries with a live memory vary from frame to frame,
/// and with them the chunk sizes) and, with threads, on how jobs
/// interleave: a job that sets a new maximum for one buffer size adds that
/// buffer to the pool once, and two threads' jobs can each do so in the
/// same frame (measured on the tiny video: 2 misses in 110 sequential
/// frames after the pool settled; 0–1 in 30 with two threads, and once, in
/// CI, two buffers of 9 and 8 KiB in one frame; every two-thread miss
/// traced, 2 in 960 frames, was the per-chunk output of the chunked
/// deformable attention, whose last chunk's size varies with the data).
/// Only the threads doing the
/// work are counted (the test thread and the rayon workers, tagged): the
/// test harness allocates on its own thread when it reports a test running
/// over 60 s, which a loaded machine reaches.
#[test]
fn steady_state_frames_allocate_only_their_result() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let t = tiny_case(Precision::F32, QUERIES.to_vec());
    for par in [Par::Seq, Par::Rayon(2)] {
        let mut tr = tracker(&t, par);
        assert_steady_allocations("Track-On", par, t.frames.len(), t.queries.len(), |i| {
            tr.step(&t.frames[i], t.wh.0, t.wh.1).expect("step")
        });
    }
}

/// The same for Track-On2 (seeded random weights of
/// `trackon2::layout::small_config_json`) over the tiny frames, through the
/// one tracker interface.
#[test]
fn trackon2_steady_state_frames_allocate_only_their_result() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let v = trackon2::layout::small_config_json();
    let model = trackon2::layout::random_model(Some(&v), 7, None).expect("model");
    let model = AnyModel::TrackOn2(Arc::new(model));
    let (frames, (fw, fh)) = tiny_frames();
    for par in [Par::Seq, Par::Rayon(2)] {
        let mut tr = model.tracker(TrackerOptions {
            par,
            ..TrackerOptions::default()
        });
        for q in QUERIES {
            tr.add_query(q[0] as usize, q[1], q[2]).expect("query");
        }
        assert_steady_allocations("Track-On2", par, frames.len(), QUERIES.len(), |i| {
            tr.step(&frames[i], fw, fh).expect("step")
        });
    }
}

/// Runs the video of `frames` frames through `step(i)` again and again on
/// `par` (inside its pool) and checks the allocations of the steady state
/// against the bounds of [`steady_state_frames_allocate_only_their_result`]
/// (`queries`: the length of each result's point vector).
fn assert_steady_allocations(
    name: &str,
    par: Par,
    frames: usize,
    queries: usize,
    mut step: impl FnMut(usize) -> FrameResult + Send,
) {
    let result_bytes = (queries * std::mem::size_of::<Option<TrackedPoint>>()) as u64;
    let n = frames as u64;
    // The loop runs inside the pool (as `Par::install` would put each
    // step): a step called from outside is one job on rayon's shared
    // injector queue, which allocates a block every 63 jobs.
    tag_thread();
    #[cfg(feature = "rayon")]
    tag_rayon_workers();
    let (settled, counts) = par.install(|| {
        let mut settled = None;
        for pass in 0..SETTLE_PASSES_MAX {
            let (a0, b0) = tagged_allocations();
            for i in 0..frames {
                drop(step(i));
            }
            let (a1, b1) = tagged_allocations();
            if (a1 - a0, b1 - b0) == (n, n * result_bytes) {
                settled = Some(pass);
                break;
            }
        }
        let mut counts = Vec::with_capacity(COUNTED_PASSES * frames);
        for _ in 0..COUNTED_PASSES {
            for i in 0..frames {
                let (a0, b0) = tagged_allocations();
                let r = step(i);
                let (a1, b1) = tagged_allocations();
                counts.push((a1 - a0, b1 - b0));
                drop(r);
            }
        }
        (settled, counts)
    });
    eprintln!(
        "{name}, {par:?}: pool settled in pass {settled:?}; allocations per frame after (count, bytes): {counts:?}"
    );
    assert!(
        settled.is_some(),
        "{name}, {par:?}: no pass of the tiny video allocated only its results in \
         {SETTLE_PASSES_MAX} passes (the scratch pool does not settle)"
    );
    // A frame: its result, then up to one new buffer per thread.
    let threads = par.threads() as u64;
    let frame_ok = |&(c, b): &(u64, u64)| {
        (c == 1 && b == result_bytes) || (c > 1 && c <= 1 + threads && b > result_bytes)
    };
    let extra_buffers: u64 = counts.iter().map(|&(c, _)| c.saturating_sub(1)).sum();
    assert!(
        counts.iter().all(frame_ok) && 10 * extra_buffers <= counts.len() as u64,
        "{name}, {par:?}: after the pool settled, a frame allocated more than its result \
         ({result_bytes} bytes) and one buffer per thread ({threads}), or the frames \
         allocated more than one buffer per ten frames beyond their results: {counts:?}"
    );
}

/// The chunked multi-threaded paths (memory attention, deformable heads,
/// correlation) give the sequential results.
#[test]
fn threads_match_sequential() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let t = tiny_case(Precision::F32, QUERIES.to_vec());
    let a = run(&t, Par::Seq);
    let b = run(&t, Par::Rayon(2));
    assert_eq!(a.len(), t.frames.len());
    assert_eq!(b.len(), a.len());
    let mut worst = 0.0f32;
    let mut compared = 0;
    for (fa, fb) in a.iter().zip(&b) {
        assert_eq!(fa.points.len(), t.queries.len());
        assert_eq!(fb.points.len(), fa.points.len());
        for (pa, pb) in fa.points.iter().zip(&fb.points) {
            match (pa, pb) {
                (Some(x), Some(y)) => {
                    for v in [x.x, x.y, y.x, y.y, x.vis_logit, y.vis_logit] {
                        assert!(v.is_finite(), "non-finite output {v}");
                    }
                    worst = worst.max((x.x - y.x).abs()).max((x.y - y.y).abs());
                    compared += 1;
                    assert_eq!(x.visible, y.visible, "visibility differs with threads");
                    assert!((x.vis_logit - y.vis_logit).abs() < 1e-3);
                }
                (None, None) => {}
                _ => panic!("started state differs with threads"),
            }
        }
    }
    // 6 queries started at 0, 0, 0, 2, 3, 5 over 10 frames.
    assert_eq!(compared, 3 * 10 + 8 + 7 + 5, "started points compared");
    assert!(worst < 1e-2, "threads move points by {worst} px");
}

/// f16 storage really stores half precision: the linear weights are the
/// bulk of the tiny model, so the heap an f16 model keeps must be well
/// under the f32 model's (a silent fall-back to f32 keeps the same), and
/// its outputs must differ from f32's (they would be bit-identical).
#[test]
fn f16_storage_holds_half_precision_weights() {
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let w = Weights::from_file(&tiny("checkpoint.pt")).expect("weights");
    let cfg = std::fs::read_to_string(tiny("config.json")).expect("config");
    let dims = ModelDims::from_config_json(&cfg).expect("dims");
    let kept = |p: Precision| {
        let before = live_bytes();
        let m = with_weight_precision(p, || Model::new(&w, dims.clone())).expect("model");
        let kept = live_bytes() - before;
        drop(m);
        kept
    };
    let (k32, k16) = (kept(Precision::F32), kept(Precision::F16));
    eprintln!("tiny model heap: f32 storage {k32} bytes, f16 storage {k16} bytes");
    assert!(k32 > 0 && k16 > 0);
    assert!(
        (k16 as f64) < 0.65 * k32 as f64,
        "f16 storage keeps {k16} bytes, f32 {k32}: weights not stored as f16"
    );
    let (frames, wh) = tiny_frames();
    let mk = |p| Tiny {
        model: tiny_model(p),
        frames: frames.clone(),
        wh,
        queries: QUERIES.to_vec(),
    };
    let (a, b) = (
        run(&mk(Precision::F32), Par::Seq),
        run(&mk(Precision::F16), Par::Seq),
    );
    let differs = a.iter().zip(&b).any(|(fa, fb)| {
        fa.points
            .iter()
            .zip(&fb.points)
            .any(|(pa, pb)| match (pa, pb) {
                (Some(x), Some(y)) => x.x != y.x || x.y != y.y || x.vis_logit != y.vis_logit,
                _ => false,
            })
    });
    assert!(differs, "f16 storage gives bit-identical results to f32");
}

/// f32 and f16 weight storage against the reference outputs (golden user
/// queries, every frame): prints the max, mean and median point error (raw
/// pixels) and the visibility flips, and asserts the figures the READMEs
/// state (`benches/README.md`, f16 weight storage).
#[test]
fn f16_weights_accuracy_on_tiny() {
    if !have_golden("tiny/outputs.safetensors") {
        return;
    }
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let out = load("tiny/outputs.safetensors");
    let gp = &out["points"];
    let gv = &out["visibility"];
    let nu = gp.shape[1];
    let queries = golden_queries();
    assert_eq!(queries.len(), nu);
    for (name, prec) in [("f32", Precision::F32), ("f16", Precision::F16)] {
        let t = tiny_case(prec, queries.clone());
        let r = run(&t, Par::Seq);
        assert_eq!(r.len(), gp.shape[0], "{name}: frames");
        let (mut worst, mut sum, mut flips) = (0.0f32, 0.0f64, 0usize);
        let mut errs = Vec::new();
        for (ti, fr) in r.iter().enumerate() {
            assert_eq!(fr.points.len(), nu, "{name}: points per frame");
            for (q, p) in fr.points.iter().enumerate() {
                let Some(p) = p else { continue };
                let i = ti * nu + q;
                let e =
                    ((p.x - gp.data[2 * i]).powi(2) + (p.y - gp.data[2 * i + 1]).powi(2)).sqrt();
                assert!(
                    e.is_finite(),
                    "{name}: frame {ti} query {q}: non-finite point {p:?}"
                );
                worst = worst.max(e);
                sum += e as f64;
                errs.push(e);
                if p.visible != (gv.data[i] > 0.5) {
                    flips += 1;
                }
            }
        }
        let total = errs.len();
        // 6 queries started at 0, 0, 0, 2, 3, 5 over 10 frames.
        assert_eq!(total, 50, "{name}: started points");
        errs.sort_by(|a, b| a.total_cmp(b));
        let (mean, median) = (sum / total as f64, errs[total / 2]);
        eprintln!(
            "{name} weights vs reference: point error max {worst:.3e} px, mean {mean:.4} px, median {median:.4} px; visibility flips {flips} of {total}"
        );
        match prec {
            // benches/README.md: "f32 storage, same test: max < 1e-4 px, 0 flips".
            Precision::F32 => assert!(
                worst < 1e-4 && flips == 0,
                "f32 must match the reference: max {worst:e} px, {flips} flips"
            ),
            // benches/README.md: median 0.067 px, mean 12.9 px, max 155 px,
            // 3 of 50 flips: bounds a little above the figures.
            Precision::F16 => assert!(
                median < 0.1 && mean < 15.0 && worst < 160.0 && flips <= 3,
                "f16 accuracy: median {median} px, mean {mean} px, max {worst} px, {flips} flips"
            ),
        }
    }
}
