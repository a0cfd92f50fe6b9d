//! Every TAP-Vid layout × numpy 1.x / 2.x module names × pickle protocols
//! 2–5, as numpy itself pickles them (fixtures written by
//! `fixtures/make_pickles.py`, whose docstring gives the contents computed
//! again here).

use std::path::PathBuf;
use trackon_model::checkpoint::{Value, load_pickle_file};
use trackon_model::eval::{DatasetKind, Frames, TapVidVideo, load_dataset, parse_dataset};

const T: usize = 3;
const H: usize = 4;
const W: usize = 5;
const N: usize = 2;

fn fixture(name: &str) -> PathBuf {
    trackon_testkit::package_dir(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/tapvid")
        .join(name)
}

fn video(v: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(T * H * W * 3);
    for t in 0..T {
        for y in 0..H {
            for x in 0..W {
                for c in 0..3 {
                    out.push(((v * 53 + t * 31 + y * 7 + x * 3 + c * 11) % 256) as u8);
                }
            }
        }
    }
    out
}

fn points(v: usize) -> Vec<[f32; 2]> {
    let mut out = Vec::new();
    for n in 0..N {
        for t in 0..T {
            out.push([
                ((v * 7 + n * 3 + t) % 64) as f32 / 64.0,
                ((v * 5 + n * 11 + t * 3) % 64) as f32 / 64.0,
            ]);
        }
    }
    out
}

fn occluded(v: usize) -> Vec<bool> {
    (0..N)
        .flat_map(|n| (0..T).map(move |t| (v + n + t).is_multiple_of(3)))
        .collect()
}

fn encoded(v: usize) -> Vec<Vec<u8>> {
    (0..T)
        .map(|t| {
            let mut f = vec![0xff, 0xd8];
            f.extend((0..5 + 3 * t).map(|i| ((v * 13 + t * 7 + i) % 255 + 1) as u8));
            f.extend([0xff, 0xd9]);
            f
        })
        .collect()
}

fn check(videos: &[TapVidVideo], want: &[(&str, usize)], jpeg: bool, what: &str) {
    let names: Vec<&str> = videos.iter().map(|v| v.name.as_str()).collect();
    let want_names: Vec<&str> = want.iter().map(|w| w.0).collect();
    assert_eq!(names, want_names, "{what}: names / order");
    for (got, &(name, v)) in videos.iter().zip(want) {
        let what = format!("{what}: video {name}");
        assert_eq!((got.num_tracks, got.num_frames), (N, T), "{what}");
        assert_eq!(got.points, points(v), "{what}: points");
        assert_eq!(got.occluded, occluded(v), "{what}: occluded");
        match (&got.frames, jpeg) {
            (Frames::Encoded(f), true) => assert_eq!(f, &encoded(v), "{what}: encoded frames"),
            (Frames::Rgb(r), false) => {
                assert_eq!((r.num_frames, r.height, r.width), (T, H, W), "{what}");
                assert_eq!(r.data, video(v), "{what}: pixels");
            }
            (other, _) => panic!("{what}: unexpected frames {other:?}"),
        }
    }
}

/// File stem, kind, the videos expected (name, content index) in order, and
/// whether the frames are encoded.
type Case = (
    &'static str,
    DatasetKind,
    &'static [(&'static str, usize)],
    bool,
);

