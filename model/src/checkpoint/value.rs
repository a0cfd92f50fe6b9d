//! The inert value tree a pickle decodes to.
//!
//! Nothing in here can run code: a global the reader does not recognise stays a
//! [`Value::Global`] and calling it stays a [`Value::Call`], data to look at
//! and report, never to execute.

use super::DType;

/// A torch storage referenced by a pickle (`BINPERSID` of
/// `('storage', <type>, key, location, numel)`); its bytes live elsewhere (the
/// zip entry `data/<key>`, or after the pickle in the legacy format).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StorageRef {
    /// The storage key (zip entry name under `data/`).
    pub key: String,
    /// Device the tensor was saved from (`cpu`, `cuda:0`, ...), informative only.
    pub location: String,
    /// Element type of the storage class (`U8` for `UntypedStorage`).
    pub dtype: DType,
    /// Declared storage size in bytes (`numel * dtype.size()`, checked).
    pub nbytes: u64,
}

/// A tensor view onto a storage, as `torch._utils._rebuild_tensor_v2` /
/// `_v3` describe it. Shapes and strides are in elements; the reader has
/// already checked that the view fits inside the storage's declared size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorRef {
    /// The storage holding the elements.
    pub storage: StorageRef,
    /// Element type of the tensor.
    pub dtype: DType,
    /// Offset of element 0 in the storage, in elements.
    pub offset: usize,
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Stride of each dimension, in elements.
    pub stride: Vec<usize>,
}

impl TensorRef {
    /// Number of elements (`shape` product; `usize::MAX` if it overflows,
    /// which the pickle reader never lets through).
    pub fn numel(&self) -> usize {
        self.shape
            .iter()
            .try_fold(1usize, |a, &n| a.checked_mul(n))
            .unwrap_or(usize::MAX)
    }

    /// True when the elements are laid out contiguously in C order.
    pub fn is_contiguous(&self) -> bool {
        let mut expect = 1usize;
        for (&n, &s) in self.shape.iter().zip(&self.stride).rev() {
            if n != 1 && s != expect {
                return false;
            }
            expect = expect.saturating_mul(n);
        }
        true
    }
}

/// A decoded numpy array: little-endian, C order (the reader byte-swaps
/// big-endian and transposes Fortran-ordered arrays).
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: DType,
    /// Dimensions, outermost first (empty for a scalar).
    pub shape: Vec<usize>,
    /// `shape.product() * dtype.size()` bytes, little-endian, row-major.
    pub data: Vec<u8>,
}

impl NdArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the array has no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All elements converted to f32 (bool to 0/1, integers rounded).
    pub fn to_f32(&self) -> Vec<f32> {
        self.dtype.le_slice_to_f32(&self.data)
    }
}

/// One node of a decoded pickle.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// Python `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer that fits in i64.
    Int(i64),
    /// A larger integer: little-endian two's-complement bytes as `LONG1`/`LONG4` store them.
    BigInt(Vec<u8>),
    /// A float.
    Float(f64),
    /// A (unicode) string.
    Str(String),
    /// `bytes`, `bytearray`, or a Python 2 `str`.
    Bytes(Vec<u8>),
    /// A list.
    List(Vec<Value>),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A set or frozenset, in pickle order.
    Set(Vec<Value>),
    /// A dict (also `OrderedDict` / `defaultdict`), in insertion order; a
    /// repeated key keeps its last value at its first position, as in Python.
    Dict(Vec<(Value, Value)>),
    /// An `argparse.Namespace`: its attributes in pickle order.
    Namespace(Vec<(String, Value)>),
    /// A torch tensor (data not read yet).
    Tensor(TensorRef),
    /// A bare torch storage (not wrapped in a tensor).
    Storage(StorageRef),
    /// A numpy array or numpy scalar (shape `[]`).
    Array(NdArray),
    /// A reference to a global the reader does not interpret (never imported).
    Global {
        /// Module path, e.g. `os`.
        module: String,
        /// Attribute name, e.g. `system`.
        name: String,
    },
    /// A call (`REDUCE` / `NEWOBJ`) of something the reader does not interpret;
    /// nothing was called.
    Call {
        /// What would have been called (usually a [`Value::Global`]).
        func: Box<Value>,
        /// Positional arguments (usually a tuple).
        args: Box<Value>,
        /// Keyword arguments (`NEWOBJ_EX`).
        kwargs: Option<Box<Value>>,
        /// State a `BUILD` would have applied.
        state: Option<Box<Value>>,
    },
    /// A persistent id the reader does not interpret.
    PersistentId(Box<Value>),
}

