//! Opening a checkpoint file of either format.

use crate::checkpoint::{self, CheckpointError, FileFormat};
use crate::weights::Weights;
use std::path::Path;

/// A checkpoint's tensors and, for `.pt` files, the run's `args`.
#[derive(Debug)]
pub struct LoadedCheckpoint {
    /// All tensors in f32, `module.` stripped.
    pub weights: Weights,
    /// The training run's `args` (argparse Namespace), when the file has one.
    pub args: Option<serde_json::Map<String, serde_json::Value>>,
}

/// Reads a `torch.save` checkpoint (zip or legacy) or a safetensors file,
/// judged by its first bytes; nothing in the file is executed.
pub fn load_checkpoint(path: &Path) -> Result<LoadedCheckpoint, CheckpointError> {
    let f = checkpoint::FileBytes::open(path)?;
    match checkpoint::detect_format(f.bytes()) {
        Some(FileFormat::Safetensors) => Ok(LoadedCheckpoint {
            weights: checkpoint::safetensors::load_file(path)?,
            args: None,
        }),
        Some(FileFormat::TorchZip | FileFormat::TorchLegacy) => {
            let c = checkpoint::pt::load_pt_file(path)?;
            Ok(LoadedCheckpoint {
                weights: c.weights,
                args: c.args,
            })
        }
        None => Err(CheckpointError::Format(format!(
            "{}: not a PyTorch checkpoint (zip or pickle) nor a safetensors file",
            path.display()
        ))),
    }
}
