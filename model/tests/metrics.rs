//! TAP-Vid evaluation: the metrics against the reference's numbers, the
//! benchmark pickle reader against the arrays it holds, Pillow's resize
//! bit for bit, and the whole protocol on the tiny model.

mod common;

use common::{G, golden_dir, have_golden, load, tiny};
use std::collections::HashMap;
use trackon_model::Weights;
use trackon_model::checkpoint::{DType, NdArray, Value};
use trackon_model::engine::{AnyModel, Model, ModelDims, Tracker, TrackerOptions};
use trackon_model::eval::metrics::{squared_distance_f32, squared_distance_f64};
use trackon_model::eval::resize::resize_u8;
use trackon_model::eval::{
    DatasetError, DatasetKind, Filter, Frames, MetricInputs, QueryMode, TapVidMetrics,
    compute_tapvid_metrics, load_dataset, parse_dataset, prepare_video, score_video, track_video,
};

const MODES: [QueryMode; 2] = [QueryMode::First, QueryMode::Strided];

struct Case {
    n: usize,
    t: usize,
    query_frames: Vec<usize>,
    gt_occ: Vec<bool>,
    gt: Vec<[f32; 2]>,
    pred_occ: Vec<bool>,
    pred: Vec<[f32; 2]>,
}

fn xy(g: &G) -> Vec<[f32; 2]> {
    g.data.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

fn cases() -> Vec<(String, Case)> {
    let m = load("metrics/metrics_cases.safetensors");
    let mut out = Vec::new();
    for k in 0.. {
        let name = format!("case{k}");
        let Some(q) = m.get(&format!("{name}.query_points_tyx")) else {
            break;
        };
        let gt = &m[&format!("{name}.gt_tracks_xy")];
        let (n, t) = (gt.shape[0], gt.shape[1]);
        let query_frames = q
            .data
            .chunks_exact(3)
            .map(|r| trackon_model::eval::metrics::round_query_frame(r[0] as f64).unwrap())
            .collect();
        let bools = |key: &str| {
            m[&format!("{name}.{key}")]
                .data
                .iter()
                .map(|&v| v != 0.0)
                .collect::<Vec<_>>()
        };
        out.push((
            name.clone(),
            Case {
                n,
                t,
                query_frames,
                gt_occ: bools("gt_occluded"),
                gt: xy(gt),
                pred_occ: bools("pred_occluded"),
                pred: xy(&m[&format!("{name}.pred_tracks_xy")]),
            },
        ));
    }
    assert_eq!(out.len(), 4, "golden metric cases");
    out
}

fn inputs(c: &Case) -> MetricInputs<'_> {
    MetricInputs {
        num_tracks: c.n,
        num_frames: c.t,
        query_frames: &c.query_frames,
        gt_occluded: &c.gt_occ,
        gt_tracks: &c.gt,
        pred_occluded: &c.pred_occ,
        pred_tracks: &c.pred,
    }
}

#[test]
fn metrics_match_the_reference() {
    if !have_golden("metrics/metrics_cases.safetensors") {
        return;
    }
    let text = std::fs::read_to_string(golden_dir().join("metrics/metrics_expected.json")).unwrap();
    let expected: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut checked = 0;
    for (name, c) in cases() {
        let e = &expected[&name];
        assert_eq!(e["n"].as_u64(), Some(c.n as u64), "{name}: n");
        assert_eq!(e["t"].as_u64(), Some(c.t as u64), "{name}: t");
        for mode in MODES {
            let m = compute_tapvid_metrics(&inputs(&c), mode).unwrap();
            let want = e[mode.name()].as_object().unwrap();
            assert_eq!(want.len(), 13, "{name}/{mode}: keys");
            for (key, w) in want {
                let w = w.as_f64().unwrap();
                let got = m
                    .get(key)
                    .unwrap_or_else(|| panic!("{name}/{mode}: no metric {key}"));
                assert!(
                    (got - w).abs() <= 1e-9,
                    "{name}/{mode}/{key}: got {got}, want {w}"
                );
                checked += 1;
            }
            // Every key we produce is one the reference produces.
            for (key, _) in m.entries() {
                assert!(want.contains_key(&key), "{name}/{mode}: extra key {key}");
            }
        }
    }
    assert_eq!(checked, 4 * 2 * 13);
}

