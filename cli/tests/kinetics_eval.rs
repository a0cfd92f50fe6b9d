//! `trackon eval --kind kinetics` end to end on a shard made the way
//! tapnet's `generate_tapvid.py` makes it (`fixtures/kinetics/make_shards.py`:
//! `S<n>` arrays of JPEG bytes in a list of examples), on the tiny model.
//! The same examples with the frames as the reference decodes them (Pillow,
//! uint8 arrays, protocol 5) must give the very same tracks and metrics.

use clap::Parser;
use std::path::{Path, PathBuf};
use trackon_cli::eval::{EvalArgs, eval};
use trackon_cli::run::Failure;

/// The tiny model of `testdata/tiny` (byte-identical to golden's).
fn tiny() -> PathBuf {
    trackon_testkit::testdata("tiny")
}

fn shard_dir(which: &str) -> PathBuf {
    trackon_testkit::package_dir(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/kinetics")
        .join(which)
}

#[derive(Parser)]
struct Wrap {
    #[command(flatten)]
    a: EvalArgs,
}

fn run(tiny: &Path, dataset: &Path, json: &Path) -> Result<serde_json::Value, Failure> {
    let argv = [
        "eval".to_string(),
        "--checkpoint".into(),
        tiny.join("checkpoint.pt").display().to_string(),
        "--config".into(),
        tiny.join("config.json").display().to_string(),
        "--dataset".into(),
        dataset.display().to_string(),
        "--kind".into(),
        "kinetics".into(),
        "--support-grid".into(),
        "2".into(),
        "--threads".into(),
        "2".into(),
        "--no-progress".into(),
        "--json".into(),
        json.display().to_string(),
        "--with-predictions".into(),
    ];
    let w = Wrap::try_parse_from(argv).map_err(|e| Failure::Usage(e.to_string()))?;
    eval(w.a)?;
    Ok(serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap())
}

#[test]
fn jpeg_shard_tracks_exactly_like_pillow_decoded_frames() {
    let tiny = tiny();
    let tmp = std::env::temp_dir().join(format!("trackon-kinetics-eval-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let jpeg = run(&tiny, &shard_dir("good"), &tmp.join("jpeg.json")).unwrap();
    let pillow = run(&tiny, &shard_dir("decoded"), &tmp.join("pillow.json")).unwrap();
    let _ = std::fs::remove_dir_all(&tmp);

    assert_eq!(jpeg["kind"], "kinetics");
    assert_eq!(jpeg["settings"]["memory_size"], 96);
    assert_eq!(jpeg["num_videos"], 2);
    let (a, b) = (
        jpeg["videos"].as_array().unwrap(),
        pillow["videos"].as_array().unwrap(),
    );
    assert_eq!(a.len(), 2);
    assert_eq!(a.len(), b.len());
    for (va, vb) in a.iter().zip(b) {
        let name = va["name"].as_str().unwrap();
        assert_eq!(
            (va["frames"].as_u64(), va["tracks"].as_u64()),
            (Some(8), Some(4)),
            "{name}"
        );
        // Every track has a visible frame: one query each.
        assert_eq!(va["queries"], 4, "{name}");
        let tracks = va["pred_tracks_xy"].as_array().unwrap();
        assert_eq!(tracks.len(), 4, "{name}");
        assert!(
            tracks
                .iter()
                .flat_map(|t| t.as_array().unwrap())
                .all(|p| p[0].as_f64().is_some_and(f64::is_finite)),
            "{name}: non-finite predictions"
        );
        for key in [
            "queries_t_x_y_track",
            "pred_tracks_xy",
            "pred_occluded",
            "metrics",
        ] {
            assert_eq!(
                va[key], vb[key],
                "{name}: {key} differs between JPEG and Pillow frames"
            );
        }
    }
    assert_eq!(jpeg["average"], pillow["average"]);
    assert!(
        jpeg["average"]["average_jaccard"]
            .as_f64()
            .is_some_and(f64::is_finite)
    );
}

#[test]
fn malformed_jpeg_in_a_shard_names_video_and_frame() {
    let tiny = tiny();
    let tmp = std::env::temp_dir().join(format!("trackon-kinetics-bad-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let r = run(&tiny, &shard_dir("bad"), &tmp.join("bad.json"));
    let _ = std::fs::remove_dir_all(&tmp);
    match r {
        Err(Failure::Input(m)) => assert!(
            m.contains("video `1`") && m.contains("frame 5") && m.contains("JPEG"),
            "{m}"
        ),
        other => panic!("{other:?}"),
    }
}
