//! Parity of the mmcv MSDA module and the deformable block against the
//! golden kernel cases (`kern.msda_*`) and the tiny model's internals.

mod common;

use common::{G, assert_close, have_golden, load};
use std::collections::HashMap;
use trackon_kernels::Par;
use trackon_kernels::sample::Level;
use trackon_model::layers::msda::Msda;
use trackon_model::{Tensor, Weights};

/// The MSDA weights of kernel case `case` as a weight store under `m.`.
fn case_weights(k: &HashMap<String, G>, case: &str) -> Weights {
    let mut w = Weights::new();
    for layer in [
        "sampling_offsets",
        "attention_weights",
        "value_proj",
        "output_proj",
    ] {
        for part in ["weight", "bias"] {
            let g = &k[&format!("kern.{case}.{layer}_{part}")];
            w.insert(
                format!("m.{layer}.{part}"),
                Tensor::new(g.shape.clone(), g.data.clone()),
            );
        }
    }
    w
}

/// Runs kernel case `case` (`heads` heads, 4 points) and compares its output.
fn run_case(case: &str, heads: usize, rel: f32) {
    let k = load("tiny/kernels.safetensors");
    let g = |n: &str| &k[&format!("kern.{case}.{n}")];
    let query = g("query");
    let value = g("value");
    let refp = g("reference_points");
    let shapes = g("spatial_shapes");
    let starts = g("level_start_index");
    let (nq, dim) = (query.shape[1], query.shape[2]);
    let nv = value.shape[1];
    let nl = shapes.shape[0];
    let ref_levels = refp.shape[2];
    let levels: Vec<Level> = (0..nl)
        .map(|l| Level {
            h: shapes.ints[2 * l] as usize,
            w: shapes.ints[2 * l + 1] as usize,
            start: starts.ints[l] as usize,
        })
        .collect();
    let mask: Option<Vec<bool>> = k
        .get(&format!("kern.{case}.key_padding_mask"))
        .map(|m| m.ints.iter().map(|&b| b != 0).collect());
    let w = case_weights(&k, case);
    let msda = Msda::new(&w, "m", dim, heads, nl, 4).expect("load MSDA");
    let out = msda.forward(
        &query.data,
        nq,
        &value.data[..nv * dim],
        &levels,
        &refp.data,
        ref_levels,
        mask.as_deref(),
        Par::Seq,
    );
    let want = &g("output").data;
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    let err = out
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (x, y)| a.max((x - y).abs()));
    eprintln!(
        "{case}: max abs err {err:.3e}, rel {:.3e} (tol {rel:e})",
        err / maxmag
    );
    assert_close(case, &out, want, rel);
}

#[test]
fn msda_1level() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    run_case("msda_1level", 6, 1e-5);
}

#[test]
fn msda_1level_kpm() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    run_case("msda_1level_kpm", 6, 1e-5);
}

#[test]
fn msda_4level() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    run_case("msda_4level", 8, 1e-5);
}

#[test]
fn msda_3level_refbcast() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    run_case("msda_3level_refbcast", 6, 1e-5);
}

#[test]
fn msda_rejects_bad_heads() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let k = load("tiny/kernels.safetensors");
    let w = case_weights(&k, "msda_1level");
    assert!(Msda::new(&w, "m", 48, 5, 1, 4).is_err());
    assert!(
        Msda::new(&w, "m", 48, 6, 2, 4).is_err(),
        "offset shape mismatch is an error"
    );
}
