//! Unit tests of the pickle reader on hand-assembled byte streams.

use super::*;
use crate::checkpoint::DType;

/// A tiny pickle assembler.
#[derive(Default)]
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
    fn i(self, v: i32) -> Self {
        self.op(b'J').raw(&v.to_le_bytes())
    }
    fn global(self, m: &str, n: &str) -> Self {
        self.op(b'c').raw(format!("{m}\n{n}\n").as_bytes())
    }
    fn put(self, k: u8) -> Self {
        self.op(b'q').raw(&[k])
    }
    fn get(self, k: u8) -> Self {
        self.op(b'h').raw(&[k])
    }
    fn stop(self) -> Vec<u8> {
        self.op(b'.').0
    }
}

fn err_of(bytes: &[u8]) -> String {
    load(bytes).unwrap_err().to_string()
}

#[test]
fn scalars_and_containers() {
    let b = P::new()
        .op(b'}')
        .op(b'(')
        .s("a")
        .i(-7)
        .s("f")
        .op(b'G')
        .raw(&1.5f64.to_be_bytes())
        .s("t")
        .op(b'K')
        .raw(&[1])
        .op(b'K')
        .raw(&[2])
        .op(0x86)
        .s("n")
        .op(b'N')
        .s("yes")
        .op(0x88)
        .s("big")
        .op(0x8a)
        .raw(&[9, 1, 0, 0, 0, 0, 0, 0, 0, 0x80])
        .s("neg")
        .op(0x8a)
        .raw(&[2, 0x00, 0xff])
        .op(b'u')
        .stop();
    let v = load(&b).unwrap();
    assert_eq!(v.get("a"), Some(&Value::Int(-7)));
    assert_eq!(v.get("f"), Some(&Value::Float(1.5)));
    assert_eq!(
        v.get("t"),
        Some(&Value::Tuple(vec![Value::Int(1), Value::Int(2)]))
    );
    assert_eq!(v.get("n"), Some(&Value::None));
    assert_eq!(v.get("yes"), Some(&Value::Bool(true)));
    assert!(matches!(v.get("big"), Some(Value::BigInt(b)) if b.len() == 9));
    assert_eq!(v.get("neg"), Some(&Value::Int(-256)));
}

#[test]
fn memo_shares_mutable_objects() {
    // l = []; memo[0] = l; d = {'x': l}; l.append(5) afterwards is visible via d.
    let b = P::new()
        .op(b'(')
        .op(b']')
        .put(0)
        .op(b'}')
        .s("x")
        .get(0)
        .op(b's')
        .put(1)
        .op(b'0') // pop the dict
        .op(b'1') // pop the mark (drops the list)
        .get(0)
        .op(b'K')
        .raw(&[5])
        .op(b'a')
        .op(b'0')
        .get(1)
        .stop();
    let v = load(&b).unwrap();
    assert_eq!(v.get("x"), Some(&Value::List(vec![Value::Int(5)])));
}

#[test]
fn dict_repeated_key_keeps_last_value_first_position() {
    let b = P::new()
        .op(b'}')
        .op(b'(')
        .s("k")
        .i(1)
        .s("z")
        .i(2)
        .s("k")
        .i(3)
        .op(b'u')
        .stop();
    let Value::Dict(items) = load(&b).unwrap() else {
        panic!("not a dict")
    };
    assert_eq!(items.len(), 2);
    assert_eq!(items[0], (Value::Str("k".into()), Value::Int(3)));
}

#[test]
fn dangerous_globals_stay_inert() {
    for (m, n) in [
        ("os", "system"),
        ("builtins", "eval"),
        ("subprocess", "Popen"),
        ("posix", "system"),
    ] {
        let b = P::new()
            .global(m, n)
            .s("touch /nonexistent/marker")
            .op(0x85)
            .op(b'R')
            .stop();
        let v = load(&b).unwrap();
        let Value::Call { func, args, .. } = &v else {
            panic!("expected an inert call, got {v:?}")
        };
        assert_eq!(
            **func,
            Value::Global {
                module: m.into(),
                name: n.into()
            }
        );
        assert_eq!(
            **args,
            Value::Tuple(vec![Value::Str("touch /nonexistent/marker".into())])
        );
        assert_eq!(v.globals(), vec![format!("{m}.{n}")]);
    }
}

