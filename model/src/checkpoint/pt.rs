//! Loading a PyTorch `.pt` checkpoint into [`Weights`].
//!
//! The state dict is the top-level `model` (or `state_dict`) entry when the
//! top level is a dict holding one, otherwise the top-level dict itself. A
//! `module.` prefix (DistributedDataParallel) is removed; every tensor is
//! converted to f32 (f16 / bf16 through `half`, integers and bools by value)
//! and its source dtype is kept. `optimizer`, `scheduler`, `scaler`, `epoch`
//! and any other entries are not read; `args` (an `argparse.Namespace`) is
//! returned as a JSON map.

use std::collections::HashMap;

use super::legacy;
use super::value::{StorageRef, TensorRef, Value};
use super::zip::ZipArchive;
use super::{CheckpointError, FileBytes, FileFormat, detect_format, pickle};
use crate::weights::{Tensor, Weights};

/// A loaded checkpoint.
#[derive(Clone, Debug, Default)]
pub struct Checkpoint {
    /// The state dict's tensors in f32 (source dtypes in [`Weights::source_dtype`]).
    pub weights: Weights,
    /// The run's `args` Namespace (or dict) as JSON, when present.
    pub args: Option<serde_json::Map<String, serde_json::Value>>,
    /// The `epoch` entry, when present and an integer.
    pub epoch: Option<i64>,
    /// Which top-level entry held the state dict (`None`: the top level itself).
    pub state_dict_key: Option<String>,
    /// Keys of the top-level dict, in file order.
    pub top_level_keys: Vec<String>,
    /// State-dict entries that were not tensors and were skipped, as `name: kind`.
    pub skipped: Vec<String>,
    /// Every global the pickle named (`module.name`), for reporting.
    pub globals: Vec<String>,
    /// Globals left uninterpreted in the decoded tree (inert, never called):
    /// anything here beyond the usual torch / collections names deserves a look.
    pub unrecognised: Vec<String>,
}

