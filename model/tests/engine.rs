//! The whole online engine against the reference: every frame of the tiny
//! case through `Tracker::step`, stage tensors for frames 0, 1 and 9 and the
//! final points and visibility for all frames.

mod common;

use common::{G, assert_close, golden_dir, have_golden, load};
use std::collections::HashMap;
use trackon_model::Weights;
use trackon_model::engine::{FrameInternals, Model, ModelDims, Tracker, TrackerOptions};

/// A (frame, query) decision counts as stable when every margin up to that
/// frame exceeds these (golden README: "Decision margins").
const STABLE_C2: f32 = 1e-6;
/// Visibility margin |sigmoid(v) − τ| for stability.
const STABLE_VIS: f32 = 1e-5;
/// c1 16th–17th gap for stability (a top-k set flip).
const STABLE_C1: f32 = 1e-7;

struct Run {
    /// Internals of every frame.
    frames: Vec<FrameInternals>,
    /// User outputs per frame.
    results: Vec<trackon_model::engine::FrameResult>,
}

fn run_tiny() -> Run {
    run_tiny_with(true, trackon_kernels::Par::Seq)
}

/// The tiny case with the context ring's kept values on or off.
fn run_tiny_with(value_cache: bool, par: trackon_kernels::Par) -> Run {
    let dir = golden_dir().join("tiny");
    let w = Weights::from_safetensors_file(&dir.join("weights.safetensors")).expect("weights");
    let cfg = std::fs::read_to_string(dir.join("config.json")).expect("config");
    let dims = ModelDims::from_config_json(&cfg).expect("dims");
    let model = Model::new(&w, dims).expect("model");
    let inputs = load("tiny/inputs.safetensors");
    let video = &inputs["video"];
    let (t_len, h, wd) = (video.shape[0], video.shape[1], video.shape[2]);
    let mut tracker = Tracker::new(
        &model,
        TrackerOptions {
            par,
            ..TrackerOptions::default()
        },
    );
    assert!(tracker.set_value_cache(value_cache), "before any query");
    tracker.record_internals(true);
    for q in inputs["queries"].data.chunks_exact(3) {
        tracker.add_query(q[0] as usize, q[1], q[2]).expect("query");
    }
    let frame_bytes = h * wd * 3;
    let bytes: Vec<u8> = video.ints.iter().map(|&v| v as u8).collect();
    let mut frames = Vec::new();
    let mut results = Vec::new();
    for t in 0..t_len {
        let r = tracker
            .step(&bytes[t * frame_bytes..(t + 1) * frame_bytes], wd, h)
            .expect("step");
        frames.push(tracker.internals().expect("internals").clone());
        results.push(r);
    }
    Run { frames, results }
}

/// Rows of golden `(N, ...)` tensor `g` picked in `idx` order.
fn rows(g: &G, idx: &[usize]) -> Vec<f32> {
    let w = g.data.len() / g.shape[0];
    idx.iter()
        .flat_map(|&i| g.data[i * w..(i + 1) * w].iter().copied())
        .collect()
}

fn margins() -> HashMap<String, G> {
    load("tiny/internals.safetensors")
}