#[test]
fn modes_differ_where_they_should() {
    if !have_golden("metrics/metrics_cases.safetensors") {
        return;
    }
    // Case 1 has queries after frame 0 (strided and first evaluate different
    // frames), so at least one metric must differ between the modes; the
    // golden numbers say so too.
    let cs = cases();
    let c = &cs[1].1;
    assert!(c.query_frames.iter().any(|&t| t > 0));
    let f = compute_tapvid_metrics(&inputs(c), QueryMode::First).unwrap();
    let s = compute_tapvid_metrics(&inputs(c), QueryMode::Strided).unwrap();
    assert_ne!(f, s);
}

#[test]
fn f32_distance_decides_like_f64_on_the_golden_cases() {
    if !have_golden("metrics/metrics_cases.safetensors") {
        return;
    }
    // The reference computes |p - g|^2 on float32 arrays; report whether an
    // f64 computation would flip any decision on the golden data.
    let mut flips = 0;
    for (_, c) in cases() {
        for (p, g) in c.pred.iter().zip(&c.gt) {
            let (a, b) = (squared_distance_f32(*p, *g), squared_distance_f64(*p, *g));
            for d in trackon_model::eval::THRESHOLDS {
                let th = (d * d) as f64;
                flips += usize::from(((a as f64) < th) != (b < th));
            }
        }
    }
    assert_eq!(flips, 0);
}

#[test]
fn metrics_reject_bad_shapes() {
    if !have_golden("metrics/metrics_cases.safetensors") {
        return;
    }
    let cs = cases();
    let c = &cs[0].1;
    let short = &c.gt[..c.gt.len() - 1];
    let bad = MetricInputs {
        gt_tracks: short,
        ..inputs(c)
    };
    let e = compute_tapvid_metrics(&bad, QueryMode::First).unwrap_err();
    assert!(e.to_string().contains("gt_tracks"), "{e}");
}

#[test]
fn mean_over_videos() {
    if !have_golden("metrics/metrics_cases.safetensors") {
        return;
    }
    let cs = cases();
    let a = compute_tapvid_metrics(&inputs(&cs[0].1), QueryMode::First).unwrap();
    let b = compute_tapvid_metrics(&inputs(&cs[1].1), QueryMode::First).unwrap();
    let m = TapVidMetrics::mean(&[a, b]).unwrap();
    assert_eq!(
        m.average_jaccard,
        (a.average_jaccard + b.average_jaccard) / 2.0
    );
    assert_eq!(m.jaccard[2], (a.jaccard[2] + b.jaccard[2]) / 2.0);
    assert!(TapVidMetrics::mean(&[]).is_none());
}

// ---------------------------------------------------------------- dataset

fn tiny_pkl() -> std::path::PathBuf {
    golden_dir().join("metrics/tapvid_davis_tiny.pkl")
}

#[test]
fn davis_pickle_reads_value_for_value() {
    if !have_golden("metrics/tapvid_davis_tiny_contents.safetensors") {
        return;
    }
    let want = load("metrics/tapvid_davis_tiny_contents.safetensors");
    let videos = load_dataset(&tiny_pkl(), DatasetKind::Davis).unwrap();
    let names: Vec<&str> = videos.iter().map(|v| v.name.as_str()).collect();
    assert_eq!(names, ["bear", "car"], "sorted names");
    for v in &videos {
        let video = &want[&format!("{}.video", v.name)];
        let points = &want[&format!("{}.points", v.name)];
        let occ = &want[&format!("{}.occluded", v.name)];
        assert_eq!(
            [v.num_tracks, v.num_frames],
            [points.shape[0], points.shape[1]]
        );
        match &v.frames {
            Frames::Rgb(r) => {
                assert_eq!([r.num_frames, r.height, r.width, 3], video.shape[..]);
                let bytes: Vec<u8> = video.ints.iter().map(|&b| b as u8).collect();
                assert_eq!(r.data, bytes, "{}: pixels", v.name);
            }
            Frames::Encoded(_) => panic!("DAVIS frames are arrays"),
        }
        let flat: Vec<f32> = v.points.iter().flat_map(|p| *p).collect();
        assert_eq!(flat, points.data, "{}: points", v.name);
        let o: Vec<bool> = occ.ints.iter().map(|&b| b != 0).collect();
        assert_eq!(v.occluded, o, "{}: occluded", v.name);
    }
}

