//! Track-On2 parity with the golden case of the official streaming
//! `Predictor` (`golden/trackon2`, see its README): every recorded internal
//! at 1e-4 relative to the golden tensor's max magnitude, each stage started
//! from the previous stage's golden output so a failure names the stage;
//! discrete decisions where the golden margins say they are stable; the
//! points of every started query end to end; the released checkpoint
//! layout (`golden/trackon2_official/manifest.json`) accepted exactly.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;
use trackon_model::backbone::AdapterState;
use trackon_model::backbone::dims::Grid;
use trackon_model::engine::{AnyModel, LoadOptions, MethodChoice, PointTracker, TrackerOptions};
use trackon_model::trackon2::{DINOV3_FOLDER, FrameFeatures, Levels, TrackOn2Model, Tracker2};
use trackon_model::{Tensor, Weights};

const REL: f32 = 1e-4;
const FRAMES: [usize; 3] = [0, 1, 9];
/// Golden point tolerance in raw pixels (the f64 run moves points by at most
/// 1.9e-5 px; f32 rounding over 10 frames stays well below this).
const POINT_TOL: f32 = 1e-3;

struct G {
    shape: Vec<usize>,
    data: Vec<f32>,
}

fn load(path: &Path) -> HashMap<String, G> {
    let bytes = std::fs::read(path).expect("read golden file");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse golden file");
    st.tensors()
        .into_iter()
        .map(|(name, v)| {
            let raw = v.data();
            let data = match v.dtype() {
                safetensors::Dtype::F32 => raw
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
                safetensors::Dtype::I64 => raw
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32)
                    .collect(),
                safetensors::Dtype::BOOL | safetensors::Dtype::U8 => {
                    raw.iter().map(|&b| b as f32).collect()
                }
                d => panic!("unsupported golden dtype {d:?} for {name}"),
            };
            (
                name,
                G {
                    shape: v.shape().to_vec(),
                    data,
                },
            )
        })
        .collect()
}

fn assert_close(name: &str, got: &[f32], want: &[f32], rel: f32) {
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (g, w)| a.max((g - w).abs()));
    eprintln!(
        "{name}: max abs error {err:.3e}, relative {:.3e}",
        err / maxmag
    );
    common::assert_close(name, got, want, rel);
}

struct Fixture {
    dir: PathBuf,
    model: Arc<TrackOn2Model>,
    any: AnyModel,
    internals: HashMap<String, G>,
    inputs: HashMap<String, G>,
    outputs: HashMap<String, G>,
}

fn fixture() -> Option<&'static Fixture> {
    static F: OnceLock<Option<Fixture>> = OnceLock::new();
    F.get_or_init(|| {
        let dir = trackon_testkit::golden("trackon2")?;
        let mut opts = LoadOptions::new(dir.join("checkpoint.pt"));
        opts.backbone_weights = Some(dir.join("dinov3"));
        opts.config = Some(dir.join("config.json"));
        let any = AnyModel::load(&opts).expect("load the golden Track-On2 checkpoint");
        let model = match &any {
            AnyModel::TrackOn2(m) => Arc::clone(m),
            _ => panic!("recognised as {}", any.method()),
        };
        Some(Fixture {
            internals: load(&dir.join("internals.safetensors")),
            inputs: load(&dir.join("inputs.safetensors")),
            outputs: load(&dir.join("outputs.safetensors")),
            dir,
            model,
            any,
        })
    })
    .as_ref()
}

impl Fixture {
    fn g(&self, name: &str) -> &[f32] {
        &self
            .internals
            .get(name)
            .unwrap_or_else(|| panic!("golden {name}"))
            .data
    }

    fn frame(&self, t: usize) -> (Vec<u8>, usize, usize) {
        let v = &self.inputs["video"];
        let (h, w) = (v.shape[1], v.shape[2]);
        let n = h * w * 3;
        (
            v.data[t * n..(t + 1) * n]
                .iter()
                .map(|&b| b as u8)
                .collect(),
            h,
            w,
        )
    }

    fn golden_levels(&self, t: usize) -> Levels {
        let m = &self.model;
        let f = ["f4", "f8", "f16", "f32"].map(|k| Buf::from_slice(self.g(&format!("f{t}.{k}"))));
        Levels {
            f,
            grids: m.backbone.grids,
        }
    }

