//! Reading checkpoints safely: PyTorch `.pt` (zip and legacy formats, through
//! our own inert pickle reader), pickled numpy data (TAP-Vid files), and
//! safetensors (memory-mapped), plus a safetensors writer.
//!
//! Nothing here executes code from a file: see [`pickle`].

mod dtype;
pub mod legacy;
pub mod pickle;
pub mod pt;
pub mod safetensors;
mod value;
pub mod zip;

use std::fmt;
use std::path::Path;

pub use dtype::DType;
pub use pt::{Checkpoint, load_pt_bytes, load_pt_file};
pub use value::{NdArray, StorageRef, TensorRef, Value};

use crate::weights::WeightError;

/// Why a checkpoint (or pickle, or zip) could not be read.
#[derive(Debug)]
pub enum CheckpointError {
    /// The file could not be opened or mapped.
    Io {
        /// The file.
        path: String,
        /// The OS error.
        error: std::io::Error,
    },
    /// The zip container is malformed or unsupported.
    Zip(zip::ZipError),
    /// The pickle is malformed, unsupported or over a limit.
    Pickle(pickle::PickleError),
    /// The structure is readable but not a checkpoint we understand.
    Format(String),
}

impl fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CheckpointError::Io { path, error } => write!(f, "{path}: {error}"),
            CheckpointError::Zip(e) => write!(f, "{e}"),
            CheckpointError::Pickle(e) => write!(f, "{e}"),
            CheckpointError::Format(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for CheckpointError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            CheckpointError::Io { error, .. } => Some(error),
            CheckpointError::Zip(e) => Some(e),
            CheckpointError::Pickle(e) => Some(e),
            CheckpointError::Format(_) => None,
        }
    }
}

impl From<zip::ZipError> for CheckpointError {
    fn from(e: zip::ZipError) -> Self {
        CheckpointError::Zip(e)
    }
}

impl From<pickle::PickleError> for CheckpointError {
    fn from(e: pickle::PickleError) -> Self {
        CheckpointError::Pickle(e)
    }
}

impl From<CheckpointError> for WeightError {
    fn from(e: CheckpointError) -> Self {
        WeightError::Other(e.to_string())
    }
}

/// A read-only view of a whole file: memory-mapped when possible.
pub struct FileBytes {
    map: Option<trackon_kernels::file_map::ReadOnlyMap>,
}

impl FileBytes {
    /// Opens and maps `path` read-only.
    pub fn open(path: &Path) -> Result<Self, CheckpointError> {
        let io = |error| CheckpointError::Io {
            path: path.display().to_string(),
            error,
        };
        let file = std::fs::File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        if len == 0 {
            return Ok(Self { map: None });
        }
        // The one unsafe call (mmap) lives in `trackon_kernels::file_map`;
        // as it requires, every length and offset read from the bytes is
        // bounds-checked before use and data is only ever copied out.
        let map = trackon_kernels::file_map::map_read_only(&file).map_err(io)?;
        Ok(Self { map: Some(map) })
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &[u8] {
        self.map.as_deref().unwrap_or(&[])
    }
}

/// Decodes a pickle file (e.g. a TAP-Vid `.pkl` of numpy arrays) into an
/// inert [`Value`] tree, numpy arrays decoded to [`NdArray`]s.
pub fn load_pickle_file(path: &Path) -> Result<Value, CheckpointError> {
    let f = FileBytes::open(path)?;
    Ok(pickle::load(f.bytes())?)
}

/// What kind of weights file `bytes` holds, judged by its first bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileFormat {
    /// A zip archive (`torch.save` since PyTorch 1.6).
    TorchZip,
    /// A bare pickle stream (legacy `torch.save`, `_use_new_zipfile_serialization=False`).
    TorchLegacy,
    /// A safetensors file.
    Safetensors,
}

/// Sniffs the format of a weights file.
pub fn detect_format(bytes: &[u8]) -> Option<FileFormat> {
    if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06") {
        Some(FileFormat::TorchZip)
    } else if bytes.first() == Some(&0x80) {
        Some(FileFormat::TorchLegacy)
    } else if bytes.len() >= 9 && bytes[8] == b'{' {
        Some(FileFormat::Safetensors)
    } else {
        None
    }
}