impl Value {
    /// Every absolute path a string in this value names (tokens of `Str` /
    /// `Bytes` values that start with `/`, split at blanks, quotes,
    /// brackets and commas), however deep: what an uninterpreted call in a
    /// hostile pickle would touch if something ran it (the robustness
    /// tests check with it that the file they watch is the only one).
    pub fn absolute_paths(&self) -> Vec<String> {
        let mut out = Vec::new();
        self.collect_paths(&mut out);
        out
    }

    fn collect_paths(&self, out: &mut Vec<String>) {
        let mut text = |s: &str| {
            for t in s.split(|c: char| c.is_whitespace() || "'\"(),".contains(c)) {
                if t.starts_with('/') {
                    out.push(t.to_string());
                }
            }
        };
        match self {
            Value::Str(s) => text(s),
            Value::Bytes(b) => text(&String::from_utf8_lossy(b)),
            Value::List(xs) | Value::Tuple(xs) | Value::Set(xs) => {
                xs.iter().for_each(|x| x.collect_paths(out))
            }
            Value::Dict(kv) => kv.iter().for_each(|(k, x)| {
                k.collect_paths(out);
                x.collect_paths(out)
            }),
            Value::Namespace(kv) => kv.iter().for_each(|(_, x)| x.collect_paths(out)),
            Value::Call {
                func,
                args,
                kwargs,
                state,
            } => {
                func.collect_paths(out);
                args.collect_paths(out);
                kwargs
                    .iter()
                    .chain(state)
                    .for_each(|x| x.collect_paths(out));
            }
            Value::PersistentId(x) => x.collect_paths(out),
            _ => {}
        }
    }

