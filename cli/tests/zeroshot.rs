//! `trackon track|eval|bench --method zeroshot` end to end on the golden
//! zero-shot cases, and its refusals of bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use trackon_model::checkpoint::safetensors::StoreDtype;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_trackon"))
}

/// A scratch directory unique to this test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trackon-zs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

/// Asserts a failure with exit code `code` whose stderr contains every
/// one of `needles`; returns stderr.
fn fails(out: &Output, code: i32, needles: &[&str]) -> String {
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(out.status.code(), Some(code), "stderr: {err}");
    for n in needles {
        assert!(err.contains(n), "stderr lacks `{n}`: {err}");
    }
    assert!(!err.contains("panicked"), "panic: {err}");
    err
}

/// `(t, x, y)` queries, the points `(T, N, 2)` and margins `(T, N)` of a case.
struct Reference {
    queries: Vec<[f32; 3]>,
    points: Vec<f32>,
    margins: Vec<f32>,
}

fn f32s(st: &safetensors::SafeTensors, k: &str) -> Vec<f32> {
    st.tensor(k)
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn reference(dir: &Path) -> Reference {
    let bytes = std::fs::read(dir.join("reference.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    Reference {
        queries: f32s(&st, "inputs.queries")
            .chunks_exact(3)
            .map(|q| [q[0], q[1], q[2]])
            .collect(),
        points: f32s(&st, "points"),
        margins: f32s(&st, "top1_top2_margin"),
    }
}

#[test]
fn track_reports_the_reference_points_from_each_start_frame() {
    let Some(dir) = trackon_testkit::golden("zeroshot/dinov2reg_s_14") else {
        return;
    };
    let r = reference(&dir);
    let tmp = scratch("track");
    // The frames directory holds the PNGs (and other files, ignored).
    let frames = tmp.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "png") {
            std::fs::copy(&p, frames.join(p.file_name().unwrap())).unwrap();
        }
    }
    let mut qs = String::new();
    for q in &r.queries {
        qs.push_str(&format!("{},{},{}\n", q[0], q[1], q[2]));
    }
    let qfile = tmp.join("q.csv");
    std::fs::write(&qfile, qs).unwrap();
    let out = bin()
        .args([
            "track",
            "--method",
            "zeroshot",
            "--feature-size",
            "24x20",
            "--checkpoint",
        ])
        .arg(dir.join("weights.safetensors"))
        .arg("--frames")
        .arg(&frames)
        .arg("--queries")
        .arg(&qfile)
        .args(["--no-progress", "--threads", "1"])
        .output()
        .unwrap();
    let text = ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("dinov2reg"),
        "the chosen family is said: {err}"
    );
    let n = r.queries.len();
    let mut lines = 0;
    let mut compared = 0;
    for (t, line) in text.lines().enumerate() {
        lines += 1;
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["frame"], t);
        let pts = v["points"].as_array().unwrap();
        assert_eq!(pts.len(), n);
        for (i, p) in pts.iter().enumerate() {
            if (t as f32) < r.queries[i][0] {
                assert!(p.is_null(), "query {i} before its start at frame {t}");
                continue;
            }
            assert_eq!(p[2], true, "zero-shot points are always visible");
            if r.margins[t * n + i] > 1e-5 {
                let (x, y) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
                let (wx, wy) = (
                    r.points[(t * n + i) * 2] as f64,
                    r.points[(t * n + i) * 2 + 1] as f64,
                );
                assert!(
                    (x - wx).abs() < 1e-3 && (y - wy).abs() < 1e-3,
                    "frame {t} query {i}: ({x}, {y}) vs ({wx}, {wy})"
                );
                compared += 1;
            }
        }
    }
    assert_eq!(lines, 6);
    assert!(compared > 0);
}