#[test]
fn errors_are_clear() {
    assert!(err_of(&[0x80, 2, 0xff]).contains("unknown opcode 0xff"));
    assert!(err_of(&[0x80, 9]).contains("protocol 9"));
    assert!(err_of(&[0x80, 2, b'.']).contains("underflow"));
    assert!(err_of(&[0x80, 2, b't', b'.']).contains("MARK"));
    assert!(err_of(&[0x80, 2, b'h', 3, b'.']).contains("memo key 3"));
    assert!(err_of(&[0x80, 2, b'I', b'1', b'\n', b'.']).contains("protocol 0/1"));
    assert!(err_of(&[0x80, 2, b'X', 0xff, 0xff, 0xff, 0x7f]).contains("truncated"));
    assert!(
        err_of(&[
            0x80, 2, 0x8d, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff
        ])
        .contains("truncated")
    );
    assert!(err_of(&[0x80, 2, b'K', 1, b'a', b'.']).contains("underflow"));
    assert!(err_of(&[0x80, 2, b'K', 1, b'K', 2, b'a', b'.']).contains("APPEND"));
    assert!(err_of(&[]).contains("truncated"));
}

#[test]
fn every_truncation_fails_cleanly() {
    let b = P::new()
        .op(b'}')
        .s("x")
        .global("collections", "OrderedDict")
        .op(b')')
        .op(b'R')
        .op(b's')
        .stop();
    assert!(load(&b).is_ok());
    for n in 0..b.len() {
        assert!(load(&b[..n]).is_err(), "prefix of {n} bytes decoded");
    }
}

#[test]
fn shared_bytes_expansion_hits_the_budget() {
    // One 1 MiB bytes object referenced 1000 times: 1 GiB if copied.
    let mut p = P::new()
        .op(b'B')
        .raw(&(1u32 << 20).to_le_bytes())
        .raw(&vec![7u8; 1 << 20])
        .put(0)
        .op(b'0')
        .op(b'(');
    for _ in 0..1000 {
        p = p.get(0);
    }
    let b = p.op(b'l').stop();
    let limits = Limits {
        alloc_floor: 1 << 20,
        ..Limits::default()
    };
    let e = load_prefix(&b, &limits).unwrap_err().to_string();
    assert!(e.contains("would allocate more than"), "{e}");
}

#[test]
fn deep_nesting_and_cycles_fail_without_overflow() {
    let mut p = P::new();
    for _ in 0..100_000 {
        p = p.op(b']');
    }
    for _ in 0..99_999 {
        p = p.op(b'a');
    }
    let e = err_of(&p.stop());
    assert!(e.contains("nesting deeper"), "{e}");
    // l = []; l.append(l)
    let b = P::new().op(b']').put(0).get(0).op(b'a').stop();
    let e = err_of(&b);
    assert!(e.contains("recursive") || e.contains("nesting"), "{e}");
}

fn storage(p: P, class: &str, numel: i32) -> P {
    p.op(b'(')
        .s("storage")
        .global("torch", class)
        .s("0")
        .s("cpu")
        .i(numel)
        .op(b't')
        .op(b'Q')
}

fn rebuild(shape: &[i32], stride: &[i32], numel: i32) -> Vec<u8> {
    let mut p = storage(
        P::new()
            .global("torch._utils", "_rebuild_tensor_v2")
            .op(b'('),
        "FloatStorage",
        numel,
    )
    .i(0)
    .op(b'(');
    for &d in shape {
        p = p.i(d);
    }
    p = p.op(b't').op(b'(');
    for &s in stride {
        p = p.i(s);
    }
    p.op(b't')
        .op(0x89)
        .global("collections", "OrderedDict")
        .op(b')')
        .op(b'R')
        .op(b't')
        .op(b'R')
        .stop()
}

