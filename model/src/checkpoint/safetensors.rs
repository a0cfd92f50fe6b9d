//! safetensors: memory-mapped loading with strict header checks, and a writer
//! (f32 or f16) for converted checkpoints.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, View};
use serde::de::{Deserializer, Error as _, IgnoredAny, MapAccess, Visitor};

use super::{CheckpointError, DType, FileBytes};
use crate::weights::{Tensor, Weights};

fn fmt_err(m: impl Into<String>) -> CheckpointError {
    CheckpointError::Format(m.into())
}

/// Checks the header's declared length and that no tensor name repeats
/// (serde would silently keep the last one).
fn check_header(bytes: &[u8]) -> Result<(), CheckpointError> {
    let Some(head) = bytes.get(..8) else {
        return Err(fmt_err(format!(
            "safetensors: {} bytes is too short for a header",
            bytes.len()
        )));
    };
    let n = u64::from_le_bytes(head.try_into().unwrap_or([0; 8]));
    let room = (bytes.len() - 8) as u64;
    if n > room {
        return Err(fmt_err(format!(
            "safetensors: header length {n} exceeds the {room} bytes after it (truncated or not safetensors)"
        )));
    }
    let json = &bytes[8..8 + n as usize];
    let mut de = serde_json::Deserializer::from_slice(json);
    de.deserialize_map(UniqueKeys)
        .map_err(|e| fmt_err(format!("safetensors header: {e}")))?;
    Ok(())
}

struct UniqueKeys;

impl<'de> Visitor<'de> for UniqueKeys {
    type Value = ();

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a JSON object of tensors")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let mut seen = HashSet::new();
        while let Some(k) = map.next_key::<String>()? {
            if !seen.insert(k.clone()) {
                return Err(A::Error::custom(format!("duplicate tensor name `{k}`")));
            }
            map.next_value::<IgnoredAny>()?;
        }
        Ok(())
    }
}

fn our_dtype(d: Dtype) -> Option<DType> {
    Some(match d {
        Dtype::F32 => DType::F32,
        Dtype::F16 => DType::F16,
        Dtype::BF16 => DType::BF16,
        Dtype::F64 => DType::F64,
        Dtype::I64 => DType::I64,
        Dtype::I32 => DType::I32,
        Dtype::I16 => DType::I16,
        Dtype::I8 => DType::I8,
        Dtype::U8 => DType::U8,
        Dtype::U16 => DType::U16,
        Dtype::U32 => DType::U32,
        Dtype::U64 => DType::U64,
        Dtype::BOOL => DType::Bool,
        _ => return None,
    })
}

/// Loads safetensors bytes into f32 [`Weights`] (source dtypes kept); a
/// leading `module.` on names is removed.
pub fn load_bytes(bytes: &[u8]) -> Result<Weights, CheckpointError> {
    check_header(bytes)?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| fmt_err(format!("safetensors: {e}")))?;
    let mut w = Weights::new();
    for (name, view) in st.iter() {
        let Some(dt) = our_dtype(view.dtype()) else {
            return Err(fmt_err(format!(
                "tensor `{name}`: unsupported dtype {:?}",
                view.dtype()
            )));
        };
        let data = dt.le_slice_to_f32(view.data());
        let short = name.strip_prefix("module.").unwrap_or(name);
        if w.contains(short) {
            return Err(fmt_err(format!(
                "duplicate tensor name `{short}` (after removing `module.`)"
            )));
        }
        w.insert_with_dtype(short, Tensor::new(view.shape().to_vec(), data), dt);
    }
    Ok(w)
}

/// Memory-maps and loads a safetensors file.
pub fn load_file(path: &Path) -> Result<Weights, CheckpointError> {
    let f = FileBytes::open(path)?;
    load_bytes(f.bytes()).map_err(|e| fmt_err(format!("{}: {e}", path.display())))
}

/// Floating-point storage type for [`write_bytes`] / [`write_file`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreDtype {
    /// Exact copy of the f32 values.
    F32,
    /// Half precision (round to nearest); a finite value beyond f16 range is an error.
    F16,
}

