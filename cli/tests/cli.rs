//! End-to-end runs of the `trackon` binary on the tiny case: on the
//! repository's `testdata/tiny` (checkpoint, config, frames) always, and
//! against the reference's outputs when the golden data is present.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

/// A file of the tiny case in the repository (`testdata/tiny`).
fn tiny(name: &str) -> PathBuf {
    trackon_testkit::testdata(&format!("tiny/{name}"))
}

/// A golden file of the tiny case, or `None` (skip; see `trackon_testkit`).
fn golden_tiny(name: &str) -> Option<PathBuf> {
    trackon_testkit::golden(&format!("tiny/{name}"))
}

/// Six queries inside the 160×120 tiny frames, starting at frames 0, 0, 0,
/// 2, 3 and 5 as the golden case's do.
const QUERIES: [[f32; 3]; 6] = [
    [0.0, 80.0, 60.0],
    [0.0, 20.5, 30.0],
    [0.0, 150.0, 100.0],
    [2.0, 40.0, 90.0],
    [3.0, 100.0, 20.0],
    [5.0, 60.0, 110.0],
];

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

/// The golden user queries (`inputs.safetensors`), `(t, x, y)`.
fn golden_queries(inputs: &Path) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(inputs).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let q = st.tensor("queries").unwrap();
    let v: Vec<f32> = q
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    v.chunks_exact(3).map(|r| [r[0], r[1], r[2]]).collect()
}

/// `queries` as a `t,x,y` file in `dir`.
fn query_file(dir: &Path, queries: &[[f32; 3]]) -> PathBuf {
    let mut s = String::from("t,x,y\n");
    for r in queries {
        s.push_str(&format!("{},{},{}\n", r[0], r[1], r[2]));
    }
    let p = dir.join("queries.csv");
    std::fs::write(&p, s).unwrap();
    p
}

