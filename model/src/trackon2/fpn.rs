//! `SimpleFPN` of Track-On2 (`model/modules.py`): laterals
//! `ReLU(GroupNorm(32)(Conv1x1(f)))` for f32, f16, f8 summed top-down with
//! nearest upsampling, added to f4, then `Conv3x3 → GroupNorm(32) → ReLU →
//! Conv3x3` gives `f_fused (P, D)`.

use super::backbone::Levels;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::relu;
use trackon_kernels::conv::{Conv2d, conv2d};
use trackon_kernels::layout::transpose;
use trackon_kernels::norm::group_norm_chw;
use trackon_kernels::resize::{add_resize_nearest, resize_nearest};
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

/// `acc (d, to) += nearest(prev (d, from))`, fused: the top-down sum
/// (`lateral + F.interpolate(mode="nearest")`, `SimpleFPN.forward`,
/// `model/modules.py`); `TRACKON_NO_OPT=fpn_add` upsamples into a map
/// first.
fn add_upsampled(
    prev: &[f32],
    d: usize,
    from: (usize, usize),
    to: (usize, usize),
    acc: &mut [f32],
    par: Par,
) {
    if crate::layers::parallel::opt_enabled("fpn_add") {
        add_resize_nearest(prev, d, from.0, from.1, to.0, to.1, acc, par);
    } else {
        let mut up = Buf::<f32>::zeros(d * to.0 * to.1);
        resize_nearest(prev, d, from.0, from.1, to.0, to.1, &mut up);
        for (a, b) in acc.iter_mut().zip(&up) {
            *a += b;
        }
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

    fn apply_relu(&self, x: &mut [f32], d: usize, par: Par) {
        group_norm_chw(x, d, GROUPS, &self.gamma, &self.beta, GN_EPS, par);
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
        let mut timer = crate::backbone::StageTimer::start("  fpn");
        let chw = |l: usize| transpose(&lv.f[l], lv.grids[l].len(), d, par);
        // top-down: f32 → f16 → f8, each lateral plus the nearest-upsampled
        // coarser sum
        let mut acc: Option<(Buf<f32>, usize, usize)> = None;
        for (k, l) in [3usize, 2, 1].into_iter().enumerate() {
            let g = lv.grids[l];
            let (conv, gn) = &self.laterals[k];
            let mut x = conv.forward(&chw(l), g.h, g.w, par);
            gn.apply_relu(&mut x, d, par);
            if let Some((prev, ph, pw)) = &acc {
                add_upsampled(prev, d, (*ph, *pw), (g.h, g.w), &mut x, par);
            }
            acc = Some((x, g.h, g.w));
        }
        timer.mark("laterals");
        let g = lv.grids[0];
        let mut f4 = chw(0);
        if let Some((prev, ph, pw)) = &acc {
            add_upsampled(prev, d, (*ph, *pw), (g.h, g.w), &mut f4, par);
        }
        timer.mark("f4 sum");
        let mut y = self.out0.forward(&f4, g.h, g.w, par);
        timer.mark("conv0");
        self.out_gn.apply_relu(&mut y, d, par);
        timer.mark("gn");
        let y = self.out3.forward(&y, g.h, g.w, par);
        timer.mark("conv3");
        let out = transpose(&y, d, g.len(), par);
        timer.finish("transpose");
        out
    }
}