    fn golden_features(&self, t: usize) -> FrameFeatures {
        FrameFeatures::new(
            self.golden_levels(t),
            Buf::from_slice(self.g(&format!("f{t}.f_fused"))),
            self.model.cfg.d,
            Par::Seq,
        )
    }

    fn golden_state(&self, t: usize, i: usize) -> AdapterState {
        let p = format!("f{t}.interaction{i}");
        let mut cls = self.g(&format!("{p}.cls")).to_vec();
        cls.extend_from_slice(self.g(&format!("{p}.reg")));
        AdapterState {
            x: Buf::from_slice(self.g(&format!("{p}.x"))),
            c: Buf::from_slice(self.g(&format!("{p}.c"))),
            cls: Buf::from_slice(&cls),
        }
    }

    /// Number of queries started at frame `t`, in tracking order.
    fn n_at(&self, t: usize) -> usize {
        self.internals[&format!("f{t}.q_init")].shape[0]
    }
}

macro_rules! fixture_or_skip {
    () => {
        match fixture() {
            Some(f) => f,
            None => return,
        }
    };
}

#[test]
fn configuration_from_checkpoint_and_json() {
    let f = fixture_or_skip!();
    let c = &f.model.cfg;
    assert_eq!(c.input_size, (96, 128));
    assert_eq!((c.d, c.m, c.m_i, c.k), (64, 4, 6, 16));
    assert_eq!(
        (c.decoder_layers, c.head_layers, c.rerank_layers),
        (3, 3, 3)
    );
    assert_eq!(c.vit_input_hw(), (96, 144));
    assert_eq!(c.dinov3.hidden_size, 96);
    assert_eq!(c.dinov3.num_attention_heads, 2);
    assert_eq!(c.delta_v, 0.8);
    assert_eq!(c.support_grid, 20);
    assert_eq!(f.any.method().name(), "trackon2");
    assert_close(
        "ext.t_embedding",
        &f.model.head.t_embedding,
        f.g("ext.t_embedding"),
        REL,
    );
}

#[test]
fn vit_embeddings_and_rope() {
    let f = fixture_or_skip!();
    let m = &f.model;
    assert_close(
        "vit.rope_cos",
        &m.backbone.rope.cos,
        f.g("f0.vit.rope_cos"),
        REL,
    );
    assert_close(
        "vit.rope_sin",
        &m.backbone.rope.sin,
        f.g("f0.vit.rope_sin"),
        REL,
    );
    for t in FRAMES {
        let (raw, h, w) = f.frame(t);
        let x = m.preprocess(&raw, h, w);
        let e = m.backbone.embeddings(&x, Par::Seq);
        assert_close(
            &format!("f{t}.vit.embeddings"),
            &e,
            f.g(&format!("f{t}.vit.embeddings")),
            REL,
        );
    }
}

fn check_state(name: &str, s: &AdapterState, f: &Fixture, t: usize, i: usize) {
    let p = format!("f{t}.interaction{i}");
    let c = f.model.cfg.adapter_dim;
    assert_close(&format!("{name} {p}.x"), &s.x, f.g(&format!("{p}.x")), REL);
    assert_close(&format!("{name} {p}.c"), &s.c, f.g(&format!("{p}.c")), REL);
    assert_close(
        &format!("{name} {p}.cls"),
        &s.cls[..c],
        f.g(&format!("{p}.cls")),
        REL,
    );
    assert_close(
        &format!("{name} {p}.reg"),
        &s.cls[c..],
        f.g(&format!("{p}.reg")),
        REL,
    );
}

#[test]
fn interaction_blocks_and_adapter_maps() {
    let f = fixture_or_skip!();
    let m = &f.model;
    let bb = &m.backbone;
    for t in FRAMES {
        let (raw, h, w) = f.frame(t);
        let x = m.preprocess(&raw, h, w);
        // block 0 from the frame; later blocks from the previous golden state
        let mut first = None;
        let maps = bb.adapter_with(&x, Par::Seq, |i, s| {
            if i == 0 {
                first = Some(s.clone());
            }
        });
        for i in 1..bb.interactions.len() {
            let mut s = f.golden_state(t, i - 1);
            bb.interactions[i].forward(&mut s, &bb.geometry, Par::Seq);
            check_state("from golden", &s, f, t, i);
        }
        check_state("from frame", first.as_ref().unwrap(), f, t, 0);
        // the four maps from the golden last state (c1 from the frame's SPM)
        let (ih, iw) = m.cfg.input_size;
        let spm = bb.spm.forward(&x, ih, iw, Par::Seq);
        let last = bb.interactions.len() - 1;
        let from_golden = bb.adapter_maps(
            f.g(&format!("f{t}.interaction{last}.c")),
            &spm.c1,
            Par::Rayon(2),
        );
        for (l, (a, b)) in maps.iter().zip(&from_golden).enumerate() {
            let key = format!("f{t}.adapter.f{}", l + 1);
            assert_close(&format!("{key} (whole adapter)"), a, f.g(&key), REL);
            assert_close(&key, b, f.g(&key), REL);
        }
    }
}