/// The tiny video (its lossless PNG frames) as raw rgb24 bytes, (T, H, W, 3).
fn video() -> (Vec<u8>, usize, usize, usize) {
    let (mut bytes, mut hw) = (Vec::new(), (0, 0));
    for t in 0..10 {
        let img = image::open(tiny(&format!("frames/{t:06}.png")))
            .unwrap()
            .to_rgb8();
        hw = (img.height() as usize, img.width() as usize);
        bytes.extend_from_slice(img.as_raw());
    }
    (bytes, 10, hw.0, hw.1)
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

/// The optimisations that skip work no output reads, or only move data,
/// give the bits of the reference's way: the memory slots that no live row
/// reads (the late starts of [`QUERIES`] leave masked slots in both
/// memories for several frames; `TRACKON_NO_OPT=live_rows` computes every
/// slot), the c3 and c4 tokens of the adapter's last block (`final_c2`),
/// and the column-major A packer of the token projection (`pack_a_cols`).
/// The points are printed at full f32 precision, on 1 and 2 threads.
#[test]
fn exact_optimisations_keep_every_bit() {
    let dir = scratch("exact-opts");
    let q = query_file(&dir, &QUERIES);
    for threads in ["1", "2"] {
        let run = |no_opt: Option<&str>| {
            let mut c = bin();
            track_args(&mut c, &tiny("checkpoint.pt"), &q);
            c.arg("--frames")
                .arg(tiny("frames"))
                .args(["--grid", "3", "--threads", threads]);
            if let Some(v) = no_opt {
                c.env("TRACKON_NO_OPT", v);
            }
            ok(&c.output().unwrap())
        };
        let skipped = run(None);
        assert_eq!(skipped.lines().count(), 10);
        for switch in ["live_rows", "final_c2", "pack_a_cols"] {
            assert_eq!(run(Some(switch)), skipped, "{switch}, {threads} threads");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn dir_raw_and_ppm_inputs_and_both_checkpoint_formats_agree_with_the_reference() {
    let Some(outputs) = golden_tiny("outputs.safetensors") else {
        return;
    };
    let dir = scratch("agree");
    let q = query_file(
        &dir,
        &golden_queries(&golden_tiny("inputs.safetensors").unwrap()),
    );
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.arg("--frames").arg(tiny("frames"));
    let from_dir = ok(&c.output().unwrap());

    let mut c = bin();
    track_args(&mut c, &golden_tiny("weights.safetensors").unwrap(), &q);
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
    let ob = std::fs::read(&outputs).unwrap();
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
    let ib = std::fs::read(golden_tiny("internals.safetensors").unwrap()).unwrap();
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
    let q = query_file(&dir, &QUERIES);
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

/// The points of every JSONL line: `[frame][query]` → `Some((x, y, visible))`
/// or `None` before the query's start; asserts the line layout.
fn jsonl_points(out: &str, n_queries: usize) -> Vec<Vec<Option<(f64, f64, bool)>>> {
    out.lines()
        .enumerate()
        .map(|(t, l)| {
            let v: serde_json::Value = serde_json::from_str(l).expect("JSON line");
            assert_eq!(v["frame"], t, "frame index of line {t}");
            let pts = v["points"].as_array().expect("points");
            assert_eq!(pts.len(), n_queries, "frame {t}: one entry per query");
            pts.iter()
                .map(|p| {
                    if p.is_null() {
                        return None;
                    }
                    let (x, y) = (p[0].as_f64().expect("x"), p[1].as_f64().expect("y"));
                    assert!(x.is_finite() && y.is_finite(), "frame {t}: {p}");
                    Some((x, y, p[2].as_bool().expect("visible")))
                })
                .collect()
        })
        .collect()
}

/// `trackon track` on the repository's tiny case with [`QUERIES`] from the
/// frames directory, plus `extra` arguments; returns the output.
fn track_testdata(dir: &Path, extra: &[&str]) -> Output {
    let q = query_file(dir, &QUERIES);
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.arg("--frames").arg(tiny("frames")).args(extra);
    c.output().unwrap()
}

/// Without any golden data: the repository's tiny checkpoint tracks its
/// frames from a directory, a raw rgb24 stream and a PPM stream alike, one
/// line per frame, `null` exactly before each query's start frame.
#[test]
fn testdata_tracks_alike_from_dir_raw_and_ppm() {
    let dir = scratch("testdata");
    let from_dir = ok(&track_testdata(&dir, &[]));
    let pts = jsonl_points(&from_dir, QUERIES.len());
    assert_eq!(pts.len(), 10, "one line per frame");
    for (t, frame) in pts.iter().enumerate() {
        for (q, p) in frame.iter().enumerate() {
            assert_eq!(
                p.is_some(),
                t >= QUERIES[q][0] as usize,
                "frame {t} query {q}"
            );
        }
    }
    let q = query_file(&dir, &QUERIES);
    let (raw, t, h, w) = video();
    assert_eq!((t, h, w), (10, 120, 160));
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.args(["--stdin", "--size", &format!("{w}x{h}")]);
    assert_eq!(ok(&run_with_stdin(c, &raw)), from_dir, "raw rgb24 differs");
    let mut ppm = Vec::new();
    for f in raw.chunks_exact(h * w * 3) {
        ppm.extend_from_slice(format!("P6\n{w} {h}\n255\n").as_bytes());
        ppm.extend_from_slice(f);
    }
    let mut c = bin();
    track_args(&mut c, &tiny("checkpoint.pt"), &q);
    c.arg("--stdin");
    assert_eq!(ok(&run_with_stdin(c, &ppm)), from_dir, "PPM stream differs");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--overlay DIR` writes one PNG per frame, of the frame's size, with the
/// tracks drawn on it (it differs from the input frame), and the tracks on
/// stdout are those of a run without it.
#[test]
fn overlay_writes_one_drawn_png_per_frame() {
    let dir = scratch("overlay");
    let plain = ok(&track_testdata(&dir, &[]));
    let ov = dir.join("overlay");
    let out = track_testdata(&dir, &["--overlay", ov.to_str().unwrap()]);
    assert_eq!(ok(&out), plain, "--overlay changed the tracks");
    let mut names: Vec<_> = std::fs::read_dir(&ov)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(names.len(), 10, "one overlay per frame: {names:?}");
    for (t, name) in names.iter().enumerate() {
        assert!(name.ends_with(".png"), "{name}");
        let drawn = image::open(ov.join(name)).expect("overlay PNG").to_rgb8();
        let input = image::open(tiny(&format!("frames/{t:06}.png")))
            .unwrap()
            .to_rgb8();
        assert_eq!(drawn.dimensions(), input.dimensions(), "{name}");
        let changed = drawn
            .as_raw()
            .chunks_exact(3)
            .zip(input.as_raw().chunks_exact(3))
            .filter(|(a, b)| a != b)
            .count();
        assert!(changed > 0, "{name}: nothing drawn on frame {t}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--progress` (even though stderr is not a terminal here) reports every
/// frame on stderr, ending at `frame 10/10`, and leaves stdout untouched.
#[test]
fn progress_reports_on_stderr_only() {
    let dir = scratch("progress");
    let plain = track_testdata(&dir, &[]);
    let quiet = String::from_utf8(plain.stderr.clone()).unwrap();
    assert!(
        !quiet.contains('\r') && !quiet.contains("frame 1/10"),
        "--no-progress printed a progress line: {quiet:?}"
    );
    let out = track_testdata(&dir, &["--progress"]);
    assert_eq!(ok(&out), ok(&plain), "--progress changed stdout");
    let err = String::from_utf8(out.stderr).unwrap();
    for t in 1..=10 {
        assert!(
            err.contains(&format!("frame {t}/10 ")),
            "frame {t} not reported: {err:?}"
        );
    }
    assert!(err.contains("\rframe 10/10 "), "{err:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--precision f16` through the CLI: it tracks (one finite line per
/// frame), its tracks differ from f32's (a silent fall-back to f32 storage
/// would give the same bytes; `model/tests/alloc.rs` checks the memory
/// kept), and they stay close to f32's for most points.
#[test]
fn precision_f16_tracks_close_to_f32() {
    let dir = scratch("f16");
    let f32_out = ok(&track_testdata(&dir, &["--precision", "f32"]));
    let f16_out = ok(&track_testdata(&dir, &["--precision", "f16"]));
    assert_ne!(f16_out, f32_out, "f16 storage gave f32's output");
    let (a, b) = (
        jsonl_points(&f32_out, QUERIES.len()),
        jsonl_points(&f16_out, QUERIES.len()),
    );
    assert_eq!((a.len(), b.len()), (10, 10));
    let mut d: Vec<f64> = Vec::new();
    for (fa, fb) in a.iter().zip(&b) {
        for (pa, pb) in fa.iter().zip(fb) {
            assert_eq!(pa.is_some(), pb.is_some());
            if let (Some(pa), Some(pb)) = (pa, pb) {
                d.push(((pa.0 - pb.0).powi(2) + (pa.1 - pb.1).powi(2)).sqrt());
            }
        }
    }
    assert_eq!(d.len(), 50);
    d.sort_by(f64::total_cmp);
    eprintln!(
        "f16 vs f32 through the CLI: median {:.4} px, max {:.3} px",
        d[25], d[49]
    );
    assert!(d[25] < 0.1, "f16 median distance to f32 {} px", d[25]);
    std::fs::remove_dir_all(&dir).unwrap();
}