    /// A short name of the variant (`dict`, `tensor`, `call`, ...), for messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::BigInt(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Set(_) => "set",
            Value::Dict(_) => "dict",
            Value::Namespace(_) => "Namespace",
            Value::Tensor(_) => "tensor",
            Value::Storage(_) => "storage",
            Value::Array(_) => "ndarray",
            Value::Global { .. } => "global",
            Value::Call { .. } => "call",
            Value::PersistentId(_) => "persistent id",
        }
    }

    /// The entry `key` of a dict (string keys) or an attribute of a Namespace.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items
                .iter()
                .find(|(k, _)| k.as_str() == Some(key))
                .map(|(_, v)| v),
            Value::Namespace(attrs) => attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// The string, if this is a `Str`.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The integer, if this is an `Int` (or a `Bool`, as in Python).
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// The number as f64, if this is a `Float` or an `Int`.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Float(f) => Some(*f),
            Value::Int(i) => Some(*i as f64),
            _ => None,
        }
    }

    /// The array, if this is an `Array`.
    pub fn as_array(&self) -> Option<&NdArray> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    /// Every global referenced anywhere in the tree, as `module.name`, in
    /// first-seen order without repeats (for reporting what a file asks for).
    pub fn globals(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        let mut todo: Vec<&Value> = vec![self];
        while let Some(v) = todo.pop() {
            match v {
                Value::Global { module, name } => {
                    let g = format!("{module}.{name}");
                    if !out.contains(&g) {
                        out.push(g);
                    }
                }
                Value::List(xs) | Value::Tuple(xs) | Value::Set(xs) => todo.extend(xs.iter().rev()),
                Value::Dict(kv) => {
                    for (k, v) in kv.iter().rev() {
                        todo.push(v);
                        todo.push(k);
                    }
                }
                Value::Namespace(kv) => todo.extend(kv.iter().rev().map(|(_, v)| v)),
                Value::Call {
                    func,
                    args,
                    kwargs,
                    state,
                } => {
                    todo.extend(state.as_deref());
                    todo.extend(kwargs.as_deref());
                    todo.push(args);
                    todo.push(func);
                }
                Value::PersistentId(p) => todo.push(p),
                _ => {}
            }
        }
        out
    }

    /// A JSON rendering: scalars, strings, lists/tuples/sets as arrays, dicts
    /// and namespaces as objects (non-string keys rendered as text); tensors,
    /// arrays, globals and calls as small descriptive objects; bytes as their
    /// length. NaN / infinite floats become `null`.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::{Value as J, json};
        match self {
            Value::None => J::Null,
            Value::Bool(b) => J::Bool(*b),
            Value::Int(i) => json!(i),
            Value::BigInt(b) => json!({ "bigint_le_bytes": b.len() }),
            Value::Float(f) => serde_json::Number::from_f64(*f).map_or(J::Null, J::Number),
            Value::Str(s) => J::String(s.clone()),
            Value::Bytes(b) => json!({ "bytes": b.len() }),
            Value::List(xs) | Value::Tuple(xs) | Value::Set(xs) => {
                J::Array(xs.iter().map(Value::to_json).collect())
            }
            Value::Dict(kv) => {
                J::Object(kv.iter().map(|(k, v)| (key_text(k), v.to_json())).collect())
            }
            Value::Namespace(kv) => {
                J::Object(kv.iter().map(|(k, v)| (k.clone(), v.to_json())).collect())
            }
            Value::Tensor(t) => json!({ "tensor": { "dtype": t.dtype.name(), "shape": t.shape } }),
            Value::Storage(s) => {
                json!({ "storage": { "dtype": s.dtype.name(), "bytes": s.nbytes } })
            }
            Value::Array(a) => json!({ "ndarray": { "dtype": a.dtype.name(), "shape": a.shape } }),
            Value::Global { module, name } => json!({ "global": format!("{module}.{name}") }),
            Value::Call { func, args, .. } => {
                json!({ "call": func.to_json(), "args": args.to_json() })
            }
            Value::PersistentId(p) => json!({ "persistent_id": p.to_json() }),
        }
    }
}

fn key_text(k: &Value) -> String {
    match k {
        Value::Str(s) => s.clone(),
        Value::Int(i) => i.to_string(),
        other => other.to_json().to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lookup_and_json() {
        let v = Value::Dict(vec![
            (Value::Str("a".into()), Value::Int(3)),
            (
                Value::Str("b".into()),
                Value::Call {
                    func: Box::new(Value::Global {
                        module: "os".into(),
                        name: "system".into(),
                    }),
                    args: Box::new(Value::Tuple(vec![Value::Str("x".into())])),
                    kwargs: None,
                    state: None,
                },
            ),
        ]);
        assert_eq!(v.get("a").and_then(Value::as_int), Some(3));
        assert!(v.get("c").is_none());
        assert_eq!(v.globals(), vec!["os.system".to_string()]);
        assert_eq!(v.to_json()["a"], serde_json::json!(3));
        assert_eq!(v.to_json()["b"]["call"]["global"], "os.system");
    }

    #[test]
    fn contiguity() {
        let s = StorageRef {
            key: "0".into(),
            location: "cpu".into(),
            dtype: DType::F32,
            nbytes: 24,
        };
        let mut t = TensorRef {
            storage: s,
            dtype: DType::F32,
            offset: 0,
            shape: vec![2, 3],
            stride: vec![3, 1],
        };
        assert!(t.is_contiguous());
        t.stride = vec![1, 2];
        assert!(!t.is_contiguous());
    }
}