#[test]
fn eval_reproduces_the_reference_metrics() {
    let (Some(eval), Some(case)) = (
        trackon_testkit::golden("zeroshot/eval"),
        trackon_testkit::golden("zeroshot/dinov2_s_14"),
    ) else {
        return;
    };
    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(eval.join("zeroshot_davis_expected.json")).unwrap(),
    )
    .unwrap();
    let tmp = scratch("eval");
    let json = tmp.join("out.json");
    let out = bin()
        .args(["eval", "--method", "zeroshot", "--checkpoint"])
        .arg(case.join("weights.safetensors"))
        .arg("--dataset")
        .arg(eval.join("zeroshot_davis.pkl"))
        .arg("--json")
        .arg(&json)
        .args(["--no-progress", "--threads", "1"])
        .output()
        .unwrap();
    let text = ok(&out);
    // δavg first in the table, the visibility metrics labelled.
    let table: Vec<&str> = text
        .lines()
        .skip_while(|l| !l.starts_with("metric"))
        .collect();
    assert!(table[1].starts_with("average_pts_within_thresh"), "{text}");
    assert!(
        table
            .iter()
            .filter(|l| l.starts_with("average_jaccard") || l.starts_with("occlusion_accuracy"))
            .all(|l| l.contains("meaningless")),
        "{text}"
    );
    let got: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9;
    let avg = got["average"].as_object().unwrap();
    let mean = want["mean"].as_object().unwrap();
    assert_eq!(avg.len(), mean.len());
    for (k, v) in mean {
        let g = avg[k].as_f64().unwrap_or(f64::NAN);
        assert!(close(g, v.as_f64().unwrap()), "mean {k}: {g} vs {v}");
    }
    let videos = got["videos"].as_array().unwrap();
    let per = want["per_video"].as_object().unwrap();
    assert_eq!(videos.len(), per.len());
    for v in videos {
        let name = v["name"].as_str().unwrap();
        for (k, w) in per[name].as_object().unwrap() {
            let g = v["metrics"][k].as_f64().unwrap_or(f64::NAN);
            assert!(close(g, w.as_f64().unwrap()), "{name} {k}: {g} vs {w}");
        }
    }
}

#[test]
fn bad_input_is_refused_before_compute() {
    let (Some(case), Some(tiny)) = (
        trackon_testkit::golden("zeroshot/dinov2_s_14"),
        trackon_testkit::golden("tiny"),
    ) else {
        return;
    };
    let tmp = scratch("bad");
    let frames = tmp.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    std::fs::copy(case.join("frame_000.png"), frames.join("0.png")).unwrap();
    let track = |ckpt: &Path, extra: &[&str]| {
        bin()
            .args(["track", "--checkpoint"])
            .arg(ckpt)
            .arg("--frames")
            .arg(&frames)
            .args(["--query", "0,10,10", "--no-progress"])
            .args(extra)
            .output()
            .unwrap()
    };
    let w = case.join("weights.safetensors");
    // A family that contradicts the keys: both are named.
    let out = track(&w, &["--method", "zeroshot", "--backbone", "dino_s_16"]);
    fails(&out, 1, &["dino_s_16", "dinov2", "LayerScale"]);
    // Unknown layout (a Track-On checkpoint): expected vs found.
    let out = track(&tiny.join("weights.safetensors"), &["--method", "zeroshot"]);
    fails(&out, 1, &["unknown checkpoint layout", "expected", "found"]);
    // An input over the frame limits.
    let out = track(&w, &["--method", "zeroshot", "--feature-size", "2000"]);
    fails(&out, 1, &["frame limits"]);
    // Zero-shot flags with another method; an unknown backbone name.
    let out = track(&w, &["--method", "trackon", "--backbone", "dinov2_s_14"]);
    fails(&out, 2, &["--method zeroshot"]);
    let out = track(&w, &["--method", "zeroshot", "--backbone", "vit_huge"]);
    fails(&out, 2, &["dinov2_s_14"]);
    // Inconsistent shapes: a block's qkv of the wrong width.
    let mut weights = trackon_model::Weights::from_safetensors_file(&w).unwrap();
    let t = weights.remove("blocks.1.attn.qkv.weight").unwrap();
    weights.insert(
        "blocks.1.attn.qkv.weight",
        trackon_model::Tensor::new(vec![3 * 128, 64], t.data[..3 * 128 * 64].to_vec()),
    );
    let bad = tmp.join("bad.safetensors");
    trackon_model::checkpoint::safetensors::write_file(&weights, &bad, StoreDtype::F32, None)
        .unwrap();
    let out = track(&bad, &["--method", "zeroshot"]);
    fails(
        &out,
        1,
        &["blocks.1.attn.qkv.weight", "[384, 128]", "[384, 64]"],
    );
}

#[test]
fn bench_reports_the_zero_shot_stages() {
    let out = bin()
        .args([
            "bench",
            "--method",
            "zeroshot",
            "--backbone",
            "dinov2_s_14",
            "--feature-size",
            "4",
            "--frames",
            "1",
            "--warmup",
            "0",
            "--threads",
            "1",
            "--json",
        ])
        .output()
        .unwrap();
    let text = ok(&out);
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(v["method"], "zeroshot");
    assert!(v["gflop_per_frame"].as_f64().unwrap() > 0.0);
    assert!(v["median_frame_seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(v["frame_size"], serde_json::json!([56, 56]));
}
