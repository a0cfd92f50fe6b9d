//! `trackon eval` end to end on the tiny model (`testdata/tiny`): the
//! TAP-Vid DAVIS layout from the golden pickle (when the golden data is
//! present), a Kinetics-layout pickle of JPEG frames written here, presets
//! and flags, errors. The metrics in the JSON are checked
//! against an independent computation on the tracker outputs it records.

use clap::Parser;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use trackon_cli::eval::{EvalArgs, decode_frame, eval};
use trackon_cli::run::Failure;

/// The golden TAP-Vid DAVIS-layout pickle, or `None` (skip; see `trackon_testkit`).
fn tiny_pkl() -> Option<PathBuf> {
    trackon_testkit::golden("metrics/tapvid_davis_tiny.pkl")
}

/// A file of the tiny case in the repository (`testdata/tiny`).
fn tiny(name: &str) -> PathBuf {
    trackon_testkit::testdata(&format!("tiny/{name}"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trackon-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[derive(Parser)]
struct Wrap {
    #[command(flatten)]
    a: EvalArgs,
}

/// `eval` with the tiny checkpoint and configuration plus `extra` flags.
fn run_eval(dataset: &Path, extra: &[&str]) -> Result<(), Failure> {
    let mut argv: Vec<String> = vec![
        "eval".into(),
        "--checkpoint".into(),
        tiny("checkpoint.pt").display().to_string(),
        "--config".into(),
        tiny("config.json").display().to_string(),
        "--dataset".into(),
        dataset.display().to_string(),
        "--no-progress".into(),
    ];
    argv.extend(extra.iter().map(|s| s.to_string()));
    let w = Wrap::try_parse_from(argv).map_err(|e| Failure::Usage(e.to_string()))?;
    eval(w.a)
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// The golden arrays of the tiny DAVIS pickle, per video:
/// (points (N, T, 2), occluded (N, T), N, T).
fn contents() -> HashMap<String, (Vec<f32>, Vec<bool>, usize, usize)> {
    let bytes = std::fs::read(trackon_testkit::golden_or_panic(
        "metrics/tapvid_davis_tiny_contents.safetensors",
    ))
    .unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out = HashMap::new();
    for name in ["bear", "car"] {
        let p = st.tensor(&format!("{name}.points")).unwrap();
        let pts: Vec<f32> = p
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let o = st.tensor(&format!("{name}.occluded")).unwrap();
        let occ: Vec<bool> = o.data().iter().map(|&b| b != 0).collect();
        out.insert(name.to_string(), (pts, occ, p.shape()[0], p.shape()[1]));
    }
    out
}

/// The reference's metrics, written from its definitions, for one video of
/// the JSON (queries and predictions recorded by `--with-predictions`).
fn recompute(
    v: &serde_json::Value,
    pts: &[f32],
    occ: &[bool],
    t: usize,
    strided: bool,
) -> HashMap<String, f64> {
    let queries = v["queries_t_x_y_track"].as_array().unwrap();
    let tracks = v["pred_tracks_xy"].as_array().unwrap();
    let pocc = v["pred_occluded"].as_array().unwrap();
    let (mut n_eval, mut occ_ok, mut vis) = (0.0, 0.0, 0.0);
    let mut within_vis = [0.0f64; 5];
    let mut tp = [0.0f64; 5];
    let mut fp = [0.0f64; 5];
    for (i, q) in queries.iter().enumerate() {
        let tq = q[0].as_u64().unwrap() as usize;
        let track = q[3].as_u64().unwrap() as usize;
        for f in 0..t {
            if f == tq || (!strided && f < tq) {
                continue;
            }
            let g_occ = occ[track * t + f];
            let g = [
                pts[(track * t + f) * 2] * 256.0,
                pts[(track * t + f) * 2 + 1] * 256.0,
            ];
            let p = [
                tracks[i][f][0].as_f64().unwrap() as f32,
                tracks[i][f][1].as_f64().unwrap() as f32,
            ];
            let p_occ = pocc[i][f].as_bool().unwrap();
            n_eval += 1.0;
            occ_ok += f64::from(u8::from(g_occ == p_occ));
            vis += f64::from(u8::from(!g_occ));
            let d2 = (p[0] - g[0]) * (p[0] - g[0]) + (p[1] - g[1]) * (p[1] - g[1]);
            for (j, th) in [1.0f32, 4.0, 16.0, 64.0, 256.0].into_iter().enumerate() {
                let w = d2 < th;
                within_vis[j] += f64::from(u8::from(w && !g_occ));
                tp[j] += f64::from(u8::from(w && !g_occ && !p_occ));
                fp[j] += f64::from(u8::from(!p_occ && (g_occ || !w)));
            }
        }
    }
    let mut m = HashMap::new();
    m.insert("occlusion_accuracy".to_string(), occ_ok / n_eval);
    let (mut aj, mut ad) = (0.0, 0.0);
    for (j, d) in [1, 2, 4, 8, 16].into_iter().enumerate() {
        let pw = within_vis[j] / vis;
        let jac = tp[j] / (vis + fp[j]);
        m.insert(format!("pts_within_{d}"), pw);
        m.insert(format!("jaccard_{d}"), jac);
        aj += jac;
        ad += pw;
    }
    m.insert("average_jaccard".into(), aj / 5.0);
    m.insert("average_pts_within_thresh".into(), ad / 5.0);
    m
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12 || (a.is_nan() && b.is_nan())
}

fn check_against_recomputation(doc: &serde_json::Value, strided: bool) {
    let c = contents();
    let videos = doc["videos"].as_array().unwrap();
    assert_eq!(videos.len(), 2);
    let mut sums: HashMap<String, f64> = HashMap::new();
    for v in videos {
        let name = v["name"].as_str().unwrap();
        let (pts, occ, n, t) = &c[name];
        assert_eq!(v["frames"].as_u64(), Some(*t as u64));
        assert_eq!(v["tracks"].as_u64(), Some(*n as u64));
        // Query sampling: first visible frame of each track / every 5th
        // frame where visible, frame-major.
        let mut want_q = Vec::new();
        if strided {
            for f in (0..*t).step_by(5) {
                want_q.extend((0..*n).filter(|&i| !occ[i * t + f]).map(|i| (f, i)));
            }
        } else {
            want_q
                .extend((0..*n).filter_map(|i| (0..*t).find(|&f| !occ[i * t + f]).map(|f| (f, i))));
        }
        let qs = v["queries_t_x_y_track"].as_array().unwrap();
        let got_q: Vec<(usize, usize)> = qs
            .iter()
            .map(|q| {
                (
                    q[0].as_u64().unwrap() as usize,
                    q[3].as_u64().unwrap() as usize,
                )
            })
            .collect();
        assert_eq!(got_q, want_q, "{name}: queries");
        assert_eq!(v["queries"].as_u64(), Some(want_q.len() as u64));
        for q in qs {
            let (f, i) = (
                q[0].as_u64().unwrap() as usize,
                q[3].as_u64().unwrap() as usize,
            );
            assert_eq!(q[1].as_f64().unwrap() as f32, pts[(i * t + f) * 2] * 256.0);
            assert_eq!(
                q[2].as_f64().unwrap() as f32,
                pts[(i * t + f) * 2 + 1] * 256.0
            );
        }
        let evaluated: usize = got_q
            .iter()
            .map(|&(f, _)| if strided { t - 1 } else { t - 1 - f })
            .sum();
        assert_eq!(
            v["evaluated_points"].as_u64(),
            Some(evaluated as u64),
            "{name}"
        );
        let want = recompute(v, pts, occ, *t, strided);
        let got = v["metrics"].as_object().unwrap();
        assert_eq!(got.len(), 13);
        for (k, w) in &want {
            let g = got[k].as_f64().unwrap_or(f64::NAN);
            assert!(close(g, *w), "{name}: {k}: json {g}, recomputed {w}");
            *sums.entry(k.clone()).or_default() += g;
        }
    }
    let avg = doc["average"].as_object().unwrap();
    for (k, s) in sums {
        let g = avg[&k].as_f64().unwrap_or(f64::NAN);
        assert!(close(g, s / 2.0), "average {k}: {g} vs {}", s / 2.0);
    }
}

#[test]
fn davis_first_and_strided() {
    let Some(pkl) = tiny_pkl() else {
        return;
    };
    let dir = scratch("davis");
    for (mode, strided) in [("first", false), ("strided", true)] {
        let out = dir.join(format!("{mode}.json"));
        run_eval(
            &pkl,
            &[
                "--query-mode",
                mode,
                "--json",
                out.to_str().unwrap(),
                "--with-predictions",
                "--threads",
                "2",
            ],
        )
        .unwrap();
        let doc = read_json(&out);
        assert_eq!(doc["kind"], "davis");
        assert_eq!(doc["query_mode"], mode);
        assert_eq!(doc["num_videos"], 2);
        assert_eq!(doc["settings"]["memory_size"], 48);
        assert_eq!(doc["settings"]["support_grid"], 20);
        assert_eq!(doc["settings"]["resize_filter"], "lanczos");
        assert!((doc["settings"]["visibility_threshold"].as_f64().unwrap() - 0.8).abs() < 1e-6);
        let names: Vec<&str> = doc["videos"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v["name"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["bear", "car"]);
        check_against_recomputation(&doc, strided);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn presets_flags_and_max_videos() {
    let Some(pkl) = tiny_pkl() else {
        return;
    };
    let dir = scratch("presets");
    let out = dir.join("a.json");
    let o = out.to_str().unwrap();
    run_eval(
        &pkl,
        &[
            "--kind",
            "rgb_stacking",
            "--max-videos",
            "1",
            "--support-grid",
            "0",
            "--json",
            o,
        ],
    )
    .unwrap();
    let doc = read_json(&out);
    assert_eq!(doc["kind"], "rgb_stacking");
    assert_eq!(doc["settings"]["memory_size"], 80);
    assert!((doc["settings"]["visibility_threshold"].as_f64().unwrap() - 0.5).abs() < 1e-6);
    assert_eq!(doc["settings"]["support_grid"], 0);
    assert_eq!(doc["num_videos"], 1);
    // RGB-Stacking keeps file order: the pickle's first video is `bear`.
    assert_eq!(doc["videos"][0]["name"], "bear");
    assert!(doc["videos"][0].get("pred_tracks_xy").is_none());
    run_eval(
        &pkl,
        &[
            "--kind",
            "kinetics",
            "--memory-size",
            "7",
            "--visibility-threshold",
            "0.3",
            "--max-videos",
            "1",
            "--support-grid",
            "0",
            "--resize-filter",
            "bilinear",
            "--json",
            o,
        ],
    )
    .unwrap();
    let doc = read_json(&out);
    assert_eq!(doc["settings"]["memory_size"], 7);
    assert!((doc["settings"]["visibility_threshold"].as_f64().unwrap() - 0.3).abs() < 1e-6);
    assert_eq!(doc["settings"]["resize_filter"], "bilinear");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_refused() {
    let dir = scratch("bad");
    let junk = dir.join("junk.pkl");
    std::fs::write(&junk, b"\x80\x04not really").unwrap();
    match run_eval(&junk, &[]) {
        Err(Failure::Input(m)) => assert!(m.contains("dataset") && m.contains("pickle"), "{m}"),
        other => panic!("{other:?}"),
    }
    match run_eval(&dir.join("missing.pkl"), &[]) {
        Err(Failure::Input(m)) => assert!(m.contains("missing.pkl"), "{m}"),
        other => panic!("{other:?}"),
    }
    // A pickle that is fine but not a TAP-Vid layout.
    let mut p = Pickle::new();
    p.list_start();
    p.int(3);
    p.list_end();
    let f = dir.join("list_of_int.pkl");
    std::fs::write(&f, p.finish()).unwrap();
    match run_eval(&f, &[]) {
        Err(Failure::Input(m)) => assert!(
            m.contains("expected a dict with video/points/occluded"),
            "{m}"
        ),
        other => panic!("{other:?}"),
    }
    // Flag checks on the golden dataset.
    let Some(pkl) = tiny_pkl() else {
        let _ = std::fs::remove_dir_all(&dir);
        return;
    };
    for (flags, what) in [
        (&["--memory-size", "0"][..], "--memory-size"),
        (&["--max-videos", "0"][..], "--max-videos"),
        (
            &["--visibility-threshold", "2"][..],
            "--visibility-threshold",
        ),
        (&["--threads", "0"][..], "--threads"),
    ] {
        match run_eval(&pkl, flags) {
            Err(Failure::Usage(m)) => assert!(m.contains(what), "{m}"),
            other => panic!("{flags:?}: {other:?}"),
        }
    }
    for flags in [
        &["--query-mode", "sideways"][..],
        &["--kind", "imagenet"][..],
        &["--resize-filter", "nearest"][..],
    ] {
        assert!(
            matches!(run_eval(&pkl, flags), Err(Failure::Usage(_))),
            "{flags:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

// ------------------------------------------------- Kinetics layout, JPEG

/// Just enough of a pickle writer (protocol 3) for TAP-Vid files: lists,
/// dicts, str, bytes, ints and numpy arrays the way numpy pickles them.
struct Pickle(Vec<u8>);

impl Pickle {
    fn new() -> Self {
        Pickle(vec![0x80, 3])
    }
    fn str(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }
    fn bytes(&mut self, b: &[u8]) {
        self.0.push(b'B');
        self.0.extend((b.len() as u32).to_le_bytes());
        self.0.extend(b);
    }
    fn int(&mut self, i: i32) {
        self.0.push(b'J');
        self.0.extend(i.to_le_bytes());
    }
    fn global(&mut self, m: &str, n: &str) {
        self.0.push(b'c');
        self.0.extend(format!("{m}\n{n}\n").as_bytes());
    }
    fn list_start(&mut self) {
        self.0.extend(b"](");
    }
    fn list_end(&mut self) {
        self.0.push(b'e');
    }
    fn dict_start(&mut self) {
        self.0.extend(b"}(");
    }
    fn dict_end(&mut self) {
        self.0.push(b'u');
    }
    /// `numpy.ndarray` with dtype `code` (`u1`, `f4`, `b1`), C order.
    fn ndarray(&mut self, code: &str, shape: &[usize], data: &[u8]) {
        self.global("numpy.core.multiarray", "_reconstruct");
        self.global("numpy", "ndarray");
        self.int(0);
        self.0.push(0x85); // TUPLE1
        self.bytes(b"b");
        self.0.push(0x87); // TUPLE3
        self.0.push(b'R');
        self.0.push(b'(');
        self.int(1);
        self.0.push(b'(');
        for &s in shape {
            self.int(s as i32);
        }
        self.0.push(b't');
        self.global("numpy", "dtype");
        self.str(code);
        self.0.extend([0x89, 0x88, 0x87]); // False, True, TUPLE3
        self.0.push(b'R');
        self.0.push(b'(');
        self.int(3);
        self.str(if code == "f4" { "<" } else { "|" });
        self.0.extend(b"NNN");
        self.int(-1);
        self.int(-1);
        self.int(0);
        self.0.push(b't');
        self.0.push(b'b');
        self.0.push(0x89);
        self.bytes(data);
        self.0.push(b't');
        self.0.push(b'b');
    }
    fn finish(mut self) -> Vec<u8> {
        self.0.push(b'.');
        self.0
    }
}

fn jpeg(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x * 7 + seed * 31) as u8,
            (y * 5 + seed) as u8,
            ((x + y) * 3) as u8,
        ])
    });
    let mut out = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut out),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    out
}

#[test]
fn kinetics_layout_with_jpeg_frames() {
    let (t, n, w, h) = (6usize, 3usize, 40u32, 30u32);
    let frames: Vec<Vec<u8>> = (0..t as u32).map(|i| jpeg(w, h, i)).collect();
    // Each frame decodes to RGB of the encoded size.
    let (rgb, dw, dh) = decode_frame(&frames[0]).unwrap();
    assert_eq!(
        (dw, dh, rgb.len()),
        (w as usize, h as usize, (w * h * 3) as usize)
    );
    assert!(decode_frame(b"not an image").is_err());

    let pts: Vec<f32> = (0..n * t)
        .flat_map(|k| [0.1 + 0.05 * (k % 7) as f32, 0.2 + 0.03 * (k % 5) as f32])
        .collect();
    // Track 0 always visible, track 1 from frame 2, track 2 never.
    let occ: Vec<u8> = (0..n * t)
        .map(|k| u8::from(k / t == 2 || (k / t == 1 && k % t < 2)))
        .collect();
    let mut p = Pickle::new();
    p.list_start();
    p.dict_start();
    p.str("video");
    p.list_start();
    for f in &frames {
        p.bytes(f);
    }
    p.list_end();
    p.str("points");
    let pb: Vec<u8> = pts.iter().flat_map(|v| v.to_le_bytes()).collect();
    p.ndarray("f4", &[n, t, 2], &pb);
    p.str("occluded");
    p.ndarray("b1", &[n, t], &occ);
    p.dict_end();
    p.list_end();
    let dir = scratch("kinetics");
    let file = dir.join("0000_of_0010.pkl");
    std::fs::write(&file, p.finish()).unwrap();

    let out = dir.join("k.json");
    // The directory form: the reference's `*_of_0010.pkl` glob.
    run_eval(
        &dir,
        &[
            "--kind",
            "kinetics",
            "--support-grid",
            "0",
            "--json",
            out.to_str().unwrap(),
            "--with-predictions",
        ],
    )
    .unwrap();
    let doc = read_json(&out);
    assert_eq!(doc["settings"]["memory_size"], 96);
    let v = &doc["videos"][0];
    assert_eq!(v["name"], "0");
    assert_eq!(v["frames"], t);
    assert_eq!(v["tracks"], n);
    // Track 2 is never visible: no query for it.
    let qs: Vec<(u64, u64)> = v["queries_t_x_y_track"]
        .as_array()
        .unwrap()
        .iter()
        .map(|q| (q[0].as_u64().unwrap(), q[3].as_u64().unwrap()))
        .collect();
    assert_eq!(qs, [(0, 0), (2, 1)]);
    assert_eq!(v["evaluated_points"], (t - 1) + (t - 3));
    // The same file, named directly.
    run_eval(
        &file,
        &[
            "--kind",
            "kinetics",
            "--support-grid",
            "0",
            "--json",
            out.to_str().unwrap(),
        ],
    )
    .unwrap();
    assert_eq!(read_json(&out)["videos"][0]["queries"], 2);

    // A corrupt JPEG frame is an error naming the video and the frame.
    let mut bad = frames.clone();
    bad[3] = b"\xff\xd8garbage".to_vec();
    let mut p = Pickle::new();
    p.list_start();
    p.dict_start();
    p.str("video");
    p.list_start();
    for f in &bad {
        p.bytes(f);
    }
    p.list_end();
    p.str("points");
    p.ndarray("f4", &[n, t, 2], &pb);
    p.str("occluded");
    p.ndarray("b1", &[n, t], &occ);
    p.dict_end();
    p.list_end();
    let badf = dir.join("bad.pkl");
    std::fs::write(&badf, p.finish()).unwrap();
    match run_eval(&badf, &["--kind", "kinetics"]) {
        Err(Failure::Input(m)) => assert!(m.contains("video `0`") && m.contains("frame 3"), "{m}"),
        other => panic!("{other:?}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn binary_runs_eval_when_wired() {
    let bin = env!("CARGO_BIN_EXE_trackon");
    let help = Command::new(bin).args(["eval", "--help"]).output().unwrap();
    assert!(
        help.status.success(),
        "`trackon eval --help` failed: {}",
        String::from_utf8_lossy(&help.stderr)
    );
    assert!(String::from_utf8_lossy(&help.stdout).contains("--dataset"));
    let bad = Command::new(bin)
        .arg("eval")
        .arg("--checkpoint")
        .arg(tiny("checkpoint.pt"))
        .args(["--dataset", "/nonexistent/tapvid_davis.pkl"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("tapvid_davis.pkl"));
    let Some(pkl) = tiny_pkl() else {
        return;
    };
    let out = Command::new(bin)
        .arg("eval")
        .arg("--checkpoint")
        .arg(tiny("checkpoint.pt"))
        .arg("--config")
        .arg(tiny("config.json"))
        .arg("--dataset")
        .arg(&pkl)
        .args(["--support-grid", "0", "--threads", "2"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.lines().any(|l| l.starts_with("bear ")), "{stdout}");
    assert!(stdout.lines().any(|l| l.starts_with("car ")), "{stdout}");
    assert!(stdout.contains("average_jaccard"), "{stdout}");
}
