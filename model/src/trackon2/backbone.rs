//! Track-On2's frame encoder: the ViT-Adapter over DINOv3
//! (`model/vit_adapter/dinov3_adapter/dinov3_vit_adapter.py`) with its four
//! batch-normed outputs, and the `Backbone` projections + positional maps
//! (`model/backbone.py`). The SPM, injector, extractor, ConvFFN, `up` +
//! `norm1` head and patch convolution are v1's ([`crate::backbone`]); what
//! differs lives here: the ViT sees an upscaled frame, its layers are
//! DINOv3's ([`Dinov3Layer`]), class + register tokens ride along, and all
//! four adapter levels are projected.

use super::config::{DINOV3_PREFIX, TrackOn2Config};
use super::dinov3::{Dinov3Layer, Rope};
use crate::backbone::adapter::{AdapterGeometry, AdapterState, InteractionBlock};
use crate::backbone::dims::{BackboneDims, Grid};
use crate::backbone::output::F1Head;
use crate::backbone::spm::{Spm, conv1x1_tokens};
use crate::backbone::vit::PatchEmbed;
use crate::backbone::{StageTimer, preprocess};
use crate::layers::linear::Linear;
use crate::weights::{WeightError, Weights};
use std::sync::Arc;
use trackon_kernels::Par;
use trackon_kernels::layout::transpose;
use trackon_kernels::norm::{BatchNorm, batch_norm_chw};
use trackon_kernels::resize::resize_bilinear;
use trackon_kernels::scratch::Buf;

const VIT_PREFIX: &str = "backbone.vit_encoder";

/// Inference BatchNorm parameters owned.
#[derive(Clone, Debug)]
pub struct BnParams {
    /// weight, bias, running_mean, running_var `(C)` each.
    pub p: [Vec<f32>; 4],
    /// eps.
    pub eps: f32,
}

impl BnParams {
    fn new(w: &Weights, prefix: &str, c: usize, eps: f32) -> Result<Self, WeightError> {
        let g = |k: &str| w.get(&format!("{prefix}.{k}"), &[c]).map(<[f32]>::to_vec);
        Ok(Self {
            p: [
                g("weight")?,
                g("bias")?,
                g("running_mean")?,
                g("running_var")?,
            ],
            eps,
        })
    }

    fn apply(&self, x: &mut [f32], c: usize) {
        let bn = BatchNorm {
            weight: &self.p[0],
            bias: &self.p[1],
            mean: &self.p[2],
            var: &self.p[3],
            eps: self.eps,
        };
        batch_norm_chw(x, c, &bn);
    }
}

/// The four projected levels `f4 (P, D)`, `f8 (P/4, D)`, `f16 (P/16, D)`,
/// `f32 (P/64, D)`, token-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Levels {
    /// The levels, finest first.
    pub f: [Buf<f32>; 4],
    /// Their grids.
    pub grids: [Grid; 4],
}

/// The ViT-Adapter's four outputs `(C, h, w)` (strides 4, 8, 16, 32).
pub type AdapterMaps = [Buf<f32>; 4];

/// The Track-On2 frame encoder with its weights.
#[derive(Clone, Debug)]
pub struct Backbone2 {
    /// Adapter sizes in v1's terms (the SPM, injector, extractor read them).
    pub dims: BackboneDims,
    /// ViT patch grid of the upscaled frame.
    pub vit_grid: Grid,
    /// Spatial prior module.
    pub spm: Spm,
    /// `(3, C)` level embeddings.
    pub level_embed: Vec<f32>,
    /// DINOv3 patch embedding (bilinear resize to the ViT size first).
    pub patch_embed: PatchEmbed,
    /// `(1 + R, C)` class token then register tokens.
    pub prefix_tokens: Vec<f32>,
    /// RoPE tables of the ViT grid.
    pub rope: Arc<Rope>,
    /// Interaction blocks with their DINOv3 layers.
    pub interactions: Vec<InteractionBlock<Dinov3Layer>>,
    /// Reference points and levels.
    pub geometry: AdapterGeometry,
    /// `up(c2) + c1` then `norm1`.
    pub f1_head: F1Head,
    /// `norm2..norm4` on c2, c3, c4.
    pub norms: [BnParams; 3],
    /// `projections.{0..3}.0`: `C → D`.
    pub projections: [Linear; 4],
    /// Positional maps per level, token-major `(P_l, D)`.
    pub pos: [Vec<f32>; 4],
    /// Feature grids of the four levels.
    pub grids: [Grid; 4],
}