#[test]
fn projections_and_fpn() {
    let f = fixture_or_skip!();
    let m = &f.model;
    for t in FRAMES {
        let maps = [1, 2, 3, 4].map(|l| Buf::from_slice(f.g(&format!("f{t}.adapter.f{l}"))));
        let lv = m.backbone.project(&maps, Par::Seq);
        for (l, k) in ["f4", "f8", "f16", "f32"].iter().enumerate() {
            assert_close(
                &format!("f{t}.{k}"),
                &lv.f[l],
                f.g(&format!("f{t}.{k}")),
                REL,
            );
        }
        let fused = m.fpn.forward(&f.golden_levels(t), Par::Seq);
        assert_close(
            &format!("f{t}.f_fused"),
            &fused,
            f.g(&format!("f{t}.f_fused")),
            REL,
        );
    }
}

#[test]
fn query_sampling_on_f_fused_at_raw_points() {
    let f = fixture_or_skip!();
    let m = &f.model;
    let feats = f.golden_features(0);
    let (_, h, w) = f.frame(0);
    let q = &f.inputs["queries"];
    let mut pts: Vec<f32> = Vec::new();
    for r in q.data.chunks_exact(3).filter(|r| r[0] == 0.0) {
        pts.extend_from_slice(&[r[1], r[2]]);
    }
    pts.extend(trackon_model::tracker::query_init::support_grid(
        m.cfg.support_grid,
        (h, w),
    ));
    assert_eq!(pts.len() / 2, f.n_at(0));
    let q0 = m.sample_queries(&feats, &pts, (h, w));
    assert_close("f0.q_init", &q0, f.g("f0.q_init"), REL);
}

/// Indices of rows whose golden margin (`margins.<name>` row `t`) is at
/// least `min`.
fn stable_rows(f: &Fixture, name: &str, t: usize, n: usize, min: f32) -> Vec<usize> {
    let m = &f.internals[&format!("margins.{name}")];
    let row = &m.data[t * m.shape[1]..(t + 1) * m.shape[1]];
    (0..n).filter(|&i| row[i] >= min).collect()
}

