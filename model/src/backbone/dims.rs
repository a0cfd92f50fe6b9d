//! Every size and constant of the backbone, and the grids derived from them.

use crate::weights::WeightError;

/// Sizes of the ViT-Adapter backbone and its projection to the tracker width.
///
/// Nothing in the backbone is hard-coded: the official model is
/// [`BackboneDims::official`]; other cases (the tiny golden model) come from
/// [`BackboneDims::from_config_json`] or are built field by field.
#[derive(Clone, Debug, PartialEq)]
pub struct BackboneDims {
    /// Model input `(Hin, Win)`; both must be multiples of 32.
    pub input_hw: (usize, usize),
    /// ViT width `C` (also the adapter width).
    pub embed_dim: usize,
    /// Number of ViT blocks.
    pub depth: usize,
    /// ViT attention heads.
    pub num_heads: usize,
    /// MLP hidden width = `mlp_ratio · C`.
    pub mlp_ratio: usize,
    /// ViT patch size (14).
    pub patch: usize,
    /// Side of the stored square position-embedding grid (37 for 518 / 14).
    pub pos_grid: usize,
    /// SPM base width (64 official).
    pub conv_inplane: usize,
    /// MSDA heads of the injectors / extractors.
    pub deform_heads: usize,
    /// MSDA sampling points per head and level.
    pub n_points: usize,
    /// ConvFFN hidden width = `cffn_ratio · C`.
    pub cffn_ratio: f32,
    /// MSDA value width ratio (only 1.0 is supported).
    pub deform_ratio: f32,
    /// Inclusive ViT block ranges `[first, last]` per interaction block.
    pub interaction_indexes: Vec<[usize; 2]>,
    /// Extra extractors applied after the last interaction block.
    pub extra_extractors: usize,
    /// ViT LayerNorm epsilon.
    pub vit_ln_eps: f32,
    /// Adapter (injector / extractor) LayerNorm epsilon.
    pub adapter_ln_eps: f32,
    /// BatchNorm epsilon (SPM and output norms).
    pub bn_eps: f32,
    /// Per-channel RGB normalisation mean.
    pub mean: [f32; 3],
    /// Per-channel RGB normalisation standard deviation.
    pub std: [f32; 3],
    /// Tracker width `D` (output of `token_projection`).
    pub d: usize,
    /// Output stride of `f_t` (only 4 is supported: f1).
    pub stride: usize,
}

/// A `(h, w)` token grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    /// Rows.
    pub h: usize,
    /// Columns.
    pub w: usize,
}

impl Grid {
    /// Number of cells `h·w`.
    pub fn len(&self) -> usize {
        self.h * self.w
    }

    /// True for an empty grid.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl BackboneDims {
    /// The official Track-On v1 backbone: DINOv2 ViT-S/14 (384 wide, 12
    /// deep, 6 heads), adapter conv_inplane 64, input 384x512, D = 256.
    pub fn official() -> Self {
        Self {
            input_hw: (384, 512),
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_ratio: 4,
            patch: 14,
            pos_grid: 37,
            conv_inplane: 64,
            deform_heads: 6,
            n_points: 4,
            cffn_ratio: 0.25,
            deform_ratio: 1.0,
            interaction_indexes: vec![[0, 2], [3, 5], [6, 8], [9, 11]],
            extra_extractors: 2,
            vit_ln_eps: 1e-6,
            adapter_ln_eps: 1e-6,
            bn_eps: 1e-5,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
            d: 256,
            stride: 4,
        }
    }

