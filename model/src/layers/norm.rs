//! LayerNorm with loaded parameters.

use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// Floats below which [`LayerNorm::apply_par`] stays on one thread.
const PAR_MIN_LEN: usize = 1 << 16;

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

    /// [`LayerNorm::apply`] with the rows dealt out to `par`'s threads in
    /// bands (each band copied and normalised while in cache) when `x` is
    /// large (`TRACKON_NO_OPT=ln_par`: one thread). Every row takes the
    /// same operations as in [`LayerNorm::apply`].
    pub fn apply_par(&self, x: &[f32], par: Par) -> Buf<f32> {
        let Some(band) = self.par_band(x.len(), par) else {
            return self.apply(x);
        };
        // (rows, d), every row written by its band
        let mut y = Buf::<f32>::for_overwrite(x.len());
        trackon_kernels::par::run_bands_mut(&mut y, band, &|i, dst: &mut [f32]| {
            dst.copy_from_slice(&x[i * band..][..dst.len()]);
            self.forward_inplace(dst);
        });
        y
    }

    /// `x = norm(x + residual)` row by row, in place (a post-norm block's
    /// residual step), the rows in bands over `par`'s threads when `x` is
    /// large (`TRACKON_NO_OPT=ln_par`: one thread). Every element takes the
    /// same operations as the add followed by [`LayerNorm::forward_inplace`].
    ///
    /// # Panics
    /// If `residual` is shorter than `x`.
    pub fn add_forward_par(&self, x: &mut [f32], residual: &[f32], par: Par) {
        let add_norm = |xs: &mut [f32], rs: &[f32]| {
            for (a, b) in xs.iter_mut().zip(rs) {
                *a += b;
            }
            self.forward_inplace(xs);
        };
        let residual = &residual[..x.len()];
        let Some(band) = self.par_band(x.len(), par) else {
            add_norm(x, residual);
            return;
        };
        par.install(|| {
            trackon_kernels::par::run_bands_mut(x, band, &|i, xs: &mut [f32]| {
                add_norm(xs, &residual[i * band..][..xs.len()]);
            })
        });
    }

    /// Floats per band (whole rows, one band per thread) when `len` floats
    /// of rows are worth spreading over `par`'s threads (`ln_par` on);
    /// `None`: one thread.
    fn par_band(&self, len: usize, par: Par) -> Option<usize> {
        let t = par.threads();
        (t > 1 && len >= PAR_MIN_LEN && crate::layers::parallel::opt_enabled("ln_par"))
            .then(|| (len / self.dim()).div_ceil(t) * self.dim())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Whether `a` and `b` hold the same bits.
    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// `apply_par` gives `apply`'s values bit for bit, over row counts that
    /// the threads divide and do not (a short last band).
    #[test]
    fn apply_par_matches_apply() {
        let d = 96;
        let ln = LayerNorm {
            weight: (0..d).map(|i| 0.5 + i as f32 / d as f32).collect(),
            bias: (0..d).map(|i| (i as f32 * 0.37).sin()).collect(),
            eps: 1e-6,
        };
        for rows in [1000usize, 1001, 683] {
            let x: Vec<f32> = (0..rows * d)
                .map(|i| ((i * 7919 % 1013) as f32 - 506.0) / 97.0)
                .collect();
            assert!(x.len() >= PAR_MIN_LEN, "the banded path runs");
            let want = ln.apply(&x);
            for par in [Par::Rayon(2), Par::Rayon(3)] {
                let got = ln.apply_par(&x, par);
                assert_eq!(got.len(), want.len(), "rows {rows}");
                assert!(same_bits(&got, &want), "rows {rows}, {par:?}");
            }
            // the residual step: add then normalise, bit for bit
            let r: Vec<f32> = x.iter().map(|v| v * 0.25 - 1.0).collect();
            let mut want = x.clone();
            for (a, b) in want.iter_mut().zip(&r) {
                *a += b;
            }
            ln.forward_inplace(&mut want);
            for par in [Par::Seq, Par::Rayon(2), Par::Rayon(3)] {
                let mut got = x.clone();
                ln.add_forward_par(&mut got, &r, par);
                assert!(
                    same_bits(&got, &want),
                    "add_forward_par rows {rows}, {par:?}"
                );
            }
        }
    }
}