#[test]
fn decoder_rerank_and_head() {
    let f = fixture_or_skip!();
    let m = &f.model;
    let d = m.cfg.d;
    let (_, h, w) = f.frame(0);
    for t in FRAMES {
        let n = f.n_at(t);
        let feats = f.golden_features(t);
        let mask: Vec<bool> = f
            .g(&format!("f{t}.mask_in"))
            .iter()
            .map(|&b| b != 0.0)
            .collect();
        let q1 = m.head.decode(
            f.g(&format!("f{t}.q_init")),
            n,
            Buf::from_slice(f.g(&format!("f{t}.memory_in"))),
            &mask,
            &feats,
            None,
            Par::Seq,
        );
        assert_close(
            &format!("f{t}.projection1_out"),
            &q1,
            f.g(&format!("f{t}.projection1_out")),
            REL,
        );
        let out = m.head.predict(
            Buf::from_slice(f.g(&format!("f{t}.projection1_out"))),
            n,
            &feats,
            Par::Seq,
        );
        for (k, got) in [
            ("c1", &out.c1),
            ("rerank_q", &out.rerank_q),
            ("projection2_out", &out.projection2_out),
            ("c2", &out.c2),
            ("vis_logit", &out.vis_logit),
            ("unc_logit", &out.unc_logit),
        ] {
            let key = format!("f{t}.{k}");
            assert_close(&key, got, f.g(&key), REL);
        }
        assert_eq!(out.projection2_out.len(), n * d);
        // argmax where the top-1/top-2 gap is clear of rounding; offsets and
        // points then follow from the same patch
        let want_idx = f.g(&format!("f{t}.c2_argmax"));
        let stable = stable_rows(f, "c2_top1_top2", t, n, 1e-4);
        assert!(
            stable.len() * 10 >= n * 9,
            "too few stable rows at frame {t}"
        );
        for &i in &stable {
            assert_eq!(
                out.c2_argmax[i] as f32, want_idx[i],
                "f{t}: c2 argmax of row {i}"
            );
        }
        let offs = f.g(&format!("f{t}.offsets"));
        let pts = f.g(&format!("f{t}.points"));
        let layers = m.cfg.head_layers;
        assert_eq!(out.offsets.len(), layers * n * 2);
        let tol_off = REL * offs.iter().fold(0.0f32, |a, b| a.max(b.abs()));
        for &i in &stable {
            for l in 0..layers {
                for c in 0..2 {
                    let k = (l * n + i) * 2 + c;
                    assert!(
                        (out.offsets[k] - offs[k]).abs() <= tol_off,
                        "f{t}: offset layer {l} row {i}: {} vs {}",
                        out.offsets[k],
                        offs[k]
                    );
                }
            }
            let p = m.to_raw(
                [out.points_model[2 * i], out.points_model[2 * i + 1]],
                (h, w),
            );
            for (pc, want) in p.iter().zip(&pts[2 * i..2 * i + 2]) {
                assert!(
                    (pc - want).abs() <= POINT_TOL,
                    "f{t}: point row {i}: {p:?} vs {:?}",
                    &pts[2 * i..2 * i + 2]
                );
            }
        }
    }
}

/// The point memory's kept value projections
/// (`trackon_model::layers::value_ring`) change no bit of any recorded
/// tensor or output, with queries that start late, on one and two threads.
#[test]
fn kept_memory_values_change_no_bit() {
    let f = fixture_or_skip!();
    let run = |keep: bool, par: Par| {
        let opts = TrackerOptions {
            par,
            ..TrackerOptions::default()
        };
        let mut tr = Tracker2::new(Arc::clone(&f.model), opts);
        assert!(tr.set_value_cache(keep), "before any query");
        tr.record_internals(true);
        for r in f.inputs["queries"].data.chunks_exact(3) {
            tr.add_query(r[0] as usize, r[1], r[2]).expect("add query");
        }
        (0..f.inputs["video"].shape[0])
            .map(|t| {
                let (raw, h, w) = f.frame(t);
                let res = tr.step(&raw, w, h).expect("step");
                // Debug prints every f32 exactly: equal strings, equal bits
                (res, format!("{:?}", tr.last_record()))
            })
            .collect::<Vec<_>>()
    };
    for par in [Par::Seq, Par::Rayon(2)] {
        let (on, off) = (run(true, par), run(false, par));
        assert!(on.len() > 2, "several frames");
        for (t, (a, b)) in on.iter().zip(&off).enumerate() {
            assert_eq!(a.0, b.0, "frame {t} ({par:?}): outputs");
            assert!(a.1 == b.1, "frame {t} ({par:?}): records differ");
        }
    }
}

