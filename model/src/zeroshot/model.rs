//! The frozen timm ViT of the zero-shot method, built for one token grid.

use super::family::BackboneName;
use super::layout::{VitSpec, convert_official_dinov2, infer_spec};
use super::pos_embed::resample_pos_embed;
use crate::backbone::Grid;
use crate::backbone::preprocess::preprocess;
use crate::backbone::vit::{BlockSpec, MlpKind, PatchEmbed, VitBlock};
use crate::layers::linear::Linear;
use crate::layers::norm::LayerNorm;
use crate::weights::Weights;
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// ImageNet mean, the reference's normalisation for every family.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Largest model input side (the CLI's frame limit per side).
pub const MAX_INPUT_SIDE: usize = 16_384;
/// Largest model input area in pixels (the CLI's frame limit).
pub const MAX_INPUT_PIXELS: usize = 1 << 26;

/// A weight error as the loader's message.
fn e<T>(r: Result<T, crate::weights::WeightError>) -> Result<T, String> {
    r.map_err(|e| e.to_string())
}

/// Intermediate tensors of one frame, for parity tests.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ZeroShotInternals {
    /// `(3, H_in, W_in)` resized and normalised frame.
    pub input: Vec<f32>,
    /// `(P, D)` patch embedding.
    pub patch_embed: Vec<f32>,
    /// `(prefix + P, D)` output of each block.
    pub blocks: Vec<Vec<f32>>,
}

/// A timm ViT with its position embedding resampled to the token grid.
#[derive(Clone, Debug)]
pub struct ZeroShotModel {
    /// The architecture.
    pub spec: VitSpec,
    /// Token grid `(Hf, Wf)`.
    pub grid: Grid,
    /// Patch embedding (input `(patch·Hf, patch·Wf)`).
    pub patch_embed: PatchEmbed,
    /// `(1 + R, D)` class token then registers (as many as the model has).
    pub prefix_tokens: Vec<f32>,
    /// `(pos_prefix + Hf·Wf, D)` position embedding after the load-time
    /// resample (timm's `checkpoint_filter_fn`).
    pub pos_embed: Vec<f32>,
    /// `norm_pre` (CLIP).
    pub norm_pre: Option<LayerNorm>,
    /// The blocks.
    pub blocks: Vec<VitBlock>,
    /// Final `norm` (absent for `fc_norm` models).
    pub norm: Option<LayerNorm>,
}

impl ZeroShotModel {
    /// Builds the model from a checkpoint's tensors (timm or official
    /// DINOv2 layout; converted in place) for a `(Hf, Wf)` token grid.
    /// `backbone`: `None` infers the family from the keys. Every tensor is
    /// checked before anything is computed.
    pub fn new(
        w: &mut Weights,
        backbone: Option<BackboneName>,
        (hf, wf): (usize, usize),
    ) -> Result<Self, String> {
        convert_official_dinov2(w)?;
        let spec = infer_spec(w, backbone)?;
        if hf == 0 || wf == 0 {
            return Err(format!("feature size {wf}x{hf}: both sides must be ≥ 1"));
        }
        let (hin, win) = (hf.saturating_mul(spec.patch), wf.saturating_mul(spec.patch));
        if hin > MAX_INPUT_SIDE
            || win > MAX_INPUT_SIDE
            || hin.saturating_mul(win) > MAX_INPUT_PIXELS
        {
            return Err(format!(
                "feature size {wf}x{hf} needs a {win}x{hin} input (patch {}), over the frame \
                 limits ({MAX_INPUT_SIDE} pixels per side, {MAX_INPUT_PIXELS} pixels)",
                spec.patch
            ));
        }
        let d = spec.width;
        let grid = Grid { h: hf, w: wf };
        let p = spec.patch;
        let weight = e(w.get("patch_embed.proj.weight", &[d, 3, p, p]))?.to_vec();
        let bias = if spec.patch_bias {
            Some(e(w.get("patch_embed.proj.bias", &[d]))?.to_vec())
        } else {
            None
        };
        let patch_embed = PatchEmbed {
            proj: Linear::from_parts(weight, bias, 3 * p * p, d),
            patch: p,
            grid,
            input_hw: (hin, win),
        };
        let mut prefix_tokens = Vec::new();
        if spec.class_token {
            prefix_tokens.extend_from_slice(e(w.get("cls_token", &[1, 1, d]))?);
        }
        if spec.reg_tokens > 0 {
            prefix_tokens.extend_from_slice(e(w.get("reg_token", &[1, spec.reg_tokens, d]))?);
        }
        let g = spec.pos_grid;
        let pos = e(w.get("pos_embed", &[1, spec.pos_prefix() + g * g, d]))?;
        let pos_embed = resample_pos_embed(pos, spec.pos_prefix(), g, d, (hf, wf));
        let norm_pre = if spec.features.norm_pre {
            Some(e(LayerNorm::new(w, "norm_pre", d, spec.eps))?)
        } else {
            None
        };
        let block = BlockSpec {
            dim: d,
            hidden: spec.hidden,
            heads: spec.heads,
            eps: spec.eps,
            layer_scale: spec.features.layer_scale,
            mlp: if spec.features.swiglu {
                MlpKind::SwiGlu
            } else {
                MlpKind::Gelu
            },
        };
        let blocks = (0..spec.depth)
            .map(|i| e(VitBlock::load(w, &format!("blocks.{i}"), &block)))
            .collect::<Result<Vec<_>, _>>()?;
        let norm = if spec.final_norm {
            Some(e(LayerNorm::new(w, "norm", d, spec.eps))?)
        } else {
            None
        };
        Ok(Self {
            spec,
            grid,
            patch_embed,
            prefix_tokens,
            pos_embed,
            norm_pre,
            blocks,
            norm,
        })
    }

