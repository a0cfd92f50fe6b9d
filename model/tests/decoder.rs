//! Parity of the query-side stages (feature decoder, query initialisation
//! and support grid, spatial-memory read, query decoder) against the
//! golden tiny case.

mod common;

use common::{G, assert_close, golden_dir, have_golden, load, tiny};
use std::collections::HashMap;
use trackon_kernels::Par;
use trackon_model::Weights;
use trackon_model::engine::ModelDims;
use trackon_model::tracker::feature_decoder::FeatureDecoder;
use trackon_model::tracker::query_decoder::{DecoderDims, QueryDecoder};
use trackon_model::tracker::query_init::{QueryInit, model_queries, support_grid};
use trackon_model::tracker::spatial_read::SpatialRead;

fn dims() -> DecoderDims {
    let text = std::fs::read_to_string(tiny("config.json")).unwrap();
    ModelDims::from_config_json(&text)
        .map(|d| d.decoder)
        .unwrap()
}

fn weights() -> Weights {
    Weights::from_safetensors_file(&golden_dir().join("tiny/weights.safetensors")).unwrap()
}

/// Prints the max error relative to `want`'s max magnitude, then asserts.
fn check(name: &str, got: &[f32], want: &[f32], rel: f32) {
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (g, w)| a.max((g - w).abs()));
    println!(
        "{name}: max abs err {err:.3e}, relative {:.3e} (tolerance {rel:e})",
        err / maxmag.max(1e-30)
    );
    assert_close(name, got, want, rel);
}

/// Rows `rows` of a `(n, w)` tensor.
fn rows<T: Copy>(x: &[T], w: usize, rows: &[usize]) -> Vec<T> {
    rows.iter()
        .flat_map(|&i| x[i * w..(i + 1) * w].iter().copied())
        .collect()
}

/// Indices of the queries started by frame `t` (start frame ≤ t).
fn started(out: &HashMap<String, G>, t: usize) -> Vec<usize> {
    let q = &out["all.queries_model"].data;
    (0..q.len() / 3).filter(|&i| q[3 * i] <= t as f32).collect()
}

fn bools(g: &G) -> Vec<bool> {
    g.ints.iter().map(|&b| b != 0).collect()
}

#[test]
fn config_dims_are_read() {
    let d = dims();
    assert_eq!((d.dim, d.heads, d.layers), (64, 8, 3));
    assert_eq!(
        (d.memory_train, d.context_memory, d.spatial_memory),
        (4, 6, 6)
    );
    assert_eq!((d.h_prime(), d.w_prime(), d.p()), (24, 32, 768));
    assert!(DecoderDims::official(48).validate().is_ok());
}

#[test]
fn feature_decoder_matches_golden() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let d = dims();
    let fd = FeatureDecoder::new(&weights(), &d).unwrap();
    let g = load("tiny/internals.safetensors");
    for t in [0, 1, 9] {
        let h = fd.forward(&g[&format!("f{t}.f_t")].data, d.p(), Par::Seq);
        check(
            &format!("f{t}.h_t"),
            &h,
            &g[&format!("f{t}.h_t")].data,
            1e-4,
        );
    }
}

#[test]
fn support_grid_and_scaled_queries_match_golden() {
    if !have_golden("tiny/outputs.safetensors") {
        return;
    }
    let d = dims();
    let inputs = load("tiny/inputs.safetensors");
    let out = load("tiny/outputs.safetensors");
    let video = &inputs["video"].shape;
    let raw_hw = (video[1], video[2]);
    let got = model_queries(&inputs["queries"].data, raw_hw, d.input_hw, 20);
    let want = &out["all.queries_model"].data;
    assert_eq!(got.len(), want.len());
    let max_ulp = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs())
        .max()
        .unwrap();
    println!("all.queries_model: max ulp difference {max_ulp}");
    let bad: Vec<(usize, f32, f32)> = (0..got.len())
        .filter(|&i| got[i] != want[i])
        .map(|i| (i, got[i], want[i]))
        .collect();
    assert!(
        bad.is_empty(),
        "queries_model differs at (index, got, want): {bad:?}"
    );
    assert_eq!(support_grid(1, d.input_hw), vec![64.0, 48.0]);
}

#[test]
fn q_init_matches_golden_for_frame0_starters() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let d = dims();
    let g = load("tiny/internals.safetensors");
    let out = load("tiny/outputs.safetensors");
    let q = &out["all.queries_model"].data;
    let idx: Vec<usize> = (0..q.len() / 3).filter(|&i| q[3 * i] == 0.0).collect();
    let points: Vec<f32> = idx
        .iter()
        .flat_map(|&i| [q[3 * i + 1], q[3 * i + 2]])
        .collect();
    let got = QueryInit::new(&d).sample(&g["f0.f_t"].data, &points);
    let want = rows(&g["q_init"].data, d.dim, &idx);
    check("q_init (frame-0 starters)", &got, &want, 1e-5);
}

