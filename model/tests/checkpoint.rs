//! Checkpoint loading against the golden files, and hostile inputs.

use std::path::{Path, PathBuf};

use trackon_model::Weights;
use trackon_model::checkpoint::{self, DType, Value};

/// Golden file `rel`, or `None` (skip; see `trackon_testkit`).
fn golden(rel: &str) -> Option<PathBuf> {
    trackon_testkit::golden(rel)
}

/// A file of the tiny case the repository holds (`testdata/tiny`).
fn tiny(rel: &str) -> PathBuf {
    trackon_testkit::testdata(&format!("tiny/{rel}"))
}

#[test]
fn tiny_pt_and_safetensors_are_bit_identical() {
    let Some(st_path) = golden("tiny/weights.safetensors") else {
        return;
    };
    let st = Weights::from_safetensors_file(&st_path).unwrap();
    let ck = checkpoint::load_pt_file(&tiny("checkpoint.pt")).unwrap();
    let pt = &ck.weights;
    assert_eq!(st.len(), 641);
    assert_eq!(pt.len(), st.len());
    for ((na, a), (nb, b)) in st.iter().zip(pt.iter()) {
        assert_eq!(na, nb);
        assert_eq!(a.shape, b.shape, "{na}");
        let bits =
            |t: &trackon_model::Tensor| t.data.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(a), bits(b), "{na}");
        assert_eq!(st.source_dtype(na), pt.source_dtype(nb), "{na}");
    }
    assert_eq!(
        pt.source_dtype("backbone.vit_encoder.spm.stem.1.num_batches_tracked"),
        DType::I64
    );
    assert_eq!(ck.epoch, Some(150));
    assert_eq!(ck.state_dict_key.as_deref(), Some("model"));
    let args = ck.args.as_ref().unwrap();
    assert_eq!(args["transformer_embedding_dim"], 64);
    assert_eq!(args["input_size"], serde_json::json!([96, 128]));
    assert!(ck.skipped.is_empty(), "{:?}", ck.skipped);
    assert_eq!(
        ck.globals,
        [
            "collections.OrderedDict",
            "torch._utils._rebuild_tensor_v2",
            "torch.FloatStorage",
            "torch.LongStorage",
            "argparse.Namespace"
        ]
    );
    // from_file dispatches on content.
    let any = Weights::from_file(&tiny("checkpoint.pt")).unwrap();
    assert_eq!(any.len(), 641);
}

#[test]
fn tapvid_pickle_matches_contents() {
    let Some(pkl) = golden("metrics/tapvid_davis_tiny.pkl") else {
        return;
    };
    let Some(contents) = golden("metrics/tapvid_davis_tiny_contents.safetensors") else {
        return;
    };
    let v = checkpoint::load_pickle_file(&pkl).unwrap();
    let bytes = std::fs::read(contents).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let Value::Dict(videos) = &v else {
        panic!("{}", v.kind())
    };
    let mut n = 0;
    for (name, video) in videos {
        let name = name.as_str().unwrap();
        for field in ["video", "points", "occluded"] {
            let a = video.get(field).and_then(Value::as_array).unwrap();
            let want = st.tensor(&format!("{name}.{field}")).unwrap();
            assert_eq!(a.shape, want.shape(), "{name}.{field}");
            assert_eq!(a.data, want.data(), "{name}.{field}");
            let dt = match field {
                "video" => DType::U8,
                "points" => DType::F32,
                _ => DType::Bool,
            };
            assert_eq!(a.dtype, dt);
            n += 1;
        }
    }
    assert_eq!(n, st.len());
    assert!(n >= 6);
}

// ------------------------------------------------------------------ fixtures

