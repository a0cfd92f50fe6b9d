//! ViT pieces: patch embedding and pre-norm transformer blocks (DINOv2 in
//! the Track-On backbone; every timm ViT variant of the zero-shot method).

use super::dims::{BackboneDims, Grid};
use crate::layers::linear::Linear;
use crate::layers::norm::LayerNorm;
use crate::layers::parallel::{chunk_size, for_each_rows_mut, opt_enabled};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::attention::{AttnShape, attention};
use trackon_kernels::gemm::Act;
use trackon_kernels::resize::resize_bilinear;
use trackon_kernels::scratch::Buf;

/// `patch x patch` stride-`patch` convolution with bias, as a linear layer
/// over flattened patches.
#[derive(Clone, Debug)]
pub struct PatchEmbed {
    /// `(C, 3·p·p)` weight (the conv weight `(C, 3, p, p)` flattened) + bias.
    pub proj: Linear,
    /// Patch side `p`.
    pub patch: usize,
    /// Token grid.
    pub grid: Grid,
    /// Input size `(Hin, Win)`.
    pub input_hw: (usize, usize),
}

impl PatchEmbed {
    /// Loads `{prefix}.proj.weight (C, 3, p, p)` and `{prefix}.proj.bias (C)`.
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let conv = format!("{prefix}.proj");
        Self::from_conv(
            w,
            &conv,
            dims.embed_dim,
            dims.patch,
            dims.vit_grid(),
            dims.input_hw,
        )
    }

    /// Loads the patch convolution `{conv}.weight (C, 3, p, p)` /
    /// `{conv}.bias (C)` for a frame of `input_hw` resized (bilinear) to
    /// `grid·p` before patching.
    pub fn from_conv(
        w: &Weights,
        conv: &str,
        c: usize,
        p: usize,
        grid: Grid,
        input_hw: (usize, usize),
    ) -> Result<Self, WeightError> {
        let weight = w.get(&format!("{conv}.weight"), &[c, 3, p, p])?.to_vec();
        let bias = w.get(&format!("{conv}.bias"), &[c])?.to_vec();
        Ok(Self {
            proj: Linear::from_parts(weight, Some(bias), 3 * p * p, c),
            patch: p,
            grid,
            input_hw,
        })
    }

    /// `x (3, Hin, Win)` normalised frame → `(Hv·Wv, C)` patch tokens.
    /// The frame is first bilinearly resized (`align_corners=False`) to the
    /// floor multiples of the patch size when it is not one already.
    pub fn forward(&self, x: &[f32], par: Par) -> Buf<f32> {
        let p = self.patch;
        let (h, w) = self.input_hw;
        let (hv, wv) = (self.grid.h * p, self.grid.w * p);
        let resized;
        let img = if (hv, wv) == (h, w) {
            x
        } else {
            // (3, hv, wv)
            let mut r = Buf::<f32>::zeros(3 * hv * wv);
            resize_bilinear(x, 3, h, w, hv, wv, false, &mut r);
            resized = r;
            &resized
        };
        // (Hv·Wv, 3·p·p) patches, each in (channel, ky, kx) order
        let k = 3 * p * p;
        let mut patches = Buf::<f32>::zeros(self.grid.len() * k);
        for gy in 0..self.grid.h {
            for gx in 0..self.grid.w {
                let dst = &mut patches[(gy * self.grid.w + gx) * k..][..k];
                for ch in 0..3 {
                    for ky in 0..p {
                        let src = &img[(ch * hv + gy * p + ky) * wv + gx * p..][..p];
                        dst[(ch * p + ky) * p..][..p].copy_from_slice(src);
                    }
                }
            }
        }
        self.proj.apply(&patches, self.grid.len(), par)
    }
}

/// The MLP of a [`VitBlock`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MlpKind {
    /// `fc2(GELU(fc1 x))` with erf GELU (timm `Mlp`).
    Gelu,
    /// `fc2(SiLU(a) ⊙ b)` where `a | b` are the two halves of `fc1 x`
    /// (timm `GluMlp` with `gate_last=False`, DINOv2's packed SwiGLU).
    SwiGlu,
}

/// Sizes and variant of one [`VitBlock`], read from a checkpoint's shapes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlockSpec {
    /// Width `C`.
    pub dim: usize,
    /// MLP hidden width (the input width of `fc2`).
    pub hidden: usize,
    /// Attention heads.
    pub heads: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
    /// Whether `ls1.gamma` / `ls2.gamma` exist (LayerScale).
    pub layer_scale: bool,
    /// The MLP variant (`fc1` is `C → 2·hidden` for SwiGLU).
    pub mlp: MlpKind,
}

