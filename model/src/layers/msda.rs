//! mmcv `MultiScaleDeformableAttention` (batch-first, inference).
//!
//! `value_proj` on the values (rows under a key-padding mask zeroed), per
//! query `sampling_offsets (heads, levels, points, 2)` divided by each
//! level's `(W, H)` and added to the reference point, `attention_weights`
//! softmaxed over `levels·points` per head, bilinear sampling
//! ([`msda_sample`]), `output_proj`, and — as mmcv does — the query added
//! back: the module returns `output_proj(attn) + query`.

use crate::layers::linear::Linear;
use crate::layers::parallel::map_query_chunks;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::activation::softmax_rows;
use trackon_kernels::sample::{Level, msda_sample};
use trackon_kernels::scratch::Buf;

/// Multi-scale deformable attention with its four linear layers.
#[derive(Clone, Debug)]
pub struct Msda {
    /// `sampling_offsets`: dim → heads·levels·points·2.
    pub sampling_offsets: Linear,
    /// `attention_weights`: dim → heads·levels·points.
    pub attention_weights: Linear,
    /// `value_proj`: dim → dim.
    pub value_proj: Linear,
    /// `output_proj`: dim → dim.
    pub output_proj: Linear,
    /// Embedding width.
    pub dim: usize,
    /// Attention heads (each owns `dim / heads` channels).
    pub heads: usize,
    /// Feature levels.
    pub levels: usize,
    /// Sampling points per head and level.
    pub points: usize,
}