#[test]
fn engine_matches_reference_stage_by_stage_and_end_to_end() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let run = run_tiny();
    let g = margins();
    let out = load("tiny/outputs.safetensors");
    let n_all = g["q_init"].shape[0];
    let c2m = &g["margins.c2_top1_top2"];
    let c1m = &g["margins.c1_top16_top17"];
    let vism = &g["margins.vis_abs"];
    // Query q's decisions are stable over frames s0..=s1 when every margin
    // (argmax, visibility, top-k set) clears its bound in each: one
    // definition for every check below. A top-k set that flips (the tiny
    // case's smallest c1 gap, 8.2e-8, does on AVX2-only CPUs) changes the
    // re-ranked query and all that follows from it.
    let stable_over = |q: usize, s0: usize, s1: usize| {
        (s0..=s1).all(|s| {
            c2m.data[s * n_all + q] > STABLE_C2
                && vism.data[s * n_all + q] > STABLE_VIS
                && c1m.data[s * n_all + q] > STABLE_C1
        })
    };

    for &t in &[0usize, 1, 9] {
        let fi = &run.frames[t];
        let idx = &fi.golden_index;
        let pre = format!("f{t}.");
        // Frame-level tensors.
        assert_close(
            &format!("{pre}f_t"),
            &fi.f_t,
            &g[&format!("{pre}f_t")].data,
            1e-4,
        );
        assert_close(
            &format!("{pre}h_t"),
            &fi.h_t,
            &g[&format!("{pre}h_t")].data,
            1e-4,
        );
        // A query is "stable" at t if every decision up to t has margin.
        let stable: Vec<bool> = idx.iter().map(|&q| stable_over(q, 0, t)).collect();
        let sel: Vec<usize> = (0..idx.len()).filter(|&a| stable[a]).collect();
        let gsel: Vec<usize> = sel.iter().map(|&a| idx[a]).collect();
        let pick = |v: &[f32], width: usize| -> Vec<f32> {
            sel.iter()
                .flat_map(|&a| v[a * width..(a + 1) * width].iter().copied())
                .collect()
        };
        let d = fi.q_init.len() / idx.len();
        let p = fi.c1.len() / idx.len();
        assert!(
            sel.len() * 20 >= idx.len() * 19,
            "frame {t}: only {} of {} queries stable",
            sel.len(),
            idx.len()
        );
        assert_close(
            &format!("{pre}q_init"),
            &pick(&fi.q_init, d),
            &rows(&g["q_init"], &gsel),
            1e-4,
        );
        for (name, ours, width) in [
            ("q_init_t", &fi.q_init_t, d),
            ("qdec_out", &fi.qdec_out, d),
            ("q_proj1", &fi.q_proj1, d),
            ("c1", &fi.c1, p),
            ("rerank.q_t", &fi.q_rerank, d),
            ("c2", &fi.c2, p),
            ("q_aug", &fi.q_aug, d),
        ] {
            let key = format!("{pre}{name}");
            if std::env::var("TRACKON_DEBUG").is_ok() {
                let want = rows(&g[&key], &gsel);
                let got = pick(ours, width);
                for (r, (a, b)) in got
                    .chunks_exact(width)
                    .zip(want.chunks_exact(width))
                    .enumerate()
                {
                    let e = a
                        .iter()
                        .zip(b)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0f32, f32::max);
                    if e > 1e-4 {
                        let q = gsel[r];
                        eprintln!(
                            "{key} golden row {q}: err {e:.2e} c1gap {:.2e} c2 {:.2e} vis {:.2e}",
                            c1m.data[t * n_all + q],
                            c2m.data[t * n_all + q],
                            vism.data[t * n_all + q]
                        );
                    }
                }
            }
            assert_close(&key, &pick(ours, width), &rows(&g[&key], &gsel), 1e-4);
        }
        // Points in model pixels: 1e-3 px typical per the golden README.
        let pw = pick(&fi.p_head, 2);
        let pg = rows(&g[&format!("{pre}p_head")], &gsel);
        for (i, (a, b)) in pw.iter().zip(&pg).enumerate() {
            assert!((a - b).abs() < 2e-3, "{pre}p_head[{i}]: {a} vs {b}");
        }
        let vl = pick(&fi.vis_logit, 1);
        let vg = rows(&g[&format!("{pre}vis_logit")], &gsel);
        for (a, b) in vl.iter().zip(&vg) {
            assert!((a - b).abs() < 1e-3, "{pre}vis_logit: {a} vs {b}");
        }
        // Discrete decisions: argmax equal wherever the margin exceeds 1e-4.
        let am = &g[&format!("{pre}c2_argmax")];
        for (a, &q) in idx.iter().enumerate() {
            if c2m.data[t * n_all + q] > 1e-4 && stable[a] {
                assert_eq!(
                    fi.c2_argmax[a] as i64, am.ints[q],
                    "{pre}c2_argmax of query {q}"
                );
            }
        }
        // Top-k as sets where the 16th/17th gap is stable.
        let tk = &g[&format!("{pre}rerank.topk_idx")];
        let k = tk.shape[1];
        for (a, &q) in idx.iter().enumerate() {
            if c1m.data[t * n_all + q] > 1e-4 && stable[a] {
                let mut ours: Vec<i64> = fi.topk_idx[a * k..(a + 1) * k]
                    .iter()
                    .map(|&v| v as i64)
                    .collect();
                let mut want = tk.ints[q * k..(q + 1) * k].to_vec();
                ours.sort();
                want.sort();
                assert_eq!(ours, want, "{pre}topk set of query {q}");
            }
        }
    }

    // Memory contents after frames 0, 1 and 9 (newest slot last): each
    // unmasked slot holds what that frame wrote; flags follow start frames
    // and the visibility decisions.
    let m_slots = g["f0.mem.spatial"].shape[1];
    for &t in &[0usize, 1, 9] {
        let (ms, mc) = (
            &g[&format!("f{t}.mem.spatial")],
            &g[&format!("f{t}.mem.context")],
        );
        let (pm, po) = (
            &g[&format!("f{t}.mem.past_mask")],
            &g[&format!("f{t}.mem.past_occ")],
        );
        let d = ms.shape[2];
        for &q in &run.frames[t].golden_index {
            for j in 0..m_slots {
                let Some(s) = (t + 1 + j).checked_sub(m_slots) else {
                    assert_eq!(
                        pm.ints[q * m_slots + j],
                        1,
                        "f{t} query {q} slot {j}: empty slot not masked"
                    );
                    continue;
                };
                let fs = &run.frames[s];
                let Some(b) = fs.golden_index.iter().position(|&x| x == q) else {
                    assert_eq!(
                        pm.ints[q * m_slots + j],
                        1,
                        "f{t} query {q} slot {j}: before start but not masked"
                    );
                    continue;
                };
                assert_eq!(
                    pm.ints[q * m_slots + j],
                    0,
                    "f{t} query {q} slot {j}: started but masked"
                );
                if !stable_over(q, 0, s) {
                    continue;
                }
                let occ = trackon_kernels::activation::sigmoid(fs.vis_logit[b]) < 0.8;
                assert_eq!(
                    occ,
                    po.ints[q * m_slots + j] != 0,
                    "f{t} query {q} slot {j}: occlusion flag"
                );
                let at = (q * m_slots + j) * d;
                assert_close(
                    &format!("f{t}.mem.spatial[{q},{j}]"),
                    &fs.q_aug[b * d..(b + 1) * d],
                    &ms.data[at..at + d],
                    1e-4,
                );
                assert_close(
                    &format!("f{t}.mem.context[{q},{j}]"),
                    &fs.q_rerank[b * d..(b + 1) * d],
                    &mc.data[at..at + d],
                    1e-4,
                );
            }
        }
    }

    // Final user outputs for all frames: points within 0.01 raw px and
    // visibility equal for stable (frame, query) pairs; None before start.
    let pts = &out["points"];
    let vis = &out["visibility"];
    let queries = load("tiny/inputs.safetensors");
    let starts: Vec<usize> = queries["queries"]
        .data
        .chunks_exact(3)
        .map(|q| q[0] as usize)
        .collect();
    let nu = starts.len();
    let mut compared = 0;
    for (t, r) in run.results.iter().enumerate() {
        assert_eq!(r.frame, t);
        for (q, p) in r.points.iter().enumerate() {
            if t < starts[q] {
                assert!(
                    p.is_none(),
                    "query {q} reported before its start at frame {t}"
                );
                continue;
            }
            let p = p.expect("started query has a point");
            if !stable_over(q, starts[q], t) {
                continue;
            }
            let (gx, gy) = (pts.data[(t * nu + q) * 2], pts.data[(t * nu + q) * 2 + 1]);
            assert!(
                (p.x - gx).abs() < 0.01 && (p.y - gy).abs() < 0.01,
                "frame {t} query {q}: ({}, {}) vs ({gx}, {gy})",
                p.x,
                p.y
            );
            assert_eq!(
                p.visible,
                vis.data[t * nu + q] != 0.0,
                "frame {t} query {q} visibility"
            );
            compared += 1;
        }
    }
    assert!(
        compared >= 45,
        "only {compared} stable user (frame, query) pairs compared"
    );

    // Every started query (support grid included) in every frame, model
    // pixels, against the reference's `all.points_model` / `all.visibility`.
    let all_p = &out["all.points_model"];
    let all_v = &out["all.visibility"];
    let am = &out["all.patch_index"];
    let mut checked = 0;
    for (t, fi) in run.frames.iter().enumerate() {
        for (a, &q) in fi.golden_index.iter().enumerate() {
            if !stable_over(q, 0, t) {
                continue;
            }
            let at = t * n_all + q;
            assert_eq!(
                fi.c2_argmax[a] as i64, am.ints[at],
                "frame {t} query {q}: argmax patch"
            );
            for c in 0..2 {
                let (ours, want) = (fi.p_head[2 * a + c], all_p.data[2 * at + c]);
                assert!(
                    (ours - want).abs() < 2e-3,
                    "frame {t} query {q}: point {ours} vs {want}"
                );
            }
            let vis = trackon_kernels::activation::sigmoid(fi.vis_logit[a]) > 0.8;
            assert_eq!(
                vis,
                all_v.data[at] != 0.0,
                "frame {t} query {q}: visibility"
            );
            checked += 1;
        }
    }
    assert!(
        checked * 20 >= 406 * 10 * 19,
        "only {checked} (frame, query) pairs stable"
    );
}

