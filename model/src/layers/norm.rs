//! LayerNorm with loaded parameters.

use crate::weights::{WeightError, Weights};
use trackon_kernels::scratch::Buf;

/// `nn.LayerNorm(d, eps)` over the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    /// Scale `(d)`.
    pub weight: Vec<f32>,
    /// Shift `(d)`.
    pub bias: Vec<f32>,
    /// Epsilon.
    pub eps: f32,
}

impl LayerNorm {
    /// Loads `{prefix}.weight` and `{prefix}.bias`, both `(d)`.
    pub fn new(w: &Weights, prefix: &str, d: usize, eps: f32) -> Result<Self, WeightError> {
        Ok(Self {
            weight: w.get(&format!("{prefix}.weight"), &[d])?.to_vec(),
            bias: w.get(&format!("{prefix}.bias"), &[d])?.to_vec(),
            eps,
        })
    }

    /// Width.
    pub fn dim(&self) -> usize {
        self.weight.len()
    }

    /// Normalises each row of `x` (rows of `d`) in place.
    pub fn forward_inplace(&self, x: &mut [f32]) {
        trackon_kernels::norm::layer_norm(x, self.dim(), &self.weight, &self.bias, self.eps);
    }

    /// Normalised copy of `x`.
    pub fn apply(&self, x: &[f32]) -> Buf<f32> {
        let mut y = Buf::from_slice(x);
        self.forward_inplace(&mut y);
        y
    }
}
