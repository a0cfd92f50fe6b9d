//! End-to-end runs of the `trackon` binary on the golden tiny case and on
//! bad input.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

fn golden() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/golden"))
}

fn tiny(name: &str) -> PathBuf {
    golden().join("tiny").join(name)
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_trackon"))
}

/// A scratch directory unique to this test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trackon-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The golden user queries as a `t,x,y` file.
fn query_file(dir: &Path) -> PathBuf {
    let bytes = std::fs::read(tiny("inputs.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let q = st.tensor("queries").unwrap();
    let v: Vec<f32> = q
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let mut s = String::from("t,x,y\n");
    for r in v.chunks_exact(3) {
        s.push_str(&format!("{},{},{}\n", r[0], r[1], r[2]));
    }
    let p = dir.join("queries.csv");
    std::fs::write(&p, s).unwrap();
    p
}

/// The golden video as raw rgb24 bytes, (T, H, W, 3).
fn video() -> (Vec<u8>, usize, usize, usize) {
    let bytes = std::fs::read(tiny("inputs.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor("video").unwrap();
    let s = v.shape();
    (v.data().to_vec(), s[0], s[1], s[2])
}

fn run_with_stdin(mut cmd: Command, input: &[u8]) -> Output {
    let mut child = cmd
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let data = input.to_vec();
    let writer = std::thread::spawn(move || {
        let _ = stdin.write_all(&data);
    });
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap();
    out
}

fn track_args(cmd: &mut Command, ckpt: &Path, queries: &Path) {
    cmd.args(["track", "--checkpoint"])
        .arg(ckpt)
        .arg("--config")
        .arg(tiny("config.json"))
        .arg("--queries")
        .arg(queries)
        .arg("--no-progress");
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

#[test]
fn dir_raw_and_ppm_inputs_and_both_checkpoint_formats_agree_with_the_reference() {
    let dir = scratch("agree");
    let q = query_file(&dir);
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.arg("--frames").arg(tiny("frames"));
    let from_dir = ok(&c.output().unwrap());

    let mut c = bin();
    track_args(&mut c, &tiny("weights.safetensors"), &q);
    c.arg("--frames").arg(tiny("frames"));
    assert_eq!(
        ok(&c.output().unwrap()),
        from_dir,
        ".pt and .safetensors differ"
    );

    let (raw, t, h, w) = video();
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.args(["--stdin", "--size", &format!("{w}x{h}")]);
    assert_eq!(
        ok(&run_with_stdin(c, &raw)),
        from_dir,
        "raw rgb24 differs from the frames directory"
    );

    let mut ppm = Vec::new();
    for f in raw.chunks_exact(h * w * 3) {
        ppm.extend_from_slice(format!("P6\n{w} {h}\n255\n").as_bytes());
        ppm.extend_from_slice(f);
    }
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.arg("--stdin");
    assert_eq!(
        ok(&run_with_stdin(c, &ppm)),
        from_dir,
        "PPM stream differs from the frames directory"
    );

    // Against the reference's outputs, where its margins are stable.
    let ob = std::fs::read(tiny("outputs.safetensors")).unwrap();
    let o = safetensors::SafeTensors::deserialize(&ob).unwrap();
    let f32s = |n: &str| -> Vec<f32> {
        o.tensor(n)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    };
    let pts = f32s("points");
    let vis: Vec<bool> = o
        .tensor("visibility")
        .unwrap()
        .data()
        .iter()
        .map(|&b| b != 0)
        .collect();
    let ib = std::fs::read(tiny("internals.safetensors")).unwrap();
    let i = safetensors::SafeTensors::deserialize(&ib).unwrap();
    let m = |n: &str| -> Vec<f32> {
        i.tensor(n)
            .unwrap()
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    };
    let (c2m, vism) = (m("margins.c2_top1_top2"), m("margins.vis_abs"));
    let n_all = c2m.len() / t;
    let lines: Vec<serde_json::Value> = from_dir
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), t);
    let nu = vis.len() / t;
    let starts = [0usize, 0, 0, 2, 3, 5];
    let mut compared = 0;
    for (f, line) in lines.iter().enumerate() {
        assert_eq!(line["frame"], f);
        let p = line["points"].as_array().unwrap();
        assert_eq!(p.len(), nu);
        for q in 0..nu {
            if f < starts[q] {
                assert!(p[q].is_null());
                continue;
            }
            if !(starts[q]..=f).all(|s| c2m[s * n_all + q] > 1e-4 && vism[s * n_all + q] > 1e-4) {
                continue;
            }
            let (x, y) = (
                p[q][0].as_f64().unwrap() as f32,
                p[q][1].as_f64().unwrap() as f32,
            );
            assert!(
                (x - pts[(f * nu + q) * 2]).abs() < 0.01
                    && (y - pts[(f * nu + q) * 2 + 1]).abs() < 0.01,
                "frame {f} query {q}"
            );
            assert_eq!(p[q][2].as_bool().unwrap(), vis[f * nu + q]);
            compared += 1;
        }
    }
    assert!(compared >= 40, "{compared}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn converted_checkpoints_track_like_the_original_and_inspect_validates() {
    let dir = scratch("convert");
    let q = query_file(&dir);
    let st = dir.join("converted.safetensors");
    let out = bin()
        .arg("convert")
        .arg(tiny("checkpoint.pt"))
        .arg(&st)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = |ckpt: &Path| {
        let mut c = bin();
        track_args(&mut c, ckpt, &q);
        c.arg("--frames").arg(tiny("frames"));
        ok(&c.output().unwrap())
    };
    assert_eq!(
        run(&st),
        run(&tiny("checkpoint.pt")),
        "f32 conversion changed the tracks"
    );

    let st16 = dir.join("converted-f16.safetensors");
    let out = bin()
        .arg("convert")
        .arg(tiny("checkpoint.pt"))
        .arg(&st16)
        .args(["--dtype", "f16"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let (a, b) = (
        std::fs::metadata(&st).unwrap().len(),
        std::fs::metadata(&st16).unwrap().len(),
    );
    assert!(
        b * 10 < a * 6,
        "f16 file ({b} bytes) is not about half of f32 ({a})"
    );

    let out = bin()
        .arg("inspect")
        .arg(tiny("checkpoint.pt"))
        .arg("--json")
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&ok_bytes(&out)).unwrap();
    assert_eq!(v["valid"], true);
    assert_eq!(v["summary"]["tensors"], 641);
    assert_eq!(v["config"]["args"]["transformer_embedding_dim"], 64);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn ok_bytes(out: &Output) -> Vec<u8> {
    assert!(
        out.status.success(),
        "exit {:?}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout.clone()
}

/// `trackon bench --json` on the tiny configuration (random weights): the
/// documented keys are there, the stage names are the issue's, and every
/// measured frame makes exactly one heap allocation (its result) with one
/// thread; with two, at most one frame shows a late pool miss.
#[test]
fn bench_json_reports_stages_and_no_steady_state_allocation() {
    for threads in ["1", "2"] {
        let out = bin()
            .args(["bench", "--config"])
            .arg(tiny("config.json"))
            .args(["--frames", "6", "--warmup", "8", "--queries", "5"])
            .args(["--memory-size", "6", "--threads", threads, "--json"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("bench JSON");
        for key in [
            "median_frame_seconds",
            "peak_rss_mib",
            "gflop_per_frame",
            "gflop_per_second",
        ] {
            assert!(
                doc[key].as_f64().is_some_and(|v| v > 0.0),
                "{key}: {}",
                doc[key]
            );
        }
        for stage in [
            "backbone",
            "query_decoder",
            "rerank",
            "correlation",
            "spatial_memory_read",
            "memory_write",
            "offset_head",
            "feature_decoder",
            "visibility",
        ] {
            assert!(
                doc["stages"][stage].as_f64().is_some(),
                "stage {stage} missing"
            );
        }
        let allocs = doc["heap_allocations_per_frame"]
            .as_array()
            .expect("allocations");
        assert_eq!(allocs.len(), 6);
        // One thread: exactly the result. Two: one late pool miss allowed
        // (a new concurrent maximum under some interleaving).
        let extra = allocs.iter().filter(|a| a.as_u64() != Some(1)).count();
        assert!(
            extra <= usize::from(threads == "2") && allocs.iter().all(|a| a.as_u64() >= Some(1)),
            "{threads} thread(s): allocations per steady-state frame {allocs:?}"
        );
    }
}
