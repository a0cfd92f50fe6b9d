//! Spatial prior module (SPM) of the ViT-Adapter: a small strided CNN giving
//! the c1..c4 feature maps (strides 4, 8, 16, 32), mapped to width `C`.

use super::dims::{BackboneDims, Grid};
use crate::layers::linear::Linear;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::relu;
use trackon_kernels::conv::{Conv2d, conv2d, max_pool3x3_s2_p1};
use trackon_kernels::gemm::{MatMut, MatRef, gemm};
use trackon_kernels::scratch::Buf;

/// A 3x3 convolution without bias followed by eval BatchNorm and ReLU, with
/// the BatchNorm folded into the convolution at load time.
#[derive(Clone, Debug)]
pub struct ConvBnRelu {
    /// Geometry (3x3, padding 1).
    pub conv: Conv2d,
    /// `(cout, cin, 3, 3)` weight with the BatchNorm scale folded in.
    pub weight: Vec<f32>,
    /// `(cout)` BatchNorm shift `b − mean·scale`.
    pub bias: Vec<f32>,
}

impl ConvBnRelu {
    /// Loads `{conv}.weight (cout, cin, 3, 3)` and the BatchNorm `{bn}.*`.
    pub fn new(
        w: &Weights,
        conv: &str,
        bn: &str,
        cin: usize,
        cout: usize,
        stride: usize,
        eps: f32,
    ) -> Result<Self, WeightError> {
        let raw = w.get(&format!("{conv}.weight"), &[cout, cin, 3, 3])?;
        let (scale, shift) = fold_batch_norm(w, bn, cout, eps)?;
        let per_out = cin * 9;
        let weight = raw
            .chunks_exact(per_out)
            .zip(&scale)
            .flat_map(|(row, &s)| row.iter().map(move |&v| (v as f64 * s) as f32))
            .collect();
        Ok(Self {
            conv: Conv2d {
                cin,
                cout,
                kh: 3,
                kw: 3,
                stride,
                pad: 1,
                groups: 1,
            },
            weight,
            bias: shift,
        })
    }

    /// `x (cin, h, w)` → `(cout, ho, wo)` and its `(ho, wo)`.
    pub fn forward(&self, x: &[f32], h: usize, w: usize, par: Par) -> (Buf<f32>, usize, usize) {
        let (ho, wo) = self.conv.out_size(h, w);
        let mut out = Buf::<f32>::for_overwrite(self.conv.cout * ho * wo);
        crate::layers::flops::gemm(self.conv.cout, ho * wo, self.conv.cin * 9);
        conv2d(
            x,
            h,
            w,
            &self.conv,
            &self.weight,
            Some(&self.bias),
            &mut out,
            par,
        );
        relu(&mut out);
        (out, ho, wo)
    }
}

/// Eval BatchNorm `{prefix}.{weight,bias,running_mean,running_var}` as a
/// per-channel `(scale (f64), shift (f32))`: `y = x·scale + shift`.
pub fn fold_batch_norm(
    w: &Weights,
    prefix: &str,
    c: usize,
    eps: f32,
) -> Result<(Vec<f64>, Vec<f32>), WeightError> {
    let g = w.get(&format!("{prefix}.weight"), &[c])?;
    let b = w.get(&format!("{prefix}.bias"), &[c])?;
    let m = w.get(&format!("{prefix}.running_mean"), &[c])?;
    let v = w.get(&format!("{prefix}.running_var"), &[c])?;
    let scale: Vec<f64> = (0..c)
        .map(|i| g[i] as f64 / (v[i] as f64 + eps as f64).sqrt())
        .collect();
    let shift = (0..c)
        .map(|i| (b[i] as f64 - m[i] as f64 * scale[i]) as f32)
        .collect();
    Ok((scale, shift))
}

/// SPM outputs, all at width `C`.
#[derive(Clone, Debug)]
pub struct SpmOut {
    /// `(C, H/4, W/4)` channel-major c1 map.
    pub c1: Buf<f32>,
    /// `(H/8·W/8, C)` c2 tokens, row-major grid.
    pub c2: Buf<f32>,
    /// `(H/16·W/16, C)` c3 tokens.
    pub c3: Buf<f32>,
    /// `(H/32·W/32, C)` c4 tokens.
    pub c4: Buf<f32>,
}

/// The spatial prior module with its `fc1..fc4` 1x1 projections.
#[derive(Clone, Debug)]
pub struct Spm {
    /// Stem: 3x3/2, 3x3, 3x3 (then a 3x3/2 max-pool).
    pub stem: [ConvBnRelu; 3],
    /// 3x3/2 convolutions giving c2, c3, c4.
    pub convs: [ConvBnRelu; 3],
    /// 1x1 convolutions with bias mapping c1..c4 to `C`.
    pub fcs: [Linear; 4],
    /// Expected c1..c4 grids for the configured input.
    pub grids: [Grid; 4],
}