impl Backbone2 {
    /// Loads `backbone.*` (the DINOv3 weights under
    /// `backbone.vit_encoder.dinov3.*`).
    pub fn new(w: &Weights, cfg: &TrackOn2Config) -> Result<Self, WeightError> {
        let c = cfg.adapter_dim;
        let vcfg = &cfg.dinov3;
        let (vh, vw) = cfg.vit_input_hw();
        let p = vcfg.patch_size;
        let vit_grid = Grid {
            h: vh / p,
            w: vw / p,
        };
        let dims = BackboneDims {
            input_hw: cfg.input_size,
            embed_dim: c,
            depth: vcfg.num_hidden_layers,
            num_heads: vcfg.num_attention_heads,
            mlp_ratio: 4,
            patch: p,
            pos_grid: 1,
            conv_inplane: cfg.conv_inplane,
            deform_heads: cfg.deform_heads,
            n_points: 4,
            cffn_ratio: 0.25,
            deform_ratio: 1.0,
            interaction_indexes: cfg.interaction_indexes.clone(),
            extra_extractors: 2,
            vit_ln_eps: vcfg.layer_norm_eps,
            adapter_ln_eps: 1e-6,
            bn_eps: 1e-5,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            d: cfg.d,
            stride: 4,
        };
        if cfg.deform_heads == 0 || !c.is_multiple_of(cfg.deform_heads) {
            return Err(WeightError::Other(format!(
                "adapter width {c} not divisible by {} deformable heads",
                cfg.deform_heads
            )));
        }
        let rope = Arc::new(Rope::new(
            vit_grid,
            c / vcfg.num_attention_heads,
            vcfg.rope_theta,
        ));
        let last = cfg.interaction_indexes.len() - 1;
        let interactions = (0..cfg.interaction_indexes.len())
            .map(|i| {
                let (a, b) = cfg.layer_range(i);
                let layers = (a..b)
                    .map(|l| {
                        Dinov3Layer::new(
                            w,
                            &format!("{DINOV3_PREFIX}.layer.{l}"),
                            vcfg,
                            rope.clone(),
                        )
                    })
                    .collect::<Result<_, _>>()?;
                let extra = if i == last { 2 } else { 0 };
                InteractionBlock::with_blocks(
                    w,
                    &format!("{VIT_PREFIX}.interactions.{i}"),
                    layers,
                    extra,
                    &dims,
                )
            })
            .collect::<Result<_, _>>()?;
        let e = format!("{DINOV3_PREFIX}.embeddings");
        let r = vcfg.num_register_tokens;
        let mut prefix_tokens = w.get(&format!("{e}.cls_token"), &[1, 1, c])?.to_vec();
        prefix_tokens.extend_from_slice(w.get(&format!("{e}.register_tokens"), &[1, r, c])?);
        let (h, wd) = cfg.input_size;
        let grids = [4, 8, 16, 32].map(|s| Grid {
            h: h / s,
            w: wd / s,
        });
        let pe = w.get(
            "backbone.pos_embedding",
            &[1, cfg.d, grids[0].h, grids[0].w],
        )?;
        let pos = std::array::from_fn(|l| {
            let g = grids[l];
            // Bilinear downscale by 2^-l (scale_factor; the grids divide
            // exactly, so it equals the size-based mapping), `model/backbone.py`.
            let mut m = Buf::<f32>::zeros(cfg.d * g.len());
            resize_bilinear(pe, cfg.d, grids[0].h, grids[0].w, g.h, g.w, false, &mut m);
            transpose(&m, cfg.d, g.len(), Par::Seq).into_vec()
        });
        let projections =
            [0, 1, 2, 3].map(|i| Linear::new(w, &format!("backbone.projections.{i}.0"), c, cfg.d));
        let [p0, p1, p2, p3] = projections;
        Ok(Self {
            spm: Spm::new(w, &format!("{VIT_PREFIX}.spm"), &dims)?,
            level_embed: w
                .get(&format!("{VIT_PREFIX}.level_embed"), &[3, c])?
                .to_vec(),
            patch_embed: PatchEmbed::from_conv(
                w,
                &format!("{e}.patch_embeddings"),
                c,
                p,
                vit_grid,
                cfg.input_size,
            )?,
            prefix_tokens,
            rope,
            interactions,
            geometry: AdapterGeometry::with_vit_grid(&dims, vit_grid),
            f1_head: F1Head::new(w, VIT_PREFIX, &dims)?,
            norms: [
                BnParams::new(w, &format!("{VIT_PREFIX}.norm2"), c, 1e-5)?,
                BnParams::new(w, &format!("{VIT_PREFIX}.norm3"), c, 1e-5)?,
                BnParams::new(w, &format!("{VIT_PREFIX}.norm4"), c, 1e-5)?,
            ],
            projections: [p0?, p1?, p2?, p3?],
            pos,
            grids,
            vit_grid,
            dims,
        })
    }