fn array(dtype: DType, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Array(NdArray {
        dtype,
        shape: shape.to_vec(),
        data,
    })
}

fn s(k: &str) -> Value {
    Value::Str(k.into())
}

fn video_dict(video: Value, points: Value, occluded: Value) -> Value {
    Value::Dict(vec![
        (s("video"), video),
        (s("points"), points),
        (s("occluded"), occluded),
    ])
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn encoded_and_listed_frames() {
    // Kinetics layout: a list of videos whose frames are encoded bytes.
    let pts = array(DType::F32, &[1, 2, 2], f32_bytes(&[0.5, 0.5, 0.25, 0.75]));
    let occ = array(DType::Bool, &[1, 2], vec![0, 1]);
    let enc = Value::List(vec![Value::Bytes(vec![1, 2]), Value::Bytes(vec![3])]);
    let list = Value::List(vec![video_dict(enc, pts.clone(), occ.clone())]);
    let v = parse_dataset(list, DatasetKind::Kinetics).unwrap();
    assert_eq!(v[0].name, "0");
    let Frames::Encoded(e) = &v[0].frames else {
        panic!("encoded")
    };
    assert_eq!(e.len(), 2);
    // The caller's decoder sees each frame; frame sizes must agree.
    let rgb = v[0]
        .frames
        .clone()
        .decode(|b| Ok((vec![b[0]; 2 * 3 * 3], 3, 2)))
        .unwrap();
    assert_eq!((rgb.num_frames, rgb.width, rgb.height), (2, 3, 2));
    assert_eq!(rgb.frame(1)[0], 3);
    let e = v[0]
        .frames
        .clone()
        .decode(|b| {
            if b[0] == 1 {
                Ok((vec![0; 12], 2, 2))
            } else {
                Ok((vec![0; 27], 3, 3))
            }
        })
        .unwrap_err();
    assert!(e.to_string().contains("frame 1 is 3x3"), "{e}");
    let e = v[0]
        .frames
        .clone()
        .decode(|_| Err("not a JPEG".into()))
        .unwrap_err();
    assert!(e.to_string().contains("frame 0: not a JPEG"), "{e}");

    // A list of per-frame arrays is stacked.
    let frames = Value::List(vec![
        array(DType::U8, &[1, 2, 3], vec![7; 6]),
        array(DType::U8, &[1, 2, 3], vec![9; 6]),
    ]);
    let d = Value::Dict(vec![(s("clip"), video_dict(frames, pts, occ))]);
    let v = parse_dataset(d, DatasetKind::RoboTap).unwrap();
    let Frames::Rgb(r) = &v[0].frames else {
        panic!("rgb")
    };
    assert_eq!((r.num_frames, r.height, r.width), (2, 1, 2));
    assert_eq!(r.frame(1), [9; 6]);
}

fn format_error(v: Value) -> String {
    match parse_dataset(v, DatasetKind::Davis) {
        Err(DatasetError::Format(m)) => m,
        other => panic!("expected a format error, got {other:?}"),
    }
}

#[test]
fn malformed_datasets_are_refused_with_a_reason() {
    if !have_golden("metrics/tapvid_davis_tiny.pkl") {
        return;
    }
    let video = || array(DType::U8, &[2, 1, 1, 3], vec![0; 6]);
    let pts = || array(DType::F32, &[1, 2, 2], f32_bytes(&[0.0; 4]));
    let occ = || array(DType::Bool, &[1, 2], vec![0, 0]);
    let one = |v: Value| Value::Dict(vec![(s("v"), v)]);

    let m = format_error(Value::Int(3));
    assert!(m.contains("dict or a list"), "{m}");
    let m = format_error(one(Value::Dict(vec![
        (s("video"), video()),
        (s("points"), pts()),
    ])));
    assert!(
        m.contains("video `v`") && m.contains("no `occluded`"),
        "{m}"
    );
    let m = format_error(one(video_dict(
        video(),
        array(DType::F32, &[1, 2], f32_bytes(&[0.0; 2])),
        occ(),
    )));
    assert!(m.contains("(N, T, 2)"), "{m}");
    let m = format_error(one(video_dict(
        video(),
        pts(),
        array(DType::Bool, &[1, 3], vec![0; 3]),
    )));
    assert!(m.contains("`occluded` has shape [1, 3]"), "{m}");
    let m = format_error(one(video_dict(
        array(DType::U8, &[3, 1, 1, 3], vec![0; 9]),
        pts(),
        occ(),
    )));
    assert!(m.contains("3 frames, but the tracks have 2"), "{m}");
    let m = format_error(one(video_dict(
        array(DType::F32, &[2, 1, 1, 3], vec![0; 24]),
        pts(),
        occ(),
    )));
    assert!(m.contains("expected uint8"), "{m}");
    let m = format_error(one(video_dict(
        video(),
        array(DType::I64, &[1, 2, 2], vec![0; 32]),
        occ(),
    )));
    assert!(m.contains("float array"), "{m}");
    let m = format_error(one(video_dict(
        video(),
        array(
            DType::F32,
            &[1, 2, 2],
            f32_bytes(&[0.0, f32::NAN, 0.0, 0.0]),
        ),
        occ(),
    )));
    assert!(m.contains("non-finite"), "{m}");
    let m = format_error(one(video_dict(Value::Str("x".into()), pts(), occ())));
    assert!(m.contains("`video` is a str"), "{m}");

    // A file that is not a pickle, and a truncated one.
    let dir = std::env::temp_dir().join(format!("trackon-metrics-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let junk = dir.join("junk.pkl");
    std::fs::write(&junk, b"this is not a pickle").unwrap();
    let e = load_dataset(&junk, DatasetKind::Davis).unwrap_err();
    assert!(matches!(e, DatasetError::Pickle(_)), "{e:?}");
    let bytes = std::fs::read(tiny_pkl()).unwrap();
    let cut = dir.join("cut.pkl");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_dataset(&cut, DatasetKind::Davis).unwrap_err();
    assert!(e.to_string().contains("pickle"), "{e}");
    let e = load_dataset(&dir.join("missing.pkl"), DatasetKind::Davis).unwrap_err();
    assert!(matches!(e, DatasetError::Io(_)), "{e:?}");
    // A directory without the kind's files.
    let e = load_dataset(&dir, DatasetKind::Kinetics).unwrap_err();
    assert!(e.to_string().contains("no kinetics pickle files"), "{e}");
    // ... and one with them: files concatenated in name order.
    let sub = dir.join("robotap");
    std::fs::create_dir_all(&sub).unwrap();
    std::fs::copy(tiny_pkl(), sub.join("robotap_split1.pkl")).unwrap();
    std::fs::copy(tiny_pkl(), sub.join("robotap_split0.pkl")).unwrap();
    std::fs::write(sub.join("other.pkl"), b"ignored").unwrap();
    let v = load_dataset(&sub, DatasetKind::RoboTap).unwrap();
    assert_eq!(v.len(), 4);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn kinds_and_presets() {
    use std::path::Path;
    assert_eq!(
        DatasetKind::from_path(Path::new("/d/tapvid_davis.pkl")),
        Some(DatasetKind::Davis)
    );
    assert_eq!(
        DatasetKind::from_path(Path::new("tapvid_rgb_stacking.pkl")),
        Some(DatasetKind::RgbStacking)
    );
    assert_eq!(
        DatasetKind::from_path(Path::new("/data/kinetics")),
        Some(DatasetKind::Kinetics)
    );
    assert_eq!(DatasetKind::from_path(Path::new("x.pkl")), None);
    let p = |k: DatasetKind| (k.preset().memory_size, k.preset().visibility_threshold);
    assert_eq!(p(DatasetKind::Davis), (48, 0.8));
    assert_eq!(p(DatasetKind::RoboTap), (48, 0.8));
    assert_eq!(p(DatasetKind::Kinetics), (96, 0.8));
    assert_eq!(p(DatasetKind::RgbStacking), (80, 0.5));
    assert_eq!(
        "rgb_stacking".parse::<DatasetKind>(),
        Ok(DatasetKind::RgbStacking)
    );
    assert!("davis2".parse::<DatasetKind>().is_err());
}

// ---------------------------------------------------------------- resize

fn fnv1a(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf29ce484222325u64, |h, &x| {
        (h ^ x as u64).wrapping_mul(0x100000001b3)
    })
}

/// The pseudo-random test image the Pillow reference hashes were made from:
/// `x = (x·1103515245 + 12345) mod 2³¹`, byte `(x >> 16) & 255`.
fn lcg_image(w: usize, h: usize, seed: u32) -> Vec<u8> {
    let mut x = seed;
    (0..w * h * 3)
        .map(|_| {
            x = x.wrapping_mul(1103515245).wrapping_add(12345) & 0x7fff_ffff;
            (x >> 16) as u8
        })
        .collect()
}

#[test]
fn resize_is_pillows_bit_for_bit() {
    // FNV-1a 64 of `np.array(Image.fromarray(img).resize((ow, oh),
    // resample=F))`, Pillow 13.0.0.
    let want: &[(usize, usize, usize, usize, u32, Filter, u64)] = &[
        (97, 61, 256, 256, 1, Filter::Lanczos, 0xc413b6dc5c3f2c1d),
        (97, 61, 256, 256, 1, Filter::Bilinear, 0x04b705fef6861051),
        (97, 61, 256, 256, 1, Filter::Bicubic, 0x5d985c9b153dc018),
        (854, 480, 256, 256, 2, Filter::Lanczos, 0x80c9a8ce3be29b17),
        (854, 480, 256, 256, 2, Filter::Bilinear, 0xa4b74b02ddffd906),
        (854, 480, 256, 256, 2, Filter::Bicubic, 0x3da692d7de337db4),
        (256, 300, 256, 256, 3, Filter::Lanczos, 0x330562915501ee80),
        (256, 300, 256, 256, 3, Filter::Bilinear, 0x5474eac3df7ec28a),
        (256, 300, 256, 256, 3, Filter::Bicubic, 0xc405d76bb0262641),
        (300, 256, 256, 256, 4, Filter::Lanczos, 0x662681fd059a1e01),
        (300, 256, 256, 256, 4, Filter::Bilinear, 0x087db02c144c19a3),
        (300, 256, 256, 256, 4, Filter::Bicubic, 0x78f4958d1b72e0d8),
        (33, 20, 7, 5, 5, Filter::Lanczos, 0x0f57d012774e3855),
        (33, 20, 7, 5, 5, Filter::Bilinear, 0xa5e9afc684ee59bb),
        (33, 20, 7, 5, 5, Filter::Bicubic, 0x5f98a0f625dad0eb),
    ];
    for &(w, h, ow, oh, seed, f, hash) in want {
        let img = lcg_image(w, h, seed);
        let out = resize_u8(&img, w, h, 3, ow, oh, f).unwrap();
        assert_eq!(out.len(), ow * oh * 3);
        assert_eq!(fnv1a(&out), hash, "{w}x{h} -> {ow}x{oh} {f:?}");
    }
}

#[test]
fn tiny_videos_resize_like_mediapy() {
    if !have_golden("metrics/tapvid_davis_tiny.pkl") {
        return;
    }
    // `mediapy.resize_video(video, (256, 256))` of the tiny DAVIS videos.
    let want: HashMap<&str, (u64, [u8; 3], [u8; 3])> = HashMap::from([
        ("bear", (0x55109c41b3976070, [108, 158, 116], [79, 101, 81])),
        (
            "car",
            (0x04b7635bf8309dc6, [160, 104, 174], [110, 114, 123]),
        ),
    ]);
    for v in load_dataset(&tiny_pkl(), DatasetKind::Davis).unwrap() {
        let Frames::Rgb(rgb) = &v.frames else {
            panic!()
        };
        let r = trackon_model::eval::protocol::resize_video(rgb, 256, Filter::Lanczos).unwrap();
        let (hash, p0, p1) = want[v.name.as_str()];
        assert_eq!(fnv1a(&r.data), hash, "{}", v.name);
        let px = |t: usize, y: usize, x: usize| -> [u8; 3] {
            let o = (y * 256 + x) * 3;
            r.frame(t)[o..o + 3].try_into().unwrap()
        };
        assert_eq!(px(0, 100, 100), p0);
        assert_eq!(px(r.num_frames - 1, 3, 250), p1);
    }
}

// ---------------------------------------------------------------- protocol

fn tiny_model() -> Model {
    let w = Weights::from_file(&tiny("checkpoint.pt")).expect("weights");
    let cfg = std::fs::read_to_string(tiny("config.json")).expect("config");
    let dims = ModelDims::from_config_json(&cfg)
        .expect("dims")
        .with_memory_size(48);
    Model::new(&w, dims).expect("model")
}

/// The metrics written out the way the reference's numpy code reads,
/// mask by mask, for the cross-check.
fn independent_metrics(
    qt: &[usize],
    gt_occ: &[bool],
    gt: &[[f32; 2]],
    pr_occ: &[bool],
    pr: &[[f32; 2]],
    t: usize,
    mode: QueryMode,
) -> HashMap<String, f64> {
    let n = qt.len();
    let eval: Vec<bool> = (0..n * t)
        .map(|k| {
            let (i, f) = (k / t, k % t);
            match mode {
                QueryMode::First => f > qt[i],
                QueryMode::Strided => f != qt[i],
            }
        })
        .collect();
    let sum = |m: &dyn Fn(usize) -> bool| (0..n * t).filter(|&k| eval[k] && m(k)).count() as f64;
    let mut out = HashMap::new();
    out.insert(
        "occlusion_accuracy".to_string(),
        sum(&|k| gt_occ[k] == pr_occ[k]) / sum(&|_| true),
    );
    let (mut aj, mut ad) = (0.0, 0.0);
    for d in [1.0f32, 2.0, 4.0, 8.0, 16.0] {
        let within = |k: usize| {
            let (dx, dy) = (pr[k][0] - gt[k][0], pr[k][1] - gt[k][1]);
            dx * dx + dy * dy < d * d
        };
        let vis = sum(&|k| !gt_occ[k]);
        let pw = sum(&|k| within(k) && !gt_occ[k]) / vis;
        let tp = sum(&|k| within(k) && !gt_occ[k] && !pr_occ[k]);
        let fp = sum(&|k| !pr_occ[k] && (gt_occ[k] || !within(k)));
        let j = tp / (vis + fp);
        out.insert(format!("pts_within_{d}"), pw);
        out.insert(format!("jaccard_{d}"), j);
        aj += j;
        ad += pw;
    }
    out.insert("average_jaccard".into(), aj / 5.0);
    out.insert("average_pts_within_thresh".into(), ad / 5.0);
    out
}

#[test]
fn protocol_on_the_tiny_model() {
    if !have_golden("metrics/tapvid_davis_tiny_contents.safetensors") {
        return;
    }
    let model = std::sync::Arc::new(tiny_model());
    let any = AnyModel::TrackOn(model.clone());
    let contents = load("metrics/tapvid_davis_tiny_contents.safetensors");
    let opts = TrackerOptions {
        visibility_threshold: Some(0.8),
        support_grid: Some(20),
        ..Default::default()
    };
    for mode in MODES {
        for v in load_dataset(&tiny_pkl(), DatasetKind::Davis).unwrap() {
            let Frames::Rgb(rgb) = v.frames.clone() else {
                panic!()
            };
            let p = prepare_video(&v, &rgb, mode, Filter::Lanczos).unwrap();
            let (n, t) = (v.num_tracks, v.num_frames);
            assert_eq!(
                (p.num_frames(), p.frames.width, p.frames.height),
                (t, 256, 256)
            );

            // Query sampling, recomputed from the safetensors copy.
            let occ: Vec<bool> = contents[&format!("{}.occluded", v.name)]
                .ints
                .iter()
                .map(|&b| b != 0)
                .collect();
            let pts = &contents[&format!("{}.points", v.name)].data;
            let mut want_q: Vec<(usize, usize)> = Vec::new(); // (t, track)
            match mode {
                QueryMode::First => {
                    for i in 0..n {
                        if let Some(f) = (0..t).find(|&f| !occ[i * t + f]) {
                            want_q.push((f, i));
                        }
                    }
                }
                QueryMode::Strided => {
                    for f in (0..t).step_by(5) {
                        for i in 0..n {
                            if !occ[i * t + f] {
                                want_q.push((f, i));
                            }
                        }
                    }
                }
            }
            let got_q: Vec<(usize, usize)> = p.queries.iter().map(|q| (q.t, q.track)).collect();
            assert_eq!(got_q, want_q, "{} {mode}: queries", v.name);
            assert!(!got_q.is_empty());
            for q in &p.queries {
                let k = (q.track * t + q.t) * 2;
                assert_eq!(
                    [q.x, q.y],
                    [pts[k] * 256.0, pts[k + 1] * 256.0],
                    "{} {mode}: query position",
                    v.name
                );
            }

            // Track, and re-run an independent tracker over the same frames.
            let mut frames_seen = 0;
            let pred = track_video(&any, opts, &p, &mut |f, total| {
                assert_eq!(total, t);
                frames_seen = f;
            })
            .unwrap();
            assert_eq!(frames_seen, t);
            let mut tr = Tracker::new(&model, opts);
            for q in &p.queries {
                tr.add_query(q.t, q.x, q.y).unwrap();
            }
            let nq = p.queries.len();
            for f in 0..t {
                let r = tr.step(p.frames.frame(f), 256, 256).unwrap();
                for (i, pt) in r.points.iter().enumerate() {
                    let k = i * t + f;
                    match pt {
                        Some(pt) => {
                            assert!(f >= p.queries[i].t);
                            assert_eq!(pred.tracks[k], [pt.x, pt.y]);
                            assert_eq!(pred.occluded[k], !pt.visible);
                            assert!(pred.produced[k]);
                        }
                        None => {
                            assert!(f < p.queries[i].t);
                            assert!(pred.occluded[k] && !pred.produced[k]);
                        }
                    }
                }
            }

            // Metrics against the independent computation on those outputs.
            let report = score_video(&p, &pred, mode).unwrap();
            assert_eq!(
                (report.num_frames, report.num_tracks, report.num_queries),
                (t, n, nq)
            );
            let qt: Vec<usize> = p.queries.iter().map(|q| q.t).collect();
            let expect_eval: usize = qt
                .iter()
                .map(|&tq| match mode {
                    QueryMode::First => t - 1 - tq,
                    QueryMode::Strided => t - 1,
                })
                .sum();
            assert_eq!(report.counts.evaluated as usize, expect_eval);
            let mut gt = Vec::new();
            let mut gt_occ = Vec::new();
            for q in &p.queries {
                for f in 0..t {
                    let k = (q.track * t + f) * 2;
                    gt.push([pts[k] * 256.0, pts[k + 1] * 256.0]);
                    gt_occ.push(occ[q.track * t + f]);
                }
            }
            let ind = independent_metrics(&qt, &gt_occ, &gt, &pred.occluded, &pred.tracks, t, mode);
            for (key, got) in report.metrics.entries() {
                let want = ind[&key];
                assert!(
                    got == want || (got.is_nan() && want.is_nan()) || (got - want).abs() < 1e-12,
                    "{} {mode} {key}: {got} vs {want}",
                    v.name
                );
            }
        }
    }
}

#[test]
fn ground_truth_alignment_with_known_predictions() {
    if !have_golden("metrics/tapvid_davis_tiny.pkl") {
        return;
    }
    // Predictions equal to the ground truth score 1 everywhere; shifted by
    // 3 px they fall outside thresholds 1 and 2 and inside 4, 8, 16. This
    // checks that each query carries its own track, scaled by 256.
    use trackon_model::eval::Predictions;
    for mode in MODES {
        for v in load_dataset(&tiny_pkl(), DatasetKind::Davis).unwrap() {
            let Frames::Rgb(rgb) = v.frames.clone() else {
                panic!()
            };
            let p = prepare_video(&v, &rgb, mode, Filter::Lanczos).unwrap();
            let perfect = Predictions {
                tracks: p.gt_tracks.clone(),
                occluded: p.gt_occluded.clone(),
                produced: vec![true; p.gt_tracks.len()],
            };
            let m = score_video(&p, &perfect, mode).unwrap().metrics;
            for (k, x) in m.entries() {
                assert_eq!(x, 1.0, "{} {mode}: {k}", v.name);
            }
            let shifted = Predictions {
                tracks: p.gt_tracks.iter().map(|g| [g[0] + 3.0, g[1]]).collect(),
                ..perfect.clone()
            };
            let m = score_video(&p, &shifted, mode).unwrap().metrics;
            assert_eq!(m.pts_within, [0.0, 0.0, 1.0, 1.0, 1.0], "{} {mode}", v.name);
            assert_eq!(m.jaccard, [0.0, 0.0, 1.0, 1.0, 1.0], "{} {mode}", v.name);
            assert_eq!(m.occlusion_accuracy, 1.0);
            assert!((m.average_jaccard - 0.6).abs() < 1e-15);
            // Everything predicted occluded: no false positive, no true one.
            let blind = Predictions {
                occluded: vec![true; p.gt_tracks.len()],
                ..perfect
            };
            let m = score_video(&p, &blind, mode).unwrap().metrics;
            assert_eq!(m.jaccard, [0.0; 5]);
            assert_eq!(m.pts_within, [1.0; 5]);
        }
    }
}

/// The README's figures for `--resize-filter` (eval section): on a smooth
/// 854×480 frame resized to 256×256, how far bicubic and bilinear land from
/// Lanczos, in grey levels (mean and max absolute difference over all
/// channels). The frame: three low-frequency sinusoids per channel.
#[test]
fn resize_filters_differ_from_lanczos_as_the_readme_says() {
    use trackon_model::eval::resize::Filter;
    let (w, h) = (854usize, 480usize);
    let mut img = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
                let k = c as f64 + 1.0;
                let s = (std::f64::consts::TAU * (1.5 * k * u + 0.5 * v)).sin()
                    + 0.5 * (std::f64::consts::TAU * (2.0 * u - 1.5 * k * v)).cos()
                    + 0.25 * (std::f64::consts::TAU * 3.0 * (u + v)).sin();
                img[(y * w + x) * 3 + c] = (128.0 + 70.0 * s).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    let lanczos = resize_u8(&img, w, h, 3, 256, 256, Filter::Lanczos).unwrap();
    let stats = |f: Filter| {
        let o = resize_u8(&img, w, h, 3, 256, 256, f).unwrap();
        assert_eq!(o.len(), lanczos.len());
        let d: Vec<i32> = o
            .iter()
            .zip(&lanczos)
            .map(|(&a, &b)| (a as i32 - b as i32).abs())
            .collect();
        let mean = d.iter().sum::<i32>() as f64 / d.len() as f64;
        (mean, *d.iter().max().unwrap())
    };
    let (bc_mean, bc_max) = stats(Filter::Bicubic);
    let (bl_mean, bl_max) = stats(Filter::Bilinear);
    eprintln!(
        "vs Lanczos on a smooth 854x480 frame: bicubic mean {bc_mean:.3} max {bc_max}; bilinear mean {bl_mean:.3} max {bl_max} grey levels"
    );
    // README (eval section): bicubic 0.025 on average (max 2), bilinear
    // 0.084 (max 2), measured by this test.
    assert!(
        (0.015..0.035).contains(&bc_mean) && bc_max <= 2,
        "bicubic {bc_mean} {bc_max}"
    );
    assert!(
        (0.06..0.11).contains(&bl_mean) && bl_max <= 2,
        "bilinear {bl_mean} {bl_max}"
    );
}