#[test]
fn time_embeddings_extend_as_golden() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let d = dims();
    let w = weights();
    let g = load("tiny/internals.safetensors");
    let sr = SpatialRead::new(&w, &d).unwrap();
    check(
        "ext.sm_query_updater.time_embedding",
        sr.time_embedding(),
        &g["ext.sm_query_updater.time_embedding"].data,
        1e-6,
    );
    let qd = QueryDecoder::new(&w, &d).unwrap();
    check(
        "ext.query_decoder.time_embedding",
        qd.time_embedding(),
        &g["ext.query_decoder.time_embedding"].data,
        1e-6,
    );
}

#[test]
fn spatial_read_matches_golden() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let d = dims();
    let sr = SpatialRead::new(&weights(), &d).unwrap();
    let g = load("tiny/internals.safetensors");
    let out = load("tiny/outputs.safetensors");
    let dd = d.dim;
    let q_init = &g["q_init"].data;
    let m = g["f0.mem.spatial"].shape[1];

    // Frame 0: empty memory (zeros, all ignored) → q_init.
    let idx = started(&out, 0);
    let n = idx.len();
    let q0 = rows(q_init, dd, &idx);
    let got = sr.forward(
        &q0,
        n,
        &vec![0.0; n * m * dd],
        &vec![true; n * m],
        m,
        Par::Seq,
    );
    check(
        "f0.q_init_t",
        &got,
        &rows(&g["f0.q_init_t"].data, dd, &idx),
        1e-4,
    );

    // Frame 1: the spatial memory after frame 0.
    let idx = started(&out, 1);
    let n = idx.len();
    let q0 = rows(q_init, dd, &idx);
    let mem = rows(&g["f0.mem.spatial"].data, m * dd, &idx);
    let pm = rows(&bools(&g["f0.mem.past_mask"]), m, &idx);
    let po = rows(&bools(&g["f0.mem.past_occ"]), m, &idx);
    let ignore: Vec<bool> = pm.iter().zip(&po).map(|(a, b)| *a | *b).collect();
    let usable = (0..n)
        .filter(|&i| ignore[i * m..(i + 1) * m].iter().any(|&b| !b))
        .count();
    println!("f1 spatial read: {usable} of {n} queries read their memory");
    assert!(usable > 0, "test would not exercise the memory path");
    let got = sr.forward(&q0, n, &mem, &ignore, m, Par::Seq);
    check(
        "f1.q_init_t",
        &got,
        &rows(&g["f1.q_init_t"].data, dd, &idx),
        1e-4,
    );
}

#[test]
fn query_decoder_matches_golden() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let d = dims();
    let qd = QueryDecoder::new(&weights(), &d).unwrap();
    let g = load("tiny/internals.safetensors");
    let out = load("tiny/outputs.safetensors");
    let (dd, p) = (d.dim, d.p());
    let m = g["f0.mem.context"].shape[1];

    // Frame 0: empty context memory.
    let idx = started(&out, 0);
    let n = idx.len();
    let q = rows(&g["f0.q_init_t"].data, dd, &idx);
    let r = qd.forward(
        &q,
        n,
        &g["f0.f_t"].data,
        p,
        &vec![0.0; n * m * dd],
        &vec![true; n * m],
        m,
        None,
        Par::Seq,
    );
    check(
        "f0.qdec_out",
        &r.decoded,
        &rows(&g["f0.qdec_out"].data, dd, &idx),
        1e-4,
    );
    check(
        "f0.q_proj1",
        &r.projected,
        &rows(&g["f0.q_proj1"].data, dd, &idx),
        1e-4,
    );

    // Frame 1: the context memory after frame 0.
    let idx = started(&out, 1);
    let n = idx.len();
    let q = rows(&g["f1.q_init_t"].data, dd, &idx);
    let mem = rows(&g["f0.mem.context"].data, m * dd, &idx);
    let pm = rows(&bools(&g["f0.mem.past_mask"]), m, &idx);
    assert!(
        pm.iter().any(|&b| !b),
        "test would not exercise the memory path"
    );
    let not_started = vec![false; n];
    let r = qd.forward(
        &q,
        n,
        &g["f1.f_t"].data,
        p,
        &mem,
        &pm,
        m,
        Some(&not_started),
        Par::Seq,
    );
    check(
        "f1.qdec_out",
        &r.decoded,
        &rows(&g["f1.qdec_out"].data, dd, &idx),
        1e-4,
    );
    check(
        "f1.q_proj1",
        &r.projected,
        &rows(&g["f1.q_proj1"].data, dd, &idx),
        1e-4,
    );
}
