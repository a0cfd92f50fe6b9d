//! Opening a checkpoint file of either format.

use super::{Model, ModelDims};
use crate::checkpoint::{self, CheckpointError, FileFormat};
use crate::config::{ModelConfig, layout};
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
/// judged by its first bytes; nothing in the file is executed. The error
/// message starts with the file's path (once).
pub fn load_checkpoint(path: &Path) -> Result<LoadedCheckpoint, String> {
    read_checkpoint(path).map_err(|e| {
        let shown = path.display().to_string();
        let mut msg = e.to_string();
        while let Some(rest) = msg.strip_prefix(&format!("{shown}: ")) {
            msg = rest.to_string();
        }
        format!("{shown}: {msg}")
    })
}

fn read_checkpoint(path: &Path) -> Result<LoadedCheckpoint, CheckpointError> {
    let f = checkpoint::FileBytes::open(path)?;
    if f.bytes().is_empty() {
        return Err(CheckpointError::Format(
            "the file is empty (0 bytes)".into(),
        ));
    }
    match checkpoint::detect_format(f.bytes()) {
        Some(FileFormat::Safetensors) => Ok(LoadedCheckpoint {
            weights: checkpoint::safetensors::load_bytes(f.bytes())?,
            args: None,
        }),
        Some(FileFormat::TorchZip | FileFormat::TorchLegacy) => {
            let c = checkpoint::pt::load_pt_bytes(f.bytes())?;
            Ok(LoadedCheckpoint {
                weights: c.weights,
                args: c.args,
            })
        }
        None => Err(CheckpointError::Format(
            "not a PyTorch checkpoint (zip or pickle) nor a safetensors file".into(),
        )),
    }
}

/// A checkpoint opened, configured and validated: what [`Model::load`]
/// builds the network from.
#[derive(Debug)]
pub struct ResolvedCheckpoint {
    /// The tensors.
    pub checkpoint: LoadedCheckpoint,
    /// Defaults ← checkpoint `args` ← tensor shapes ← JSON file.
    pub config: ModelConfig,
}

/// Opens `path`, resolves the configuration (with the optional JSON file in
/// the golden `config.json` layout) and validates every tensor against it;
/// the error names every missing, unexpected and mis-shaped tensor.
pub fn resolve_checkpoint(
    path: &Path,
    config_json: Option<&Path>,
) -> Result<ResolvedCheckpoint, String> {
    let json = config_json.map(read_config_json).transpose()?;
    let checkpoint = load_checkpoint(path).map_err(|e| format!("checkpoint {e}"))?;
    resolve_loaded_json(checkpoint, path, json)
}

/// Reads a configuration JSON file; the error names the file.
pub fn read_config_json(p: &Path) -> Result<serde_json::Value, String> {
    let text = std::fs::read_to_string(p).map_err(|e| format!("config {}: {e}", p.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("config {}: {e}", p.display()))
}

/// [`resolve_checkpoint`] of a checkpoint already read from `path`.
pub fn resolve_loaded(
    checkpoint: LoadedCheckpoint,
    path: &Path,
    config_json: Option<&Path>,
) -> Result<ResolvedCheckpoint, String> {
    let json = config_json.map(read_config_json).transpose()?;
    resolve_loaded_json(checkpoint, path, json)
}

fn resolve_loaded_json(
    checkpoint: LoadedCheckpoint,
    path: &Path,
    json: Option<serde_json::Value>,
) -> Result<ResolvedCheckpoint, String> {
    let config = ModelConfig::resolve(
        checkpoint.args.as_ref(),
        Some(&checkpoint.weights),
        json.as_ref(),
    )
    .map_err(|e| format!("checkpoint {}: {e}", path.display()))?;
    layout::validate(&config, &checkpoint.weights)
        .map_err(|e| format!("checkpoint {}: {e}", path.display()))?;
    Ok(ResolvedCheckpoint { checkpoint, config })
}

impl Model {
    /// Opens, configures, validates and builds a model from a checkpoint
    /// file (`.pt` or safetensors) and an optional configuration JSON, run
    /// with `memory_size` slots (`None`: the configuration's
    /// `val_memory_size`).
    pub fn load(
        path: &Path,
        config_json: Option<&Path>,
        memory_size: Option<usize>,
    ) -> Result<Self, String> {
        let r = resolve_checkpoint(path, config_json)?;
        let mut dims = ModelDims::from_config(&r.config).map_err(|e| e.to_string())?;
        if let Some(k) = memory_size {
            dims = dims.with_memory_size(k);
        }
        Model::new(&r.checkpoint.weights, dims)
            .map_err(|e| format!("checkpoint {}: {e}", path.display()))
    }
}
