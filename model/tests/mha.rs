//! Parity of `nn.MultiheadAttention` against the golden kernel cases
//! `kern.mha_cross` and `kern.mha_self_fastpath`.

mod common;

use common::{G, assert_close, have_golden, load};
use std::collections::HashMap;
use trackon_kernels::Par;
use trackon_model::layers::mha::{MhaBlock, MultiheadAttention};
use trackon_model::{Tensor, Weights};

/// The golden case's module as weights named `m.*` (width 32, 4 heads).
fn module(k: &HashMap<String, G>) -> (Weights, usize) {
    let mut w = Weights::new();
    for (src, dst) in [
        ("in_proj_weight", "m.in_proj_weight"),
        ("in_proj_bias", "m.in_proj_bias"),
        ("out_proj_weight", "m.out_proj.weight"),
        ("out_proj_bias", "m.out_proj.bias"),
    ] {
        let g = &k[&format!("kern.mha_cross.{src}")];
        w.insert(dst, Tensor::new(g.shape.clone(), g.data.clone()));
    }
    let d = k["kern.mha_cross.out_proj_bias"].shape[0];
    (w, d)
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

fn mask(g: &G) -> Vec<bool> {
    g.ints.iter().map(|&b| b != 0).collect()
}

#[test]
fn mha_cross_matches_golden() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let k = load("tiny/kernels.safetensors");
    let (w, d) = module(&k);
    let mha = MultiheadAttention::new(&w, "m", d, 4).unwrap();
    let q = &k["kern.mha_cross.q"];
    let kk = &k["kern.mha_cross.k"];
    let v = &k["kern.mha_cross.v"];
    let (b, nq, nk) = (q.shape[0], q.shape[1], kk.shape[1]);
    let m = mask(&k["kern.mha_cross.key_padding_mask"]);
    let out = mha.forward(&q.data, &kk.data, &v.data, b, nq, nk, Some(&m), Par::Seq);
    check("mha_cross", &out, &k["kern.mha_cross.output"].data, 1e-5);
}

#[test]
fn mha_self_fastpath_matches_golden() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let k = load("tiny/kernels.safetensors");
    let (w, d) = module(&k);
    let mha = MultiheadAttention::new(&w, "m", d, 4).unwrap();
    let x = &k["kern.mha_self_fastpath.x"];
    let (b, n) = (x.shape[0], x.shape[1]);
    let m = mask(&k["kern.mha_self_fastpath.key_padding_mask"]);
    // packed path: q, k, v are the same slice
    let out = mha.forward(&x.data, &x.data, &x.data, b, n, n, Some(&m), Par::Seq);
    let want = &k["kern.mha_self_fastpath.output"].data;
    check("mha_self_fastpath (packed)", &out, want, 1e-5);
    // separate-projection path on copies gives the same result
    let (x2, x3) = (x.data.clone(), x.data.clone());
    let out = mha.forward(&x.data, &x2, &x3, b, n, n, Some(&m), Par::Seq);
    check("mha_self_fastpath (separate)", &out, want, 1e-5);
    // shared q/k path
    let out = mha.forward(&x.data, &x.data, &x2, b, n, n, Some(&m), Par::Seq);
    check("mha_self_fastpath (shared qk)", &out, want, 1e-5);
    // shared k/v path
    let out = mha.forward(&x2, &x.data, &x.data, b, n, n, Some(&m), Par::Seq);
    check("mha_self_fastpath (shared kv)", &out, want, 1e-5);
}

#[test]
fn mha_rejects_bad_heads_and_shapes() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let k = load("tiny/kernels.safetensors");
    let (w, d) = module(&k);
    assert!(MultiheadAttention::new(&w, "m", d, 5).is_err());
    assert!(MultiheadAttention::new(&w, "m", d + 4, 4).is_err());
    assert!(MhaBlock::new(&w, "m_missing", d, 4).is_err());
}
