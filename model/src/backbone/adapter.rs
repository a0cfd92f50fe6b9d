//! ViT-Adapter interaction blocks: the injector (adapter tokens → ViT
//! tokens), the ViT block range, and the extractor (ViT tokens → adapter
//! tokens), each cross step a multi-scale deformable attention.

use super::conv_ffn::ConvFfn;
use super::dims::{BackboneDims, Grid};
use super::vit::{VitBlock, add_residual_on};
use crate::layers::msda::Msda;
use crate::layers::norm::LayerNorm;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::sample::Level;
use trackon_kernels::scratch::Buf;

/// Cell-centre reference points of the grids, concatenated:
/// `(Σ h·w, 1, 2)` as `((j + 0.5)/w, (i + 0.5)/h)` for cell `(i, j)`, as
/// `torch.linspace(0.5, n − 0.5, n) / n` gives them (the step is exactly 1,
/// so both halves of linspace agree with `i + 0.5`).
pub fn reference_points(grids: &[Grid]) -> Vec<f32> {
    let mut r = Vec::with_capacity(grids.iter().map(|g| 2 * g.len()).sum());
    for g in grids {
        for i in 0..g.h {
            for j in 0..g.w {
                r.push((j as f32 + 0.5) / g.w as f32);
                r.push((i as f32 + 0.5) / g.h as f32);
            }
        }
    }
    r
}

/// MSDA levels for grids laid out one after another.
pub fn levels_of(grids: &[Grid]) -> Vec<Level> {
    let mut start = 0;
    grids
        .iter()
        .map(|g| {
            let l = Level {
                h: g.h,
                w: g.w,
                start,
            };
            start += g.len();
            l
        })
        .collect()
}

/// Injector: `x = x + gamma ⊙ MSDA(LNq(x), LNf(c))`, where MSDA includes
/// its `+ LNq(x)` residual.
#[derive(Clone, Debug)]
pub struct Injector {
    /// Query LayerNorm (on the ViT tokens).
    pub query_norm: LayerNorm,
    /// Feature LayerNorm (on the adapter tokens).
    pub feat_norm: LayerNorm,
    /// Deformable attention over the c2, c3, c4 levels.
    pub attn: Msda,
    /// Per-channel gate `(C)`.
    pub gamma: Vec<f32>,
}

impl Injector {
    /// Loads `{prefix}.{query_norm,feat_norm,attn,gamma}`.
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let (c, eps) = (dims.embed_dim, dims.adapter_ln_eps);
        Ok(Self {
            query_norm: LayerNorm::new(w, &format!("{prefix}.query_norm"), c, eps)?,
            feat_norm: LayerNorm::new(w, &format!("{prefix}.feat_norm"), c, eps)?,
            attn: Msda::new(
                w,
                &format!("{prefix}.attn"),
                c,
                dims.deform_heads,
                3,
                dims.n_points,
            )?,
            gamma: w.get(&format!("{prefix}.gamma"), &[c])?.to_vec(),
        })
    }

    /// `x (nv, C)` ViT tokens updated in place from `c (nc, C)`; `refs`
    /// `(nv, 1, 2)` the ViT cell centres, `levels` the c2, c3, c4 layout.
    pub fn forward(&self, x: &mut [f32], c: &[f32], refs: &[f32], levels: &[Level], par: Par) {
        let nv = x.len() / self.gamma.len();
        let q = self.query_norm.apply_par(x, par);
        let f = self.feat_norm.apply_par(c, par);
        // (nv, C) attn + LNq(x)
        let a = self.attn.forward(&q, nv, &f, levels, refs, 1, None, par);
        add_residual_on(x, &a, Some(&self.gamma), self.gamma.len(), par);
    }
}

/// Extractor: `c = c + MSDA(LNq(c), LNf(x))` (MSDA includes `+ LNq(c)`),
/// then `c = c + ConvFFN(LNffn(c))`.
#[derive(Clone, Debug)]
pub struct Extractor {
    /// Query LayerNorm (on the adapter tokens).
    pub query_norm: LayerNorm,
    /// Feature LayerNorm (on the ViT tokens).
    pub feat_norm: LayerNorm,
    /// Deformable attention over the single ViT level.
    pub attn: Msda,
    /// LayerNorm before the ConvFFN.
    pub ffn_norm: LayerNorm,
    /// The ConvFFN.
    pub ffn: ConvFfn,
}