#[test]
fn torch_tensor_references() {
    let v = load(&rebuild(&[2, 3], &[3, 1], 6)).unwrap();
    let Value::Tensor(t) = v else { panic!("{v:?}") };
    assert_eq!(
        (t.dtype, t.shape.clone(), t.stride.clone()),
        (DType::F32, vec![2, 3], vec![3, 1])
    );
    assert_eq!(t.storage.nbytes, 24);
    let e = err_of(&rebuild(&[2, 3], &[3, 1], 5));
    assert!(e.contains("needs 6 elements"), "{e}");
    let e = err_of(&rebuild(&[i32::MAX, i32::MAX, i32::MAX], &[1, 1, 1], 6));
    assert!(e.contains("overflows") || e.contains("needs"), "{e}");
    let e = err_of(&rebuild(&[1 << 30, 1 << 30], &[0, 0], 1));
    assert!(e.contains("more elements"), "{e}");
    let e = err_of(&rebuild(&[2], &[1, 1], 6));
    assert!(e.contains("differ"), "{e}");
}

#[test]
fn unknown_storage_class_is_an_error() {
    let b = storage(P::new(), "EvilStorage", 1).stop();
    assert!(err_of(&b).contains("EvilStorage"));
    let b = storage(P::new(), "FloatStorage", -1).stop();
    assert!(err_of(&b).contains("storage size"));
}

fn ndarray(shape: &[i32], code: &str, order: &str, fortran: bool, data: &[u8]) -> Vec<u8> {
    let mut p = P::new()
        .global("numpy.core.multiarray", "_reconstruct")
        .global("numpy", "ndarray")
        .i(0)
        .op(0x85)
        .op(b'C')
        .raw(&[1, b'b'])
        .op(0x87)
        .op(b'R')
        .op(b'(')
        .i(1)
        .op(b'(');
    for &d in shape {
        p = p.i(d);
    }
    p.op(b't')
        .global("numpy", "dtype")
        .s(code)
        .op(0x89)
        .op(0x88)
        .op(0x87)
        .op(b'R')
        .op(b'(')
        .i(3)
        .s(order)
        .op(b'N')
        .op(b'N')
        .op(b'N')
        .i(-1)
        .i(-1)
        .i(0)
        .op(b't')
        .op(b'b')
        .op(if fortran { 0x88 } else { 0x89 })
        .op(b'B')
        .raw(&(data.len() as u32).to_le_bytes())
        .raw(data)
        .op(b't')
        .op(b'b')
        .stop()
}