    /// Token width `D`.
    pub fn dim(&self) -> usize {
        self.spec.width
    }

    /// Model input size `(H_in, W_in) = patch · (Hf, Wf)`.
    pub fn input_hw(&self) -> (usize, usize) {
        self.patch_embed.input_hw
    }

    /// Raw RGB `(h, w, 3)` frame → `(Hf·Wf, D)` final tokens (prefix
    /// tokens dropped, row-major). `internals` collects the intermediate
    /// tensors when given.
    pub fn encode(
        &self,
        rgb: &[u8],
        h: usize,
        w: usize,
        par: Par,
        mut internals: Option<&mut ZeroShotInternals>,
    ) -> Buf<f32> {
        let d = self.dim();
        // (3, H_in, W_in)
        let x = preprocess(rgb, h, w, self.input_hw(), &MEAN, &STD);
        // (P, D)
        let mut patches = self.patch_embed.forward(&x, par);
        if let Some(i) = internals.as_deref_mut() {
            i.input = x.to_vec();
            i.patch_embed = patches.to_vec();
        }
        let p = self.grid.len();
        let n_prefix = self.spec.num_prefix();
        let n = n_prefix + p;
        // (prefix + P, D) tokens after `_pos_embed`
        let mut tokens = Buf::<f32>::zeros(n * d);
        if self.spec.features.no_embed_class {
            for (t, pe) in patches.iter_mut().zip(&self.pos_embed) {
                *t += pe;
            }
            tokens[..n_prefix * d].copy_from_slice(&self.prefix_tokens);
            tokens[n_prefix * d..].copy_from_slice(&patches);
        } else {
            tokens[..n_prefix * d].copy_from_slice(&self.prefix_tokens);
            tokens[n_prefix * d..].copy_from_slice(&patches);
            for (t, pe) in tokens.iter_mut().zip(&self.pos_embed) {
                *t += pe;
            }
        }
        if let Some(norm) = &self.norm_pre {
            norm.forward_inplace(&mut tokens);
        }
        for b in &self.blocks {
            b.forward(&mut tokens, n, par);
            if let Some(i) = internals.as_deref_mut() {
                i.blocks.push(tokens.to_vec());
            }
        }
        // (P, D) patch tokens
        let mut out = Buf::from_slice(&tokens[n_prefix * d..]);
        if let Some(norm) = &self.norm {
            norm.forward_inplace(&mut out);
        }
        out
    }

    /// Upper-bound bytes of one frame's working set per query (its feature
    /// and cost row), for the CLI's memory check.
    pub fn bytes_per_query(&self) -> u64 {
        ((self.dim() + self.grid.len() + 16) * 4) as u64
    }
}
