//! Zero-shot point tracking with a frozen foundation-model ViT (the
//! thesis's chapter 3, `fomo_point_tracking`'s `zero_shot.py`): the query's
//! feature is sampled (bilinear, border padding) from its start frame's
//! final tokens; on every later frame the prediction is the centre of the
//! patch with the highest cosine similarity (first argmax). The method has
//! no visibility: every point is reported visible.
//!
//! Backbones: any timm `VisionTransformer` checkpoint of the DINOv2 (with
//! and without registers, SwiGLU giant), DINO, MAE, CLIP and DeiT-III
//! families, in timm's key layout or the official DINOv2 one. SAM
//! (windowed ViT) and Stable Diffusion (U-Net) are out of scope.
//!
//! Numerics (timm 1.0.12): the frame `/255`, bilinear resize to
//! `patch·(Hf, Wf)`, ImageNet normalisation; the position embedding
//! resampled once at load with torch's antialiased bicubic (a = −0.5);
//! `_pos_embed`, `norm_pre`, the pre-norm blocks (LayerScale, erf GELU or
//! SwiGLU MLP), the final norm; `F.normalize` with eps 1e-12.

pub mod family;
pub mod layout;
pub mod model;
pub mod pos_embed;
pub mod random;
pub mod tracker;

pub use family::{BACKBONE_NAMES, BackboneName, Family};
pub use layout::VitSpec;
pub use model::{ZeroShotInternals, ZeroShotModel};
pub use tracker::{ZeroShotFrame, ZeroShotTracker};

/// Default token grid `(Hf, Wf)`: the chapter's 32 × 32.
pub const DEFAULT_FEATURE_SIZE: (usize, usize) = (32, 32);
