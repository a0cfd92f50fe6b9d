//! The DINOv3 ViT of Track-On2 (Hugging Face `DINOv3ViTModel`,
//! `transformers/models/dinov3_vit/modeling_dinov3_vit.py`): patch
//! embedding + class and register tokens, RoPE on patch coordinates (no
//! absolute position embedding), layers with LayerScale and a gated MLP.
//! The final `norm` is not used by the adapter.

use super::config::Dinov3Config;
use crate::backbone::adapter::TokenLayer;
use crate::backbone::dims::Grid;
use crate::backbone::vit::{add_residual_on, packed_self_attention};
use crate::layers::linear::Linear;
use crate::layers::norm::LayerNorm;
use crate::layers::parallel::{chunk_size, for_each_rows_mut, opt_enabled};
use crate::weights::{WeightError, Weights};
use std::sync::Arc;
use trackon_kernels::Par;
use trackon_kernels::activation::{silu_mul, silu_mul_scalar};
use trackon_kernels::gemm::Act;
use trackon_kernels::scratch::Buf;

/// RoPE tables of a patch grid: `cos`, `sin` `(h·w, head_dim)`
/// (`DINOv3ViTRopePositionEmbedding.forward`, eval mode: no augmentation).
#[derive(Clone, Debug, PartialEq)]
pub struct Rope {
    /// `(P, dh)` cosines.
    pub cos: Vec<f32>,
    /// `(P, dh)` sines.
    pub sin: Vec<f32>,
    /// Head width `dh`.
    pub head_dim: usize,
}

impl Rope {
    /// Tables for `grid` with `head_dim` (multiple of 4) and base `theta`:
    /// `inv_freq = 1 / θ^(arange(0, 1, 4/dh))`; patch centres
    /// `2·(i + 0.5)/n − 1` (y then x); angles `2π·coord·inv_freq`, the y
    /// and x halves concatenated, then tiled twice.
    pub fn new(grid: Grid, head_dim: usize, theta: f32) -> Self {
        let nf = head_dim / 4;
        let step = 4.0 / head_dim as f64;
        let inv: Vec<f32> = (0..nf)
            .map(|i| 1.0 / theta.powf((i as f64 * step) as f32))
            .collect();
        let two_pi = (2.0 * std::f64::consts::PI) as f32;
        let mut cos = Vec::with_capacity(grid.len() * head_dim);
        let mut sin = Vec::with_capacity(grid.len() * head_dim);
        let mut ang = vec![0.0f32; head_dim];
        for i in 0..grid.h {
            for j in 0..grid.w {
                let cy = 2.0 * ((i as f32 + 0.5) / grid.h as f32) - 1.0;
                let cx = 2.0 * ((j as f32 + 0.5) / grid.w as f32) - 1.0;
                for (k, f) in inv.iter().enumerate() {
                    ang[k] = two_pi * cy * f;
                    ang[nf + k] = two_pi * cx * f;
                }
                ang.copy_within(0..2 * nf, 2 * nf);
                cos.extend(ang.iter().map(|a| a.cos()));
                sin.extend(ang.iter().map(|a| a.sin()));
            }
        }
        Self { cos, sin, head_dim }
    }

    /// Number of patch positions.
    pub fn len(&self) -> usize {
        self.cos.len() / self.head_dim
    }

    /// True for an empty grid.
    pub fn is_empty(&self) -> bool {
        self.cos.is_empty()
    }

    /// Rotates one head row `x (dh)` of patch `p` in place:
    /// `x·cos + rotate_half(x)·sin`, `rotate_half(x) = [−x₂, x₁]`.
    fn rotate(&self, x: &mut [f32], p: usize) {
        let dh = self.head_dim;
        let half = dh / 2;
        let (c, s) = (&self.cos[p * dh..][..dh], &self.sin[p * dh..][..dh]);
        let mut r = [0.0f32; 512];
        let r = &mut r[..dh];
        let (r1, r2) = r.split_at_mut(half);
        for ((a, b), (x1, x2)) in r1
            .iter_mut()
            .zip(r2.iter_mut())
            .zip(x[..half].iter().zip(&x[half..]))
        {
            *a = -x2;
            *b = *x1;
        }
        for (((xi, ri), ci), si) in x.iter_mut().zip(r.iter()).zip(c).zip(s) {
            *xi = *xi * ci + ri * si;
        }
    }
}

/// The MLP of a DINOv3 layer: gated `down(silu(gate(x)) ⊙ up(x))` or plain
/// `down(act(up(x)))`.
#[derive(Clone, Debug)]
pub struct Mlp {
    /// `gate_proj` (gated MLP only).
    pub gate: Option<Linear>,
    /// `up_proj`.
    pub up: Linear,
    /// `down_proj`.
    pub down: Linear,
}

/// One `DINOv3ViTLayer`: pre-norm attention with RoPE on the patch tokens
/// and LayerScale, then pre-norm MLP with LayerScale.
#[derive(Clone, Debug)]
pub struct Dinov3Layer {
    /// `norm1`.
    pub norm1: LayerNorm,
    /// `[q_proj; k_proj; v_proj]` as one `C → 3C` linear (`k_proj` has no
    /// bias: its part of the bias is zero).
    pub qkv: Linear,
    /// `o_proj`.
    pub o_proj: Linear,
    /// `layer_scale1.lambda1 (C)`.
    pub ls1: Vec<f32>,
    /// `norm2`.
    pub norm2: LayerNorm,
    /// The MLP.
    pub mlp: Mlp,
    /// `layer_scale2.lambda1 (C)`.
    pub ls2: Vec<f32>,
    /// Attention heads.
    pub heads: usize,
    /// RoPE tables of the patch grid (shared by all layers).
    pub rope: Arc<Rope>,
}

