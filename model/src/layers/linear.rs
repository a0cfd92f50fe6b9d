//! `nn.Linear` (and 1x1 convolutions viewed as one).

use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::gemm::{Act, linear};

/// A linear layer `y = x·Wᵀ + b` with `W (out, in)` as PyTorch stores it.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `(out, in)` row-major.
    pub weight: Vec<f32>,
    /// `(out)`, if the layer has a bias.
    pub bias: Option<Vec<f32>>,
    /// Input width.
    pub d_in: usize,
    /// Output width.
    pub d_out: usize,
}

impl Linear {
    /// Loads `{prefix}.weight (d_out, d_in)` and `{prefix}.bias (d_out)`.
    pub fn new(w: &Weights, prefix: &str, d_in: usize, d_out: usize) -> Result<Self, WeightError> {
        Ok(Self {
            weight: w.get(&format!("{prefix}.weight"), &[d_out, d_in])?.to_vec(),
            bias: Some(w.get(&format!("{prefix}.bias"), &[d_out])?.to_vec()),
            d_in,
            d_out,
        })
    }

    /// Loads `{prefix}.weight` only (no bias).
    pub fn new_no_bias(
        w: &Weights,
        prefix: &str,
        d_in: usize,
        d_out: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            weight: w.get(&format!("{prefix}.weight"), &[d_out, d_in])?.to_vec(),
            bias: None,
            d_in,
            d_out,
        })
    }

    /// Loads a 1x1 convolution `{prefix}.weight (d_out, d_in, 1, 1)` + bias
    /// as a linear layer over channel-last tokens.
    pub fn new_conv1x1(
        w: &Weights,
        prefix: &str,
        d_in: usize,
        d_out: usize,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            weight: w
                .get(&format!("{prefix}.weight"), &[d_out, d_in, 1, 1])?
                .to_vec(),
            bias: Some(w.get(&format!("{prefix}.bias"), &[d_out])?.to_vec()),
            d_in,
            d_out,
        })
    }

    /// `y (m, d_out) = act(x (m, d_in)·Wᵀ + b)`.
    pub fn forward_act(&self, x: &[f32], m: usize, act: Act, y: &mut [f32], par: Par) {
        linear(
            x,
            m,
            self.d_in,
            &self.weight,
            self.d_out,
            self.bias.as_deref(),
            act,
            y,
            par,
        );
    }

    /// `y (m, d_out) = x (m, d_in)·Wᵀ + b`.
    pub fn forward(&self, x: &[f32], m: usize, y: &mut [f32], par: Par) {
        self.forward_act(x, m, Act::None, y, par);
    }

    /// Allocating form of [`Linear::forward`].
    pub fn apply(&self, x: &[f32], m: usize, par: Par) -> Vec<f32> {
        let mut y = vec![0.0; m * self.d_out];
        self.forward(x, m, &mut y, par);
        y
    }
}
