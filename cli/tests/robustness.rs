//! Issue #7: the `trackon` binary on broken input. Every case checks the exit
//! code (1 for bad input, 2 for usage), a message on stderr that names the
//! problem, the absence of any panic report, and — where frames came before
//! the fault — that every earlier frame's output is byte-identical to a clean
//! run's.
//!
//! Bad files are built here from bytes (nothing in `testdata/` is
//! modified): truncated copies of the tiny checkpoint (`testdata/tiny`, a
//! byte copy of the golden one), zips written by a tiny stored-zip writer,
//! hand-assembled pickles, re-packed safetensors. Nothing here needs the
//! golden data outside the repository.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

use trackon_cli::output::{Format, PointOut, TrackWriter};
use trackon_cli::queries::QuerySpec;
use trackon_model::checkpoint::Value;

// ---------------------------------------------------------------- helpers

/// A file of the tiny case in the repository (`testdata/tiny`).
fn tiny(name: &str) -> PathBuf {
    trackon_testkit::testdata(&format!("tiny/{name}"))
}

/// A scratch directory unique to this test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trackon-robust-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The queries every run here uses: one from frame 0, one from frame 2.
const QUERIES: [&str; 2] = ["0,80,60", "2,40.5,30"];

/// `trackon track` on `ckpt` with the golden configuration, the two
/// [`QUERIES`], no support grid and one thread (fast and deterministic).
fn track(ckpt: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_trackon"));
    c.args(["track", "--checkpoint"]).arg(ckpt);
    c.arg("--config").arg(tiny("config.json"));
    c.args(["--support-grid", "0", "--threads", "1", "--no-progress"]);
    c
}

fn with_queries(mut c: Command) -> Command {
    for q in QUERIES {
        c.args(["--query", q]);
    }
    c
}

/// [`track`] on the golden `.pt` with the two [`QUERIES`].
fn golden_track() -> Command {
    with_queries(track(&tiny("checkpoint.pt")))
}

fn run(mut c: Command) -> Output {
    c.stdin(Stdio::null()).output().unwrap()
}

fn run_with_stdin(mut c: Command, input: Vec<u8>) -> Output {
    let mut child = c
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let writer = std::thread::spawn(move || {
        let _ = stdin.write_all(&input);
    });
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap();
    out
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8(o.stdout.clone()).expect("stdout is UTF-8")
}

/// Asserts that no panic report or internal error reached the user.
fn no_panic(o: &Output) {
    let e = stderr(o);
    for bad in [
        "panicked",
        "internal error",
        "RUST_BACKTRACE",
        "stack backtrace",
    ] {
        assert!(!e.contains(bad), "panic text `{bad}` on stderr:\n{e}");
    }
}

/// Asserts exit `code` and that stderr names the problem with every needle.
#[track_caller]
fn fails(o: &Output, code: i32, needles: &[&str]) -> String {
    no_panic(o);
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(code), "exit code; stderr:\n{e}");
    for n in needles {
        assert!(e.contains(n), "stderr lacks `{n}`:\n{e}");
    }
    e
}

#[track_caller]
fn succeeds(o: &Output) -> String {
    no_panic(o);
    assert!(
        o.status.success(),
        "exit {:?}; stderr:\n{}",
        o.status,
        stderr(o)
    );
    stdout(o)
}

/// The JSON lines of a clean run over the golden frames (10 frames).
fn reference() -> &'static [String] {
    static REF: OnceLock<Vec<String>> = OnceLock::new();
    REF.get_or_init(|| {
        let mut c = golden_track();
        c.arg("--frames").arg(tiny("frames"));
        let s = succeeds(&run(c));
        let lines: Vec<String> = s.lines().map(str::to_string).collect();
        assert_eq!(lines.len(), 10);
        lines
    })
}

/// Asserts that `out` is exactly the first `n` lines of the clean run.
#[track_caller]
fn first_frames_intact(out: &Output, n: usize) {
    let s = stdout(out);
    let lines: Vec<&str> = s.lines().collect();
    assert_eq!(lines.len(), n, "frames written before the fault:\n{s}");
    for (i, l) in lines.iter().enumerate() {
        assert_eq!(*l, reference()[i], "frame {i} differs from the clean run");
    }
}

/// The tiny video (its 10 lossless PNG frames) as raw rgb24 bytes and its
/// frame size `(w, h)`.
fn raw_video() -> (Vec<u8>, usize, usize) {
    let (mut bytes, mut wh) = (Vec::new(), (0, 0));
    for t in 0..10 {
        let img = image::open(tiny(&format!("frames/{t:06}.png")))
            .unwrap()
            .to_rgb8();
        wh = (img.width() as usize, img.height() as usize);
        bytes.extend_from_slice(img.as_raw());
    }
    assert_eq!(bytes.len(), 10 * wh.0 * wh.1 * 3);
    (bytes, wh.0, wh.1)
}

fn ppm(frame: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut v = format!("P6\n{w} {h}\n255\n").into_bytes();
    v.extend_from_slice(frame);
    v
}

/// Copies the golden frames into a fresh directory.
fn frames_copy(name: &str) -> PathBuf {
    let d = scratch(name);
    for e in std::fs::read_dir(tiny("frames")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
    }
    d
}

/// A small deterministic byte generator (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| (self.next() >> 56) as u8).collect()
    }
}