/// The context ring's kept value projections
/// (`trackon_model::layers::value_ring`) change no bit of any internal or
/// output, with queries that start late, on one and two threads.
#[test]
fn kept_memory_values_change_no_bit() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    for par in [trackon_kernels::Par::Seq, trackon_kernels::Par::Rayon(2)] {
        let (on, off) = (run_tiny_with(true, par), run_tiny_with(false, par));
        assert!(on.frames.len() > 2, "several frames");
        for (t, (a, b)) in on.frames.iter().zip(&off.frames).enumerate() {
            // Debug prints every f32 exactly (shortest round trip, −0 and
            // NaN apart), so equal strings are equal bits
            assert!(
                format!("{a:?}") == format!("{b:?}"),
                "frame {t} ({par:?}): internals differ"
            );
        }
        assert_eq!(on.results, off.results, "{par:?}: outputs");
    }
}

/// `TrackerOptions::memory_size` gives what a model built with that memory
/// size gives (bit for bit), and it takes effect: one tiny model serves a
/// tracker of 9 slots as a 9-slot model does, unlike its own 6.
#[test]
fn tracker_memory_size_option_equals_a_model_built_with_it() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let dir = golden_dir().join("tiny");
    let w = Weights::from_safetensors_file(&dir.join("weights.safetensors")).expect("weights");
    let cfg = std::fs::read_to_string(dir.join("config.json")).expect("config");
    let dims = ModelDims::from_config_json(&cfg).expect("dims");
    assert_eq!(dims.decoder.context_memory, 6, "tiny config memory size");
    let model6 = Model::new(&w, dims.clone()).expect("model");
    let model9 = Model::new(&w, dims.with_memory_size(9)).expect("model");
    let inputs = load("tiny/inputs.safetensors");
    let video = &inputs["video"];
    let (t_len, h, wd) = (video.shape[0], video.shape[1], video.shape[2]);
    let bytes: Vec<u8> = video.ints.iter().map(|&v| v as u8).collect();
    let run = |model: &Model, k: Option<usize>| {
        let mut tr = Tracker::new(
            model,
            TrackerOptions {
                memory_size: k.and_then(std::num::NonZeroUsize::new),
                ..TrackerOptions::default()
            },
        );
        for q in inputs["queries"].data.chunks_exact(3) {
            tr.add_query(q[0] as usize, q[1], q[2]).expect("query");
        }
        let fb = h * wd * 3;
        (0..t_len)
            .map(|t| tr.step(&bytes[t * fb..(t + 1) * fb], wd, h).expect("step"))
            .collect::<Vec<_>>()
    };
    let by_option = run(&model6, Some(9));
    let by_model = run(&model9, None);
    let own = run(&model6, None);
    assert_eq!(
        by_option, by_model,
        "memory_size option vs model built with it"
    );
    assert_ne!(by_option, own, "a 9-slot memory changes the tiny results");
}
