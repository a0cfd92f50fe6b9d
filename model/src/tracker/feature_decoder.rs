//! The feature decoder (reference `Token_Decoder`, no norms): three residual
//! ReLU linear layers and a final linear map, `f_t → h_t`.

use crate::layers::linear::Linear;
use crate::tracker::query_decoder::DecoderDims;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::relu;
use trackon_kernels::scratch::Buf;

/// `a = relu(L1 f + f)`, `a = relu(L2 a + a)`, `a = relu(L3 a + a)`,
/// `h = L4 a`, every `L` a `D → D` linear layer (`feature_decoder.linear{1..4}`).
#[derive(Clone, Debug)]
pub struct FeatureDecoder {
    /// `linear1..linear3`, each followed by the residual add and ReLU.
    residual: Vec<Linear>,
    /// `linear4`, the output map.
    out: Linear,
    /// Width `D`.
    dim: usize,
}

impl FeatureDecoder {
    /// Loads `feature_decoder.linear{1..4}.{weight (D, D), bias (D)}`.
    pub fn new(w: &Weights, dims: &DecoderDims) -> Result<Self, WeightError> {
        let d = dims.dim;
        let residual = (1..=3)
            .map(|i| Linear::new(w, &format!("feature_decoder.linear{i}"), d, d))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            residual,
            out: Linear::new(w, "feature_decoder.linear4", d, d)?,
            dim: d,
        })
    }

    /// `f (p, D)` tokens → `h (p, D)`.
    pub fn forward(&self, f: &[f32], p: usize, par: Par) -> Buf<f32> {
        let d = self.dim;
        assert!(
            f.len() >= p * d,
            "feature decoder: input shorter than (p, D)"
        );
        // The first layer reads `f` itself (`TRACKON_NO_OPT=fd_borrow`: a
        // copy of it, as before)
        let borrow = crate::layers::parallel::opt_enabled("fd_borrow");
        // (p, D) running activation
        let mut a = if borrow {
            Buf::<f32>::for_overwrite(p * d)
        } else {
            Buf::from_slice(&f[..p * d])
        };
        let mut y = Buf::<f32>::for_overwrite(p * d);
        let t = par.threads();
        let fused = t > 1 && p > 0 && crate::layers::parallel::opt_enabled("fd_residual");
        for (layer, l) in self.residual.iter().enumerate() {
            // (p, D) this layer's input
            let x: &[f32] = if layer == 0 && borrow {
                &f[..p * d]
            } else {
                &a
            };
            l.forward(x, p, &mut y, par);
            if fused {
                // y = relu(y + x) in one pass, rows dealt out to the
                // threads (`TRACKON_NO_OPT=fd_residual`: two passes on the
                // calling thread); the same two operations per element
                let band = p.div_ceil(t) * d;
                let job = |i: usize, ys: &mut [f32]| {
                    for (yi, xi) in ys.iter_mut().zip(&x[i * band..]) {
                        *yi = (*yi + xi).max(0.0);
                    }
                };
                trackon_kernels::par::run_bands_mut(&mut y[..p * d], band, &job);
            } else {
                for (yi, xi) in y.iter_mut().zip(x) {
                    *yi += xi;
                }
                relu(&mut y);
            }
            std::mem::swap(&mut a, &mut y);
        }
        if self.residual.is_empty() && borrow {
            return self.out.apply(&f[..p * d], p, par);
        }
        self.out.apply(&a, p, par)
    }
}