/// One pre-norm ViT block (timm `Block`):
/// `x += ls1 ⊙ Attn(LN1 x)`, `x += ls2 ⊙ MLP(LN2 x)` (no `ls` without
/// LayerScale).
#[derive(Clone, Debug)]
pub struct VitBlock {
    /// Pre-attention LayerNorm.
    pub norm1: LayerNorm,
    /// Packed `q, k, v` projection `C → 3C` with bias.
    pub qkv: Linear,
    /// Attention output projection `C → C`.
    pub proj: Linear,
    /// LayerScale after attention `(C)`, when the model has one.
    pub ls1: Option<Vec<f32>>,
    /// Pre-MLP LayerNorm.
    pub norm2: LayerNorm,
    /// MLP `C → hidden` (`C → 2·hidden` for SwiGLU).
    pub fc1: Linear,
    /// MLP `hidden → C`.
    pub fc2: Linear,
    /// The MLP variant.
    pub mlp: MlpKind,
    /// LayerScale after the MLP `(C)`, when the model has one.
    pub ls2: Option<Vec<f32>>,
    /// Attention heads.
    pub heads: usize,
}

impl VitBlock {
    /// Loads a DINOv2 block of the Track-On backbone (LayerScale, GELU MLP)
    /// `{prefix}` (`norm1`, `attn.qkv`, `attn.proj`, `ls1.gamma`, `norm2`,
    /// `mlp.fc1`, `mlp.fc2`, `ls2.gamma`).
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let spec = BlockSpec {
            dim: dims.embed_dim,
            hidden: dims.mlp_ratio * dims.embed_dim,
            heads: dims.num_heads,
            eps: dims.vit_ln_eps,
            layer_scale: true,
            mlp: MlpKind::Gelu,
        };
        Self::load(w, prefix, &spec)
    }

    /// Loads block `{prefix}` of the variant `spec` describes.
    pub fn load(w: &Weights, prefix: &str, spec: &BlockSpec) -> Result<Self, WeightError> {
        let c = spec.dim;
        let eps = spec.eps;
        let fc1_out = match spec.mlp {
            MlpKind::Gelu => spec.hidden,
            MlpKind::SwiGlu => 2 * spec.hidden,
        };
        let gamma = |name: &str| -> Result<Option<Vec<f32>>, WeightError> {
            if spec.layer_scale {
                Ok(Some(
                    w.get(&format!("{prefix}.{name}.gamma"), &[c])?.to_vec(),
                ))
            } else {
                Ok(None)
            }
        };
        Ok(Self {
            norm1: LayerNorm::new(w, &format!("{prefix}.norm1"), c, eps)?,
            qkv: Linear::new(w, &format!("{prefix}.attn.qkv"), c, 3 * c)?,
            proj: Linear::new(w, &format!("{prefix}.attn.proj"), c, c)?,
            ls1: gamma("ls1")?,
            norm2: LayerNorm::new(w, &format!("{prefix}.norm2"), c, eps)?,
            fc1: Linear::new(w, &format!("{prefix}.mlp.fc1"), c, fc1_out)?,
            fc2: Linear::new(w, &format!("{prefix}.mlp.fc2"), spec.hidden, c)?,
            mlp: spec.mlp,
            ls2: gamma("ls2")?,
            heads: spec.heads,
        })
    }

    /// Runs the block on `x (n, C)` in place.
    pub fn forward(&self, x: &mut [f32], n: usize, par: Par) {
        let c = self.proj.d_out;
        let dh = c / self.heads;
        // (n, C) LN1 x
        let mut timer = crate::backbone::StageTimer::start("    vit");
        let y = self.norm1.apply_par(x, par);
        timer.mark("ln1");
        // (n, 3C) packed q | k | v
        let qkv = self.qkv.apply(&y, n, par);
        timer.mark("qkv");
        // (n, C) attention, heads concatenated
        let att = packed_self_attention(&qkv, n, self.heads, dh, par);
        timer.mark("attn");
        let o = self.proj.apply(&att, n, par);
        timer.mark("proj");
        add_residual_on(x, &o, self.ls1.as_deref(), c, par);
        let y = self.norm2.apply_par(x, par);
        timer.mark("res+ln2");
        let o = match self.mlp {
            MlpKind::Gelu => {
                // (n, hidden) MLP hidden
                let mut hdn = Buf::<f32>::for_overwrite(n * self.fc1.d_out);
                self.fc1.forward_act(&y, n, Act::Gelu, &mut hdn, par);
                timer.mark("fc1");
                let o = self.fc2.apply(&hdn, n, par);
                timer.mark("fc2");
                o
            }
            MlpKind::SwiGlu => {
                // (n, 2·hidden) packed a | b
                let ab = self.fc1.apply(&y, n, par);
                let hid = self.fc2.d_in;
                // (n, hidden) SiLU(a) ⊙ b
                let mut hdn = Buf::<f32>::zeros(n * hid);
                for (h, r) in hdn.chunks_exact_mut(hid).zip(ab.chunks_exact(2 * hid)) {
                    let (a, b) = r.split_at(hid);
                    for ((h, &a), &b) in h.iter_mut().zip(a).zip(b) {
                        *h = a / (1.0 + (-a).exp()) * b;
                    }
                }
                let o = self.fc2.apply(&hdn, n, par);
                timer.mark("mlp");
                o
            }
        };
        add_residual_on(x, &o, self.ls2.as_deref(), c, par);
        timer.finish("res");
    }
}

