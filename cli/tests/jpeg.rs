//! JPEG frames decode bit-identically to Pillow (libjpeg-turbo): the pixel
//! hashes of Pillow's decode of the files in `fixtures/jpeg` (written by its
//! `make_jpegs.py`) are compared here without Python, through the one
//! decoder every entry point uses (frame directories, dataset frames).

use std::path::PathBuf;
use trackon_cli::eval::decode_frame;
use trackon_cli::frames::{DirSource, FrameSource, decode_image};

fn fixtures() -> PathBuf {
    trackon_testkit::package_dir(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg")
}

/// FNV-1a 64, as `make_jpegs.py` computes it.
fn fnv1a64(data: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in data {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{h:016x}")
}

fn expected() -> Vec<(String, serde_json::Value)> {
    let text = std::fs::read_to_string(fixtures().join("pillow_decode.json")).unwrap();
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    doc.as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| !k.starts_with('_'))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

#[test]
fn pixels_match_pillow() {
    let cases = expected();
    assert!(cases.len() >= 20, "only {} cases", cases.len());
    let (mut decoded, mut refused) = (0, 0);
    for (name, want) in &cases {
        let bytes = std::fs::read(fixtures().join(name)).unwrap();
        let got = decode_image(&bytes);
        if let Some(e) = want.get("error") {
            match got {
                Err(m) => {
                    assert!(m.starts_with("JPEG: "), "{name}: {m}");
                    refused += 1;
                }
                Ok(f) => panic!(
                    "{name}: Pillow refuses it ({e}), we decoded {}x{}",
                    f.width, f.height
                ),
            }
            continue;
        }
        let f = got.unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            (f.width as u64, f.height as u64),
            (
                want["width"].as_u64().unwrap(),
                want["height"].as_u64().unwrap()
            ),
            "{name}: size"
        );
        assert_eq!(f.rgb.len(), f.width * f.height * 3, "{name}");
        assert_eq!(
            fnv1a64(&f.rgb),
            want["fnv1a64"].as_str().unwrap(),
            "{name}: pixels differ from Pillow's decode"
        );
        // The dataset path is the same decoder.
        let (rgb, w, h) = decode_frame(&bytes).unwrap();
        assert_eq!(
            (rgb, w, h),
            (f.rgb, f.width, f.height),
            "{name}: decode_frame"
        );
        decoded += 1;
    }
    assert!(
        decoded >= 15 && refused >= 4,
        "{decoded} decoded, {refused} refused"
    );
}

#[test]
fn refusals_say_why() {
    let msg =
        |name: &str| decode_image(&std::fs::read(fixtures().join(name)).unwrap()).unwrap_err();
    let m = msg("cmyk_adobe.jpg");
    assert!(m.contains("CMYK"), "{m}");
    for name in [
        "truncated_half.jpg",
        "truncated_progressive.jpg",
        "no_eoi_baseline.jpg",
    ] {
        let m = msg(name);
        assert!(m.contains("truncated"), "{name}: {m}");
    }
    let m = decode_image(b"\xff\xd8garbage").unwrap_err();
    assert!(m.starts_with("JPEG: "), "{m}");
    let m = decode_image(b"\xff\xd8").unwrap_err();
    assert!(m.starts_with("JPEG: "), "{m}");
    assert!(decode_image(b"not an image").is_err());
}

#[test]
fn frame_directories_use_the_same_decoder() {
    let dir = std::env::temp_dir().join(format!("trackon-jpeg-dir-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let names = [
        "baseline_420_q85.jpg",
        "progressive_422_q60.jpg",
        "grey_q85.jpg",
    ];
    for (i, n) in names.iter().enumerate() {
        std::fs::copy(fixtures().join(n), dir.join(format!("{i}.jpg"))).unwrap();
    }
    let want: std::collections::HashMap<String, serde_json::Value> =
        expected().into_iter().collect();
    let mut src = DirSource::new(&dir).unwrap();
    for n in names {
        let f = src.next_frame().unwrap().unwrap();
        assert_eq!(fnv1a64(&f.rgb), want[n]["fnv1a64"].as_str().unwrap(), "{n}");
    }
    assert!(src.next_frame().unwrap().is_none());
    // A broken JPEG in a directory names the frame and the file.
    std::fs::copy(fixtures().join("truncated_half.jpg"), dir.join("3.jpg")).unwrap();
    let mut src = DirSource::new(&dir).unwrap();
    for _ in 0..3 {
        src.next_frame().unwrap().unwrap();
    }
    let e = src.next_frame().unwrap_err().to_string();
    assert!(
        e.contains("frame 3") && e.contains("3.jpg") && e.contains("truncated"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn every_prefix_and_damage_is_handled_without_panic() {
    for name in [
        "progressive_444_q95_odd.jpg",
        "restart_rows_444_odd.jpg",
        "baseline_420_q50_odd.jpg",
    ] {
        let bytes = std::fs::read(fixtures().join(name)).unwrap();
        for cut in 0..bytes.len() {
            let _ = decode_image(&bytes[..cut]);
        }
        for i in (0..bytes.len()).step_by(5) {
            let mut b = bytes.clone();
            b[i] ^= 0x5a;
            let _ = decode_image(&b);
        }
    }
}
