//! The legacy (pre-1.6, non-zip) `torch.save` format: a magic-number pickle,
//! a protocol-version pickle, a system-info pickle, the object pickle, a
//! pickle listing the storage keys, then each storage as an 8-byte element
//! count followed by its raw bytes.

use std::collections::HashMap;

use super::CheckpointError;
use super::pickle::{self, Limits};
use super::value::{StorageRef, Value};

/// `0x1950a86a20f9469cfc6c`, little-endian, as `LONG1` stores it.
const MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

fn fmt_err(m: impl Into<String>) -> CheckpointError {
    CheckpointError::Format(m.into())
}

/// True when `bytes` starts with the legacy format's magic-number pickle.
pub fn is_legacy(bytes: &[u8]) -> bool {
    let head = &bytes[..bytes.len().min(64)];
    matches!(
        pickle::load_prefix(head, &Limits::default()),
        Ok(d) if d.value == Value::BigInt(MAGIC.to_vec())
    )
}

/// A decoded legacy file.
pub struct Legacy<'a> {
    /// The saved object.
    pub value: Value,
    /// Each storage's bytes by key.
    pub storages: HashMap<String, &'a [u8]>,
    /// Globals named by the pickles.
    pub globals: Vec<String>,
}

/// Decodes a legacy checkpoint: the object tree and each storage's bytes by key.
pub fn read(bytes: &[u8]) -> Result<Legacy<'_>, CheckpointError> {
    let limits = Limits::default();
    let mut pos = 0usize;
    let mut globals = Vec::new();
    let mut next = |pos: &mut usize| -> Result<Value, CheckpointError> {
        let d = pickle::load_prefix(&bytes[*pos..], &limits).map_err(|mut e| {
            e.offset += *pos;
            CheckpointError::Pickle(e)
        })?;
        *pos += d.end;
        globals.extend(d.globals);
        Ok(d.value)
    };
    match next(&mut pos)? {
        Value::BigInt(b) if b == MAGIC => {}
        _ => return Err(fmt_err("not a legacy torch file (bad magic number)")),
    }
    match next(&mut pos)? {
        Value::Int(1001) => {}
        v => {
            return Err(fmt_err(format!(
                "unsupported legacy protocol version {:?}",
                v.as_int()
            )));
        }
    }
    let sys_info = next(&mut pos)?;
    if let Some(Value::Bool(false)) = sys_info.get("little_endian") {
        return Err(fmt_err("big-endian legacy checkpoints are not supported"));
    }
    let value = next(&mut pos)?;
    let keys = match next(&mut pos)? {
        Value::List(ks) => ks,
        _ => return Err(fmt_err("legacy storage key list is not a list")),
    };
    let refs = storage_refs(&value);
    let mut out = HashMap::new();
    for k in keys {
        let Some(key) = k.as_str() else {
            return Err(fmt_err("legacy storage key is not a string"));
        };
        let Some(s) = refs.get(key) else {
            return Err(fmt_err(format!("storage `{key}` is listed but never used")));
        };
        let Some(head) = bytes.get(pos..pos + 8) else {
            return Err(fmt_err(format!("truncated before storage `{key}`")));
        };
        let count = u64::from_le_bytes(head.try_into().unwrap_or([0; 8]));
        let n = count
            .checked_mul(s.dtype.size() as u64)
            .filter(|&n| n == s.nbytes)
            .ok_or_else(|| {
                fmt_err(format!(
                    "storage `{key}` holds {count} elements, the pickle declared {} bytes",
                    s.nbytes
                ))
            })?;
        pos += 8;
        if n > (bytes.len() - pos) as u64 {
            return Err(fmt_err(format!(
                "storage `{key}` ({n} bytes) runs past the end of the file (truncated?)"
            )));
        }
        out.insert(key.to_string(), &bytes[pos..pos + n as usize]);
        pos += n as usize;
    }
    Ok(Legacy {
        value,
        storages: out,
        globals,
    })
}

/// Every storage referenced by a tensor in the tree, by key.
fn storage_refs(v: &Value) -> HashMap<String, StorageRef> {
    let mut out = HashMap::new();
    let mut todo = vec![v];
    while let Some(v) = todo.pop() {
        match v {
            Value::Tensor(t) => {
                out.insert(t.storage.key.clone(), t.storage.clone());
            }
            Value::Storage(s) => {
                out.insert(s.key.clone(), s.clone());
            }
            Value::List(xs) | Value::Tuple(xs) | Value::Set(xs) => todo.extend(xs),
            Value::Dict(kv) => todo.extend(kv.iter().map(|(_, v)| v)),
            Value::Namespace(kv) => todo.extend(kv.iter().map(|(_, v)| v)),
            _ => {}
        }
    }
    out
}