struct Out {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for &Out {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn encode(name: &str, t: &Tensor, src: DType, store: StoreDtype) -> Result<Out, CheckpointError> {
    let shape = t.shape.clone();
    // Integer buffers (e.g. BatchNorm `num_batches_tracked`) stay int64, bools stay bool.
    if !src.is_float() && src != DType::Bool {
        let data = t
            .data
            .iter()
            .flat_map(|&v| (v as i64).to_le_bytes())
            .collect();
        return Ok(Out {
            dtype: Dtype::I64,
            shape,
            data,
        });
    }
    if src == DType::Bool {
        let data = t.data.iter().map(|&v| u8::from(v != 0.0)).collect();
        return Ok(Out {
            dtype: Dtype::BOOL,
            shape,
            data,
        });
    }
    match store {
        StoreDtype::F32 => Ok(Out {
            dtype: Dtype::F32,
            shape,
            data: t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }),
        StoreDtype::F16 => {
            let mut data = Vec::with_capacity(t.data.len() * 2);
            for &v in &t.data {
                let h = half::f16::from_f32(v);
                if h.is_infinite() && v.is_finite() {
                    return Err(fmt_err(format!(
                        "tensor `{name}`: value {v} does not fit in f16; write f32 instead"
                    )));
                }
                data.extend_from_slice(&h.to_le_bytes());
            }
            Ok(Out {
                dtype: Dtype::F16,
                shape,
                data,
            })
        }
    }
}

fn prepare(w: &Weights, store: StoreDtype) -> Result<Vec<(String, Out)>, CheckpointError> {
    w.iter()
        .map(|(name, t)| {
            Ok((
                name.to_string(),
                encode(name, t, w.source_dtype(name), store)?,
            ))
        })
        .collect()
}

/// Serialises `w` as safetensors bytes with optional `__metadata__`.
pub fn write_bytes(
    w: &Weights,
    store: StoreDtype,
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>, CheckpointError> {
    let outs = prepare(w, store)?;
    safetensors::serialize(outs.iter().map(|(n, o)| (n.as_str(), o)), metadata)
        .map_err(|e| fmt_err(format!("safetensors: {e}")))
}

/// Writes `w` to a safetensors file (see [`write_bytes`]).
pub fn write_file(
    w: &Weights,
    path: &Path,
    store: StoreDtype,
    metadata: Option<HashMap<String, String>>,
) -> Result<(), CheckpointError> {
    let outs = prepare(w, store)?;
    safetensors::serialize_to_file(outs.iter().map(|(n, o)| (n.as_str(), o)), metadata, path)
        .map_err(|e| fmt_err(format!("{}: safetensors: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(json: &str, data: usize) -> Vec<u8> {
        let mut b = (json.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(json.as_bytes());
        b.resize(b.len() + data, 0);
        b
    }

    #[test]
    fn duplicate_keys_are_rejected() {
        let j = r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
        let e = load_bytes(&header(j, 4)).unwrap_err().to_string();
        assert!(e.contains("duplicate tensor name `a`"), "{e}");
    }

    #[test]
    fn header_length_beyond_file() {
        let mut b = header("{}", 0);
        b[..8].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let e = load_bytes(&b).unwrap_err().to_string();
        assert!(e.contains("exceeds"), "{e}");
        assert!(load_bytes(&[1, 2, 3]).is_err());
    }

    #[test]
    fn wrong_dtype_and_sizes() {
        let j = r#"{"a":{"dtype":"F99","shape":[1],"data_offsets":[0,4]}}"#;
        assert!(load_bytes(&header(j, 4)).is_err());
        let j = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#;
        assert!(load_bytes(&header(j, 4)).is_err());
        let j = r#"{"a":{"dtype":"F32","shape":[4611686018427387904,4],"data_offsets":[0,4]}}"#;
        assert!(load_bytes(&header(j, 4)).is_err());
    }

    #[test]
    fn round_trip_f32_f16_and_int() {
        let mut w = Weights::new();
        w.insert("x", Tensor::new(vec![2, 2], vec![1.0, -2.5, 3.25e-3, 7.0]));
        w.insert_with_dtype("n", Tensor::new(vec![], vec![5.0]), DType::I64);
        let b = write_bytes(&w, StoreDtype::F32, None).unwrap();
        let r = load_bytes(&b).unwrap();
        assert_eq!(r.tensor("x").unwrap(), w.tensor("x").unwrap());
        assert_eq!(r.source_dtype("n"), DType::I64);
        let b = write_bytes(&w, StoreDtype::F16, None).unwrap();
        let r = load_bytes(&b).unwrap();
        assert_eq!(r.source_dtype("x"), DType::F16);
        for (a, b) in r
            .tensor("x")
            .unwrap()
            .data
            .iter()
            .zip(&w.tensor("x").unwrap().data)
        {
            assert!((a - b).abs() <= b.abs() * 1e-3);
        }
        w.insert("big", Tensor::new(vec![1], vec![1e6]));
        assert!(write_bytes(&w, StoreDtype::F16, None).is_err());
    }
}