#[test]
fn streaming_tracker_end_to_end() {
    let f = fixture_or_skip!();
    let m = &f.model;
    let q = &f.inputs["queries"];
    let opts = TrackerOptions::default();
    let mut tr = Tracker2::new(Arc::clone(m), opts);
    tr.record_internals(true);
    for r in q.data.chunks_exact(3) {
        tr.add_query(r[0] as usize, r[1], r[2]).expect("add query");
    }
    let nq = q.shape[0];
    let pts = &f.outputs["points"].data;
    let vis = &f.outputs["visibility"].data;
    let tframes = f.inputs["video"].shape[0];
    let (mut checked_vis, mut compared) = (0, 0);
    for t in 0..tframes {
        let (raw, h, w) = f.frame(t);
        let res = tr.step(&raw, w, h).expect("step");
        assert_eq!(res.points.len(), nq);
        if FRAMES.contains(&t) {
            let rec = tr.last_record().expect("record");
            let n = f.n_at(t);
            assert_eq!(tr.num_active(), n);
            assert_close(
                "tracker q_init",
                &rec.q_init,
                f.g(&format!("f{t}.q_init")),
                REL,
            );
            // Rows whose c1 top-16/17 gap fell below 1e-6 at an earlier
            // frame may have re-ranked another patch set (a discrete
            // decision rounding can flip): their memory is compared only
            // for frames before that.
            let d = m.cfg.d;
            let mi = m.head.memory;
            let c1m = &f.internals["margins.c1_top16_top17"];
            let flipped = |row: usize, upto: usize| {
                (0..upto).any(|s| c1m.data[s * c1m.shape[1] + row] < 1e-6)
            };
            let stable: Vec<usize> = (0..n).filter(|&r| !flipped(r, t)).collect();
            assert!(
                stable.len() + 8 >= n,
                "f{t}: {} unstable rows",
                n - stable.len()
            );
            let pick = |x: &[f32], w: usize| -> Vec<f32> {
                stable
                    .iter()
                    .flat_map(|&r| x[r * w..(r + 1) * w].to_vec())
                    .collect()
            };
            for (k, got, w) in [
                ("memory_in", &rec.memory_in[..], mi * d),
                ("q_new", &rec.out.projection2_out[..], d),
            ] {
                let key = format!("f{t}.{k}");
                assert_close(
                    &format!("tracker {key}"),
                    &pick(got, w),
                    &pick(f.g(&key), w),
                    REL,
                );
            }
            let mask: Vec<f32> = rec.mask_in.iter().map(|&b| b as u8 as f32).collect();
            assert_eq!(mask, f.g(&format!("f{t}.mask_in")), "f{t}.mask_in");
        }
        // tracking order: user queries sorted by start (stable), then the
        // grid right after the frame-0 users; margins are in that order
        let mut order: Vec<usize> = (0..nq).collect();
        order.sort_by_key(|&i| q.data[3 * i] as usize);
        let n0 = order.iter().filter(|&&i| q.data[3 * i] == 0.0).count();
        let margins = &f.internals["margins.vis_abs"];
        for (i, p) in res.points.iter().enumerate() {
            let start = q.data[3 * i] as usize;
            match p {
                None => assert!(t < start, "query {i} missing at frame {t}"),
                Some(p) => {
                    assert!(t >= start, "query {i} reported before its start");
                    let k = (t * nq + i) * 2;
                    assert!(
                        (p.x - pts[k]).abs() <= POINT_TOL && (p.y - pts[k + 1]).abs() <= POINT_TOL,
                        "frame {t} query {i}: ({}, {}) vs ({}, {})",
                        p.x,
                        p.y,
                        pts[k],
                        pts[k + 1]
                    );
                    compared += 1;
                    let pos = order.iter().position(|&j| j == i).unwrap();
                    let row = if pos < n0 {
                        pos
                    } else {
                        pos + m.cfg.support_grid.pow(2)
                    };
                    if margins.data[t * margins.shape[1] + row] >= 1e-4 {
                        assert_eq!(
                            p.visible,
                            vis[t * nq + i] != 0.0,
                            "frame {t} query {i} visibility"
                        );
                        checked_vis += 1;
                    }
                }
            }
        }
    }
    let started: usize = (0..tframes)
        .map(|t| {
            q.data
                .chunks_exact(3)
                .filter(|r| r[0] as usize <= t)
                .count()
        })
        .sum();
    assert_eq!(compared, started);
    assert!(
        checked_vis * 10 >= started * 9,
        "too few stable visibilities"
    );
}