fn linear_opt_bias(
    w: &Weights,
    prefix: &str,
    bias: bool,
    d_in: usize,
    d_out: usize,
) -> Result<Linear, WeightError> {
    if bias {
        Linear::new(w, prefix, d_in, d_out)
    } else {
        Linear::new_no_bias(w, prefix, d_in, d_out)
    }
}

impl Dinov3Layer {
    /// Loads `{prefix}.*` (Hugging Face names) for `cfg`.
    pub fn new(
        w: &Weights,
        prefix: &str,
        cfg: &Dinov3Config,
        rope: Arc<Rope>,
    ) -> Result<Self, WeightError> {
        let c = cfg.hidden_size;
        let eps = cfg.layer_norm_eps;
        let a = format!("{prefix}.attention");
        let mut weight = Vec::with_capacity(3 * c * c);
        let mut bias = Vec::with_capacity(3 * c);
        for (name, has_bias) in [
            ("q_proj", cfg.query_bias),
            ("k_proj", cfg.key_bias),
            ("v_proj", cfg.value_bias),
        ] {
            weight.extend_from_slice(w.get(&format!("{a}.{name}.weight"), &[c, c])?);
            if has_bias {
                bias.extend_from_slice(w.get(&format!("{a}.{name}.bias"), &[c])?);
            } else {
                bias.extend(std::iter::repeat_n(0.0, c));
            }
        }
        let i = cfg.intermediate_size;
        let m = format!("{prefix}.mlp");
        let mlp = Mlp {
            gate: if cfg.use_gated_mlp {
                Some(linear_opt_bias(
                    w,
                    &format!("{m}.gate_proj"),
                    cfg.mlp_bias,
                    c,
                    i,
                )?)
            } else {
                None
            },
            up: linear_opt_bias(w, &format!("{m}.up_proj"), cfg.mlp_bias, c, i)?,
            down: linear_opt_bias(w, &format!("{m}.down_proj"), cfg.mlp_bias, i, c)?,
        };
        Ok(Self {
            norm1: LayerNorm::new(w, &format!("{prefix}.norm1"), c, eps)?,
            qkv: Linear::from_parts(weight, Some(bias), c, 3 * c),
            o_proj: linear_opt_bias(w, &format!("{a}.o_proj"), cfg.proj_bias, c, c)?,
            ls1: w
                .get(&format!("{prefix}.layer_scale1.lambda1"), &[c])?
                .to_vec(),
            norm2: LayerNorm::new(w, &format!("{prefix}.norm2"), c, eps)?,
            mlp,
            ls2: w
                .get(&format!("{prefix}.layer_scale2.lambda1"), &[c])?
                .to_vec(),
            heads: cfg.num_attention_heads,
            rope,
        })
    }
}

impl TokenLayer for Dinov3Layer {
    /// `x (n, C)`: prefix tokens (class, registers) then the RoPE grid's
    /// patches.
    fn forward(&self, x: &mut [f32], n: usize, par: Par) {
        let c = self.ls1.len();
        let dh = c / self.heads;
        let np = self.rope.len();
        assert!(n >= np && x.len() == n * c, "dinov3 layer: token shape");
        let mut timer = crate::backbone::StageTimer::start("    dinov3");
        let y = self.norm1.apply(x);
        timer.mark("ln1");
        // (n, 3C) [q | k | v]; RoPE on the patch rows of q and k
        let mut qkv = self.qkv.apply(&y, n, par);
        timer.mark("qkv");
        for (p, row) in qkv.chunks_exact_mut(3 * c).skip(n - np).enumerate() {
            for head in row[..2 * c].chunks_exact_mut(dh) {
                self.rope.rotate(head, p);
            }
        }
        timer.mark("rope");
        // (n, C) attention, heads concatenated
        let att = packed_self_attention(&qkv, n, self.heads, dh, par);
        timer.mark("attn");
        let o = self.o_proj.apply(&att, n, par);
        timer.mark("o_proj");
        add_residual_on(x, &o, Some(&self.ls1), self.ls1.len(), par);
        let y = self.norm2.apply(x);
        timer.mark("res+ln2");
        let hidden = self.mlp.up.d_out;
        // every element written by `up` (beta = 0)
        let mut h = Buf::<f32>::for_overwrite(n * hidden);
        match &self.mlp.gate {
            Some(gate) => {
                let g = gate.apply(&y, n, par);
                timer.mark("gate");
                self.mlp.up.forward(&y, n, &mut h, par);
                timer.mark("up");
                // silu(g) · u, vectorised, rows dealt out to the threads
                // (`TRACKON_NO_OPT=silu_par`: libm's `expf`, one thread)
                if opt_enabled("silu_par") {
                    let rows = chunk_size(par, n, 16, n);
                    for_each_rows_mut(par, &mut h, hidden, rows, |r0, hr, _| {
                        silu_mul(hr, &g[r0 * hidden..]);
                    });
                } else {
                    silu_mul_scalar(&mut h, &g);
                }
                timer.mark("silu*up");
            }
            None => {
                self.mlp.up.forward_act(&y, n, Act::Gelu, &mut h, par);
                timer.mark("up+gelu");
            }
        }
        let o = self.mlp.down.apply(&h, n, par);
        timer.mark("down");
        add_residual_on(x, &o, Some(&self.ls2), self.ls2.len(), par);
        timer.finish("res");
    }
}