impl Extractor {
    /// Loads `{prefix}.{query_norm,feat_norm,attn,ffn_norm,ffn}`.
    pub fn new(w: &Weights, prefix: &str, dims: &BackboneDims) -> Result<Self, WeightError> {
        let (c, eps) = (dims.embed_dim, dims.adapter_ln_eps);
        Ok(Self {
            query_norm: LayerNorm::new(w, &format!("{prefix}.query_norm"), c, eps)?,
            feat_norm: LayerNorm::new(w, &format!("{prefix}.feat_norm"), c, eps)?,
            attn: Msda::new(
                w,
                &format!("{prefix}.attn"),
                c,
                dims.deform_heads,
                1,
                dims.n_points,
            )?,
            ffn_norm: LayerNorm::new(w, &format!("{prefix}.ffn_norm"), c, eps)?,
            ffn: ConvFfn::new(w, &format!("{prefix}.ffn"), c, dims.cffn_hidden())?,
        })
    }

    /// `c (nc, C)` adapter tokens updated in place from `x (nv, C)`; `refs`
    /// `(nc, 1, 2)` the c2, c3, c4 cell centres, `vit` the single value
    /// level, `c_grids` the c2, c3, c4 grids.
    pub fn forward(
        &self,
        c: &mut [f32],
        x: &[f32],
        refs: &[f32],
        vit: Level,
        c_grids: &[Grid],
        par: Par,
    ) {
        let mut timer = super::StageTimer::start("    extractor");
        let nc = c.len() / self.query_norm.dim();
        let q = self.query_norm.apply_par(c, par);
        let f = self.feat_norm.apply_par(x, par);
        timer.mark("norms");
        // (nc, C) attn + LNq(c)
        let a = self.attn.forward(&q, nc, &f, &[vit], refs, 1, None, par);
        timer.mark("msda");
        add_residual_on(c, &a, None, self.query_norm.dim(), par);
        let y = self.ffn_norm.apply_par(c, par);
        timer.mark("res+ln");
        let o = self.ffn.forward(&y, c_grids, par);
        timer.mark("conv ffn");
        add_residual_on(c, &o, None, self.query_norm.dim(), par);
        timer.finish("res");
    }
}

/// The running state of the adapter between interaction blocks.
#[derive(Clone, Debug, PartialEq)]
pub struct AdapterState {
    /// `(Hv·Wv, C)` ViT tokens (prefix tokens removed).
    pub x: Buf<f32>,
    /// `(Nc, C)` adapter tokens c2 | c3 | c4.
    pub c: Buf<f32>,
    /// `(n_prefix, C)` prefix tokens the ViT blocks see before the patches:
    /// the class token (Track-On v1, DINOv2), or the class token then the
    /// register tokens (Track-On2, DINOv3).
    pub cls: Buf<f32>,
}

/// A ViT layer the interaction blocks run over `(n, C)` tokens, prefix
/// tokens first: DINOv2's [`VitBlock`] (v1) or DINOv3's layer (Track-On2,
/// [`crate::trackon2::dinov3::Dinov3Layer`]).
pub trait TokenLayer: Clone + std::fmt::Debug + Send + Sync {
    /// Updates `x (n, C)` in place.
    fn forward(&self, x: &mut [f32], n: usize, par: Par);
}

impl TokenLayer for VitBlock {
    fn forward(&self, x: &mut [f32], n: usize, par: Par) {
        VitBlock::forward(self, x, n, par);
    }
}

/// One `InteractionBlockWithCls`: injector, the ViT block range with the
/// prefix tokens prepended, extractor, and any extra extractors.
#[derive(Clone, Debug)]
pub struct InteractionBlock<B: TokenLayer = VitBlock> {
    /// Adapter → ViT.
    pub injector: Injector,
    /// The ViT blocks this interaction runs (possibly none).
    pub blocks: Vec<B>,
    /// ViT → adapter.
    pub extractor: Extractor,
    /// Further extractors (the last block only).
    pub extra_extractors: Vec<Extractor>,
}

/// Geometry shared by all interaction blocks.
#[derive(Clone, Debug)]
pub struct AdapterGeometry {
    /// `(Hv·Wv, 1, 2)` ViT cell centres (injector queries).
    pub vit_refs: Vec<f32>,
    /// `(Nc, 1, 2)` c2, c3, c4 cell centres (extractor queries).
    pub c_refs: Vec<f32>,
    /// c2, c3, c4 as MSDA levels (injector values).
    pub c_levels: Vec<Level>,
    /// The c2, c3, c4 grids.
    pub c_grids: [Grid; 3],
    /// The ViT grid as one MSDA level (extractor values).
    pub vit_level: Level,
}

impl AdapterGeometry {
    /// Grids and reference points for `dims`.
    pub fn new(dims: &BackboneDims) -> Self {
        Self::with_vit_grid(dims, dims.vit_grid())
    }

