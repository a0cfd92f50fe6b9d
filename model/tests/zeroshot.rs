//! The zero-shot tracker against the five golden cases of
//! `golden/zeroshot` (the chapter's official code on timm 1.0.12): per case
//! the load-time resampled position embedding, frame 0's input, patch
//! embedding and block outputs (1e-4 relative), the final tokens of every
//! frame, the query features, every argmax whose top1–top2 margin exceeds
//! 1e-5, and the points from each query's start frame. Also the official
//! DINOv2 layout and the refusals of bad checkpoints.

mod common;

use common::{G, assert_close};
use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;
use trackon_kernels::Par;
use trackon_model::Weights;
use trackon_model::engine::PointTracker;
use trackon_model::zeroshot::{BackboneName, ZeroShotModel, ZeroShotTracker};

/// Relative tolerance of every f32 tensor (of its max magnitude).
const REL: f32 = 1e-4;
/// Margin above which an argmax must match the reference.
const MARGIN: f32 = 1e-5;

const CASES: [&str; 5] = [
    "dinov2_s_14",
    "dinov2reg_s_14",
    "dino_s_16",
    "clip_b_16",
    "dinov2_g_14",
];

/// Every tensor of a safetensors file as [`G`].
fn load_file(path: &Path) -> HashMap<String, G> {
    common::load_path(path)
}

struct Case {
    reference: HashMap<String, G>,
    weights: Weights,
    feature_size: (usize, usize),
}

fn case(name: &str) -> Option<Case> {
    let dir = trackon_testkit::golden(&format!("zeroshot/{name}"))?;
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let fs = cfg["feature_size"].as_array().unwrap();
    let feature_size = (
        fs[0].as_u64().unwrap() as usize,
        fs[1].as_u64().unwrap() as usize,
    );
    Some(Case {
        reference: load_file(&dir.join("reference.safetensors")),
        weights: Weights::from_safetensors_file(&dir.join("weights.safetensors")).unwrap(),
        feature_size,
    })
}

fn g<'a>(r: &'a HashMap<String, G>, k: &str) -> &'a G {
    r.get(k).unwrap_or_else(|| panic!("golden tensor {k}"))
}