#[test]
fn every_layout_numpy_version_and_protocol() {
    let cases: [Case; 6] = [
        // DAVIS: name order, not file order.
        (
            "davis",
            DatasetKind::Davis,
            &[("apple", 1), ("zebra", 0)],
            false,
        ),
        (
            "rgb_stacking",
            DatasetKind::RgbStacking,
            &[("0", 0), ("1", 1)],
            false,
        ),
        // generate_tapvid.py: S<n> arrays of JPEG bytes, zero-padded.
        (
            "kinetics",
            DatasetKind::Kinetics,
            &[("0", 0), ("1", 1)],
            true,
        ),
        (
            "kinetics_dict",
            DatasetKind::Kinetics,
            &[("a", 0), ("b", 1)],
            true,
        ),
        // np.array(list_of_bytes, dtype=object).
        (
            "kinetics_object",
            DatasetKind::Kinetics,
            &[("0", 0), ("1", 1)],
            true,
        ),
        (
            "robotap",
            DatasetKind::RoboTap,
            &[("ep_b", 0), ("ep_a", 1)],
            false,
        ),
    ];
    let mut n = 0;
    for (layout, kind, want, jpeg) in cases {
        for np in [1, 2] {
            for proto in 2..=5 {
                let name = format!("{layout}_np{np}_p{proto}.pkl");
                let path = fixture(&name);
                let bytes = std::fs::read(&path).unwrap();
                assert_eq!(bytes[..2], [0x80, proto], "{name}: protocol byte");
                let videos = load_dataset(&path, kind).unwrap_or_else(|e| panic!("{name}: {e}"));
                check(&videos, want, jpeg, &name);
                n += 1;
            }
        }
    }
    assert_eq!(n, 48);
}

#[test]
fn strings_unicode_and_fortran_arrays() {
    let b = |s: &[u8]| Value::Bytes(s.to_vec());
    for np in [1, 2] {
        for proto in 2..=5 {
            let name = format!("strings_np{np}_p{proto}.pkl");
            let v = load_pickle_file(&fixture(&name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(
                v.get("names"),
                Some(&Value::List(vec![
                    Value::Str("bear".into()),
                    Value::Str("c\u{e4}t".into()),
                    Value::Str(String::new()),
                ])),
                "{name}"
            );
            // Trailing NULs go, inner ones stay (numpy's semantics).
            assert_eq!(
                v.get("tags"),
                Some(&Value::List(vec![
                    Value::List(vec![b(b"a"), b(b"bb\0c")]),
                    Value::List(vec![b(b""), b(b"ddd")]),
                ])),
                "{name}"
            );
            assert_eq!(v.get("scalar"), Some(&b(b"xy")), "{name}");
            let f = v.get("fortran").and_then(Value::as_array).unwrap();
            assert_eq!(
                (f.shape.clone(), f.data.clone()),
                (vec![2, 3], vec![0, 1, 2, 3, 4, 5])
            );
        }
    }
}

#[test]
fn kinetics_directory_reads_shards_in_sorted_order() {
    let dir = std::env::temp_dir().join(format!("trackon-kinetics-shards-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // Written in reverse; a file outside the glob is ignored.
    std::fs::copy(
        fixture("kinetics_dict_np2_p5.pkl"),
        dir.join("0001_of_0010.pkl"),
    )
    .unwrap();
    std::fs::copy(fixture("kinetics_np1_p4.pkl"), dir.join("0000_of_0010.pkl")).unwrap();
    std::fs::copy(fixture("davis_np2_p4.pkl"), dir.join("notes.pkl")).unwrap();
    let videos = load_dataset(&dir, DatasetKind::Kinetics).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    // Shard 0 (a list), then shard 1 (a dict: its values), renamed by index.
    check(
        &videos,
        &[("0", 0), ("1", 1), ("2", 0), ("3", 1)],
        true,
        "directory",
    );
}

#[test]
fn truncated_fixtures_are_errors_not_panics() {
    for name in [
        "kinetics_np2_p5.pkl",
        "kinetics_object_np1_p2.pkl",
        "strings_np2_p4.pkl",
    ] {
        let bytes = std::fs::read(fixture(name)).unwrap();
        for cut in (1..bytes.len()).step_by(7) {
            let r = trackon_model::checkpoint::pickle::load(&bytes[..cut]);
            if let Ok(v) = r {
                // A prefix that happens to end at a STOP must still parse as a layout or fail cleanly.
                let _ = parse_dataset(v, DatasetKind::Kinetics);
            }
        }
    }
}