    /// Reads the sizes from a golden-case `config.json` (sections `args`
    /// and `backbone`, as written by the reference dump script).
    pub fn from_config_json(text: &str) -> Result<Self, WeightError> {
        let bad =
            |what: &str| WeightError::Other(format!("config.json: missing or invalid `{what}`"));
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| WeightError::Other(format!("config.json: {e}")))?;
        let num = |path: &[&str]| -> Result<f64, WeightError> {
            let mut cur = &v;
            for p in path {
                cur = cur.get(p).ok_or_else(|| bad(&path.join(".")))?;
            }
            cur.as_f64().ok_or_else(|| bad(&path.join(".")))
        };
        let uint = |path: &[&str]| -> Result<usize, WeightError> {
            let x = num(path)?;
            if x < 0.0 || x.fract() != 0.0 {
                return Err(bad(&path.join(".")));
            }
            Ok(x as usize)
        };
        let arr = |path: &[&str]| -> Result<Vec<f64>, WeightError> {
            let mut cur = &v;
            for p in path {
                cur = cur.get(p).ok_or_else(|| bad(&path.join(".")))?;
            }
            let a = cur.as_array().ok_or_else(|| bad(&path.join(".")))?;
            a.iter()
                .map(|x| x.as_f64().ok_or_else(|| bad(&path.join("."))))
                .collect()
        };
        let three = |path: &[&str]| -> Result<[f32; 3], WeightError> {
            let a = arr(path)?;
            if a.len() != 3 {
                return Err(bad(&path.join(".")));
            }
            Ok([a[0] as f32, a[1] as f32, a[2] as f32])
        };
        let input = arr(&["args", "input_size"])?;
        if input.len() != 2 {
            return Err(bad("args.input_size"));
        }
        let ranges = v
            .pointer("/backbone/adapter/interaction_indexes")
            .and_then(|r| r.as_array())
            .ok_or_else(|| bad("backbone.adapter.interaction_indexes"))?
            .iter()
            .map(|r| {
                let pair = r.as_array().filter(|p| p.len() == 2);
                match pair.map(|p| (p[0].as_u64(), p[1].as_u64())) {
                    Some((Some(a), Some(b))) => Ok([a as usize, b as usize]),
                    _ => Err(bad("backbone.adapter.interaction_indexes")),
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        let pos = arr(&["backbone", "vit", "pos_embed_grid"])?;
        if pos.len() != 2 || pos[0] != pos[1] {
            return Err(bad("backbone.vit.pos_embed_grid"));
        }
        let extra = if v
            .pointer("/backbone/adapter/use_extra_extractor")
            .and_then(|b| b.as_bool())
            .unwrap_or(true)
        {
            uint(&["backbone", "adapter", "extra_extractors_on_last_block"])?
        } else {
            0
        };
        let dims = Self {
            input_hw: (input[0] as usize, input[1] as usize),
            embed_dim: uint(&["backbone", "vit", "embed_dim"])?,
            depth: uint(&["backbone", "vit", "depth"])?,
            num_heads: uint(&["backbone", "vit", "num_heads"])?,
            mlp_ratio: uint(&["backbone", "vit", "mlp_ratio"])?,
            patch: uint(&["backbone", "vit", "patch_size"])?,
            pos_grid: pos[0] as usize,
            conv_inplane: uint(&["backbone", "adapter", "conv_inplane"])?,
            deform_heads: uint(&["backbone", "adapter", "deform_num_heads"])?,
            n_points: uint(&["backbone", "adapter", "n_points"])?,
            cffn_ratio: num(&["backbone", "adapter", "cffn_ratio"])? as f32,
            deform_ratio: num(&["backbone", "adapter", "deform_ratio"])? as f32,
            interaction_indexes: ranges,
            extra_extractors: extra,
            vit_ln_eps: num(&["backbone", "vit", "layer_norm_eps"])? as f32,
            adapter_ln_eps: num(&["backbone", "adapter", "layer_norm_eps"])? as f32,
            bn_eps: num(&["backbone", "adapter", "batch_norm_eps"])? as f32,
            mean: three(&["backbone", "normalization", "mean"])?,
            std: three(&["backbone", "normalization", "std"])?,
            d: uint(&["args", "transformer_embedding_dim"])?,
            stride: uint(&["args", "stride"])?,
        };
        dims.validate()?;
        Ok(dims)
    }

    /// Checks that the sizes describe a model this implementation runs.
    pub fn validate(&self) -> Result<(), WeightError> {
        let err = |m: String| Err(WeightError::Other(format!("backbone dims: {m}")));
        let (h, w) = self.input_hw;
        if h == 0 || w == 0 || !h.is_multiple_of(32) || !w.is_multiple_of(32) {
            return err(format!("input {h}x{w} must be non-empty multiples of 32"));
        }
        if self.patch == 0 || h < self.patch || w < self.patch {
            return err(format!("input {h}x{w} smaller than patch {}", self.patch));
        }
        if self.embed_dim == 0
            || self.num_heads == 0
            || !self.embed_dim.is_multiple_of(self.num_heads)
        {
            return err(format!(
                "width {} not divisible by {} heads",
                self.embed_dim, self.num_heads
            ));
        }
        if self.deform_heads == 0 || !self.embed_dim.is_multiple_of(self.deform_heads) {
            return err(format!(
                "width {} not divisible by {} deformable heads",
                self.embed_dim, self.deform_heads
            ));
        }
        if self.deform_ratio != 1.0 {
            return err(format!(
                "deform_ratio {} (only 1.0 is supported)",
                self.deform_ratio
            ));
        }
        if self.cffn_hidden() == 0 {
            return err("ConvFFN hidden width is 0".into());
        }
        if self.stride != 4 {
            return err(format!("stride {} (only 4 is supported)", self.stride));
        }
        if self.pos_grid == 0 {
            return err("empty position-embedding grid".into());
        }
        let mut next = 0;
        for r in &self.interaction_indexes {
            if r[0] != next || r[1] < r[0] || r[1] >= self.depth {
                return err(format!(
                    "interaction indexes {:?} must tile blocks 0..{} in order",
                    self.interaction_indexes, self.depth
                ));
            }
            next = r[1] + 1;
        }
        if self.interaction_indexes.is_empty() {
            return err("no interaction blocks".into());
        }
        Ok(())
    }

    /// ConvFFN hidden width `int(C · cffn_ratio)`.
    pub fn cffn_hidden(&self) -> usize {
        (self.embed_dim as f32 * self.cffn_ratio) as usize
    }

    /// Adapter level grids c2, c3, c4: input / 8, / 16, / 32.
    pub fn c_grids(&self) -> [Grid; 3] {
        let (h, w) = self.input_hw;
        [8, 16, 32].map(|s| Grid { h: h / s, w: w / s })
    }

    /// Total adapter tokens `Nc` over c2, c3, c4.
    pub fn n_c(&self) -> usize {
        self.c_grids().iter().map(Grid::len).sum()
    }

    /// The stride-4 grid of c1, f1 and f_t: `(Hin/4, Win/4)`.
    pub fn f_grid(&self) -> Grid {
        let (h, w) = self.input_hw;
        Grid { h: h / 4, w: w / 4 }
    }

    /// Pixel size of the ViT input: floor multiples of the patch size.
    pub fn vit_input_hw(&self) -> (usize, usize) {
        let (h, w) = self.input_hw;
        (h / self.patch * self.patch, w / self.patch * self.patch)
    }

    /// ViT token grid `(Hin/14, Win/14)`.
    pub fn vit_grid(&self) -> Grid {
        let (h, w) = self.input_hw;
        Grid {
            h: h / self.patch,
            w: w / self.patch,
        }
    }
}