fn manifest_weights(dinov3_width: usize) -> Option<Weights> {
    let path = trackon_testkit::golden("trackon2_official/manifest.json")?;
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut w = Weights::new();
    for (name, t) in v["tensors"].as_object().unwrap() {
        let shape: Vec<usize> = serde_json::from_value(t["shape"].clone()).unwrap();
        let n = shape.iter().product();
        w.insert(name.clone(), Tensor::new(shape, vec![0.01; n]));
    }
    assert_eq!(w.len(), v["n_tensors"].as_u64().unwrap() as usize);
    // a ViT-S/16+ layout of zeros under the excluded prefix
    let (c, i, l) = (dinov3_width, 4 * dinov3_width, 12);
    let p = "backbone.vit_encoder.dinov3";
    let mut put = |k: String, shape: Vec<usize>| {
        let n = shape.iter().product();
        w.insert(k, Tensor::new(shape, vec![0.0; n]));
    };
    put(format!("{p}.embeddings.cls_token"), vec![1, 1, c]);
    put(format!("{p}.embeddings.mask_token"), vec![1, 1, c]);
    put(format!("{p}.embeddings.register_tokens"), vec![1, 4, c]);
    put(
        format!("{p}.embeddings.patch_embeddings.weight"),
        vec![c, 3, 16, 16],
    );
    put(format!("{p}.embeddings.patch_embeddings.bias"), vec![c]);
    for j in 0..l {
        let q = format!("{p}.layer.{j}");
        for n in ["norm1", "norm2"] {
            put(format!("{q}.{n}.weight"), vec![c]);
            put(format!("{q}.{n}.bias"), vec![c]);
        }
        for n in ["q_proj", "k_proj", "v_proj", "o_proj"] {
            put(format!("{q}.attention.{n}.weight"), vec![c, c]);
            if n != "k_proj" {
                put(format!("{q}.attention.{n}.bias"), vec![c]);
            }
        }
        put(format!("{q}.layer_scale1.lambda1"), vec![c]);
        put(format!("{q}.layer_scale2.lambda1"), vec![c]);
        for n in ["gate_proj", "up_proj"] {
            put(format!("{q}.mlp.{n}.weight"), vec![i, c]);
            put(format!("{q}.mlp.{n}.bias"), vec![i]);
        }
        put(format!("{q}.mlp.down_proj.weight"), vec![c, i]);
        put(format!("{q}.mlp.down_proj.bias"), vec![c]);
    }
    put(format!("{p}.norm.weight"), vec![c]);
    put(format!("{p}.norm.bias"), vec![c]);
    Some(w)
}

#[test]
fn released_layout_is_accepted_exactly() {
    let Some(w) = manifest_weights(384) else {
        return;
    };
    let m = TrackOn2Model::from_weights(&w, None, None, None).expect("released layout");
    let c = &m.cfg;
    assert_eq!(c.input_size, (384, 512));
    assert_eq!((c.d, c.m, c.m_i, c.k), (256, 24, 72, 16));
    assert_eq!(
        (c.decoder_layers, c.head_layers, c.rerank_layers),
        (3, 3, 3)
    );
    assert_eq!(c.deform_heads, 6);
    assert_eq!(c.vit_input_hw(), (432, 576));
    assert_eq!(m.backbone.vit_grid, Grid { h: 27, w: 36 });
    assert_eq!(m.head.t_embedding.len(), 73 * 256);
    // an extra tensor is refused, a missing one too
    let mut extra = w.clone();
    extra.insert("surprise.weight", Tensor::new(vec![1], vec![0.0]));
    let e = TrackOn2Model::from_weights(&extra, None, None, None).unwrap_err();
    assert!(
        e.contains("unexpected") && e.contains("surprise.weight"),
        "{e}"
    );
    let mut missing = w.clone();
    missing.remove("fpn.output.3.weight");
    let e = TrackOn2Model::from_weights(&missing, None, None, None).unwrap_err();
    assert!(e.contains("fpn.output.3.weight"), "{e}");
}

#[test]
fn backbone_weights_refused_before_compute() {
    let Some(w) = manifest_weights(384) else {
        return;
    };
    // no DINOv3 weights at all (what the released file holds)
    let mut bare = Weights::new();
    for (k, t) in w
        .iter()
        .filter(|(k, _)| !k.starts_with("backbone.vit_encoder.dinov3."))
    {
        bare.insert(k, t.clone());
    }
    let e = TrackOn2Model::from_weights(&bare, None, None, None).unwrap_err();
    assert!(e.contains(DINOV3_FOLDER), "{e}");
    // a DINOv3 of another width (ViT-B) does not fit the adapter
    let wrong = manifest_weights(768).unwrap();
    let e = TrackOn2Model::from_weights(&wrong, None, None, None).unwrap_err();
    assert!(e.contains(DINOV3_FOLDER), "{e}");
    // the CLI path: a missing folder and a non-DINOv3 file
    let Some(dir) = trackon_testkit::golden("trackon2") else {
        return;
    };
    let mut opts = LoadOptions::new(dir.join("checkpoint.pt"));
    let e = AnyModel::load(&opts).unwrap_err();
    assert!(
        e.contains(DINOV3_FOLDER) && e.contains("--backbone-weights"),
        "{e}"
    );
    opts.backbone_weights = Some(dir.join("no-such-folder"));
    let e = AnyModel::load(&opts).unwrap_err();
    assert!(e.contains(DINOV3_FOLDER), "{e}");
    opts.backbone_weights = Some(dir.join("weights.safetensors"));
    let e = AnyModel::load(&opts).unwrap_err();
    assert!(e.contains(DINOV3_FOLDER) && e.contains("not DINOv3"), "{e}");
    opts.backbone_weights = Some(dir.join("dinov3"));
    opts.method = MethodChoice::Force(trackon_model::engine::Method::TrackOn);
    let e = AnyModel::load(&opts).unwrap_err();
    assert!(e.contains("trackon2 checkpoint"), "{e}");
}

