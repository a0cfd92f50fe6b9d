//! Backbone families of the zero-shot method and their `--backbone` names.
//!
//! A family stands for a checkpoint layout and its numerics, never for a
//! size: depth, width and patch size always come from the checkpoint's
//! shapes (heads = width / 64). The size letter of a name is informative;
//! its patch size and the layout features are checked against the file.

use std::fmt;

/// A ViT family: what its timm model looks like.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// DINOv2 (LayerScale, class token in the position embedding; the giant
    /// has a packed SwiGLU MLP).
    Dinov2,
    /// DINOv2 with register tokens (`no_embed_class`).
    Dinov2Reg,
    /// DINO v1 (plain ViT).
    Dino,
    /// MAE (plain ViT, the same layout and numerics as DINO).
    Mae,
    /// OpenAI CLIP image tower (`norm_pre`, LayerNorm eps 1e-5, patch
    /// convolution without bias).
    Clip,
    /// DeiT-III (LayerScale, `no_embed_class`).
    Deit3,
}

impl Family {
    /// Name prefix on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Family::Dinov2 => "dinov2",
            Family::Dinov2Reg => "dinov2reg",
            Family::Dino => "dino",
            Family::Mae => "mae",
            Family::Clip => "clip",
            Family::Deit3 => "deit3",
        }
    }

    /// LayerNorm epsilon of the family's timm model.
    pub fn norm_eps(self) -> f32 {
        match self {
            Family::Clip => 1e-5,
            _ => 1e-6,
        }
    }

    /// The layout features a checkpoint of this family has (`swiglu` only
    /// for the DINOv2 giant: pass the size letter).
    pub fn features(self, size: char) -> Features {
        let base = Features {
            layer_scale: false,
            norm_pre: false,
            registers: false,
            no_embed_class: false,
            swiglu: false,
        };
        match self {
            Family::Dinov2 => Features {
                layer_scale: true,
                swiglu: size == 'g',
                ..base
            },
            Family::Dinov2Reg => Features {
                layer_scale: true,
                registers: true,
                no_embed_class: true,
                swiglu: size == 'g',
                ..base
            },
            Family::Dino | Family::Mae => base,
            Family::Clip => Features {
                norm_pre: true,
                ..base
            },
            Family::Deit3 => Features {
                layer_scale: true,
                no_embed_class: true,
                ..base
            },
        }
    }

    /// The family whose layout has exactly `f`, if any (DINO and MAE share
    /// theirs: DINO is said).
    pub fn from_features(f: &Features) -> Option<Family> {
        [
            (Family::Dinov2, 'g'),
            (Family::Dinov2, 's'),
            (Family::Dinov2Reg, 'g'),
            (Family::Dinov2Reg, 's'),
            (Family::Dino, 's'),
            (Family::Clip, 'b'),
            (Family::Deit3, 'b'),
        ]
        .into_iter()
        .find(|&(fam, size)| fam.features(size) == *f)
        .map(|(fam, _)| fam)
    }
}

impl fmt::Display for Family {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The layout features that tell the families apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Features {
    /// `blocks.*.ls1.gamma` / `ls2.gamma` (LayerScale).
    pub layer_scale: bool,
    /// `norm_pre` LayerNorm before the blocks.
    pub norm_pre: bool,
    /// Register tokens (`reg_token`, official `register_tokens`).
    pub registers: bool,
    /// The position embedding covers the patches only.
    pub no_embed_class: bool,
    /// Packed SwiGLU MLP (`fc1` twice as wide as `fc2`'s input).
    pub swiglu: bool,
}

impl Features {
    /// Every feature that differs between `self` (expected) and `found`,
    /// one phrase each (`"LayerScale: expected no, found yes"`).
    pub fn differences(&self, found: &Features) -> Vec<String> {
        let rows = [
            (
                "LayerScale (ls1/ls2.gamma)",
                self.layer_scale,
                found.layer_scale,
            ),
            ("norm_pre", self.norm_pre, found.norm_pre),
            ("register tokens", self.registers, found.registers),
            (
                "position embedding without the class token (no_embed_class)",
                self.no_embed_class,
                found.no_embed_class,
            ),
            ("SwiGLU MLP", self.swiglu, found.swiglu),
        ];
        let yn = |b: bool| if b { "yes" } else { "no" };
        rows.iter()
            .filter(|r| r.1 != r.2)
            .map(|r| format!("{}: expected {}, found {}", r.0, yn(r.1), yn(r.2)))
            .collect()
    }
}

/// A `--backbone` name: `dinov2_{s,b,l,g}_14`, `dinov2reg_{s,b,l,g}_14`,
/// `dino_{s,b}_{16,8}`, `mae_b_16`, `clip_b_16`, `deit3_b_16`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BackboneName {
    /// The family.
    pub family: Family,
    /// Size letter (`s`, `b`, `l`, `g`).
    pub size: char,
    /// Patch size.
    pub patch: usize,
}

/// Every name `--backbone` accepts besides `auto`.
pub const BACKBONE_NAMES: [&str; 15] = [
    "dinov2_s_14",
    "dinov2_b_14",
    "dinov2_l_14",
    "dinov2_g_14",
    "dinov2reg_s_14",
    "dinov2reg_b_14",
    "dinov2reg_l_14",
    "dinov2reg_g_14",
    "dino_s_16",
    "dino_b_16",
    "dino_s_8",
    "dino_b_8",
    "mae_b_16",
    "clip_b_16",
    "deit3_b_16",
];

impl BackboneName {
    /// Parses one of [`BACKBONE_NAMES`]; the error lists them.
    pub fn parse(s: &str) -> Result<Self, String> {
        let lower = s.trim().to_ascii_lowercase();
        if !BACKBONE_NAMES.contains(&lower.as_str()) {
            return Err(format!(
                "unknown backbone `{s}`: expected auto or one of {}",
                BACKBONE_NAMES.join(", ")
            ));
        }
        let mut parts = lower.split('_');
        let (fam, size, patch) = (parts.next(), parts.next(), parts.next());
        let family = match fam {
            Some("dinov2") => Family::Dinov2,
            Some("dinov2reg") => Family::Dinov2Reg,
            Some("dino") => Family::Dino,
            Some("mae") => Family::Mae,
            Some("clip") => Family::Clip,
            _ => Family::Deit3,
        };
        let size = size.and_then(|s| s.chars().next()).unwrap_or('s');
        let patch = patch.and_then(|p| p.parse().ok()).unwrap_or(16);
        Ok(Self {
            family,
            size,
            patch,
        })
    }

    /// The layout features this name expects.
    pub fn features(&self) -> Features {
        self.family.features(self.size)
    }
}

impl fmt::Display for BackboneName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}_{}_{}", self.family, self.size, self.patch)
    }
}

/// The size letter of a checkpoint width (`?` for widths no public model
/// of these families has).
pub fn size_letter(width: usize) -> char {
    match width {
        384 => 's',
        768 => 'b',
        1024 => 'l',
        1536 => 'g',
        _ => '?',
    }
}
