//! `SimpleFPN` of Track-On2 (`model/modules.py`): laterals
//! `ReLU(GroupNorm(32)(Conv1x1(f)))` for f32, f16, f8 summed top-down with
//! nearest upsampling, added to f4, then `Conv3x3 → GroupNorm(32) → ReLU →
//! Conv3x3` gives `f_fused (P, D)`.

use super::backbone::Levels;
use crate::backbone::pos_embed::transpose;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::relu;
use trackon_kernels::conv::{Conv2d, conv2d};
use trackon_kernels::norm::group_norm_chw;
use trackon_kernels::resize::resize_nearest;
use trackon_kernels::scratch::Buf;

/// GroupNorm groups of the FPN.
const GROUPS: usize = 32;
/// GroupNorm eps (PyTorch default).
const GN_EPS: f32 = 1e-5;

/// A convolution with its weights.
#[derive(Clone, Debug)]
struct ConvW {
    cv: Conv2d,
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl ConvW {
    fn new(w: &Weights, prefix: &str, d: usize, k: usize) -> Result<Self, WeightError> {
        Ok(Self {
            cv: Conv2d {
                cin: d,
                cout: d,
                kh: k,
                kw: k,
                stride: 1,
                pad: k / 2,
                groups: 1,
            },
            weight: w.get(&format!("{prefix}.weight"), &[d, d, k, k])?.to_vec(),
            bias: w.get(&format!("{prefix}.bias"), &[d])?.to_vec(),
        })
    }

    /// `(D, h, w)` → `(D, h, w)`.
    fn forward(&self, x: &[f32], h: usize, w: usize, par: Par) -> Buf<f32> {
        let mut out = Buf::<f32>::zeros(self.cv.cout * h * w);
        // counted as the GEMM it is (`trackon bench`'s GFLOP)
        crate::layers::flops::gemm(self.cv.cout, h * w, self.cv.cin * self.cv.kh * self.cv.kw);
        conv2d(
            x,
            h,
            w,
            &self.cv,
            &self.weight,
            Some(&self.bias),
            &mut out,
            par,
        );
        out
    }
}

/// GroupNorm affine parameters.
#[derive(Clone, Debug)]
struct Gn {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl Gn {
    fn new(w: &Weights, prefix: &str, d: usize) -> Result<Self, WeightError> {
        Ok(Self {
            gamma: w.get(&format!("{prefix}.weight"), &[d])?.to_vec(),
            beta: w.get(&format!("{prefix}.bias"), &[d])?.to_vec(),
        })
    }

    fn apply_relu(&self, x: &mut [f32], d: usize) {
        group_norm_chw(x, d, GROUPS, &self.gamma, &self.beta, GN_EPS);
        relu(x);
    }
}

/// The FPN with its weights.
#[derive(Clone, Debug)]
pub struct SimpleFpn {
    /// `lateral32`, `lateral16`, `lateral8`: conv 1x1 + GroupNorm (+ ReLU).
    laterals: [(ConvW, Gn); 3],
    /// `output.0` conv 3x3, `output.1` GroupNorm, `output.3` conv 3x3.
    out0: ConvW,
    out_gn: Gn,
    out3: ConvW,
    d: usize,
}

impl SimpleFpn {
    /// Loads `fpn.*` for width `d`.
    pub fn new(w: &Weights, d: usize) -> Result<Self, WeightError> {
        let lat = |name: &str| -> Result<(ConvW, Gn), WeightError> {
            Ok((
                ConvW::new(w, &format!("fpn.{name}.0"), d, 1)?,
                Gn::new(w, &format!("fpn.{name}.1"), d)?,
            ))
        };
        Ok(Self {
            laterals: [lat("lateral32")?, lat("lateral16")?, lat("lateral8")?],
            out0: ConvW::new(w, "fpn.output.0", d, 3)?,
            out_gn: Gn::new(w, "fpn.output.1", d)?,
            out3: ConvW::new(w, "fpn.output.3", d, 3)?,
            d,
        })
    }

    /// The four levels → `f_fused (P, D)`.
    pub fn forward(&self, lv: &Levels, par: Par) -> Buf<f32> {
        let d = self.d;
        let chw = |l: usize| transpose(&lv.f[l], lv.grids[l].len(), d);
        // top-down: f32 → f16 → f8, each lateral plus the nearest-upsampled
        // coarser sum
        let mut acc: Option<(Buf<f32>, usize, usize)> = None;
        for (k, l) in [3usize, 2, 1].into_iter().enumerate() {
            let g = lv.grids[l];
            let (conv, gn) = &self.laterals[k];
            let mut x = conv.forward(&chw(l), g.h, g.w, par);
            gn.apply_relu(&mut x, d);
            if let Some((prev, ph, pw)) = &acc {
                let mut up = Buf::<f32>::zeros(d * g.len());
                resize_nearest(prev, d, *ph, *pw, g.h, g.w, &mut up);
                for (a, b) in x.iter_mut().zip(&up) {
                    *a += b;
                }
            }
            acc = Some((x, g.h, g.w));
        }
        let g = lv.grids[0];
        let mut f4 = chw(0);
        if let Some((prev, ph, pw)) = &acc {
            let mut up = Buf::<f32>::zeros(d * g.len());
            resize_nearest(prev, d, *ph, *pw, g.h, g.w, &mut up);
            for (a, b) in f4.iter_mut().zip(&up) {
                *a += b;
            }
        }
        let mut y = self.out0.forward(&f4, g.h, g.w, par);
        self.out_gn.apply_relu(&mut y, d);
        let y = self.out3.forward(&y, g.h, g.w, par);
        transpose(&y, d, g.len())
    }
}
