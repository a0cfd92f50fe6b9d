//! `trackon track` with a Track-On2 checkpoint on the golden case: method
//! recognised and said on stderr, the points of the official Predictor, and
//! the refusal without the DINOv3 weights.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_trackon"))
}

/// `c` given the golden case's model in `dir`: the checkpoint, the DINOv3
/// folder and the configuration.
fn golden_model<'c>(c: &'c mut Command, dir: &std::path::Path) -> &'c mut Command {
    c.arg("--checkpoint")
        .arg(dir.join("checkpoint.pt"))
        .arg("--backbone-weights")
        .arg(dir.join("dinov3"))
        .arg("--config")
        .arg(dir.join("config.json"))
}

fn tensor(dir: &std::path::Path, file: &str, name: &str) -> (Vec<usize>, Vec<u8>) {
    let bytes = std::fs::read(dir.join(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    (t.shape().to_vec(), t.data().to_vec())
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn track_golden_case_matches_the_official_predictor() {
    let Some(dir) = trackon_testkit::golden("trackon2") else {
        return;
    };
    let (qs, qb) = tensor(&dir, "inputs.safetensors", "queries");
    let q = f32s(&qb);
    let scratch: PathBuf =
        std::env::temp_dir().join(format!("trackon2-cli-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    let qfile = scratch.join("q.csv");
    let mut s = String::from("t,x,y\n");
    for r in q.chunks_exact(3) {
        s.push_str(&format!("{},{},{}\n", r[0], r[1], r[2]));
    }
    std::fs::write(&qfile, s).unwrap();
    // `track` on the golden case, with `TRACKON_NO_OPT` set to `no_opt`
    let track = |no_opt: Option<&str>| {
        let mut c = bin();
        golden_model(c.arg("track"), &dir)
            .arg("--frames")
            .arg(dir.join("frames"))
            .arg("--queries")
            .arg(&qfile)
            .args(["--threads", "1", "--no-progress"]);
        if let Some(v) = no_opt {
            c.env("TRACKON_NO_OPT", v);
        }
        c.output().unwrap()
    };
    let out = track(None);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("method trackon2"), "{stderr}");
    let (_, pb) = tensor(&dir, "outputs.safetensors", "points");
    let pts = f32s(&pb);
    let nq = qs[0];
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with("{\"frame\""))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 10);
    let mut compared = 0;
    for (t, l) in lines.iter().enumerate() {
        let p = l["points"].as_array().unwrap();
        assert_eq!(p.len(), nq);
        for (i, v) in p.iter().enumerate() {
            if (q[3 * i] as usize) > t {
                assert!(v.is_null());
                continue;
            }
            let a = v.as_array().unwrap();
            let (x, y) = (a[0].as_f64().unwrap() as f32, a[1].as_f64().unwrap() as f32);
            let k = (t * nq + i) * 2;
            // as the model test (printed at full f32 precision)
            assert!(
                (x - pts[k]).abs() <= 1e-3 && (y - pts[k + 1]).abs() <= 1e-3,
                "frame {t} query {i}"
            );
            compared += 1;
        }
    }
    assert!(compared > 40);
    // Skipping the masked memory slots (the late starts leave some) gives
    // the bits of computing every slot: the points are printed at full
    // f32 precision.
    let all_rows = track(Some("live_rows"));
    assert!(all_rows.status.success());
    assert!(
        all_rows.stdout == out.stdout,
        "TRACKON_NO_OPT=live_rows changed the points"
    );
    // without the DINOv3 weights: refused, naming the folder to obtain
    let out = bin()
        .arg("track")
        .arg("--checkpoint")
        .arg(dir.join("checkpoint.pt"))
        .arg("--frames")
        .arg(dir.join("frames"))
        .args(["--query", "0,10,10"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("facebook/dinov3-vits16plus-pretrain-lvd1689m"),
        "{stderr}"
    );
    assert!(out.stdout.is_empty());
    let _ = std::fs::remove_dir_all(&scratch);
}

/// A tiny Track-On2 configuration for random weights (D = 32, 64×64 input,
/// a 4-layer 48-wide DINOv3), written to a scratch file.
fn tiny_bench_config() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("trackon2-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("tiny.json");
    let mut v = trackon_model::trackon2::layout::small_config_json();
    v["support_grid"] = serde_json::json!(4);
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

/// `trackon bench --method trackon2` with random weights at a tiny size:
/// the table has Track-On2's stages and every field of v1's bench; the
/// JSON has the keys, the method, the memory and the active queries.
#[test]
fn bench_trackon2_random_weights_reports_every_field() {
    let cfg = tiny_bench_config();
    let run = |json: bool| {
        let mut c = bin();
        c.args(["bench", "--method", "trackon2", "--config"])
            .arg(&cfg)
            .args(["--frames", "1", "--warmup", "0", "--threads", "1"]);
        if json {
            c.arg("--json");
        }
        let out = c.output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let text = run(false);
    for want in [
        "method trackon2",
        "5 user + 21 active queries",
        "K = 3",
        "memory pre-filled",
        "backbone",
        "query_decoder",
        "rerank",
        "correlation",
        "memory_write",
        "offset_head",
        "visibility",
        "frame (median)",
        "CPU ",
        "peak RSS",
        "heap allocations per measured frame",
    ] {
        assert!(text.contains(want), "missing {want:?} in\n{text}");
    }
    // no v1-only stage
    assert!(!text.contains("spatial_memory_read"), "{text}");
    let v: serde_json::Value = serde_json::from_str(run(true).trim()).unwrap();
    assert_eq!(v["method"], "trackon2");
    assert_eq!(v["memory_size"], 3);
    assert_eq!(v["active_queries"], 21);
    assert_eq!(v["frame_size"], serde_json::json!([64, 64]));
    // CPU seconds come from /proc/self/stat in clock ticks (10 ms): a tiny
    // frame may take less than one, so 0 is a valid reading there
    assert!(
        v["median_frame_cpu_seconds"]
            .as_f64()
            .is_some_and(|x| x.is_finite() && x >= 0.0),
        "median_frame_cpu_seconds: {}",
        v["median_frame_cpu_seconds"]
    );
    for key in [
        "median_frame_seconds",
        "gflop_per_frame",
        "gflop_per_second",
        "peak_rss_mib",
    ] {
        assert!(
            v[key].as_f64().is_some_and(|x| x > 0.0),
            "{key}: {}",
            v[key]
        );
    }
    let stages = v["stages"].as_object().unwrap();
    assert_eq!(stages.len(), 7, "{stages:?}");
    // every stage but the memory ring counts operations
    for (name, g) in v["stage_gflop"].as_object().unwrap() {
        assert!(
            name == "memory_write" || g.as_f64().unwrap() > 0.0,
            "{name}: {g}"
        );
    }
    assert_eq!(v["heap_allocations_per_frame"].as_array().unwrap().len(), 1);
}

/// `trackon bench --checkpoint --backbone-weights` on the golden Track-On2
/// case loads it through the common loader; `--backbone-weights` without a
/// checkpoint is refused.
#[test]
fn bench_trackon2_checkpoint_and_refusals() {
    let out = bin()
        .args(["bench", "--method", "trackon2", "--backbone-weights", "x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--checkpoint"));
    let Some(dir) = trackon_testkit::golden("trackon2") else {
        return;
    };
    let out = golden_model(bin().arg("bench"), &dir)
        .args(["--frames", "1", "--warmup", "0", "--threads", "1", "--json"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("method trackon2"), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["method"], "trackon2");
    assert_eq!(v["weights"], "checkpoint");
    assert_eq!(v["memory_size"], 6);
    assert_eq!(v["frame_size"], serde_json::json!([128, 96]));
}