fn fixture(name: &str) -> PathBuf {
    trackon_testkit::package_dir(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

#[test]
fn plain_pickles_of_every_protocol() {
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("plain.json")).unwrap()).unwrap();
    for p in 2..=5 {
        let v = checkpoint::load_pickle_file(&fixture(&format!("plain_p{p}.pkl"))).unwrap();
        assert_eq!(v.to_json(), want, "protocol {p}");
        assert!(v.globals().is_empty());
    }
    for p in [2, 4, 5] {
        let v = checkpoint::load_pickle_file(&fixture(&format!("extras_p{p}.pkl"))).unwrap();
        assert_eq!(
            v.get("bytes"),
            Some(&Value::Bytes(vec![0, 1, 255])),
            "protocol {p}"
        );
        assert_eq!(
            v.get("bytearray"),
            Some(&Value::Bytes(b"ab".to_vec())),
            "protocol {p}"
        );
        let mut big = vec![0u8; 9];
        big[8] = 0x40; // 2**70
        assert_eq!(v.get("big"), Some(&Value::BigInt(big)), "protocol {p}");
        assert!(
            matches!(v.get("negbig"), Some(Value::BigInt(b)) if b.last() == Some(&0xfe)),
            "protocol {p}"
        );
        assert_eq!(
            v.get("set"),
            Some(&Value::Set(vec![Value::Int(5)])),
            "protocol {p}"
        );
        assert_eq!(
            v.get("frozenset"),
            Some(&Value::Set(vec![Value::Int(6)])),
            "protocol {p}"
        );
    }
}

#[test]
fn numpy_layout_pickles() {
    for p in [2, 4] {
        let v = checkpoint::load_pickle_file(&fixture(&format!("numpy_p{p}.pkl"))).unwrap();
        let clip = v.get("clip").unwrap();
        let arr = |k: &str| clip.get(k).and_then(Value::as_array).unwrap().clone();
        let video = arr("video");
        assert_eq!(
            (video.dtype, video.shape.clone()),
            (DType::U8, vec![2, 2, 2, 3])
        );
        assert_eq!(video.data, (0u8..24).collect::<Vec<_>>());
        let want = [0.0, 0.25, -1.5, 3.0, 100.0, -0.125];
        assert_eq!(arr("points").to_f32(), want, "protocol {p}");
        let bf = arr("points_be_fortran");
        assert_eq!(
            (bf.shape.clone(), bf.to_f32()),
            (vec![3, 2], want.to_vec()),
            "protocol {p}"
        );
        let occ = arr("occluded");
        assert_eq!(
            (occ.dtype, occ.data.clone()),
            (DType::Bool, vec![0, 1, 1, 0, 0, 1])
        );
        let ids = arr("ids");
        assert_eq!(ids.dtype, DType::I64);
        assert_eq!(ids.data[8..16], (1i64 << 40).to_le_bytes());
    }
}

fn check_fake_torch(ck: &checkpoint::Checkpoint) {
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("fake_torch.json")).unwrap())
            .unwrap();
    let want = want.as_object().unwrap();
    assert_eq!(ck.weights.len(), want.len());
    for (name, spec) in want {
        let t = ck.weights.tensor(name).unwrap();
        let shape: Vec<usize> = serde_json::from_value(spec["shape"].clone()).unwrap();
        let vals: Vec<f64> = serde_json::from_value(spec["values"].clone()).unwrap();
        let vals: Vec<f32> = vals.iter().map(|&v| v as f32).collect();
        assert_eq!(t.shape, shape, "{name}");
        assert_eq!(t.data, vals, "{name}");
        assert_eq!(
            ck.weights.source_dtype(name).name(),
            spec["dtype"],
            "{name}"
        );
    }
    assert_eq!(ck.epoch, Some(7));
    let args = ck.args.as_ref().unwrap();
    assert_eq!(args["transformer_embedding_dim"], 64);
    assert_eq!(args["name"], "fake");
    assert!(ck.top_level_keys.contains(&"optimizer".to_string()));
    assert!(ck.unrecognised.is_empty(), "{:?}", ck.unrecognised);
}