    /// Geometry with the ViT on its own grid `vit` (Track-On2 feeds the ViT
    /// an upscaled frame: `deform_inputs(vit_size, adapter_size)` of
    /// `dinov3_adapter_modules.py`).
    pub fn with_vit_grid(dims: &BackboneDims, vit: Grid) -> Self {
        let c_grids = dims.c_grids();
        Self {
            vit_refs: reference_points(&[vit]),
            c_refs: reference_points(&c_grids),
            c_levels: levels_of(&c_grids),
            c_grids,
            vit_level: Level {
                h: vit.h,
                w: vit.w,
                start: 0,
            },
        }
    }
}

impl InteractionBlock {
    /// Loads `{prefix}.injector`, `{prefix}.extractor`, `extra` extractors
    /// `{prefix}.extra_extractors.{k}`, and the ViT blocks
    /// `{vit_prefix}.blocks.{first..=last}`.
    pub fn new(
        w: &Weights,
        prefix: &str,
        vit_prefix: &str,
        range: [usize; 2],
        extra: usize,
        dims: &BackboneDims,
    ) -> Result<Self, WeightError> {
        let blocks = (range[0]..=range[1])
            .map(|b| VitBlock::new(w, &format!("{vit_prefix}.blocks.{b}"), dims))
            .collect::<Result<_, _>>()?;
        Self::with_blocks(w, prefix, blocks, extra, dims)
    }
}

impl<B: TokenLayer> InteractionBlock<B> {
    /// Loads `{prefix}.injector`, `{prefix}.extractor` and `extra` extractors
    /// `{prefix}.extra_extractors.{k}` around the given ViT `blocks`.
    pub fn with_blocks(
        w: &Weights,
        prefix: &str,
        blocks: Vec<B>,
        extra: usize,
        dims: &BackboneDims,
    ) -> Result<Self, WeightError> {
        Ok(Self {
            injector: Injector::new(w, &format!("{prefix}.injector"), dims)?,
            blocks,
            extractor: Extractor::new(w, &format!("{prefix}.extractor"), dims)?,
            extra_extractors: (0..extra)
                .map(|k| Extractor::new(w, &format!("{prefix}.extra_extractors.{k}"), dims))
                .collect::<Result<_, _>>()?,
        })
    }

    /// Runs the block on `s` in place.
    pub fn forward(&self, s: &mut AdapterState, geo: &AdapterGeometry, par: Par) {
        self.forward_levels(s, geo, geo.c_grids.len(), par);
    }

    /// [`InteractionBlock::forward`] with the extractors updating only the
    /// first `levels` of the c2, c3, c4 token levels (`s.c`'s leading
    /// rows); the tokens of the other levels keep the values the injector
    /// read.
    ///
    /// Every step of an extractor works on each adapter token alone (its
    /// MSDA queries sample the ViT tokens only; LayerNorms, residuals and
    /// the ConvFFN's linears are row by row), except the ConvFFN's
    /// depthwise conv, which runs on each level's own grid. So the kept
    /// levels get the same bits as in the full block. After the last block
    /// of Track-On v1 only the c2 tokens are read (`f1`,
    /// [`super::Backbone::adapter`]).
    pub fn forward_levels(
        &self,
        s: &mut AdapterState,
        geo: &AdapterGeometry,
        levels: usize,
        par: Par,
    ) {
        let cdim = self.injector.gamma.len();
        let n_prefix = s.cls.len();
        let mut timer = super::StageTimer::start("  interaction");
        self.injector
            .forward(&mut s.x, &s.c, &geo.vit_refs, &geo.c_levels, par);
        timer.mark("injector");
        // (n_prefix + Hv·Wv, C) prefix tokens first
        let n = (n_prefix + s.x.len()) / cdim;
        let mut t = Buf::with_capacity(n * cdim);
        t.extend_from_slice(&s.cls);
        t.extend_from_slice(&s.x);
        for b in &self.blocks {
            b.forward(&mut t, n, par);
        }
        s.cls.copy_from_slice(&t[..n_prefix]);
        s.x.copy_from_slice(&t[n_prefix..]);
        timer.mark("vit blocks");
        // (nc, C) the kept levels' tokens, and their (nc, 1, 2) centres
        let grids = &geo.c_grids[..levels.min(geo.c_grids.len())];
        let nc: usize = grids.iter().map(Grid::len).sum();
        for e in std::iter::once(&self.extractor).chain(&self.extra_extractors) {
            e.forward(
                &mut s.c[..nc * cdim],
                &s.x,
                &geo.c_refs[..nc * 2],
                geo.vit_level,
                grids,
                par,
            );
        }
        timer.finish("extractors");
    }
}