// ------------------------------------------------------ file builders

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xedb8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A zip archive of stored (uncompressed) entries.
fn zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let offset = out.len() as u32;
        let crc = crc32(data);
        let mut common = Vec::new();
        common.extend_from_slice(&20u16.to_le_bytes()); // version needed
        common.extend_from_slice(&0u16.to_le_bytes()); // flags
        common.extend_from_slice(&0u16.to_le_bytes()); // method: stored
        common.extend_from_slice(&0u32.to_le_bytes()); // time, date
        common.extend_from_slice(&crc.to_le_bytes());
        common.extend_from_slice(&(data.len() as u32).to_le_bytes());
        common.extend_from_slice(&(data.len() as u32).to_le_bytes());
        common.extend_from_slice(&(name.len() as u16).to_le_bytes());
        common.extend_from_slice(&0u16.to_le_bytes()); // extra length
        out.extend_from_slice(b"PK\x03\x04");
        out.extend_from_slice(&common);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        central.extend_from_slice(b"PK\x01\x02");
        central.extend_from_slice(&20u16.to_le_bytes()); // version made by
        central.extend_from_slice(&common);
        central.extend_from_slice(&[0; 6]); // comment len, disk, internal attrs
        central.extend_from_slice(&0u32.to_le_bytes()); // external attrs
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    out.extend_from_slice(&central);
    out.extend_from_slice(b"PK\x05\x06");
    out.extend_from_slice(&[0; 4]); // disk numbers
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out
}

/// Pickle protocol-2 bytes for `module.name(arg)` via GLOBAL + REDUCE.
fn pickle_call_global(module: &str, name: &str, arg: &str) -> Vec<u8> {
    let mut p = b"\x80\x02c".to_vec();
    p.extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    p.extend_from_slice(&binunicode(arg));
    p.extend_from_slice(b"\x85R"); // TUPLE1, REDUCE
    p
}

/// Protocol-4 `module.name(arg)` via STACK_GLOBAL + REDUCE.
fn pickle_call_stack_global(module: &str, name: &str, arg: &str) -> Vec<u8> {
    let mut p = b"\x80\x04".to_vec();
    p.extend_from_slice(&binunicode(module));
    p.extend_from_slice(&binunicode(name));
    p.push(0x93); // STACK_GLOBAL
    p.extend_from_slice(&binunicode(arg));
    p.extend_from_slice(b"\x85R");
    p
}

fn binunicode(s: &str) -> Vec<u8> {
    let mut v = vec![b'X'];
    v.extend_from_slice(&(s.len() as u32).to_le_bytes());
    v.extend_from_slice(s.as_bytes());
    v
}

/// `{"model": {"w": <call>}}` around a call built by [`pickle_call_global`]
/// (without its protocol header).
fn pickle_call_in_state_dict(call: &[u8]) -> Vec<u8> {
    let mut p = b"\x80\x02}".to_vec(); // EMPTY_DICT
    p.extend_from_slice(&binunicode("model"));
    p.push(b'}');
    p.extend_from_slice(&binunicode("w"));
    p.extend_from_slice(&call[2..]);
    p.push(b's'); // SETITEM: w -> call
    p.push(b's'); // SETITEM: model -> {...}
    p
}