    /// Raw RGB `(hraw, wraw, 3)` → `/255`, bilinear to the input size,
    /// ImageNet normalisation: `(3, H, W)`.
    pub fn preprocess(&self, raw: &[u8], hraw: usize, wraw: usize) -> Buf<f32> {
        let d = &self.dims;
        preprocess::preprocess(raw, hraw, wraw, d.input_hw, &d.mean, &d.std)
    }

    /// `embeddings (1 + R + P_vit, C)`: class, registers, patches of the
    /// upscaled frame.
    pub fn embeddings(&self, frame: &[f32], par: Par) -> Buf<f32> {
        let patches = self.patch_embed.forward(frame, par);
        let mut e = Buf::with_capacity(self.prefix_tokens.len() + patches.len());
        e.extend_from_slice(&self.prefix_tokens);
        e.extend_from_slice(&patches);
        e
    }

    /// The adapter state entering interaction 0.
    pub fn initial_state(&self, frame: &[f32], spm_c: [&[f32]; 3], par: Par) -> AdapterState {
        let c = self.dims.embed_dim;
        let e = self.embeddings(frame, par);
        let np = self.prefix_tokens.len();
        let mut tokens = Buf::with_capacity(self.dims.n_c() * c);
        for (level, le) in spm_c.into_iter().zip(self.level_embed.chunks_exact(c)) {
            for row in level.chunks_exact(c) {
                tokens.extend(row.iter().zip(le).map(|(a, b)| a + b));
            }
        }
        AdapterState {
            x: Buf::from_slice(&e[np..]),
            c: tokens,
            cls: Buf::from_slice(&e[..np]),
        }
    }

    /// Normalised frame `(3, H, W)` → the adapter's four maps, calling
    /// `each(i, state)` after interaction block `i` (tests record them).
    pub fn adapter_with(
        &self,
        frame: &[f32],
        par: Par,
        mut each: impl FnMut(usize, &AdapterState),
    ) -> AdapterMaps {
        let mut timer = StageTimer::start("backbone2");
        let (h, w) = self.dims.input_hw;
        let spm = self.spm.forward(frame, h, w, par);
        timer.mark("spm");
        let mut s = self.initial_state(frame, [&spm.c2, &spm.c3, &spm.c4], par);
        timer.mark("embeddings");
        for (i, block) in self.interactions.iter().enumerate() {
            block.forward(&mut s, &self.geometry, par);
            each(i, &s);
        }
        timer.mark("interactions");
        let maps = self.adapter_maps(&s.c, &spm.c1, par);
        timer.finish("maps");
        maps
    }

    /// Final adapter tokens `c (Nc, C)` and SPM `c1 (C, H/4, W/4)` →
    /// `f1 = BN1(up(c2) + c1)`, `f2..f4 = BN(c2..c4)` `(C, h, w)`.
    pub fn adapter_maps(&self, c: &[f32], c1: &[f32], par: Par) -> AdapterMaps {
        let cd = self.dims.embed_dim;
        let f1 = self.f1_head.forward(c, c1, par);
        let mut start = 0;
        let rest: [Buf<f32>; 3] = std::array::from_fn(|l| {
            let g = self.grids[l + 1];
            let mut m = transpose(&c[start * cd..(start + g.len()) * cd], g.len(), cd, par);
            start += g.len();
            self.norms[l].apply(&mut m, cd);
            m
        });
        let [f2, f3, f4] = rest;
        [f1, f2, f3, f4]
    }

    /// Adapter maps → the projected levels `f4..f32 (P_l, D)` (+ positional
    /// maps).
    pub fn project(&self, maps: &AdapterMaps, par: Par) -> Levels {
        let f = std::array::from_fn(|l| {
            let mut t = conv1x1_tokens(&self.projections[l], &maps[l], self.grids[l].len(), par);
            for (a, b) in t.iter_mut().zip(&self.pos[l]) {
                *a += b;
            }
            t
        });
        Levels {
            f,
            grids: self.grids,
        }
    }

    /// Normalised frame → projected levels; the adapter maps (≈ 25 MB at
    /// the released size) are freed on return, before the caller's FPN.
    pub fn encode_frame(&self, frame: &[f32], par: Par) -> Levels {
        let maps = self.adapter_with(frame, par, |_, _| {});
        self.project(&maps, par)
    }
}