impl Spm {
    /// Loads `{prefix}.stem.{0,3,6}` (+ BatchNorms `.1,.4,.7`),
    /// `{prefix}.conv{2,3,4}.{0,1}` and `{prefix}.fc{1..4}`.
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let i = dims.conv_inplane;
        let eps = dims.bn_eps;
        let cb = |conv: &str, bn: &str, cin, cout, s| {
            ConvBnRelu::new(
                w,
                &format!("{prefix}.{conv}"),
                &format!("{prefix}.{bn}"),
                cin,
                cout,
                s,
                eps,
            )
        };
        let stem = [
            cb("stem.0", "stem.1", 3, i, 2)?,
            cb("stem.3", "stem.4", i, i, 1)?,
            cb("stem.6", "stem.7", i, i, 1)?,
        ];
        let convs = [
            cb("conv2.0", "conv2.1", i, 2 * i, 2)?,
            cb("conv3.0", "conv3.1", 2 * i, 4 * i, 2)?,
            cb("conv4.0", "conv4.1", 4 * i, 4 * i, 2)?,
        ];
        let c = dims.embed_dim;
        let fc = |k: usize, cin: usize| Linear::new_conv1x1(w, &format!("{prefix}.fc{k}"), cin, c);
        let fcs = [fc(1, i)?, fc(2, 2 * i)?, fc(3, 4 * i)?, fc(4, 4 * i)?];
        let [g2, g3, g4] = dims.c_grids();
        Ok(Self {
            stem,
            convs,
            fcs,
            grids: [dims.f_grid(), g2, g3, g4],
        })
    }

    /// `x (3, H, W)` normalised frame → c1 map and c2..c4 tokens.
    pub fn forward(&self, x: &[f32], h: usize, w: usize, par: Par) -> SpmOut {
        let mut timer = super::StageTimer::start("  spm");
        // (I, H/2, W/2) → (I, H/2, W/2) ×2
        let (s, sh, sw) = self.stem[0].forward(x, h, w, par);
        timer.mark("stem0");
        let (s, sh, sw) = self.stem[1].forward(&s, sh, sw, par);
        timer.mark("stem1");
        let (s, sh, sw) = self.stem[2].forward(&s, sh, sw, par);
        timer.mark("stem2");
        // (I, H/4, W/4)
        let (h1, w1) = ((sh - 1) / 2 + 1, (sw - 1) / 2 + 1);
        // every element written by the pool
        let mut m1 = Buf::<f32>::for_overwrite(self.stem[2].conv.cout * h1 * w1);
        max_pool3x3_s2_p1(&s, self.stem[2].conv.cout, sh, sw, &mut m1, par);
        timer.mark("pool");
        // (2I, H/8, W/8), (4I, H/16, W/16), (4I, H/32, W/32)
        let (m2, h2, w2) = self.convs[0].forward(&m1, h1, w1, par);
        let (m3, h3, w3) = self.convs[1].forward(&m2, h2, w2, par);
        let (m4, h4, w4) = self.convs[2].forward(&m3, h3, w3, par);
        timer.mark("conv2-4");
        debug_assert_eq!(
            [(h1, w1), (h2, w2), (h3, w3), (h4, w4)],
            self.grids.map(|g| (g.h, g.w)),
            "SPM grids"
        );
        let out = SpmOut {
            c1: conv1x1_chw(&self.fcs[0], &m1, h1 * w1, par),
            c2: conv1x1_tokens(&self.fcs[1], &m2, h2 * w2, par),
            c3: conv1x1_tokens(&self.fcs[2], &m3, h3 * w3, par),
            c4: conv1x1_tokens(&self.fcs[3], &m4, h4 * w4, par),
        };
        timer.finish("fc1-4");
        out
    }
}

/// 1x1 convolution of a channel-major map `x (cin, hw)` to channel-last
/// tokens `(hw, cout)`.
pub fn conv1x1_tokens(fc: &Linear, x: &[f32], hw: usize, par: Par) -> Buf<f32> {
    let mut y = Buf::<f32>::for_overwrite(hw * fc.d_out);
    // (hw, cin) view of the (cin, hw) map times Wᵀ (cin, cout)
    let a = MatRef {
        data: x,
        rows: hw,
        cols: fc.d_in,
        rs: 1,
        cs: hw,
    };
    crate::layers::flops::gemm(hw, fc.d_out, fc.d_in);
    fc.with_weight(|w| {
        let b = MatRef::row_major(w, fc.d_out, fc.d_in).t();
        gemm(1.0, a, b, 0.0, MatMut::row_major(&mut y, hw, fc.d_out), par);
    });
    if let Some(bias) = &fc.bias {
        for row in y.chunks_exact_mut(fc.d_out) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v += b;
            }
        }
    }
    y
}

/// 1x1 convolution of a channel-major map `x (cin, hw)` to `(cout, hw)`.
pub fn conv1x1_chw(fc: &Linear, x: &[f32], hw: usize, par: Par) -> Buf<f32> {
    let mut y = Buf::<f32>::for_overwrite(fc.d_out * hw);
    crate::layers::flops::gemm(fc.d_out, hw, fc.d_in);
    fc.with_weight(|w| {
        let a = MatRef::row_major(w, fc.d_out, fc.d_in);
        let b = MatRef::row_major(x, fc.d_in, hw);
        gemm(1.0, a, b, 0.0, MatMut::row_major(&mut y, fc.d_out, hw), par);
    });
    if let Some(bias) = &fc.bias {
        for (plane, b) in y.chunks_exact_mut(hw).zip(bias) {
            for v in plane {
                *v += b;
            }
        }
    }
    y
}