/// Runs one case end to end and checks everything the README lists.
fn check_case(name: &str) {
    let Some(mut c) = case(name) else { return };
    let model = ZeroShotModel::new(&mut c.weights, None, c.feature_size)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(
        model.spec.name.split('_').next(),
        name.split('_').next(),
        "{name}: family inferred from the keys"
    );
    let r = &c.reference;
    let d = model.dim();
    let pos = g(r, "pos_embed_resampled");
    assert_close(
        &format!("{name} pos_embed_resampled"),
        &model.pos_embed,
        &pos.data,
        REL,
    );
    let video = g(r, "inputs.video");
    let (t_n, h, w) = (video.shape[0], video.shape[1], video.shape[2]);
    let frames: Vec<Vec<u8>> = video
        .ints
        .chunks_exact(h * w * 3)
        .map(|f| f.iter().map(|&v| v as u8).collect())
        .collect();
    assert_eq!(frames.len(), t_n);
    let queries = g(r, "inputs.queries");
    let n = queries.shape[0];
    let mut tr = ZeroShotTracker::new(Arc::new(model), Par::Seq);
    tr.capture_internals(true);
    for q in queries.data.chunks_exact(3) {
        tr.add_query(q[0] as usize, q[1], q[2]).unwrap();
    }
    let (hf, wf) = c.feature_size;
    let p = hf * wf;
    let tokens = g(r, "tokens");
    assert_eq!(tokens.shape, vec![t_n, hf, wf, d]);
    let qf = g(r, "query_features");
    let argmax = g(r, "argmax");
    let margin = g(r, "top1_top2_margin");
    let points = g(r, "points");
    let mut got_qf = vec![f32::NAN; n * d];
    let (mut compared, mut started) = (0, 0);
    for (t, f) in frames.iter().enumerate() {
        let out = tr.step(f, w, h).unwrap();
        assert_eq!(out.points.len(), n);
        let fr = tr
            .last_frame()
            .expect("a frame with started queries computes");
        if t == 0 {
            assert_close(
                &format!("{name} frame0_input"),
                &fr.encoder.input,
                &g(r, "frame0_input").data,
                REL,
            );
            assert_close(
                &format!("{name} frame0_patch_embed"),
                &fr.encoder.patch_embed,
                &g(r, "frame0_patch_embed").data,
                REL,
            );
            assert_eq!(fr.encoder.blocks.len(), tr.model().blocks.len());
            for (i, b) in fr.encoder.blocks.iter().enumerate() {
                assert_close(
                    &format!("{name} frame0_block{i}"),
                    b,
                    &g(r, &format!("frame0_block{i}")).data,
                    REL,
                );
            }
        }
        assert_close(
            &format!("{name} tokens[{t}]"),
            &fr.tokens,
            &tokens.data[t * p * d..][..p * d],
            REL,
        );
        let new: Vec<usize> = (0..n)
            .filter(|&i| queries.data[3 * i] as usize == t)
            .collect();
        assert_eq!(fr.new_query_features.len(), new.len() * d);
        for (k, &i) in new.iter().enumerate() {
            got_qf[i * d..][..d].copy_from_slice(&fr.new_query_features[k * d..][..d]);
        }
        for (i, pt) in out.points.iter().enumerate() {
            let start = queries.data[3 * i] as usize;
            let Some(pt) = pt else {
                assert!(t < start, "{name}: query {i} missing at frame {t}");
                continue;
            };
            assert!(t >= start, "{name}: query {i} reported before its start");
            assert!(pt.visible);
            started += 1;
            let row = fr.rows.iter().position(|&o| o == i).unwrap();
            let cost_ref = &g(r, "cost").data[(t * n + i) * p..][..p];
            assert_close(
                &format!("{name} cost[{t}, {i}]"),
                &fr.cost[row * p..][..p],
                cost_ref,
                REL,
            );
            if margin.data[t * n + i] > MARGIN {
                compared += 1;
                let k = argmax.ints[t * n + i] as usize;
                let (want_x, want_y) = (
                    points.data[(t * n + i) * 2],
                    points.data[(t * n + i) * 2 + 1],
                );
                assert!(
                    (pt.x - want_x).abs() <= 1e-4 * want_x.abs().max(1.0)
                        && (pt.y - want_y).abs() <= 1e-4 * want_y.abs().max(1.0),
                    "{name}: frame {t} query {i}: point ({}, {}) vs reference ({want_x}, {want_y}) (argmax {k})",
                    pt.x,
                    pt.y
                );
            }
        }
    }
    assert_close(&format!("{name} query_features"), &got_qf, &qf.data, REL);
    assert!(started > 0 && compared > 0, "{name}: nothing compared");
    eprintln!("{name}: {compared} of {started} predictions compared (margin > {MARGIN:e})");
}

#[test]
fn dinov2_s_14() {
    check_case(CASES[0]);
}

#[test]
fn dinov2reg_s_14() {
    check_case(CASES[1]);
}

#[test]
fn dino_s_16() {
    check_case(CASES[2]);
}

#[test]
fn clip_b_16() {
    check_case(CASES[3]);
}

#[test]
fn dinov2_g_14() {
    check_case(CASES[4]);
}

/// Rewrites a timm-layout checkpoint into the official DINOv2 repository's
/// layout: `mask_token`; with registers `register_tokens`, the class
/// token's position back in `pos_embed` (`cls_token - p0` stored, `p0`
/// prepended); the giant's `mlp.w12` / `mlp.w3`.
fn to_official(w: &Weights, registers: bool, swiglu: bool) -> Weights {
    use trackon_model::Tensor;
    let mut o = Weights::new();
    for (k, t) in w.iter() {
        let k = if swiglu {
            k.replace(".mlp.fc1.", ".mlp.w12.")
                .replace(".mlp.fc2.", ".mlp.w3.")
        } else {
            k.to_string()
        };
        o.insert(k, t.clone());
    }
    let d = w.tensor("cls_token").unwrap().data.len();
    o.insert("mask_token", Tensor::new(vec![1, d], vec![0.0; d]));
    if registers {
        let reg = o.remove("reg_token").unwrap();
        o.insert("register_tokens", reg);
        let p0: Vec<f32> = (0..d).map(|i| (i as f32 * 0.37).sin() * 0.1).collect();
        let cls = o.remove("cls_token").unwrap();
        let cls_off: Vec<f32> = cls.data.iter().zip(&p0).map(|(c, p)| c - p).collect();
        o.insert("cls_token", Tensor::new(vec![1, 1, d], cls_off));
        let pos = o.remove("pos_embed").unwrap();
        let mut data = p0.clone();
        data.extend_from_slice(&pos.data);
        o.insert("pos_embed", Tensor::new(vec![1, pos.shape[1] + 1, d], data));
    }
    o
}

