//! The frame encoder: preprocessing, the ViT-Adapter over a DINOv2 ViT, the
//! stride-4 adapter output `f1`, and its projection to the tracker tokens
//! `f_t (P, D)`.
//!
//! Stages (each a method, so the parity tests can check one at a time):
//! [`Backbone::preprocess`] → [`Backbone::spm`] + [`Backbone::adapter_tokens`]
//! and [`Backbone::vit_tokens`] → [`Backbone::interaction`] per block →
//! [`Backbone::f1`] → [`Backbone::project`].

pub mod adapter;
pub mod conv_ffn;
pub mod dims;
pub mod output;
pub mod pos_embed;
pub mod preprocess;
pub(crate) mod profile;
pub mod spm;
pub mod vit;

pub use adapter::AdapterState;
pub use dims::{BackboneDims, Grid};
pub use spm::SpmOut;

use crate::layers::parallel::opt_enabled;
use crate::weights::{WeightError, Weights};
use adapter::{AdapterGeometry, InteractionBlock};
use output::{F1Head, TokenProjection};
use pos_embed::PosEmbed;
pub(crate) use profile::StageTimer;
use spm::Spm;
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;
use vit::PatchEmbed;

/// Checkpoint prefix of the backbone (`token_projection`,
/// `frame_pos_embedding`).
const PREFIX: &str = "backbone";
/// Checkpoint prefix of the ViT-Adapter.
const VIT_PREFIX: &str = "backbone.vit_encoder";

/// The whole frame encoder with its weights.
#[derive(Clone, Debug)]
pub struct Backbone {
    /// Sizes.
    pub dims: BackboneDims,
    /// Spatial prior module.
    pub spm: Spm,
    /// `(3, C)` level embeddings added to c2, c3, c4.
    pub level_embed: Vec<f32>,
    /// ViT patch embedding.
    pub patch_embed: PatchEmbed,
    /// Resized position embedding and the initial class token.
    pub pos_embed: PosEmbed,
    /// The interaction blocks (they own the ViT blocks).
    pub interactions: Vec<InteractionBlock>,
    /// Reference points and levels of the injectors / extractors.
    pub geometry: AdapterGeometry,
    /// `f1` head.
    pub f1_head: F1Head,
    /// `token_projection` + `frame_pos_embedding`.
    pub projection: TokenProjection,
}

impl Backbone {
    /// Loads every backbone tensor (`backbone.*`) with shape checks.
    pub fn new(w: &Weights, dims: &BackboneDims) -> Result<Self, WeightError> {
        dims.validate()?;
        let c = dims.embed_dim;
        let last = dims.interaction_indexes.len() - 1;
        let interactions = dims
            .interaction_indexes
            .iter()
            .enumerate()
            .map(|(i, &range)| {
                let extra = if i == last { dims.extra_extractors } else { 0 };
                let prefix = format!("{VIT_PREFIX}.interactions.{i}");
                InteractionBlock::new(w, &prefix, VIT_PREFIX, range, extra, dims)
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            dims: dims.clone(),
            spm: Spm::new(w, &format!("{VIT_PREFIX}.spm"), dims)?,
            level_embed: w
                .get(&format!("{VIT_PREFIX}.level_embed"), &[3, c])?
                .to_vec(),
            patch_embed: PatchEmbed::new(w, &format!("{VIT_PREFIX}.patch_embed"), dims)?,
            pos_embed: PosEmbed::new(w, VIT_PREFIX, dims, dims.vit_grid())?,
            interactions,
            geometry: AdapterGeometry::new(dims),
            f1_head: F1Head::new(w, VIT_PREFIX, dims)?,
            projection: TokenProjection::new(w, PREFIX, dims)?,
        })
    }

    /// Raw RGB frame `(hraw, wraw, 3)` → `f_t (P, D)`.
    ///
    /// # Panics
    /// If `raw.len() != hraw·wraw·3`.
    pub fn encode(&self, raw: &[u8], hraw: usize, wraw: usize, par: Par) -> Buf<f32> {
        let frame = self.preprocess(raw, hraw, wraw);
        self.encode_frame(&frame, par)
    }

    /// Normalised frame `(3, Hin, Win)` → `f_t (P, D)`.
    pub fn encode_frame(&self, frame: &[f32], par: Par) -> Buf<f32> {
        let mut timer = StageTimer::start("encode");
        let f1 = self.adapter(frame, par);
        timer.mark("adapter");
        let f_t = self.project(&f1, par);
        timer.finish("projection");
        f_t
    }