#[test]
fn numpy_arrays() {
    let le: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let a = load(&ndarray(&[2, 3], "f4", "<", false, &le)).unwrap();
    let a = a.as_array().unwrap();
    assert_eq!((a.dtype, a.shape.clone()), (DType::F32, vec![2, 3]));
    assert_eq!(a.to_f32(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    // Big-endian, Fortran order: column-major 1,4,2,5,3,6.
    let be: Vec<u8> = [1.0f32, 4.0, 2.0, 5.0, 3.0, 6.0]
        .iter()
        .flat_map(|x| x.to_be_bytes())
        .collect();
    let b = load(&ndarray(&[2, 3], "f4", ">", true, &be)).unwrap();
    assert_eq!(
        b.as_array().unwrap().to_f32(),
        vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    );
    let e = err_of(&ndarray(&[2, 4], "f4", "<", false, &le));
    assert!(e.contains("needs 32 bytes"), "{e}");
    let e = err_of(&ndarray(
        &[1 << 30, 1 << 30, 1 << 30],
        "f8",
        "<",
        false,
        &le,
    ));
    assert!(e.contains("overflows"), "{e}");
    let e = err_of(&ndarray(&[2], "c16", "<", false, &le));
    assert!(e.contains("unsupported numpy dtype"), "{e}");
    // An object array's data is the list of its elements, not raw bytes.
    let e = err_of(&ndarray(&[2], "O8", "|", false, &le));
    assert!(e.contains("not a list"), "{e}");
}

fn bytes_list(xs: &[&[u8]]) -> Vec<Value> {
    xs.iter().map(|b| Value::Bytes(b.to_vec())).collect()
}

#[test]
fn numpy_fixed_width_strings() {
    // np.array([b"ab", b"c\0d", b""]) is S4: zero-padded, trailing NULs
    // stripped on read, inner NULs kept.
    let raw = b"ab\0\0c\0d\0\0\0\0\0";
    let v = load(&ndarray(&[3], "S4", "|", false, raw)).unwrap();
    assert_eq!(v, Value::List(bytes_list(&[b"ab", b"c\0d", b""])));
    // 2-D in Fortran order: [[a, b, c], [d, e, f]] stored column-major.
    let v = load(&ndarray(&[2, 3], "S1", "|", true, b"adbecf")).unwrap();
    assert_eq!(
        v,
        Value::List(vec![
            Value::List(bytes_list(&[b"a", b"b", b"c"])),
            Value::List(bytes_list(&[b"d", b"e", b"f"])),
        ])
    );
    // U2, little- and big-endian UCS-4; trailing NUL characters stripped.
    let mut le = Vec::new();
    for c in ['h', '\u{e9}', '\u{2713}', '\0'] {
        le.extend((c as u32).to_le_bytes());
    }
    let v = load(&ndarray(&[2], "U2", "<", false, &le)).unwrap();
    assert_eq!(
        v,
        Value::List(vec![
            Value::Str("h\u{e9}".into()),
            Value::Str("\u{2713}".into())
        ])
    );
    let be: Vec<u8> = le
        .chunks(4)
        .flat_map(|c| [c[3], c[2], c[1], c[0]])
        .collect();
    let v2 = load(&ndarray(&[2], ">U2", ">", false, &be)).unwrap();
    assert_eq!(v2, v);
    let e = err_of(&ndarray(&[1], "U1", "<", false, &0xd800u32.to_le_bytes()));
    assert!(e.contains("invalid code point"), "{e}");
    let e = err_of(&ndarray(&[3], "S4", "|", false, b"short"));
    assert!(e.contains("needs 12 bytes"), "{e}");
    // A 0-d string array is its element.
    let v = load(&ndarray(&[], "S3", "|", false, b"xy\0")).unwrap();
    assert_eq!(v, Value::Bytes(b"xy".to_vec()));
}

#[test]
fn numpy_object_array_of_bytes() {
    // np.array([b"\xff\xd8", b"x\0"], dtype=object): the state's data is the
    // list of elements, kept as they are (no NUL stripping for objects).
    let head = ndarray(&[2], "O8", "|", false, b"");
    // Replace the trailing `B <len=0>` `t b .` with a list of two bytes.
    let cut = head.len() - 1 - 2 - 5;
    let mut b = head[..cut].to_vec();
    b.extend(b"](C\x02\xff\xd8C\x02x\x00etb.");
    let v = load(&b).unwrap();
    assert_eq!(v, Value::List(bytes_list(&[b"\xff\xd8", b"x\0"])));
    // Element count must match the shape.
    let mut b = ndarray(&[3], "O8", "|", false, b"")[..cut].to_vec();
    b.extend(b"](C\x01aetb.");
    assert!(err_of(&b).contains("holds 1 elements, expected 3"));
}

/// `_frombuffer(BYTEARRAY8 data, dtype(code), shape, order)` as protocol 5
/// writes it, under `module`.
fn frombuffer(
    module: &str,
    code: &str,
    order_ch: &str,
    shape: &[i32],
    order: &str,
    data: &[u8],
) -> Vec<u8> {
    let mut p = P(vec![0x80, 5])
        .global(module, "_frombuffer")
        .op(b'(')
        .op(0x96)
        .raw(&(data.len() as u64).to_le_bytes())
        .raw(data)
        .global("numpy", "dtype")
        .s(code)
        .op(0x89)
        .op(0x88)
        .op(0x87)
        .op(b'R')
        .op(b'(')
        .i(3)
        .s(order_ch)
        .op(b'N')
        .op(b'N')
        .op(b'N')
        .i(-1)
        .i(-1)
        .i(0)
        .op(b't')
        .op(b'b')
        .op(b'(');
    for &d in shape {
        p = p.i(d);
    }
    p.op(b't').s(order).op(b't').op(b'R').stop()
}

#[test]
fn numpy_protocol5_frombuffer() {
    let data: Vec<u8> = (0u8..6).collect();
    for module in ["numpy.core.numeric", "numpy._core.numeric"] {
        let v = load(&frombuffer(module, "u1", "|", &[2, 3], "C", &data)).unwrap();
        let a = v.as_array().unwrap();
        assert_eq!((a.dtype, a.shape.clone()), (DType::U8, vec![2, 3]));
        assert_eq!(a.data, data);
        // Fortran order: the buffer is column-major.
        let v = load(&frombuffer(
            module,
            "u1",
            "|",
            &[2, 3],
            "F",
            &[0, 3, 1, 4, 2, 5],
        ))
        .unwrap();
        assert_eq!(v.as_array().unwrap().data, data);
        let v = load(&frombuffer(module, "S3", "|", &[2], "C", b"ab\0cde")).unwrap();
        assert_eq!(v, Value::List(bytes_list(&[b"ab", b"cde"])));
        let be: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        let v = load(&frombuffer(module, "f4", ">", &[2], "C", &be)).unwrap();
        assert_eq!(v.as_array().unwrap().to_f32(), vec![1.5, -2.0]);
    }
    let e = err_of(&frombuffer(
        "numpy._core.numeric",
        "u1",
        "|",
        &[4],
        "C",
        &data,
    ));
    assert!(e.contains("needs 4 bytes"), "{e}");
    let e = err_of(&frombuffer(
        "numpy._core.numeric",
        "u1",
        "|",
        &[6],
        "K",
        &data,
    ));
    assert!(e.contains("order"), "{e}");
    // An unknown module of the same name stays an inert call.
    let v = load(&frombuffer("evil.numeric", "u1", "|", &[6], "C", &data)).unwrap();
    assert!(matches!(v, Value::Call { .. }));
    // Out-of-band buffers: NEXT_BUFFER (+ READONLY_BUFFER) are refused.
    let b = P(vec![0x80, 5])
        .global("numpy._core.numeric", "_frombuffer")
        .op(b'(')
        .op(0x97)
        .op(0x98)
        .stop();
    let e = err_of(&b);
    assert!(
        e.contains("out-of-band") && e.contains("buffer_callback"),
        "{e}"
    );
}

#[test]
fn namespace_attributes() {
    let b = P::new()
        .global("argparse", "Namespace")
        .op(b')')
        .op(0x81)
        .op(b'}')
        .op(b'(')
        .s("lr")
        .op(b'G')
        .raw(&0.5f64.to_be_bytes())
        .s("input_size")
        .op(b']')
        .op(b'(')
        .i(96)
        .i(128)
        .op(b'e')
        .op(b'u')
        .op(b'b')
        .stop();
    let v = load(&b).unwrap();
    assert_eq!(v.kind(), "Namespace");
    assert_eq!(v.get("lr").and_then(Value::as_f64), Some(0.5));
    assert_eq!(v.to_json()["input_size"], serde_json::json!([96, 128]));
}

#[test]
fn stop_offset_is_reported() {
    let mut b = P::new().i(1).stop();
    let n = b.len();
    b.extend_from_slice(b"trailing");
    let d = load_prefix(&b, &Limits::default()).unwrap();
    assert_eq!((d.value, d.end), (Value::Int(1), n));
}

#[test]
fn tensor_subclass_and_parameter_wrappers() {
    let args = |p: P| {
        storage(p.op(b'('), "FloatStorage", 2)
            .i(0)
            .op(b'(')
            .i(2)
            .op(b't')
            .op(b'(')
            .i(1)
            .op(b't')
            .op(0x89)
            .op(b'}')
            .op(b't')
    };
    // _rebuild_from_type_v2(_rebuild_tensor_v2, Tensor, args, {})
    let p = P::new()
        .global("torch._tensor", "_rebuild_from_type_v2")
        .op(b'(')
        .global("torch._utils", "_rebuild_tensor_v2")
        .global("torch", "Tensor");
    let b = args(p).op(b'}').op(b't').op(b'R').stop();
    assert!(matches!(load(&b).unwrap(), Value::Tensor(t) if t.shape == [2]));
    // _rebuild_parameter(_rebuild_tensor_v2(...), True, OrderedDict())
    let p = P::new()
        .global("torch._utils", "_rebuild_parameter")
        .op(b'(')
        .global("torch._utils", "_rebuild_tensor_v2");
    let b = args(p).op(b'R').op(0x88).op(b'}').op(b't').op(b'R').stop();
    assert!(matches!(load(&b).unwrap(), Value::Tensor(t) if t.shape == [2]));
    // A non-torch inner function stays an inert call.
    let p = P::new()
        .global("torch._tensor", "_rebuild_from_type_v2")
        .op(b'(')
        .global("os", "system")
        .global("torch", "Tensor");
    let b = args(p).op(b'}').op(b't').op(b'R').stop();
    assert!(matches!(load(&b).unwrap(), Value::Call { .. }));
}