#[test]
fn official_dinov2_layout_loads_like_timms() {
    for (name, registers, swiglu) in [
        ("dinov2reg_s_14", true, false),
        ("dinov2_g_14", false, true),
    ] {
        let Some(mut c) = case(name) else { return };
        let mut official = to_official(&c.weights, registers, swiglu);
        assert!(official.contains("mask_token"));
        let a = ZeroShotModel::new(&mut c.weights, None, c.feature_size).unwrap();
        let b = ZeroShotModel::new(&mut official, None, c.feature_size)
            .unwrap_or_else(|e| panic!("{name} official layout: {e}"));
        assert_eq!(a.spec, b.spec, "{name}");
        assert_close(
            &format!("{name} official pos_embed"),
            &b.pos_embed,
            &a.pos_embed,
            1e-6,
        );
        assert_close(
            &format!("{name} official prefix tokens"),
            &b.prefix_tokens,
            &a.prefix_tokens,
            1e-6,
        );
        let video = g(&c.reference, "inputs.video");
        let (h, w) = (video.shape[1], video.shape[2]);
        let f0: Vec<u8> = video.ints[..h * w * 3].iter().map(|&v| v as u8).collect();
        let ta = a.encode(&f0, h, w, Par::Seq, None);
        let tb = b.encode(&f0, h, w, Par::Seq, None);
        assert_close(&format!("{name} official tokens"), &tb, &ta, 1e-5);
        assert_close(
            &format!("{name} official vs reference tokens"),
            &tb,
            &g(&c.reference, "tokens").data[..ta.len()],
            REL,
        );
    }
}

#[test]
fn bad_checkpoints_are_refused_with_expected_and_found() {
    let Some(c) = case("dinov2_s_14") else { return };
    let fs = c.feature_size;
    // --backbone contradicting the keys names both.
    let mut w = c.weights.clone();
    let err = ZeroShotModel::new(&mut w, Some(BackboneName::parse("dino_s_16").unwrap()), fs)
        .unwrap_err();
    assert!(
        err.contains("dino_s_16") && err.contains("dinov2") && err.contains("LayerScale"),
        "{err}"
    );
    let err = ZeroShotModel::new(
        &mut w,
        Some(BackboneName::parse("dinov2_s_14").unwrap()),
        fs,
    );
    assert!(err.is_ok(), "the right name loads: {:?}", err.err());
    let err = ZeroShotModel::new(
        &mut w,
        Some(BackboneName::parse("dinov2_g_14").unwrap()),
        fs,
    )
    .unwrap_err();
    assert!(err.contains("SwiGLU"), "{err}");
    // Unknown layout.
    let mut w = Weights::new();
    w.insert(
        "backbone.x",
        trackon_model::Tensor::new(vec![2], vec![0.0; 2]),
    );
    let err = ZeroShotModel::new(&mut w, None, fs).unwrap_err();
    assert!(
        err.contains("unknown checkpoint layout") && err.contains("backbone.x"),
        "{err}"
    );
    // A missing and a mis-shaped tensor, both listed.
    let mut w = c.weights.clone();
    w.remove("blocks.2.ls2.gamma");
    let t = w.remove("blocks.1.mlp.fc2.bias").unwrap();
    w.insert(
        "blocks.1.mlp.fc2.bias",
        trackon_model::Tensor::new(vec![t.data.len() - 1], t.data[1..].to_vec()),
    );
    let err = ZeroShotModel::new(&mut w, None, fs).unwrap_err();
    assert!(
        err.contains("missing blocks.2.ls2.gamma")
            && err.contains("blocks.1.mlp.fc2.bias: expected [128], found [127]"),
        "{err}"
    );
    // A feature size whose input exceeds the frame limits; a zero one.
    let mut w = c.weights.clone();
    let err = ZeroShotModel::new(&mut w, None, (2000, 10)).unwrap_err();
    assert!(err.contains("frame limits"), "{err}");
    assert!(ZeroShotModel::new(&mut w, None, (0, 10)).is_err());
}