/// The tiny weights as safetensors (the repository's `checkpoint.pt`
/// written the way `trackon convert` writes it) as `(name, dtype, shape,
/// bytes)`, in file order.
fn golden_tensors() -> Vec<(String, String, Vec<usize>, Vec<u8>)> {
    use trackon_model::checkpoint::safetensors::{StoreDtype, write_bytes};
    let w = trackon_model::Weights::from_file(&tiny("checkpoint.pt")).unwrap();
    let bytes = write_bytes(&w, StoreDtype::F32, None).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    let mut v: Vec<_> = header
        .iter()
        .filter(|(k, _)| k.as_str() != "__metadata__")
        .map(|(k, e)| {
            let off: Vec<usize> = e["data_offsets"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect();
            let shape = e["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect();
            (
                k.clone(),
                e["dtype"].as_str().unwrap().to_string(),
                shape,
                data[off[0]..off[1]].to_vec(),
                off[0],
            )
        })
        .collect();
    v.sort_by_key(|t| t.4);
    v.into_iter().map(|(a, b, c, d, _)| (a, b, c, d)).collect()
}

/// Writes tensors as a safetensors file.
fn safetensors_bytes(tensors: &[(String, String, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (name, dtype, shape, bytes) in tensors {
        let start = data.len();
        data.extend_from_slice(bytes);
        header.insert(
            name.clone(),
            serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    let mut h = serde_json::to_vec(&header).unwrap();
    while !h.len().is_multiple_of(8) {
        h.push(b' ');
    }
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&h);
    out.extend_from_slice(&data);
    out
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Runs [`golden_track`]-style tracking over the golden frames with `ckpt`.
fn track_frames_with(ckpt: &Path) -> Output {
    let mut c = with_queries(track(ckpt));
    c.arg("--frames").arg(tiny("frames"));
    run(c)
}

// ------------------------------------------------------------ checkpoints

#[test]
fn empty_checkpoint_is_named_as_empty() {
    let d = scratch("ckpt-empty");
    let p = write(&d, "zero.pt", b"");
    let o = track_frames_with(&p);
    fails(&o, 1, &["zero.pt", "empty (0 bytes)"]);
    assert!(o.stdout.is_empty());
}

#[test]
fn missing_checkpoint_file_is_named() {
    let o = track_frames_with(Path::new("/nonexistent/trackon/ckpt.pt"));
    fails(&o, 1, &["/nonexistent/trackon/ckpt.pt"]);
}

#[test]
fn random_bytes_are_not_a_checkpoint() {
    let d = scratch("ckpt-random");
    let mut rng = Rng(0x5eed);
    let mut bytes = rng.bytes(64 << 10);
    bytes[0] = b'R'; // not a zip/pickle magic, not a safetensors header
    let p = write(&d, "random.pt", &bytes);
    fails(
        &track_frames_with(&p),
        1,
        &["random.pt", "not a PyTorch checkpoint"],
    );
    // Random bytes behind a pickle protocol byte go through the pickle reader.
    bytes[0] = 0x80;
    bytes[1] = 2;
    let p = write(&d, "r2.pt", &bytes);
    fails(&track_frames_with(&p), 1, &["r2.pt", "pickle: at byte"]);
    // ... and behind a zip magic through the zip reader.
    bytes[..4].copy_from_slice(b"PK\x03\x04");
    let p = write(&d, "r3.pt", &bytes);
    fails(&track_frames_with(&p), 1, &["r3.pt", "zip:"]);
}

#[test]
fn truncated_zip_checkpoint() {
    let d = scratch("ckpt-trunc-zip");
    let full = std::fs::read(tiny("checkpoint.pt")).unwrap();
    for cut in [4, 1000, full.len() / 2, full.len() - 10] {
        let p = write(&d, "cut.pt", &full[..cut]);
        let e = fails(&track_frames_with(&p), 1, &["cut.pt", "zip"]);
        assert!(
            e.contains("truncated")
                || e.contains("end-of-central-directory")
                || e.contains("too short"),
            "cut at {cut}: {e}"
        );
    }
}

#[test]
fn zip_whose_pickle_is_truncated() {
    let d = scratch("ckpt-trunc-pkl");
    let full = std::fs::read(tiny("checkpoint.pt")).unwrap();
    let z = trackon_model::checkpoint::zip::ZipArchive::new(&full).unwrap();
    let mut found = false;
    let entries: Vec<(String, Vec<u8>)> = z
        .entries()
        .iter()
        .map(|e| {
            let mut data = z.read(e).unwrap().to_vec();
            if e.name.ends_with("data.pkl") {
                data.truncate(data.len() / 2);
                found = true;
            }
            (e.name.clone(), data)
        })
        .collect();
    assert!(found, "golden checkpoint has no data.pkl");
    let p = write(&d, "trunc-pickle.pt", &zip(&entries));
    fails(
        &track_frames_with(&p),
        1,
        &["trunc-pickle.pt", "pickle: at byte", "truncated"],
    );
    // The zip writer itself is sound: the same entries untruncated track.
    let whole: Vec<(String, Vec<u8>)> = z
        .entries()
        .iter()
        .map(|e| (e.name.clone(), z.read(e).unwrap().to_vec()))
        .collect();
    let p = write(&d, "rezipped.pt", &zip(&whole));
    assert_eq!(succeeds(&track_frames_with(&p)).lines().count(), 10);
}

/// Asserts that the hostile payload `v` names `marker` and no other path.
#[track_caller]
fn names_only_the_marker(what: &str, v: &Value, marker: &Path) {
    trackon_testkit::assert_names_only_the_marker(what, &v.absolute_paths(), marker);
}

#[test]
fn pickles_that_call_os_system_or_exec_are_never_run() {
    let d = scratch("ckpt-evil");
    let marker = d.join("MARKER");
    let shell = format!("touch {}", marker.display());
    let py = format!(
        "open({:?}, 'w').write('pwned')",
        marker.display().to_string()
    );
    let calls = [
        ("os", "system", shell.as_str()),
        ("posix", "system", shell.as_str()),
        ("builtins", "exec", py.as_str()),
        ("builtins", "eval", py.as_str()),
    ];
    // (file name, bytes, the global it calls, how it is placed). File names
    // do not contain the global, so a message naming it really names it.
    let mut cases: Vec<(String, Vec<u8>, String, &str)> = Vec::new();
    for (i, (m, n, arg)) in calls.into_iter().enumerate() {
        let mut top = pickle_call_global(m, n, arg);
        top.push(b'.');
        let mut stack = pickle_call_stack_global(m, n, arg);
        stack.push(b'.');
        let mut nested = pickle_call_in_state_dict(&pickle_call_global(m, n, arg));
        nested.push(b'.');
        for (kind, p) in [
            ("global", top),
            ("stack-global", stack),
            ("in-state-dict", nested),
        ] {
            let g = format!("{m}.{n}");
            cases.push((
                format!("evil{i}-{kind}-legacy.pt"),
                p.clone(),
                g.clone(),
                kind,
            ));
            let z = zip(&[
                ("archive/data.pkl".into(), p),
                ("archive/version".into(), b"3\n".to_vec()),
            ]);
            cases.push((format!("evil{i}-{kind}-zip.pt"), z, g, kind));
        }
    }
    for (name, bytes, global, kind) in &cases {
        // The pickle (the file, or the zip's stored data.pkl) names exactly
        // the marker this test watches.
        let pkl = if name.ends_with("-zip.pt") {
            let z = trackon_model::checkpoint::zip::ZipArchive::new(bytes).unwrap();
            let e = z
                .entries()
                .iter()
                .find(|e| e.name.ends_with("data.pkl"))
                .unwrap();
            z.read(e).unwrap().to_vec()
        } else {
            bytes.clone()
        };
        let v = trackon_model::checkpoint::pickle::load(&pkl).unwrap();
        names_only_the_marker(name, &v, &marker);
        let p = write(&d, name, bytes);
        let o = track_frames_with(&p);
        let e = fails(&o, 1, &[name]);
        // The message says why: the call of a global where a dict was
        // expected, or a state dict without tensors.
        let why = if *kind == "in-state-dict" {
            "no tensors"
        } else {
            "call"
        };
        assert!(
            e.contains(global.as_str()) || e.contains(why),
            "{name}: message does not say what the pickle holds: {e}"
        );
        assert!(o.stdout.is_empty(), "{name}: output written");
        assert!(!marker.exists(), "{name}: the pickle's code ran");
    }
    // `inspect` reads the same files: still nothing runs.
    for (name, ..) in &cases {
        let o = Command::new(env!("CARGO_BIN_EXE_trackon"))
            .arg("inspect")
            .arg(d.join(name))
            .output()
            .unwrap();
        no_panic(&o);
        assert!(!marker.exists(), "inspect {name}: the pickle's code ran");
    }
}

#[test]
fn safetensors_header_length_beyond_the_file() {
    let d = scratch("st-header");
    let mut b = 1_000_000u64.to_le_bytes().to_vec();
    b.extend_from_slice(b"{\"a\": {\"dtype\": \"F32\", \"shape\": [1], \"data_offsets\": [0, 4]}}");
    let p = write(&d, "st1.safetensors", &b);
    fails(
        &track_frames_with(&p),
        1,
        &["st1.safetensors", "header length 1000000", "exceeds"],
    );
    // An absurd length (u64::MAX) too.
    let mut b = u64::MAX.to_le_bytes().to_vec();
    b.extend_from_slice(b"{}");
    let p = write(&d, "st2.safetensors", &b);
    fails(
        &track_frames_with(&p),
        1,
        &["st2.safetensors", "header length"],
    );
}

#[test]
fn tensor_with_the_wrong_shape_is_named() {
    let d = scratch("st-shape");
    let mut t = golden_tensors();
    let name = "offset_head.offset_layer.1.weight";
    let e = t.iter_mut().find(|e| e.0 == name).unwrap();
    assert_eq!(e.2, [2, 64]);
    e.2 = vec![64, 2]; // same bytes, transposed shape
    let p = write(&d, "s.safetensors", &safetensors_bytes(&t));
    let msg = fails(&track_frames_with(&p), 1, &["s.safetensors", name]);
    // Both shapes are named, the expected and the found.
    let shapes = ["[2, 64]", "[64, 2]", "(2, 64)", "(64, 2)", "2x64", "64x2"];
    assert!(
        shapes.iter().filter(|s| msg.contains(*s)).count() >= 2,
        "{msg}"
    );
}

#[test]
fn missing_tensor_is_named() {
    let d = scratch("st-missing");
    let mut t = golden_tensors();
    let name = "visibility_head.vis_layer.bias";
    let before = t.len();
    t.retain(|e| e.0 != name);
    assert_eq!(t.len(), before - 1);
    let p = write(&d, "m.safetensors", &safetensors_bytes(&t));
    let msg = fails(&track_frames_with(&p), 1, &["m.safetensors", name]);
    assert!(msg.contains("missing"), "{msg}");
    // The re-packer itself is sound: the full set loads and tracks.
    let p = write(
        &d,
        "full.safetensors",
        &safetensors_bytes(&golden_tensors()),
    );
    assert_eq!(succeeds(&track_frames_with(&p)).lines().count(), 10);
}

// ------------------------------------------------------ frame directories

#[test]
fn empty_frames_directory() {
    let d = scratch("dir-empty");
    let mut c = golden_track();
    c.arg("--frames").arg(&d);
    fails(&run(c), 1, &["holds no images", d.to_str().unwrap()]);
    // Hidden files and subdirectories are not frames either.
    std::fs::write(d.join(".DS_Store"), b"x").unwrap();
    std::fs::create_dir(d.join("sub")).unwrap();
    let mut c = golden_track();
    c.arg("--frames").arg(&d);
    fails(&run(c), 1, &["holds no images"]);
    // A directory that does not exist.
    let mut c = golden_track();
    c.arg("--frames").arg(d.join("nope"));
    fails(&run(c), 1, &["nope"]);
}

#[test]
fn corrupt_png_mid_way_keeps_the_earlier_frames() {
    let d = frames_copy("dir-corrupt");
    let good = std::fs::read(d.join("000005.png")).unwrap();
    for (what, bytes) in [
        ("truncated", good[..good.len() / 3].to_vec()),
        ("garbage", Rng(7).bytes(4000)),
    ] {
        std::fs::write(d.join("000005.png"), &bytes).unwrap();
        let mut c = golden_track();
        c.arg("--frames").arg(&d);
        let o = run(c);
        let e = fails(&o, 1, &["frame 5", "000005.png"]);
        assert!(
            !e.contains("frame 6"),
            "{what}: reading stops at the bad frame: {e}"
        );
        first_frames_intact(&o, 5);
    }
}

#[test]
fn frame_of_a_different_size_keeps_the_earlier_frames() {
    let d = frames_copy("dir-size");
    image::RgbImage::from_pixel(80, 60, image::Rgb([10, 200, 30]))
        .save(d.join("000004.png"))
        .unwrap();
    let mut c = golden_track();
    c.arg("--frames").arg(&d);
    let o = run(c);
    fails(&o, 1, &["frame 4", "000004.png", "80x60", "160x120"]);
    first_frames_intact(&o, 4);
}

#[test]
fn non_image_files_are_refused_by_name() {
    let d = frames_copy("dir-nonimage");
    std::fs::write(d.join("notes.txt"), b"hello").unwrap();
    let mut c = golden_track();
    c.arg("--frames").arg(&d);
    let o = run(c);
    fails(&o, 1, &["notes.txt", "not a frame image"]);
    assert!(o.stdout.is_empty());
    // A file with an image extension that is not an image: named when reached.
    std::fs::remove_file(d.join("notes.txt")).unwrap();
    std::fs::write(d.join("000010.png"), b"this is text").unwrap();
    let mut c = golden_track();
    c.arg("--frames").arg(&d);
    let o = run(c);
    fails(&o, 1, &["frame 10", "000010.png"]);
    first_frames_intact(&o, 10);
}

// ------------------------------------------------------------ stdin streams

#[test]
fn raw_frames_truncated_mid_frame() {
    let (raw, w, h) = raw_video();
    let fb = w * h * 3;
    let mut c = golden_track();
    c.args(["--stdin", "--size", &format!("{w}x{h}")]);
    let o = run_with_stdin(c, raw[..3 * fb + fb / 2].to_vec());
    fails(
        &o,
        1,
        &[
            "frame 3 is truncated",
            &format!("expected {fb} bytes"),
            &format!("found {}", fb / 2),
        ],
    );
    first_frames_intact(&o, 3);
}

#[test]
fn raw_frames_truncated_keep_the_json_document() {
    let (raw, w, h) = raw_video();
    let fb = w * h * 3;
    let mut c = golden_track();
    c.args(["--stdin", "--size", &format!("{w}x{h}"), "--format", "json"]);
    let o = run_with_stdin(c, raw[..2 * fb + 7].to_vec());
    fails(&o, 1, &["frame 2 is truncated"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("a complete JSON document");
    assert_eq!(v["points"].as_array().unwrap().len(), 2);
    assert_eq!(v["queries"].as_array().unwrap().len(), 2);
}

#[test]
fn size_that_does_not_divide_the_stream() {
    let (raw, _, _) = raw_video();
    assert_eq!(raw.len() % 30_000, 6_000);
    let mut c = golden_track();
    c.args(["--stdin", "--size", "100x100"]);
    let o = run_with_stdin(c, raw);
    fails(
        &o,
        1,
        &[
            "frame 19 is truncated",
            "expected 30000 bytes",
            "found 6000",
            "--size",
        ],
    );
    assert_eq!(
        stdout(&o).lines().count(),
        19,
        "every complete frame is written"
    );
}

#[test]
fn bad_size_arguments_are_usage_errors() {
    for (size, needle) in [
        ("0x10", "positive"),
        ("abc", "WxH"),
        ("10x", "height"),
        ("20000x10", "limit"),
        ("10000x10000", "pixels"),
    ] {
        let mut c = golden_track();
        c.args(["--stdin", "--size", size]);
        fails(&run_with_stdin(c, vec![0; 300]), 2, &[needle]);
    }
}

#[test]
fn ppm_stream_with_a_bad_header() {
    let (raw, w, h) = raw_video();
    let fb = w * h * 3;
    let cases: [(&[u8], &[&str]); 7] = [
        (b"P5\n160 120\n255\n", &["frame 0", "P6"]),
        (b"P3\n160 120\n255\n", &["frame 0", "P6"]),
        (b"P6\n160 x120\n255\n", &["frame 0", "height"]),
        (b"P6\n160 120\n65535\n", &["frame 0", "maxval"]),
        (b"P6\n160 120\n0\n", &["frame 0", "maxval"]),
        (b"P6\n160", &["frame 0", "ends"]),
        (b"GIF89a", &["frame 0", "P6"]),
    ];
    for (header, needles) in cases {
        let mut c = golden_track();
        c.arg("--stdin");
        let mut input = header.to_vec();
        if !needles.contains(&"ends") {
            input.extend_from_slice(&raw[..fb]);
        }
        let o = run_with_stdin(c, input);
        fails(&o, 1, needles);
        assert!(o.stdout.is_empty(), "{:?}", String::from_utf8_lossy(header));
    }
    // Three good frames, then a bad header: the three are kept.
    let mut input = Vec::new();
    for f in raw.chunks_exact(fb).take(3) {
        input.extend_from_slice(&ppm(f, w, h));
    }
    input.extend_from_slice(b"P7\n");
    input.extend_from_slice(&raw[..fb]);
    let mut c = golden_track();
    c.arg("--stdin");
    let o = run_with_stdin(c, input);
    fails(&o, 1, &["frame 3", "P6"]);
    first_frames_intact(&o, 3);
}

#[test]
fn ppm_stream_with_zero_or_huge_size() {
    for (header, needle) in [
        (&b"P6 0 0 255\n"[..], "empty"),
        (&b"P6 160 0 255\n"[..], "empty"),
        (&b"P6 100000 10 255\n"[..], "limit per side"),
        (&b"P6 16000 16000 255\n"[..], "pixels per frame"),
        (&b"P6 99999999999999999999999 1 255\n"[..], "too large"),
    ] {
        let mut c = golden_track();
        c.arg("--stdin");
        let mut input = header.to_vec();
        input.extend_from_slice(&[0; 1000]);
        let o = run_with_stdin(c, input);
        fails(&o, 1, &["frame 0", needle]);
    }
}

#[test]
fn ppm_frame_truncated_or_of_another_size_keeps_earlier_frames() {
    let (raw, w, h) = raw_video();
    let fb = w * h * 3;
    let mut good = Vec::new();
    for f in raw.chunks_exact(fb).take(4) {
        good.extend_from_slice(&ppm(f, w, h));
    }
    let mut truncated = good.clone();
    truncated.extend_from_slice(&ppm(&raw[4 * fb..4 * fb + 100], w, h));
    let mut c = golden_track();
    c.arg("--stdin");
    let o = run_with_stdin(c, truncated);
    fails(
        &o,
        1,
        &[
            "frame 4 is truncated",
            &format!("expected {fb} bytes"),
            "found 100",
        ],
    );
    first_frames_intact(&o, 4);

    let mut resized = good;
    resized.extend_from_slice(&ppm(&vec![128; 32 * 24 * 3], 32, 24));
    let mut c = golden_track();
    c.arg("--stdin");
    let o = run_with_stdin(c, resized);
    fails(&o, 1, &["frame 4"]);
    let e = stderr(&o);
    assert!(
        e.contains("32") && e.contains("24"),
        "the new size is named: {e}"
    );
    first_frames_intact(&o, 4);
}

#[test]
fn empty_stdin_is_an_error() {
    for raw in [true, false] {
        let mut c = golden_track();
        c.arg("--stdin");
        if raw {
            c.args(["--size", "160x120"]);
        }
        fails(&run_with_stdin(c, Vec::new()), 1, &["no frames"]);
        // Also when only a grid is asked for (no explicit start frame).
        let mut c = track(&tiny("checkpoint.pt"));
        c.args(["--stdin", "--grid", "2"]);
        fails(&run_with_stdin(c, Vec::new()), 1, &["no frames"]);
    }
}

// ---------------------------------------------------------------- queries

fn track_query_file(text: &[u8], name: &str, extra: &[&str]) -> (Output, PathBuf) {
    let d = scratch(&format!("q-{name}"));
    let p = write(&d, name, text);
    let mut c = track(&tiny("checkpoint.pt"));
    c.arg("--queries")
        .arg(&p)
        .arg("--frames")
        .arg(tiny("frames"))
        .args(extra);
    (run(c), p)
}

#[test]
fn non_finite_queries_are_refused() {
    for bad in [
        "0,nan,10",
        "0,10,inf",
        "0,-inf,3",
        "0,1e999,3",
        "0,1e39,3",
        "nan,1,1",
        "inf,1,1",
    ] {
        // From a file: bad input, the place is named.
        let (o, _) = track_query_file(format!("t,x,y\n0,5,5\n{bad}\n").as_bytes(), "q.csv", &[]);
        fails(&o, 1, &["q.csv:3"]);
        let e = stderr(&o);
        assert!(
            e.contains("finite") || e.contains("whole number"),
            "{bad}: {e}"
        );
        // On the command line: a usage error.
        let mut c = track(&tiny("checkpoint.pt"));
        c.args(["--query", bad]).arg("--frames").arg(tiny("frames"));
        fails(&run(c), 2, &["--query #1"]);
    }
    // JSON has no NaN; an out-of-range literal is refused too.
    for bad in ["[[0, NaN, 1]]", "[[0, 1e999, 1]]", "[[0, Infinity, 1]]"] {
        let (o, _) = track_query_file(bad.as_bytes(), "q.json", &[]);
        fails(&o, 1, &["q.json"]);
    }
}

#[test]
fn out_of_frame_queries_are_refused_unless_clamped() {
    for (q, shown) in [
        ("0,-3,60", "(-3, 60)"),
        ("0,80,-0.5", "(80, -0.5)"),
        ("0,160.01,10", "(160.01, 10)"),
        ("3,1e6,1e6", "(1000000, 1000000)"),
    ] {
        let mut c = track(&tiny("checkpoint.pt"));
        c.args(["--query", "0,10,10", "--query", q])
            .arg("--frames")
            .arg(tiny("frames"));
        let o = run(c);
        fails(
            &o,
            1,
            &[
                "query 1",
                shown,
                "outside the 160x120 frame",
                "--clamp-queries",
            ],
        );
        assert!(o.stdout.is_empty(), "refused before any output");
    }
    // The borders themselves are inside: 0 ≤ x ≤ W, 0 ≤ y ≤ H.
    let mut c = track(&tiny("checkpoint.pt"));
    c.args(["--query", "0,0,0", "--query", "0,160,120"])
        .arg("--frames")
        .arg(tiny("frames"));
    assert_eq!(succeeds(&run(c)).lines().count(), 10);
}

#[test]
fn clamped_queries_track_exactly_like_the_border_point() {
    let out = |qs: &[&str], clamp: bool| {
        let mut c = track(&tiny("checkpoint.pt"));
        for q in qs {
            c.args(["--query", q]);
        }
        if clamp {
            c.arg("--clamp-queries");
        }
        c.arg("--frames").arg(tiny("frames"));
        succeeds(&run(c))
    };
    let clamped = out(&["0,-30,60", "1,500,-7"], true);
    let border = out(&["0,0,60", "1,160,0"], false);
    assert_eq!(clamped, border);
    assert_eq!(clamped.lines().count(), 10);
    // In the JSON document, the queries are reported where they were moved.
    let d = scratch("q-clamp-json");
    let mut c = track(&tiny("checkpoint.pt"));
    c.args([
        "--query",
        "0,-30,60",
        "--clamp-queries",
        "--format",
        "json",
        "--output",
    ]);
    c.arg(d.join("t.json")).arg("--frames").arg(tiny("frames"));
    succeeds(&run(c));
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("t.json")).unwrap()).unwrap();
    let q: Vec<f64> = v["queries"][0]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(q, [0.0, 0.0, 60.0]);
}

#[test]
fn start_frame_beyond_the_video_end() {
    // A directory's length is known: refused before any work.
    let mut c = track(&tiny("checkpoint.pt"));
    c.args(["--query", "0,10,10", "--query", "10,5,5"])
        .arg("--frames")
        .arg(tiny("frames"));
    let o = run(c);
    fails(&o, 1, &["query 1 starts at frame 10", "only 10 frames"]);
    assert!(o.stdout.is_empty());
    // A stream's is not: every frame is written, then the error.
    let (raw, w, h) = raw_video();
    let mut c = golden_track();
    c.args([
        "--query",
        "50,5,5",
        "--stdin",
        "--size",
        &format!("{w}x{h}"),
    ]);
    let o = run_with_stdin(c, raw);
    fails(
        &o,
        1,
        &["query 2 starts at frame 50", "ended after 10 frames"],
    );
    let s = stdout(&o);
    assert_eq!(s.lines().count(), 10);
    for (i, l) in s.lines().enumerate() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        assert!(v["points"][2].is_null(), "query 2 never started");
        let mut expected: serde_json::Value = serde_json::from_str(&reference()[i]).unwrap();
        expected["points"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::Value::Null);
        assert_eq!(v, expected, "frame {i}");
    }
}

#[test]
fn empty_query_files_are_refused() {
    for (text, name) in [
        ("", "empty.csv"),
        ("t,x,y\n", "header.csv"),
        ("# nothing\n\n", "comments.csv"),
        ("[]", "empty.json"),
    ] {
        let (o, p) = track_query_file(text.as_bytes(), name, &[]);
        fails(&o, 1, &[p.to_str().unwrap(), "holds no query"]);
    }
    let (o, _) = track_query_file(b"\xff\xfe0,1,2", "binary.csv", &[]);
    fails(&o, 1, &["binary.csv"]);
}

#[test]
fn a_million_queries_are_refused_with_the_memory_they_need() {
    let mut text = String::with_capacity(12 << 20);
    text.push_str("t,x,y\n");
    for i in 0..1_000_000u32 {
        text.push_str(&format!("0,{}.5,{}.25\n", i % 160, i % 120));
    }
    let (o, _) = track_query_file(text.as_bytes(), "million.csv", &[]);
    let e = fails(
        &o,
        1,
        &["1000000 queries", "MiB of working memory", "available"],
    );
    assert!(o.stdout.is_empty(), "{e}");
    // A grid that large, and grids so large their square overflows.
    for g in ["1000", "5000000000", "18446744073709551615"] {
        let mut c = track(&tiny("checkpoint.pt"));
        c.args(["--grid", g]).arg("--frames").arg(tiny("frames"));
        fails(&run(c), 1, &["queries would need", "MiB"]);
        let mut c = Command::new(env!("CARGO_BIN_EXE_trackon"));
        c.args(["track", "--checkpoint"]).arg(tiny("checkpoint.pt"));
        c.args(["--query", "0,1,1", "--support-grid", g])
            .arg("--frames")
            .arg(tiny("frames"));
        fails(&run(c), 1, &["queries would need", "MiB"]);
    }
}

// ---------------------------------------------------------- numeric safety

fn nan_points() -> Vec<Option<PointOut>> {
    vec![
        Some(PointOut {
            x: 1.5,
            y: 2.0,
            visible: true,
        }),
        Some(PointOut {
            x: f32::NAN,
            y: 3.0,
            visible: true,
        }),
        None,
        Some(PointOut {
            x: 4.0,
            y: f32::INFINITY,
            visible: false,
        }),
        Some(PointOut {
            x: f32::NEG_INFINITY,
            y: f32::NAN,
            visible: true,
        }),
    ]
}

#[test]
fn writers_never_print_non_finite_numbers() {
    for format in [Format::Jsonl, Format::Csv, Format::Json] {
        let mut buf = Vec::new();
        {
            let mut w = TrackWriter::new(format, &mut buf).unwrap();
            w.write_frame(0, &nan_points()).unwrap();
            w.write_frame(1, &nan_points()[..1]).unwrap();
            w.finish(&[QuerySpec {
                t: 0,
                x: 1.0,
                y: 2.0,
            }])
            .unwrap();
        }
        let s = String::from_utf8(buf).unwrap();
        for bad in ["NaN", "nan", "inf", "Infinity"] {
            assert!(!s.contains(bad), "{format:?} wrote `{bad}`:\n{s}");
        }
        match format {
            Format::Jsonl => {
                let l: Vec<serde_json::Value> = s
                    .lines()
                    .map(|l| serde_json::from_str(l).unwrap())
                    .collect();
                assert_eq!(l[0]["nonfinite"], serde_json::json!([1, 3, 4]));
                assert_eq!(l[0]["points"][1], serde_json::json!([null, null, false]));
                assert_eq!(l[0]["points"][4], serde_json::json!([null, null, false]));
                assert_eq!(l[0]["points"][0][0].as_f64(), Some(1.5));
                assert_eq!(l[0]["points"][0][1].as_f64(), Some(2.0));
                assert_eq!(l[0]["points"][0][2], true);
                assert!(l[0]["points"][2].is_null());
                assert!(
                    l[1].get("nonfinite").is_none(),
                    "only frames with one are marked"
                );
            }
            Format::Csv => {
                let rows: Vec<&str> = s.lines().collect();
                assert_eq!(
                    rows,
                    [
                        "frame,query,x,y,visible",
                        "0,0,1.5,2,1",
                        "0,1,,,0",
                        "0,3,,,0",
                        "0,4,,,0",
                        "1,0,1.5,2,1"
                    ]
                );
            }
            Format::Json => {
                let v: serde_json::Value = serde_json::from_str(&s).unwrap();
                assert_eq!(v["points"][0][1], serde_json::Value::Null);
                assert_eq!(v["visibility"][0][3], serde_json::Value::Null);
                assert_eq!(v["points"][0][0][0].as_f64(), Some(1.5));
                assert_eq!(v["points"][0][0][1].as_f64(), Some(2.0));
            }
        }
    }
}

#[test]
fn a_model_that_produces_nan_is_reported_per_query() {
    // NaN in the offset head's last bias: every point's coordinates are NaN.
    let d = scratch("nan-model");
    let mut t = golden_tensors();
    let e = t
        .iter_mut()
        .find(|e| e.0 == "offset_head.offset_layer.1.bias")
        .unwrap();
    e.3 = [f32::NAN, f32::NAN]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let p = write(&d, "nan.safetensors", &safetensors_bytes(&t));
    let s = succeeds(&track_frames_with(&p));
    assert!(
        !s.contains("NaN") && !s.contains("nan") && !s.contains("inf"),
        "{s}"
    );
    let lines: Vec<serde_json::Value> = s
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 10);
    for (f, l) in lines.iter().enumerate() {
        let started: Vec<usize> = if f < 2 { vec![0] } else { vec![0, 1] };
        assert_eq!(l["nonfinite"], serde_json::json!(started), "frame {f}");
        for q in started {
            assert_eq!(l["points"][q], serde_json::json!([null, null, false]));
        }
    }
}

// ------------------------------------------------------------ environment

/// A malformed `TRACKON_SCRATCH_IDLE_MIB` is a usage error naming the
/// variable; a valid one (a number or `max`) tracks as usual.
#[test]
fn scratch_budget_variable_is_validated() {
    let mut c = with_queries(track(&tiny("checkpoint.pt")));
    c.arg("--frames").arg(tiny("frames"));
    c.env("TRACKON_SCRATCH_IDLE_MIB", "lots");
    fails(&run(c), 2, &["TRACKON_SCRATCH_IDLE_MIB=lots"]);
    for ok in ["0", "max"] {
        let mut c = with_queries(track(&tiny("checkpoint.pt")));
        c.arg("--frames").arg(tiny("frames"));
        c.env("TRACKON_SCRATCH_IDLE_MIB", ok);
        let out = succeeds(&run(c));
        assert!(!out.is_empty(), "no output with budget {ok}");
    }
}

/// Every committed `query_file` fuzz seed, the `regress_*` reproducers of
/// fixed crashes included, goes through the query parser under the fuzz
/// target's invariants: `Ok` with finite, bounded queries or a clean `Err`;
/// each `regress_*` seed is refused with a message.
#[test]
fn query_file_fuzz_seeds_parse_or_fail_cleanly() {
    let dir = trackon_testkit::repo_root().join("fuzz/corpus/query_file");
    let mut regress = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let text = String::from_utf8_lossy(&std::fs::read(&p).unwrap()).into_owned();
        match trackon_cli::queries::parse_queries(&text, &name) {
            Ok(qs) => {
                assert!(!name.starts_with("regress_"), "{name}: accepted {qs:?}");
                assert!(!qs.is_empty(), "{name}: Ok with no query");
                for q in &qs {
                    assert!(
                        q.x.is_finite() && q.y.is_finite() && q.t <= 1_000_000_000,
                        "{name}: {q:?}"
                    );
                }
            }
            Err(m) => assert!(!m.to_string().is_empty(), "{name}: empty message"),
        }
        regress += usize::from(name.starts_with("regress_"));
    }
    assert!(regress >= 1, "no regression seed in {}", dir.display());
}