#[test]
fn fake_torch_zip_and_legacy_formats() {
    let zip = checkpoint::load_pt_file(&fixture("fake_torch.pt")).unwrap();
    check_fake_torch(&zip);
    assert!(
        zip.globals
            .contains(&"torch._utils._rebuild_tensor_v3".to_string())
    );
    let legacy = checkpoint::load_pt_file(&fixture("fake_torch_legacy.pt")).unwrap();
    check_fake_torch(&legacy);
    assert_eq!(
        Weights::from_file(&fixture("fake_torch_legacy.pt"))
            .unwrap()
            .len(),
        zip.weights.len()
    );
}

/// Asserts that the hostile payload `v` names `marker` and no other path.
#[track_caller]
fn names_only_the_marker(what: &str, v: &Value, marker: &Path) {
    trackon_testkit::assert_names_only_the_marker(what, &v.absolute_paths(), marker);
}

fn marker(name: &str) -> PathBuf {
    PathBuf::from(format!("/tmp/trackon_pickle_marker_{name}"))
}

#[test]
fn malicious_fixture_pickles_stay_inert() {
    for (file, tag, global) in [
        ("evil_os_system_p2.pkl", "os_system", "posix.system"),
        ("evil_eval_p4.pkl", "eval", "builtins.eval"),
        ("evil_popen_p5.pkl", "popen", "subprocess.Popen"),
        ("evil_exec_p3.pkl", "exec", "builtins.exec"),
    ] {
        let _ = std::fs::remove_file(marker(tag));
        let v = checkpoint::load_pickle_file(&fixture(file)).unwrap();
        assert!(
            v.globals().contains(&global.to_string()),
            "{file}: {:?}",
            v.globals()
        );
        let Some(Value::Call { func, .. }) = v.get("x") else {
            panic!("{file}: not an inert call")
        };
        names_only_the_marker(file, &v, &marker(tag));
        assert_eq!(func.kind(), "global");
        // As a checkpoint it fails cleanly: no tensors.
        let bytes = std::fs::read(fixture(file)).unwrap();
        let e = checkpoint::load_pt_bytes(&bytes).unwrap_err().to_string();
        assert!(e.contains("no tensors"), "{file}: {e}");
        assert!(!marker(tag).exists(), "{file} created its marker");
    }
}

// -------------------------------------------------- hand-built hostile inputs

/// A tiny pickle assembler (protocol 2).
struct P(Vec<u8>);

impl P {
    fn new() -> Self {
        P(vec![0x80, 2])
    }
    fn op(mut self, b: u8) -> Self {
        self.0.push(b);
        self
    }
    fn raw(mut self, b: &[u8]) -> Self {
        self.0.extend_from_slice(b);
        self
    }
    fn s(self, s: &str) -> Self {
        let n = (s.len() as u32).to_le_bytes();
        self.op(b'X').raw(&n).raw(s.as_bytes())
    }
    fn i(self, v: i64) -> Self {
        self.op(0x8a).raw(&[8]).raw(&v.to_le_bytes())
    }
    fn global(self, m: &str, n: &str) -> Self {
        self.op(b'c').raw(format!("{m}\n{n}\n").as_bytes())
    }
    fn tuple_of(mut self, xs: &[i64]) -> Self {
        self = self.op(b'(');
        for &x in xs {
            self = self.i(x);
        }
        self.op(b't')
    }
    fn stop(self) -> Vec<u8> {
        self.op(b'.').0
    }
}

/// `_rebuild_tensor_v2(storage(key, class, numel), 0, shape, stride, False, OrderedDict())`.
fn tensor(p: P, class: &str, key: &str, numel: i64, shape: &[i64], stride: &[i64]) -> P {
    p.global("torch._utils", "_rebuild_tensor_v2")
        .op(b'(')
        .op(b'(')
        .s("storage")
        .global("torch", class)
        .s(key)
        .s("cpu")
        .i(numel)
        .op(b't')
        .op(b'Q')
        .i(0)
        .tuple_of(shape)
        .tuple_of(stride)
        .op(0x89)
        .global("collections", "OrderedDict")
        .op(b')')
        .op(b'R')
        .op(b't')
        .op(b'R')
}