    /// Normalised frame `(3, Hin, Win)` → `f1 (C, Hin/4, Win/4)`: every
    /// [`Backbone::interaction`], the last with its extractors on the c2
    /// tokens alone ([`InteractionBlock::forward_levels`]), then
    /// [`Backbone::f1`].
    pub fn adapter(&self, frame: &[f32], par: Par) -> Buf<f32> {
        let mut timer = StageTimer::start("backbone");
        let spm = self.spm(frame, par);
        timer.mark("spm");
        let mut s = AdapterState {
            x: self.vit_tokens(frame, par),
            c: self.adapter_tokens(&spm),
            cls: Buf::from_slice(self.cls_in()),
        };
        timer.mark("patch embed");
        // f1 reads only the c2 tokens of the last block's output, so that
        // block's extractors update only those (the same bits;
        // `TRACKON_NO_OPT=final_c2` updates c3 and c4 as well)
        let last = self.interactions.len().saturating_sub(1);
        for (i, block) in self.interactions.iter().enumerate() {
            let levels = if i == last && opt_enabled("final_c2") {
                1
            } else {
                self.geometry.c_grids.len()
            };
            block.forward_levels(&mut s, &self.geometry, levels, par);
        }
        timer.mark("interactions");
        let f1 = self.f1(&s.c, &spm.c1, par);
        timer.finish("f1");
        f1
    }

    /// Raw RGB `(hraw, wraw, 3)` → normalised `(3, Hin, Win)`.
    pub fn preprocess(&self, raw: &[u8], hraw: usize, wraw: usize) -> Buf<f32> {
        let d = &self.dims;
        preprocess::preprocess(raw, hraw, wraw, d.input_hw, &d.mean, &d.std)
    }

    /// Spatial prior module on the normalised frame `(3, Hin, Win)`.
    pub fn spm(&self, frame: &[f32], par: Par) -> SpmOut {
        let (h, w) = self.dims.input_hw;
        self.spm.forward(frame, h, w, par)
    }

    /// Adapter tokens `c (Nc, C)` = `[c2 + le0, c3 + le1, c4 + le2]`.
    pub fn adapter_tokens(&self, spm: &SpmOut) -> Buf<f32> {
        let c = self.dims.embed_dim;
        let mut out = Buf::with_capacity(self.dims.n_c() * c);
        for (level, le) in [&spm.c2, &spm.c3, &spm.c4]
            .into_iter()
            .zip(self.level_embed.chunks_exact(c))
        {
            for row in level.chunks_exact(c) {
                out.extend(row.iter().zip(le).map(|(a, b)| a + b));
            }
        }
        out
    }

    /// ViT patch embedding `(Hv·Wv, C)` of the normalised frame.
    pub fn patch_embed(&self, frame: &[f32], par: Par) -> Buf<f32> {
        self.patch_embed.forward(frame, par)
    }

    /// ViT tokens entering interaction 0: patch embedding + resized position
    /// embedding, `(Hv·Wv, C)`.
    pub fn vit_tokens(&self, frame: &[f32], par: Par) -> Buf<f32> {
        let mut x = self.patch_embed(frame, par);
        for (a, b) in x.iter_mut().zip(&self.pos_embed.grid) {
            *a += b;
        }
        x
    }

    /// The class token entering interaction 0, `cls_token + pos_embed[0]`
    /// `(C)`.
    pub fn cls_in(&self) -> &[f32] {
        &self.pos_embed.cls
    }

    /// Runs interaction block `i` on the adapter state in place.
    pub fn interaction(&self, i: usize, state: &mut AdapterState, par: Par) {
        self.interactions[i].forward(state, &self.geometry, par);
    }

    /// `f1 (C, H/4, W/4)` from the final adapter tokens `c (Nc, C)` and the
    /// SPM's `c1 (C, H/4, W/4)`.
    pub fn f1(&self, c: &[f32], c1: &[f32], par: Par) -> Buf<f32> {
        self.f1_head.forward(c, c1, par)
    }

    /// `f1 (C, H', W')` → `f_t (P, D)`.
    pub fn project(&self, f1: &[f32], par: Par) -> Buf<f32> {
        self.projection.forward(f1, par)
    }
}