/// Loads a `.pt` file (zip or legacy format).
pub fn load_pt_file(path: &std::path::Path) -> Result<Checkpoint, CheckpointError> {
    let f = FileBytes::open(path)?;
    load_pt_bytes(f.bytes()).map_err(|e| match e {
        CheckpointError::Format(m) => CheckpointError::Format(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// Loads a `.pt` checkpoint from its bytes.
pub fn load_pt_bytes(bytes: &[u8]) -> Result<Checkpoint, CheckpointError> {
    match detect_format(bytes) {
        Some(FileFormat::TorchZip) => load_zip(bytes),
        Some(FileFormat::TorchLegacy) if !legacy::is_legacy(bytes) => {
            // A bare pickle (not written by torch.save): decode it; tensors
            // in it would have no storage data.
            let d = pickle::load_prefix(bytes, &pickle::Limits::default())?;
            from_value(
                d.value,
                d.globals,
                |s| {
                    Err(CheckpointError::Format(format!(
                        "tensor storage `{}` has no data: a bare pickle, not a torch.save file",
                        s.key
                    )))
                },
                false,
            )
        }
        Some(FileFormat::TorchLegacy) => {
            let l = legacy::read(bytes)?;
            let storages = l.storages;
            from_value(
                l.value,
                l.globals,
                |s| {
                    storages.get(&s.key).copied().ok_or_else(|| {
                        CheckpointError::Format(format!(
                            "storage `{}` missing from the file",
                            s.key
                        ))
                    })
                },
                false,
            )
        }
        _ => Err(CheckpointError::Format(
            "not a PyTorch checkpoint (neither a zip archive nor a pickle)".into(),
        )),
    }
}

fn load_zip(bytes: &[u8]) -> Result<Checkpoint, CheckpointError> {
    let zip = ZipArchive::new(bytes)?;
    let pkls: Vec<&str> = zip
        .entries()
        .iter()
        .map(|e| e.name.as_str())
        .filter(|n| n.ends_with("data.pkl") && n.matches('/').count() <= 1)
        .collect();
    let pkl = match pkls.as_slice() {
        [one] => *one,
        [] => {
            return Err(CheckpointError::Format(
                "zip has no `*/data.pkl` entry".into(),
            ));
        }
        many => {
            return Err(CheckpointError::Format(format!(
                "zip has several pickles: {many:?}"
            )));
        }
    };
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    let big = match zip.find(&format!("{prefix}byteorder")) {
        Some(e) => match zip.read(e)? {
            b"little" => false,
            b"big" => true,
            other => {
                return Err(CheckpointError::Format(format!(
                    "unknown byteorder `{}`",
                    String::from_utf8_lossy(other)
                )));
            }
        },
        None => false,
    };
    let d = pickle::load_prefix(zip.read_name(pkl)?, &pickle::Limits::default())?;
    let mut cache: HashMap<String, &[u8]> = HashMap::new();
    from_value(
        d.value,
        d.globals,
        |s| {
            if let Some(b) = cache.get(&s.key) {
                return Ok(*b);
            }
            let b = zip.read_name(&format!("{prefix}data/{}", s.key))?;
            cache.insert(s.key.clone(), b);
            Ok(b)
        },
        big,
    )
}

/// `"; it names globals that were not called: a, b"` when `globals` is not
/// empty (a file that tries to run code says so in its error).
fn uncalled_note(globals: &[String]) -> String {
    if globals.is_empty() {
        String::new()
    } else {
        format!(
            " (the file names globals that were left inert, never called: {})",
            globals.join(", ")
        )
    }
}

/// Builds the checkpoint from a decoded pickle; `storage` returns the bytes of a storage.
fn from_value<'a>(
    value: Value,
    globals: Vec<String>,
    mut storage: impl FnMut(&StorageRef) -> Result<&'a [u8], CheckpointError>,
    big_endian: bool,
) -> Result<Checkpoint, CheckpointError> {
    let unrecognised = value.globals();
    let Value::Dict(top) = value else {
        return Err(CheckpointError::Format(format!(
            "top level is a {}, not a dict{}",
            value.kind(),
            uncalled_note(&unrecognised)
        )));
    };
    let top_level_keys: Vec<String> = top
        .iter()
        .map(|(k, _)| {
            k.as_str()
                .map_or_else(|| k.kind().to_string(), str::to_string)
        })
        .collect();
    let mut ck = Checkpoint {
        top_level_keys,
        globals,
        unrecognised,
        ..Checkpoint::default()
    };
    let mut state: Option<Vec<(Value, Value)>> = None;
    let mut rest = Vec::new();
    for (k, v) in top {
        match (k.as_str(), v) {
            (Some(key @ ("model" | "state_dict" | "model_state_dict")), v) if state.is_none() => {
                match v {
                    Value::Dict(sd) => {
                        ck.state_dict_key = Some(key.to_string());
                        state = Some(sd);
                    }
                    other => {
                        return Err(CheckpointError::Format(format!(
                            "entry `{key}` is a {} ({}), not a state dict of tensors; \
                             save `model.state_dict()` instead",
                            other.kind(),
                            other.globals().join(", ")
                        )));
                    }
                }
            }
            (Some("args"), v @ (Value::Namespace(_) | Value::Dict(_))) => {
                if let serde_json::Value::Object(m) = v.to_json() {
                    ck.args = Some(m);
                }
            }
            (Some("epoch"), Value::Int(e)) => ck.epoch = Some(e),
            (_, v) => rest.push((k, v)),
        }
    }
    // No `model` / `state_dict`: the top level is the state dict.
    let sd = match state {
        Some(sd) => sd,
        None => rest,
    };
    for (k, v) in sd {
        let Some(key) = k.as_str() else {
            ck.skipped.push(format!("{}: non-string key", k.kind()));
            continue;
        };
        let name = key.strip_prefix("module.").unwrap_or(key).to_string();
        let Value::Tensor(t) = v else {
            ck.skipped.push(format!("{key}: {}", v.kind()));
            continue;
        };
        if ck.weights.contains(&name) {
            return Err(CheckpointError::Format(format!(
                "duplicate tensor name `{name}` (after removing `module.`)"
            )));
        }
        let bytes = storage(&t.storage)?;
        let data = decode_tensor(&name, &t, bytes, big_endian)?;
        ck.weights
            .insert_with_dtype(name, Tensor::new(t.shape.clone(), data), t.dtype);
    }
    if ck.weights.is_empty() {
        return Err(CheckpointError::Format(format!(
            "no tensors found in the checkpoint's state dict{}",
            uncalled_note(&ck.unrecognised)
        )));
    }
    Ok(ck)
}

/// Reads a tensor's elements (any strides and offset) from its storage bytes.
pub fn decode_tensor(
    name: &str,
    t: &TensorRef,
    bytes: &[u8],
    big_endian: bool,
) -> Result<Vec<f32>, CheckpointError> {
    if bytes.len() as u64 != t.storage.nbytes {
        return Err(CheckpointError::Format(format!(
            "tensor `{name}`: storage `{}` declares {} bytes but the file holds {}",
            t.storage.key,
            t.storage.nbytes,
            bytes.len()
        )));
    }
    let es = t.dtype.size();
    let n = t.numel();
    if n == 0 {
        return Ok(Vec::new());
    }
    if n.checked_mul(es).is_none_or(|b| b > bytes.len()) {
        return Err(CheckpointError::Format(format!(
            "tensor `{name}` of shape {:?} has more elements than its storage",
            t.shape
        )));
    }
    // The pickle reader checked offset + extent <= storage elements; re-check
    // here so a hand-built TensorRef cannot index out of bounds.
    let span = t
        .shape
        .iter()
        .zip(&t.stride)
        .try_fold(t.offset, |a, (&d, &s)| {
            a.checked_add((d - 1).checked_mul(s)?)
        })
        .and_then(|a| a.checked_add(1))
        .unwrap_or(usize::MAX);
    if span.checked_mul(es).is_none_or(|b| b > bytes.len()) || t.shape.len() != t.stride.len() {
        return Err(CheckpointError::Format(format!(
            "tensor `{name}` of shape {:?} does not fit its storage",
            t.shape
        )));
    }
    let elem = |i: usize| -> f32 {
        let b = &bytes[i * es..(i + 1) * es];
        if big_endian && es > 1 {
            let mut r = [0u8; 8];
            for (d, s) in r.iter_mut().zip(b.iter().rev()) {
                *d = *s;
            }
            t.dtype.le_to_f32(&r[..es])
        } else {
            t.dtype.le_to_f32(b)
        }
    };
    if t.is_contiguous() && !big_endian {
        return Ok(t
            .dtype
            .le_slice_to_f32(&bytes[t.offset * es..(t.offset + n) * es]));
    }
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; t.shape.len()];
    for _ in 0..n {
        let at = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
        out.push(elem(at));
        for k in (0..idx.len()).rev() {
            idx[k] += 1;
            if idx[k] < t.shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::DType;

    fn tref(shape: Vec<usize>, stride: Vec<usize>, offset: usize, nbytes: u64) -> TensorRef {
        TensorRef {
            storage: StorageRef {
                key: "0".into(),
                location: "cpu".into(),
                dtype: DType::F32,
                nbytes,
            },
            dtype: DType::F32,
            offset,
            shape,
            stride,
        }
    }

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn strided_and_offset_views() {
        let bytes = f32s(&[0., 1., 2., 3., 4., 5., 6.]);
        // Transposed 2x3 view of a 3x2 matrix starting at element 1.
        let t = tref(vec![2, 3], vec![1, 2], 1, 28);
        assert_eq!(
            decode_tensor("t", &t, &bytes, false).unwrap(),
            vec![1., 3., 5., 2., 4., 6.]
        );
        let t = tref(vec![3], vec![1], 4, 28);
        assert_eq!(
            decode_tensor("t", &t, &bytes, false).unwrap(),
            vec![4., 5., 6.]
        );
    }

    #[test]
    fn big_endian_storage() {
        let bytes: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|x| x.to_be_bytes())
            .collect();
        let t = tref(vec![2], vec![1], 0, 8);
        assert_eq!(
            decode_tensor("t", &t, &bytes, true).unwrap(),
            vec![1.5, -2.0]
        );
    }

    #[test]
    fn empty_and_broadcast_views() {
        let bytes = f32s(&[1.0]);
        // Empty with a wild offset: nothing to read, no out-of-bounds slice.
        let t = tref(vec![0, 5], vec![5, 1], usize::MAX / 2, 4);
        assert!(decode_tensor("t", &t, &bytes, false).unwrap().is_empty());
        // A stride-0 view with a billion elements over one stored float.
        let t = tref(vec![1 << 30], vec![0], 0, 4);
        assert!(decode_tensor("t", &t, &bytes, false).is_err());
        let t = tref(vec![usize::MAX, 2], vec![0, 0], 0, 4);
        assert!(decode_tensor("t", &t, &bytes, false).is_err());
    }

    #[test]
    fn view_past_storage_is_an_error() {
        let bytes = f32s(&[0., 1.]);
        let t = tref(vec![3], vec![1], 0, 8);
        assert!(decode_tensor("t", &t, &bytes, false).is_err());
        let t = tref(vec![2], vec![1], 0, 12);
        let e = decode_tensor("t", &t, &bytes, false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("declares 12 bytes"), "{e}");
    }
}