/// `x (n, C) += gamma (C) ⊙ y (n, C)`, or `x += y` without `gamma`.
fn add_residual(x: &mut [f32], y: &[f32], gamma: Option<&[f32]>) {
    match gamma {
        Some(g) => add_scaled(x, y, g),
        None => {
            for (a, b) in x.iter_mut().zip(y) {
                *a += b;
            }
        }
    }
}

/// Self-attention of `n` tokens from their packed projections
/// `qkv (n, 3C)` (`q | k | v`, `C = heads·dh`) with the scale
/// `head_dim ** -0.5`, unmasked: the `(n, C)` output, heads concatenated.
/// The attention of both ViTs (DINOv2's here, DINOv3's in `trackon2`).
pub fn packed_self_attention(qkv: &[f32], n: usize, heads: usize, dh: usize, par: Par) -> Buf<f32> {
    let c = heads * dh;
    // every element written by the attention
    let mut att = Buf::<f32>::for_overwrite(n * c);
    let shape = AttnShape {
        batch: 1,
        nq: n,
        nk: n,
        heads,
        dh,
        ldq: 3 * c,
        ldk: 3 * c,
        ldv: 3 * c,
        ldo: c,
        // `head_dim ** -0.5` is a Python double, cast to f32 in the product
        scale: (dh as f64).powf(-0.5) as f32,
    };
    crate::layers::flops::attention(1, n, n, c);
    attention(qkv, &qkv[c..], &qkv[2 * c..], None, &shape, &mut att, par);
    att
}

/// `add_residual` of `(n, dim)` maps (`dim = gamma.len()` when given) in
/// row chunks on `par`'s threads when `res_par` is on: the residual steps
/// of the ViT blocks, the injectors and the extractors were one thread's
/// pass over the tokens while the other waited. Each element gets the same
/// operation either way, so the bits do not depend on the split.
pub fn add_residual_on(x: &mut [f32], y: &[f32], gamma: Option<&[f32]>, dim: usize, par: Par) {
    assert_eq!(x.len(), y.len(), "residual of unequal maps");
    if dim == 0 || par.threads() <= 1 || !opt_enabled("res_par") {
        return add_residual(x, y, gamma);
    }
    let per = chunk_size(par, x.len() / dim, 64, 1024);
    for_each_rows_mut(par, x, dim, per, |row0, piece, _| {
        add_residual(piece, &y[row0 * dim..][..piece.len()], gamma)
    });
}

/// `x (n, C) += gamma (C) ⊙ y (n, C)`, row by row.
fn add_scaled(x: &mut [f32], y: &[f32], gamma: &[f32]) {
    let c = gamma.len();
    for (xr, yr) in x.chunks_exact_mut(c).zip(y.chunks_exact(c)) {
        for ((a, b), g) in xr.iter_mut().zip(yr).zip(gamma) {
            *a += g * b;
        }
    }
}

#[cfg(test)]
mod residual_tests {
    use super::*;

    /// The threaded residual step gives the one-thread bits, with and
    /// without a layer scale, over row counts that split unevenly.
    #[test]
    fn threaded_residual_gives_the_one_thread_bits() {
        for (rows, dim) in [(1usize, 3usize), (65, 8), (973, 48), (4032, 40)] {
            let x: Vec<f32> = (0..rows * dim)
                .map(|i| (i % 97) as f32 * 0.37 - 11.0)
                .collect();
            let y: Vec<f32> = (0..rows * dim)
                .map(|i| (i % 89) as f32 * 1e-3 + 0.1)
                .collect();
            let g: Vec<f32> = (0..dim).map(|i| 0.5 + i as f32 * 0.01).collect();
            for gamma in [None, Some(&g[..])] {
                let mut want = x.clone();
                add_residual(&mut want, &y, gamma);
                for par in [Par::Seq, Par::Rayon(2), Par::Rayon(3)] {
                    let mut got = x.clone();
                    add_residual_on(&mut got, &y, gamma, dim, par);
                    let same = got
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{rows} x {dim}, gamma {}, {par:?}", gamma.is_some());
                }
            }
        }
    }
}