#[test]
fn bare_safetensors_backbone_infers_the_config() {
    let f = fixture_or_skip!();
    let mut opts = LoadOptions::new(f.dir.join("checkpoint.pt"));
    opts.backbone_weights = Some(f.dir.join("dinov3/model.safetensors"));
    opts.config = Some(f.dir.join("config.json"));
    // inferred heads are C / 64 = 1 here (the golden ViT has 2): the layer
    // shapes still fit, so it loads; the config.json route is what pins heads
    let any = AnyModel::load(&opts).expect("bare safetensors");
    let m = any.as_trackon2().unwrap();
    assert_eq!(m.cfg.dinov3.hidden_size, 96);
    assert_eq!(m.cfg.dinov3.num_hidden_layers, 4);
    assert_eq!(m.cfg.dinov3.num_register_tokens, 4);
    assert!(m.cfg.dinov3.use_gated_mlp && !m.cfg.dinov3.key_bias);
}

/// The layout behind `trackon bench --method trackon2`'s random weights is
/// the released checkpoint's (every name, shape and dtype of the manifest,
/// in its order) at the released configuration, and the golden case's
/// (tracker and DINOv3 folder) at the golden configuration.
#[test]
fn random_weight_layout_is_the_released_and_golden_layout() {
    use trackon_model::checkpoint::DType;
    use trackon_model::trackon2::layout::{dinov3_tensors, expected_tensors};
    use trackon_model::trackon2::{Dinov3Config, TrackOn2Config};
    let dtype = |d: DType| if d == DType::F32 { "float32" } else { "int64" };
    if let Some(path) = trackon_testkit::golden("trackon2_official/manifest.json") {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let want: Vec<(String, Vec<usize>, String)> = v["tensors"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, t)| {
                (
                    k.clone(),
                    serde_json::from_value(t["shape"].clone()).unwrap(),
                    t["dtype"].as_str().unwrap().to_string(),
                )
            })
            .collect();
        // (serde_json's map is sorted by name: compare sorted)
        let mut got: Vec<(String, Vec<usize>, String)> =
            expected_tensors(&TrackOn2Config::released())
                .into_iter()
                .map(|s| (s.name, s.shape, dtype(s.dtype).to_string()))
                .collect();
        got.sort();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g, w);
        }
    }
    let Some(dir) = trackon_testkit::golden("trackon2") else {
        return;
    };
    let shapes = |file: PathBuf| -> Vec<(String, Vec<usize>)> {
        let bytes = std::fs::read(file).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut v: Vec<(String, Vec<usize>)> = st
            .tensors()
            .into_iter()
            .map(|(k, t)| (k, t.shape().to_vec()))
            .collect();
        v.sort();
        v
    };
    let sorted = |specs: Vec<trackon_model::config::TensorSpec>| {
        let mut v: Vec<(String, Vec<usize>)> =
            specs.into_iter().map(|s| (s.name, s.shape)).collect();
        v.sort();
        v
    };
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let mut cfg_json = json.clone();
    cfg_json["args"]["conv_inplane"] = 16.into();
    let c = TrackOn2Config::for_random_weights(Some(&cfg_json)).unwrap();
    assert_eq!(
        sorted(expected_tensors(&c)),
        shapes(dir.join("weights.safetensors"))
    );
    let d = Dinov3Config::from_json(&json["dinov3"]).unwrap();
    assert_eq!(
        sorted(dinov3_tensors(&d, "")),
        shapes(dir.join("dinov3/model.safetensors"))
    );
}
