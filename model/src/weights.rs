//! The weight store: every tensor of a checkpoint, by name, in f32.
//!
//! Loaders (safetensors, PyTorch `.pt`) fill a [`Weights`]; model layers take
//! their parameters from it by name with a shape check, so a missing or
//! mis-shaped tensor is reported with its full name.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use crate::checkpoint::{self, DType, FileBytes, FileFormat};

/// One dense tensor in f32, row-major (C order).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values, row-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor from its shape and data; panics in debug builds if they disagree.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Self { shape, data }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True when the tensor holds no element.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
}

/// Why a weight lookup failed.
#[derive(Clone, Debug, PartialEq)]
pub enum WeightError {
    /// No tensor with this name.
    Missing(String),
    /// The tensor exists with another shape.
    Shape {
        /// Full tensor name.
        name: String,
        /// Shape the model needs.
        expected: Vec<usize>,
        /// Shape found in the checkpoint.
        found: Vec<usize>,
    },
    /// Anything else: unreadable file, unsupported dtype, ...
    Other(String),
}

impl fmt::Display for WeightError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WeightError::Missing(n) => write!(f, "missing tensor `{n}`"),
            WeightError::Shape {
                name,
                expected,
                found,
            } => write!(
                f,
                "tensor `{name}` has shape {found:?}, expected {expected:?}"
            ),
            WeightError::Other(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for WeightError {}

/// All tensors of a checkpoint by name (a `module.` prefix already removed).
#[derive(Clone, Debug, Default)]
pub struct Weights {
    tensors: BTreeMap<String, Tensor>,
    /// Source dtype of tensors that were not stored as f32 (absent = f32).
    dtypes: BTreeMap<String, DType>,
}

impl Weights {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) a tensor whose source dtype is f32.
    pub fn insert(&mut self, name: impl Into<String>, t: Tensor) {
        self.insert_with_dtype(name, t, DType::F32);
    }

    /// Adds (or replaces) a tensor, recording the dtype it was stored in
    /// before conversion to f32 (for `inspect` and for writing it back).
    pub fn insert_with_dtype(&mut self, name: impl Into<String>, t: Tensor, dtype: DType) {
        let name = name.into();
        if dtype == DType::F32 {
            self.dtypes.remove(&name);
        } else {
            self.dtypes.insert(name.clone(), dtype);
        }
        self.tensors.insert(name, t);
    }

    /// Removes a tensor, returning it.
    pub fn remove(&mut self, name: &str) -> Option<Tensor> {
        self.dtypes.remove(name);
        self.tensors.remove(name)
    }

    /// The dtype tensor `name` was stored in (f32 when unknown or absent).
    pub fn source_dtype(&self, name: &str) -> DType {
        self.dtypes.get(name).copied().unwrap_or(DType::F32)
    }

    /// The tensor `name`, whatever its shape.
    pub fn tensor(&self, name: &str) -> Result<&Tensor, WeightError> {
        self.tensors
            .get(name)
            .ok_or_else(|| WeightError::Missing(name.to_string()))
    }

    /// The data of tensor `name`, checked to have exactly `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&[f32], WeightError> {
        let t = self.tensor(name)?;
        if t.shape != shape {
            return Err(WeightError::Shape {
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.shape.clone(),
            });
        }
        Ok(&t.data)
    }

    /// Whether a tensor named `name` exists.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// Iterates over `(name, tensor)` in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.tensors.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// True when no tensor is stored.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Loads safetensors bytes; every dtype safetensors has besides the
    /// 8-bit floats (f32, f16, bf16, f64, integers, bool) becomes f32, the
    /// source dtype is kept. A leading `module.` on names is stripped; a header
    /// longer than the file, duplicate names and unsupported dtypes are errors.
    pub fn from_safetensors_bytes(bytes: &[u8]) -> Result<Self, WeightError> {
        Ok(checkpoint::safetensors::load_bytes(bytes)?)
    }

    /// Memory-maps and loads a safetensors file from disk.
    pub fn from_safetensors_file(path: &Path) -> Result<Self, WeightError> {
        Ok(checkpoint::safetensors::load_file(path)?)
    }

    /// Loads a PyTorch `.pt` checkpoint's state dict (zip or legacy format);
    /// see [`checkpoint::load_pt_file`] for `args` and the rest.
    pub fn from_pt_file(path: &Path) -> Result<Self, WeightError> {
        Ok(checkpoint::load_pt_file(path)?.weights)
    }

    /// Loads a weights file of any supported format, judged by its first bytes
    /// (zip / legacy `.pt`, or safetensors).
    pub fn from_file(path: &Path) -> Result<Self, WeightError> {
        let f = FileBytes::open(path)?;
        let named = |e: WeightError| WeightError::Other(format!("{}: {e}", path.display()));
        match checkpoint::detect_format(f.bytes()) {
            Some(FileFormat::TorchZip | FileFormat::TorchLegacy) => {
                Ok(checkpoint::load_pt_bytes(f.bytes())
                    .map_err(|e| named(e.into()))?
                    .weights)
            }
            Some(FileFormat::Safetensors) => Self::from_safetensors_bytes(f.bytes()).map_err(named),
            None => Err(WeightError::Other(format!(
                "{}: not a safetensors file or PyTorch checkpoint",
                path.display()
            ))),
        }
    }
}
