//! Seeded random weights in the official key/shape layout (for benchmarks
//! without a checkpoint): every tensor of
//! [`crate::config::expected_tensors`], filled so that no path is
//! degenerate — matrices uniform in `±1/√fan_in` (PyTorch's default
//! init), biases small, LayerNorm / BatchNorm scales near 1, BatchNorm
//! variances positive, embeddings small.

use crate::checkpoint::DType;
use crate::config::{ModelConfig, TensorSpec, expected_tensors};
use crate::weights::{Tensor, Weights};

/// SplitMix64: small, fast, good enough for weights.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[-1, 1)`.
    fn sym(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Random weights for configuration `c` (seeded; the same seed gives the
/// same tensors). Integer buffers (`num_batches_tracked`) are left out: the
/// model never reads them.
pub fn random_weights(c: &ModelConfig, seed: u64) -> Weights {
    random_from_specs(&expected_tensors(c), seed)
}

/// Random weights for every float tensor of `specs` (any method's layout),
/// by the rules of [`random_weights`]; integer buffers are left out.
pub(crate) fn random_from_specs(specs: &[TensorSpec], seed: u64) -> Weights {
    let mut rng = Rng(seed ^ 0x7261_6E64_6F6D_5F77);
    let mut w = Weights::new();
    for spec in specs {
        if spec.dtype != DType::F32 {
            continue;
        }
        let n: usize = spec.shape.iter().product();
        let name = spec.name.as_str();
        let fan_in: usize = if spec.shape.len() >= 2 {
            spec.shape[1..].iter().product()
        } else {
            1
        };
        let leaf = name.rsplit('.').next().unwrap_or("");
        let is_norm_scale = leaf == "weight" && spec.shape.len() == 1;
        let is_matrix = spec.shape.len() >= 2 && !name.contains("embed") && !name.contains("token");
        let scale = 1.0 / (fan_in as f32).sqrt();
        let data: Vec<f32> = (0..n)
            .map(|_| {
                let u = rng.sym();
                match leaf {
                    "running_var" => 1.0 + 0.25 * u.abs(),
                    "running_mean" => 0.05 * u,
                    "bias" | "in_proj_bias" => 0.02 * u,
                    // LayerScale (timm `gamma`, DINOv3 `lambda1`)
                    "gamma" | "lambda1" => 0.5 + 0.25 * u,
                    _ if is_norm_scale => 1.0 + 0.1 * u,
                    _ if is_matrix => u * scale,
                    _ => 0.1 * u,
                }
            })
            .collect();
        w.insert(spec.name.clone(), Tensor::new(spec.shape.clone(), data));
    }
    w
}