/// One state-dict entry: name, storage key, storage numel, shape, stride.
type Entry<'a> = (&'a str, &'a str, i64, &'a [i64], &'a [i64]);

/// `{"model": {name: tensor, ...}}` with float storages.
fn state_pickle(entries: &[Entry]) -> Vec<u8> {
    let mut p = P::new().op(b'}').s("model").op(b'}').op(b'(');
    for (name, key, numel, shape, stride) in entries {
        p = tensor(p.s(name), "FloatStorage", key, *numel, shape, stride);
    }
    p.op(b'u').op(b's').stop()
}

/// A stored zip (method 0 unless given) with correct CRCs.
fn zip(entries: &[(&str, &[u8], u16)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut cd = Vec::new();
    for (name, data, method) in entries {
        let crc = checkpoint::zip::crc32(data);
        let off = out.len() as u32;
        let mut local = Vec::new();
        local.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        local.extend_from_slice(&[20, 0, 0, 0]);
        local.extend_from_slice(&method.to_le_bytes());
        local.extend_from_slice(&[0; 4]);
        local.extend_from_slice(&crc.to_le_bytes());
        local.extend_from_slice(&(data.len() as u32).to_le_bytes());
        local.extend_from_slice(&(data.len() as u32).to_le_bytes());
        local.extend_from_slice(&(name.len() as u16).to_le_bytes());
        local.extend_from_slice(&[0, 0]);
        local.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&local);
        out.extend_from_slice(data);
        cd.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        cd.extend_from_slice(&[20, 0, 20, 0, 0, 0]);
        cd.extend_from_slice(&method.to_le_bytes());
        cd.extend_from_slice(&[0; 4]);
        cd.extend_from_slice(&crc.to_le_bytes());
        cd.extend_from_slice(&(data.len() as u32).to_le_bytes());
        cd.extend_from_slice(&(data.len() as u32).to_le_bytes());
        cd.extend_from_slice(&(name.len() as u16).to_le_bytes());
        cd.extend_from_slice(&[0; 12]);
        cd.extend_from_slice(&off.to_le_bytes());
        cd.extend_from_slice(name.as_bytes());
    }
    let cd_off = out.len() as u32;
    out.extend_from_slice(&cd);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    let n = (entries.len() as u16).to_le_bytes();
    out.extend_from_slice(&n);
    out.extend_from_slice(&n);
    out.extend_from_slice(&(cd.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_off.to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    out
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn pt_err(bytes: &[u8]) -> String {
    checkpoint::load_pt_bytes(bytes).unwrap_err().to_string()
}

#[test]
fn hand_built_zip_checkpoint_loads() {
    let pkl = state_pickle(&[
        ("module.a", "0", 6, &[2, 3], &[3, 1]),
        ("b", "0", 6, &[3], &[2]),
    ]);
    let data = f32_bytes(&[0., 1., 2., 3., 4., 5.]);
    let z = zip(&[("ck/data.pkl", &pkl, 0), ("ck/data/0", &data, 0)]);
    let ck = checkpoint::load_pt_bytes(&z).unwrap();
    assert_eq!(
        ck.weights.get("a", &[2, 3]).unwrap(),
        &[0., 1., 2., 3., 4., 5.]
    );
    assert_eq!(ck.weights.get("b", &[3]).unwrap(), &[0., 2., 4.]);
}

#[test]
fn truncated_and_corrupt_zips_fail_cleanly() {
    let bytes = std::fs::read(tiny("checkpoint.pt")).unwrap();
    let n = bytes.len();
    for cut in [
        0,
        1,
        4,
        100,
        133_000,
        n / 3,
        n / 2,
        n - 30_000,
        n - 200,
        n - 23,
        n - 1,
    ] {
        let e = pt_err(&bytes[..cut]);
        assert!(!e.is_empty(), "cut {cut}");
    }
    // One flipped byte inside a storage: CRC mismatch.
    let mut bad = bytes.clone();
    bad[n / 2] ^= 0x55;
    let e = pt_err(&bad);
    assert!(e.contains("corrupt") || e.contains("CRC"), "{e}");
    // Hand-built archive cut inside its central directory.
    let pkl = state_pickle(&[("a", "0", 1, &[1], &[1])]);
    let z = zip(&[
        ("ck/data.pkl", &pkl, 0),
        ("ck/data/0", &f32_bytes(&[1.0]), 0),
    ]);
    for cut in 0..z.len() {
        assert!(checkpoint::load_pt_bytes(&z[..cut]).is_err(), "cut {cut}");
    }
}

#[test]
fn compressed_entries_are_refused() {
    let pkl = state_pickle(&[("a", "0", 1, &[1], &[1])]);
    let z = zip(&[
        ("ck/data.pkl", &pkl, 8),
        ("ck/data/0", &f32_bytes(&[1.0]), 0),
    ]);
    let e = pt_err(&z);
    assert!(e.contains("compressed") && e.contains("deflate"), "{e}");
}

#[test]
fn storage_larger_than_file_is_refused() {
    // Declares 10^12 floats; the entry holds 4 bytes. Nothing large is allocated.
    let pkl = state_pickle(&[("a", "0", 1_000_000_000_000, &[1_000_000_000_000], &[1])]);
    let z = zip(&[
        ("ck/data.pkl", &pkl, 0),
        ("ck/data/0", &f32_bytes(&[1.0]), 0),
    ]);
    let e = pt_err(&z);
    assert!(e.contains("declares 4000000000000 bytes"), "{e}");
    // A storage key with no entry at all.
    let pkl = state_pickle(&[("a", "9", 1, &[1], &[1])]);
    let z = zip(&[("ck/data.pkl", &pkl, 0)]);
    assert!(pt_err(&z).contains("no entry `ck/data/9`"));
}

#[test]
fn absurd_shapes_are_refused() {
    let data = f32_bytes(&[1.0]);
    for (shape, stride) in [
        (&[1i64 << 40, 1 << 40, 1 << 40][..], &[1i64, 1, 1][..]),
        (&[i64::MAX][..], &[1][..]),
        (&[1 << 62, 4][..], &[0, 0][..]),
        (&[-1][..], &[1][..]),
    ] {
        let pkl = state_pickle(&[("a", "0", 1, shape, stride)]);
        let z = zip(&[("ck/data.pkl", &pkl, 0), ("ck/data/0", &data, 0)]);
        let e = pt_err(&z);
        assert!(e.starts_with("pickle:"), "{shape:?}: {e}");
    }
}

#[test]
fn duplicate_names_are_refused() {
    let data = f32_bytes(&[1.0]);
    let pkl = state_pickle(&[("module.a", "0", 1, &[1], &[1]), ("a", "0", 1, &[1], &[1])]);
    let z = zip(&[("ck/data.pkl", &pkl, 0), ("ck/data/0", &data, 0)]);
    assert!(pt_err(&z).contains("duplicate tensor name `a`"));
    let z = zip(&[
        ("ck/data.pkl", &pkl, 0),
        ("ck/data/0", &data, 0),
        ("ck/data/0", &data, 0),
    ]);
    assert!(pt_err(&z).contains("duplicate entry name"));
    let j = r#"{"module.a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#;
    let mut st = (j.len() as u64).to_le_bytes().to_vec();
    st.extend_from_slice(j.as_bytes());
    st.extend_from_slice(&[0; 8]);
    let e = Weights::from_safetensors_bytes(&st)
        .unwrap_err()
        .to_string();
    assert!(e.contains("duplicate tensor name `a`"), "{e}");
}

#[test]
fn wrong_dtypes_are_refused() {
    let mut p = P::new().op(b'}').s("model").op(b'}').s("a");
    p = tensor(p, "ComplexFloatStorage", "0", 1, &[1], &[1])
        .op(b's')
        .op(b's');
    let z = zip(&[("ck/data.pkl", &p.stop(), 0), ("ck/data/0", &[0; 8], 0)]);
    let e = pt_err(&z);
    assert!(
        e.contains("unsupported torch storage type torch.ComplexFloatStorage"),
        "{e}"
    );
    let j = r#"{"a":{"dtype":"F8_E4M3","shape":[1],"data_offsets":[0,1]}}"#;
    let mut st = (j.len() as u64).to_le_bytes().to_vec();
    st.extend_from_slice(j.as_bytes());
    st.push(0);
    let e = Weights::from_safetensors_bytes(&st)
        .unwrap_err()
        .to_string();
    assert!(e.contains("unsupported dtype"), "{e}");
}

#[test]
fn reduce_of_dangerous_globals_never_runs() {
    let dir = std::env::temp_dir().join(format!("trackon_evil_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let m = dir.join("marker");
    let cmd = format!("touch {}", m.display());
    let py = format!("open('{}', 'w')", m.display());
    let cases = [
        P::new().global("os", "system").s(&cmd).op(0x85).op(b'R'),
        P::new().global("builtins", "eval").s(&py).op(0x85).op(b'R'),
        P::new()
            .global("subprocess", "Popen")
            .op(b']')
            .s("touch")
            .op(b'a')
            .s(&m.display().to_string())
            .op(b'a')
            .op(0x85)
            .op(b'R'),
        // NEWOBJ and BUILD (a `__setstate__` call in Python) on a dangerous class.
        P::new()
            .global("subprocess", "Popen")
            .s(&cmd)
            .op(0x85)
            .op(0x81)
            .op(b'}')
            .op(b'b'),
        // STACK_GLOBAL spelling.
        P::new()
            .s("os")
            .s("system")
            .op(0x93)
            .s(&cmd)
            .op(0x85)
            .op(b'R'),
    ];
    for (i, c) in cases.into_iter().enumerate() {
        let as_state = P::new().op(b'}').s("model").raw(&c.0[2..]).op(b's').stop();
        let v = checkpoint::pickle::load(&as_state).unwrap();
        assert!(
            matches!(v.get("model"), Some(Value::Call { .. })),
            "case {i}: {v:?}"
        );
        names_only_the_marker(&format!("case {i}"), &v, &m);
        let e = checkpoint::load_pt_bytes(&zip(&[("ck/data.pkl", &as_state, 0)]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a state dict"), "case {i}: {e}");
    }
    assert!(!m.exists(), "a pickle created the marker file");
    let _ = std::fs::remove_dir_all(&dir);
}

// ------------------------------------------------------- configuration & layout

use trackon_model::config::{self, ModelConfig};

fn manifest(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `(name, shape, dtype)` of a manifest's `state_dict` (official) or `weights.safetensors` (tiny).
fn manifest_shapes(m: &serde_json::Value, section: &str) -> Vec<(String, Vec<usize>, String)> {
    m[section]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let shape = serde_json::from_value(v["shape"].clone()).unwrap();
            (k.clone(), shape, v["dtype"].as_str().unwrap().to_string())
        })
        .collect()
}

#[test]
fn official_manifest_validates_against_defaults() {
    let Some(official) = golden("official/manifest.json") else {
        return;
    };
    let m = manifest(&official);
    let found = manifest_shapes(&m, "state_dict");
    let cfg = ModelConfig::default();
    config::validate_shapes(
        &cfg,
        found.iter().map(|(n, s, _)| (n.as_str(), s.as_slice())),
    )
    .unwrap();
    // Same names, shapes and dtypes, in the file's (state-dict) order.
    let specs = config::expected_tensors(&cfg);
    assert_eq!(specs.len(), m["n_tensors"].as_u64().unwrap() as usize);
    let raw = std::fs::read_to_string(&official).unwrap();
    let start = raw.find("\"state_dict\"").unwrap();
    let mut last = start;
    for spec in &specs {
        let at = raw[start..]
            .find(&format!("\"{}\": {{", spec.name))
            .unwrap()
            + start;
        assert!(at > last, "{} out of order", spec.name);
        last = at;
        let (_, s, dt) = found.iter().find(|(n, _, _)| *n == spec.name).unwrap();
        assert_eq!(&spec.shape, s);
        assert_eq!(spec.dtype.name(), dt, "{}", spec.name);
    }
    // Parameter counts as the manifest states them.
    let sum = config::summary::summarize_shapes(found.iter().map(|(n, s, dt)| {
        let d = if dt == "int64" {
            DType::I64
        } else {
            DType::F32
        };
        (n.as_str(), s.as_slice(), d)
    }));
    assert_eq!(sum.parameters as u64, m["n_parameters"].as_u64().unwrap());
    assert_eq!(sum.elements as u64, m["n_state_elements"].as_u64().unwrap());
    let per: serde_json::Map<String, serde_json::Value> = sum
        .per_module
        .iter()
        .map(|(k, v)| (k.clone(), (*v).into()))
        .collect();
    assert_eq!(serde_json::Value::Object(per), m["per_top_module"]);
    assert_eq!(sum.dtypes[&DType::I64].0, 10);
    // Shapes imply nothing new over the defaults.
    let mut c = ModelConfig::default();
    let notes = c.infer_from_shapes(found.iter().map(|(n, s, _)| (n.as_str(), s.as_slice())));
    assert!(notes.is_empty(), "{notes:?}");
    // The manifest's own config section reads as the defaults too.
    let mut c = ModelConfig::default();
    c.apply_json(&m["config"]).unwrap();
    assert_eq!(c, ModelConfig::default());
}

fn tiny_config() -> ModelConfig {
    ModelConfig::from_json_file(&tiny("config.json")).unwrap()
}

#[test]
fn tiny_config_and_weights_validate() {
    let cfg = tiny_config();
    assert_eq!((cfg.dim, cfg.vit.embed_dim, cfg.vit.depth), (64, 96, 4));
    assert_eq!((cfg.memory_size, cfg.val_memory_size), (4, 6));
    assert_eq!(cfg.adapter.conv_inplane, 16);
    assert_eq!(
        cfg.adapter.interaction_indexes,
        vec![[0, 0], [1, 1], [2, 2], [3, 3]]
    );
    assert_eq!(cfg.input_size, [96, 128]);
    // The repository's checkpoint.pt holds the tensors of golden
    // weights.safetensors bit for bit (`tiny_pt_and_safetensors_are_bit_identical`).
    let w = Weights::from_file(&tiny("checkpoint.pt")).unwrap();
    config::validate(&cfg, &w).unwrap();
    // Also in the documented order: defaults <- checkpoint args <- shapes <- file.
    let ck = checkpoint::load_pt_file(&tiny("checkpoint.pt")).unwrap();
    let json = manifest(&tiny("config.json"));
    let resolved = ModelConfig::resolve(ck.args.as_ref(), Some(&ck.weights), Some(&json)).unwrap();
    assert_eq!(resolved, cfg);
    // Without the file, args + shapes alone already give a valid layout.
    let mut c = ModelConfig::default();
    c.apply_args(ck.args.as_ref().unwrap()).unwrap();
    let notes = c.infer_from_weights(&ck.weights);
    assert!(
        notes.iter().any(|n| n.starts_with("vit.depth: 12 -> 4")),
        "{notes:?}"
    );
    config::validate(&c, &ck.weights).unwrap();
    assert_eq!(c.val_memory_size, 6);
    // Summary of the tiny model.
    let s = config::summarize(&w);
    assert_eq!(s.tensors, 641);
    assert_eq!(s.dtypes[&DType::I64].0, 10);
    let text = s.to_string();
    assert!(
        text.contains("backbone.vit_encoder") && text.contains("blocks"),
        "{text}"
    );
}

#[test]
fn validation_reports_missing_and_mis_shaped_together() {
    let cfg = tiny_config();
    let mut w = Weights::from_file(&tiny("checkpoint.pt")).unwrap();
    w.remove("projection2.bias").unwrap();
    w.insert(
        "query_decoder.time_embedding",
        trackon_model::Tensor::new(vec![1, 13, 64], vec![0.0; 13 * 64]),
    );
    w.insert(
        "extra.thing",
        trackon_model::Tensor::new(vec![2], vec![0.0; 2]),
    );
    let e = config::validate(&cfg, &w).unwrap_err();
    assert_eq!(e.missing, vec![("projection2.bias".to_string(), vec![64])]);
    assert_eq!(
        e.mis_shaped,
        vec![(
            "query_decoder.time_embedding".to_string(),
            vec![1, 5, 64],
            vec![1, 13, 64]
        )]
    );
    assert_eq!(e.unexpected, vec![("extra.thing".to_string(), vec![2])]);
    let text = e.to_string();
    assert!(
        text.contains("1 missing, 1 unexpected, 1 mis-shaped"),
        "{text}"
    );
    assert!(
        text.contains("projection2.bias")
            && text.contains("expected [1, 5, 64], found [1, 13, 64]"),
        "{text}"
    );
    // The official config against tiny weights: everything reported, nothing panics.
    let e = config::validate(&ModelConfig::default(), &w).unwrap_err();
    assert!(
        e.mis_shaped.len() > 400 && !e.missing.is_empty(),
        "{}",
        e.mis_shaped.len()
    );
}

#[test]
fn convert_round_trips() {
    use checkpoint::safetensors::{StoreDtype, write_bytes, write_file};
    let ck = checkpoint::load_pt_file(&tiny("checkpoint.pt")).unwrap();
    let w = &ck.weights;
    let dir = std::env::temp_dir().join(format!("trackon_convert_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tiny_f32.safetensors");
    write_file(w, &path, StoreDtype::F32, None).unwrap();
    let back = Weights::from_safetensors_file(&path).unwrap();
    assert_eq!(back.len(), w.len());
    for (n, t) in w.iter() {
        let b = back.tensor(n).unwrap();
        assert_eq!(b.shape, t.shape, "{n}");
        assert_eq!(b.data.len(), t.data.len(), "{n}");
        assert!(
            b.data
                .iter()
                .zip(&t.data)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{n}"
        );
        assert_eq!(back.source_dtype(n), w.source_dtype(n), "{n}");
    }
    // Byte-identical to the golden safetensors' tensors as well (when present).
    if let Some(p) = golden("tiny/weights.safetensors") {
        let golden_st = Weights::from_safetensors_file(&p).unwrap();
        assert_eq!(golden_st.len(), back.len());
        assert!(golden_st.iter().all(|(n, t)| back.tensor(n).unwrap() == t));
    }
    let meta = std::collections::HashMap::from([("format".to_string(), "pt".to_string())]);
    let half = write_bytes(w, StoreDtype::F16, Some(meta)).unwrap();
    let back = Weights::from_safetensors_bytes(&half).unwrap();
    for (n, t) in w.iter() {
        let b = back.tensor(n).unwrap();
        assert_eq!(b.data.len(), t.data.len(), "{n}");
        for (x, y) in b.data.iter().zip(&t.data) {
            let want = half::f16::from_f32(*y).to_f32();
            assert_eq!(x.to_bits(), want.to_bits(), "{n}");
        }
    }
    assert_eq!(back.source_dtype("projection1.weight"), DType::F16);
    assert_eq!(
        back.source_dtype("backbone.vit_encoder.norm1.num_batches_tracked"),
        DType::I64
    );
    let _ = std::fs::remove_dir_all(&dir);
}
