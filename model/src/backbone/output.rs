//! The adapter output `f1` (stride 4) and its projection to the tracker
//! tokens `f_t`.

use super::dims::{BackboneDims, Grid};
use super::spm::conv1x1_tokens;
use crate::layers::linear::Linear;
use crate::layers::parallel::opt_enabled;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::conv::{conv_transpose2x2_s2, conv_transpose2x2_s2_tokens};
use trackon_kernels::layout::transpose;
use trackon_kernels::norm::{BatchNorm, batch_norm_chw};
use trackon_kernels::scratch::Buf;

/// `f1 = BN(ConvTranspose2x2/2(c2) + c1)`.
#[derive(Clone, Debug)]
pub struct F1Head {
    /// `up.weight (C, C, 2, 2)` (in, out, kh, kw).
    pub up_weight: Vec<f32>,
    /// `up.bias (C)`.
    pub up_bias: Vec<f32>,
    /// `norm1` weight, bias, running mean, running var, each `(C)`.
    pub bn: [Vec<f32>; 4],
    /// BatchNorm epsilon.
    pub eps: f32,
    /// Width `C`.
    pub c: usize,
    /// The c2 grid.
    pub c2: Grid,
}

impl F1Head {
    /// Loads `{prefix}.up` and the BatchNorm `{prefix}.norm1`.
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let c = dims.embed_dim;
        let bn = |k: &str| {
            w.get(&format!("{prefix}.norm1.{k}"), &[c])
                .map(<[f32]>::to_vec)
        };
        Ok(Self {
            up_weight: w
                .get(&format!("{prefix}.up.weight"), &[c, c, 2, 2])?
                .to_vec(),
            up_bias: w.get(&format!("{prefix}.up.bias"), &[c])?.to_vec(),
            bn: [
                bn("weight")?,
                bn("bias")?,
                bn("running_mean")?,
                bn("running_var")?,
            ],
            eps: dims.bn_eps,
            c,
            c2: dims.c_grids()[0],
        })
    }

    /// `c` `(Nc, C)` final adapter tokens (c2 first) and `c1 (C, H/4, W/4)`
    /// from the SPM → `f1 (C, H/4, W/4)`.
    ///
    /// The transposed convolution reads the c2 tokens in place and the sum
    /// with c1 and the BatchNorm are fused into its scatter, on `par`
    /// threads (`TRACKON_NO_OPT=f1_fused`: the transposed copy of c2, a
    /// one-thread GEMM and separate passes, as before).
    pub fn forward(&self, c: &[f32], c1: &[f32], par: Par) -> Buf<f32> {
        let g = self.c2;
        let bn = BatchNorm {
            weight: &self.bn[0],
            bias: &self.bn[1],
            mean: &self.bn[2],
            var: &self.bn[3],
            eps: self.eps,
        };
        if opt_enabled("f1_fused") {
            // (C, H/4, W/4), every element written by the scatter
            let mut f1 = Buf::<f32>::for_overwrite(self.c * 4 * g.len());
            conv_transpose2x2_s2_tokens(
                &c[..g.len() * self.c],
                self.c,
                g.h,
                g.w,
                &self.up_weight,
                self.c,
                Some(&self.up_bias),
                Some(c1),
                Some(&bn),
                &mut f1,
                par,
            );
            return f1;
        }
        // (C, H/8, W/8)
        let c2 = transpose(&c[..g.len() * self.c], g.len(), self.c, par);
        // (C, H/4, W/4)
        let mut f1 = Buf::<f32>::zeros(self.c * 4 * g.len());
        conv_transpose2x2_s2(
            &c2,
            self.c,
            g.h,
            g.w,
            &self.up_weight,
            self.c,
            Some(&self.up_bias),
            &mut f1,
        );
        for (a, b) in f1.iter_mut().zip(c1) {
            *a += b;
        }
        batch_norm_chw(&mut f1, self.c, &bn);
        f1
    }
}

/// `f_t = token_projection(f1) + frame_pos_embedding`, as `(P, D)` tokens.
#[derive(Clone, Debug)]
pub struct TokenProjection {
    /// 1x1 convolution `C → D` with bias.
    pub proj: Linear,
    /// `(P, D)` frame position embedding (stored `(1, D, H', W')`).
    pub pos: Vec<f32>,
    /// Number of tokens `P = H'·W'`.
    pub p: usize,
}

impl TokenProjection {
    /// Loads `{prefix}.token_projection` and `{prefix}.frame_pos_embedding`.
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let g = dims.f_grid();
        let (c, d) = (dims.embed_dim, dims.d);
        let pos = w.get(&format!("{prefix}.frame_pos_embedding"), &[1, d, g.h, g.w])?;
        Ok(Self {
            proj: Linear::new_conv1x1(w, &format!("{prefix}.token_projection"), c, d)?,
            pos: transpose(pos, d, g.len(), Par::Seq).into_vec(),
            p: g.len(),
        })
    }

    /// `f1 (C, H', W')` → `f_t (P, D)`.
    pub fn forward(&self, f1: &[f32], par: Par) -> Buf<f32> {
        let mut t = conv1x1_tokens(&self.proj, f1, self.p, par);
        for (a, b) in t.iter_mut().zip(&self.pos) {
            *a += b;
        }
        t
    }
}