impl Msda {
    /// Loads the four linear layers under `prefix`
    /// (`{prefix}.sampling_offsets`, `.attention_weights`, `.value_proj`,
    /// `.output_proj`, each with weight and bias).
    pub fn new(
        w: &Weights,
        prefix: &str,
        dim: usize,
        heads: usize,
        levels: usize,
        points: usize,
    ) -> Result<Self, WeightError> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            return Err(WeightError::Other(format!(
                "{prefix}: MSDA width {dim} is not divisible by {heads} heads"
            )));
        }
        let hlp = heads * levels * points;
        let mut msda = Self {
            sampling_offsets: Linear::new(w, &format!("{prefix}.sampling_offsets"), dim, hlp * 2)?,
            attention_weights: Linear::new(w, &format!("{prefix}.attention_weights"), dim, hlp)?,
            value_proj: Linear::new(w, &format!("{prefix}.value_proj"), dim, dim)?,
            output_proj: Linear::new(w, &format!("{prefix}.output_proj"), dim, dim)?,
            dim,
            heads,
            levels,
            points,
        };
        // The query-side projections run once per chunk of queries
        // ([`Msda::forward_projected`]): packed once here, not per chunk.
        // `value_proj` runs once per call on all the value tokens, where
        // packing is a small share of the product.
        for l in [
            &mut msda.sampling_offsets,
            &mut msda.attention_weights,
            &mut msda.output_proj,
        ] {
            l.prepack();
        }
        Ok(msda)
    }

    /// Projects value tokens: `(nv, dim) -> (nv, dim)`. Rows where
    /// `key_padding_mask[i]` is true are zeroed (mmcv `masked_fill`).
    pub fn project_value(
        &self,
        value: &[f32],
        nv: usize,
        key_padding_mask: Option<&[bool]>,
        par: Par,
    ) -> Buf<f32> {
        // (nv, dim) projected values
        let mut v = self.value_proj.apply(value, nv, par);
        if let Some(mask) = key_padding_mask {
            assert_eq!(mask.len(), nv, "MSDA key_padding_mask length");
            for (row, &m) in v.chunks_exact_mut(self.dim).zip(mask) {
                if m {
                    row.fill(0.0);
                }
            }
        }
        v
    }

    /// Full forward with an already-projected value.
    ///
    /// * `query`: `(nq, dim)`.
    /// * `value_proj`: `(sum_l h_l·w_l, dim)` from [`Msda::project_value`],
    ///   levels laid out as `levels` says.
    /// * `ref_points`: `(nq, ref_levels, 2)` normalised `(x, y)` in `[0, 1]`;
    ///   `ref_levels == 1` is broadcast over all levels, otherwise it must
    ///   equal the number of levels.
    ///
    /// Returns `output_proj(sampled) + query` (the mmcv residual) as `(nq, dim)`.
    ///
    /// Queries are independent: with several threads they run in chunks,
    /// chunks in parallel (the sampling kernel itself is sequential).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_projected(
        &self,
        query: &[f32],
        nq: usize,
        value_proj: &[f32],
        levels: &[Level],
        ref_points: &[f32],
        ref_levels: usize,
        par: Par,
    ) -> Buf<f32> {
        map_query_chunks(
            par,
            query,
            nq,
            self.dim,
            ref_points,
            ref_levels * 2,
            (32, 512),
            "MSDA",
            |q, refs, c, inner| {
                self.forward_projected_seq(q, c, value_proj, levels, refs, ref_levels, inner)
            },
        )
    }

    /// [`Msda::forward_projected`] without query chunking.
    #[allow(clippy::too_many_arguments)]
    fn forward_projected_seq(
        &self,
        query: &[f32],
        nq: usize,
        value_proj: &[f32],
        levels: &[Level],
        ref_points: &[f32],
        ref_levels: usize,
        par: Par,
    ) -> Buf<f32> {
        let (d, nh, nl, np) = (self.dim, self.heads, self.levels, self.points);
        assert_eq!(levels.len(), nl, "MSDA: level count");
        assert!(
            ref_levels == 1 || ref_levels == nl,
            "MSDA: reference level count"
        );
        assert_eq!(query.len(), nq * d, "MSDA: query shape");
        assert_eq!(
            ref_points.len(),
            nq * ref_levels * 2,
            "MSDA: reference shape"
        );

        // (nq, heads, levels, points, 2) offsets in level cells, then locations
        let mut loc = self.sampling_offsets.apply(query, nq, par);
        for q in 0..nq {
            for h in 0..nh {
                for (l, lv) in levels.iter().enumerate() {
                    let r = if ref_levels == 1 { 0 } else { l };
                    let rx = ref_points[(q * ref_levels + r) * 2];
                    let ry = ref_points[(q * ref_levels + r) * 2 + 1];
                    let (wl, hl) = (lv.w as f32, lv.h as f32);
                    for p in 0..np {
                        let i = (((q * nh + h) * nl + l) * np + p) * 2;
                        loc[i] = rx + loc[i] / wl;
                        loc[i + 1] = ry + loc[i + 1] / hl;
                    }
                }
            }
        }

        // (nq, heads, levels·points) logits → softmax per head
        let mut attn = self.attention_weights.apply(query, nq, par);
        softmax_rows(&mut attn, nl * np);

        // (nq, dim) sampled, heads concatenated
        let mut sampled = Buf::<f32>::zeros(nq * d);
        // 4 bilinear taps, a multiply-add each, per channel and point
        crate::layers::flops::add(8 * (nq * nl * np * d) as u64);
        msda_sample(
            value_proj,
            levels,
            nh,
            d / nh,
            np,
            nq,
            &loc,
            &attn,
            &mut sampled,
        );

        // (nq, dim) output_proj(sampled) + query
        let mut out = self.output_proj.apply(&sampled, nq, par);
        for (o, q) in out.iter_mut().zip(query) {
            *o += q;
        }
        out
    }

    /// [`Msda::project_value`] followed by [`Msda::forward_projected`]:
    /// `value (nv, dim)` with `nv = sum_l h_l·w_l`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        query: &[f32],
        nq: usize,
        value: &[f32],
        levels: &[Level],
        ref_points: &[f32],
        ref_levels: usize,
        key_padding_mask: Option<&[bool]>,
        par: Par,
    ) -> Buf<f32> {
        let nv = value.len() / self.dim;
        let v = self.project_value(value, nv, key_padding_mask, par);
        self.forward_projected(query, nq, &v, levels, ref_points, ref_levels, par)
    }
}
