//! The weight store: every tensor of a checkpoint, by name, in f32.
//!
//! Loaders (safetensors, PyTorch `.pt`) fill a [`Weights`]; model layers take
//! their parameters from it by name with a shape check, so a missing or
//! mis-shaped tensor is reported with its full name.

use std::collections::BTreeMap;
use std::fmt;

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
}

impl Weights {
    /// An empty store.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds (or replaces) a tensor.
    pub fn insert(&mut self, name: impl Into<String>, t: Tensor) {
        self.tensors.insert(name.into(), t);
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

    /// Loads a safetensors file; f32, f16, bf16 become f32, integer tensors
    /// (e.g. BatchNorm `num_batches_tracked`) are converted to f32 too.
    /// A leading `module.` on names is stripped.
    pub fn from_safetensors_bytes(bytes: &[u8]) -> Result<Self, WeightError> {
        use safetensors::{Dtype, SafeTensors};
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| WeightError::Other(format!("safetensors: {e}")))?;
        let mut w = Weights::new();
        for (name, view) in st.tensors() {
            let shape = view.shape().to_vec();
            let raw = view.data();
            let data: Vec<f32> = match view.dtype() {
                Dtype::F32 => raw
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
                Dtype::F16 => raw
                    .chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect(),
                Dtype::BF16 => raw
                    .chunks_exact(2)
                    .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                    .collect(),
                Dtype::I64 => raw
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32)
                    .collect(),
                other => {
                    return Err(WeightError::Other(format!(
                        "tensor `{name}`: unsupported dtype {other:?}"
                    )));
                }
            };
            let name = name.strip_prefix("module.").unwrap_or(&name).to_string();
            w.insert(name, Tensor::new(shape, data));
        }
        Ok(w)
    }

    /// Reads and loads a safetensors file from disk.
    pub fn from_safetensors_file(path: &std::path::Path) -> Result<Self, WeightError> {
        let bytes = std::fs::read(path)
            .map_err(|e| WeightError::Other(format!("{}: {e}", path.display())))?;
        Self::from_safetensors_bytes(&bytes)
    }
}
