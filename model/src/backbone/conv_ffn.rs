//! The adapter's ConvFFN: Linear, a depthwise 3x3 conv on each level's own
//! grid, GELU, Linear.

use super::dims::Grid;
use crate::layers::linear::Linear;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::gelu;
use trackon_kernels::conv::{Conv2d, conv2d, depthwise3x3_hwc};
use trackon_kernels::layout::transpose;
use trackon_kernels::scratch::Buf;

/// `fc2(GELU(DWConv(fc1(x))))` over the concatenated c2, c3, c4 tokens.
#[derive(Clone, Debug)]
pub struct ConvFfn {
    /// `C → hidden`.
    pub fc1: Linear,
    /// Depthwise 3x3 weight `(hidden, 1, 3, 3)`.
    pub dw_weight: Vec<f32>,
    /// The same weight as `(9, hidden)`, tap-major, for the channel-last
    /// path ([`depthwise3x3_hwc`]).
    pub dw_weight_t: Vec<f32>,
    /// Depthwise conv bias `(hidden)`.
    pub dw_bias: Vec<f32>,
    /// `hidden → C`.
    pub fc2: Linear,
}

impl ConvFfn {
    /// Loads `{prefix}.fc1`, `{prefix}.dwconv.dwconv`, `{prefix}.fc2`.
    pub fn new(w: &Weights, prefix: &str, c: usize, hidden: usize) -> Result<Self, WeightError> {
        let dw_weight = w
            .get(
                &format!("{prefix}.dwconv.dwconv.weight"),
                &[hidden, 1, 3, 3],
            )?
            .to_vec();
        let dw_weight_t = (0..9 * hidden)
            .map(|i| dw_weight[(i % hidden) * 9 + i / hidden])
            .collect();
        Ok(Self {
            fc1: Linear::new(w, &format!("{prefix}.fc1"), c, hidden)?,
            dw_weight,
            dw_weight_t,
            dw_bias: w
                .get(&format!("{prefix}.dwconv.dwconv.bias"), &[hidden])?
                .to_vec(),
            fc2: Linear::new(w, &format!("{prefix}.fc2"), hidden, c)?,
        })
    }

    /// `x (Σ grids, C)` tokens, the levels laid out one after another as
    /// `grids` lists them → `(Σ grids, C)`.
    pub fn forward(&self, x: &[f32], grids: &[Grid], par: Par) -> Buf<f32> {
        let n: usize = grids.iter().map(Grid::len).sum();
        let hid = self.fc1.d_out;
        // (n, hidden)
        let mut h = self.fc1.apply(x, n, par);
        let cv = Conv2d {
            cin: hid,
            cout: hid,
            kh: 3,
            kw: 3,
            stride: 1,
            pad: 1,
            groups: hid,
        };
        if crate::layers::parallel::opt_enabled("dw_hwc") {
            // (n, hidden) each level's depthwise conv on its own grid,
            // channel-last as the tokens are
            let mut out = Buf::<f32>::for_overwrite(n * hid);
            let mut start = 0;
            for g in grids {
                let span = start * hid..(start + g.len()) * hid;
                depthwise3x3_hwc(
                    &h[span.clone()],
                    g.h,
                    g.w,
                    hid,
                    &self.dw_weight_t,
                    &self.dw_bias,
                    &mut out[span],
                    par,
                );
                start += g.len();
            }
            h = out;
        } else {
            let mut start = 0;
            for g in grids {
                let rows = &mut h[start * hid..(start + g.len()) * hid];
                // (hidden, gh, gw) map of this level, zero-padded on its own
                let chw = transpose(rows, g.len(), hid, par);
                let mut out = Buf::<f32>::for_overwrite(hid * g.len());
                conv2d(
                    &chw,
                    g.h,
                    g.w,
                    &cv,
                    &self.dw_weight,
                    Some(&self.dw_bias),
                    &mut out,
                    par,
                );
                rows.copy_from_slice(&transpose(&out, hid, g.len(), par));
                start += g.len();
            }
        }
        gelu(&mut h);
        // (n, C)
        self.fc2.apply(&h, n, par)
    }
}
