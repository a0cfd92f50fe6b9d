//! mmcv `MultiScaleDeformableAttention` (batch-first, inference).
//!
//! `value_proj` on the values (rows under a key-padding mask zeroed), per
//! query `sampling_offsets (heads, levels, points, 2)` divided by each
//! level's `(W, H)` and added to the reference point, `attention_weights`
//! softmaxed over `levels·points` per head, bilinear sampling
//! ([`msda_sample`]), `output_proj`, and — as mmcv does — the query added
//! back: the module returns `output_proj(attn) + query`.

use crate::layers::linear::Linear;
use crate::layers::parallel::{map_query_chunks, opt_enabled};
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

        // Runs of identical query rows (the re-ranker's first block: one
        // copy of each query per patch) are projected once.
        let runs = QueryRuns::of(query, nq, d);
        // (nq, heads, levels, points, 2) offsets in level cells, then locations
        let mut loc = runs.project(&self.sampling_offsets, query, par);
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
        let mut attn = runs.project(&self.attention_weights, query, par);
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

/// Where the runs of bitwise-identical consecutive rows of a `(nq, D)`
/// query matrix start, when there are fewer runs than rows.
///
/// The re-ranker's first deformable block gets one copy of every query
/// per candidate patch (16 identical rows each): its offset and weight
/// projections ran on all `n·16` rows. Projecting each run's row once and
/// copying the result out gives the same bits (a GEMM row does not depend
/// on the other rows of the product) for 1/16 of the products.
/// `TRACKON_NO_OPT=msda_runs` projects every row.
struct QueryRuns {
    /// First row of each run, ascending (empty: every row is its own run,
    /// or the switch is off).
    starts: Buf<usize>,
    /// `(runs, D)` each run's row (empty with `starts`).
    unique: Buf<f32>,
    /// Rows `nq`.
    rows: usize,
}

impl QueryRuns {
    /// The runs of `query (nq, D)`: each row is compared with the one
    /// before it (bit patterns, so NaN rows are runs too), stopping at the
    /// first differing value.
    fn of(query: &[f32], nq: usize, d: usize) -> Self {
        let mut starts = Buf::<usize>::with_capacity(0);
        let mut unique = Buf::<f32>::with_capacity(0);
        if nq > 1 && d > 0 && opt_enabled("msda_runs") {
            let row = |r: usize| &query[r * d..(r + 1) * d];
            let same =
                |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            starts = Buf::collect(nq, (0..nq).filter(|&r| r == 0 || !same(row(r), row(r - 1))));
            if starts.len() == nq {
                starts.clear();
            } else {
                let u = starts.len();
                unique = Buf::collect(u * d, starts.iter().flat_map(|&r| row(r).iter().copied()));
            }
        }
        Self {
            starts,
            unique,
            rows: nq,
        }
    }

    /// `layer(query)` `(nq, d_out)`: on every row, or on each run's first
    /// row, copied to the rest of its run.
    fn project(&self, layer: &Linear, query: &[f32], par: Par) -> Buf<f32> {
        if self.starts.is_empty() {
            return layer.apply(query, self.rows, par);
        }
        let (o, u) = (layer.d_out, self.starts.len());
        // (u, d_out) each run's projection
        let up = layer.apply(&self.unique, u, par);
        let mut out = Buf::<f32>::for_overwrite(self.rows * o);
        for (i, &r0) in self.starts.iter().enumerate() {
            let r1 = self.starts.get(i + 1).copied().unwrap_or(self.rows);
            for r in r0..r1 {
                out[r * o..(r + 1) * o].copy_from_slice(&up[i * o..(i + 1) * o]);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` deterministic values in about [−2, 2).
    fn probe(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 2654435761usize + seed * 97) % 1000) as f32 / 250.0 - 2.0)
            .collect()
    }

    /// Runs are found where consecutive rows repeat bit for bit (NaN rows
    /// included, −0 apart from +0), and projecting each run's row once
    /// gives every row's projection bit for bit: the re-ranker's 16 copies
    /// per query, runs of other lengths, singletons, on a packed and an
    /// unpacked layer, on one and two threads.
    #[test]
    fn runs_project_like_every_row() {
        let (d, o) = (64, 72);
        let mut layers = [
            Linear::from_parts(probe(o * d, 1), Some(probe(o, 2)), d, o),
            Linear::from_parts(probe(o * d, 3), Some(probe(o, 4)), d, o),
        ];
        layers[1].prepack();
        // run lengths: 16 copies of 7 queries, then 1, 3, 1, 2, 16, 1
        let lens = [16, 16, 16, 16, 16, 16, 16, 1, 3, 1, 2, 16, 1];
        let mut q = Vec::new();
        for (i, &len) in lens.iter().enumerate() {
            let mut row = probe(d, 10 + i);
            match i {
                8 => row[5] = f32::NAN,
                9 => row.fill(0.0),
                10 => {
                    row.fill(0.0);
                    row[d - 1] = -0.0;
                }
                _ => {}
            }
            for _ in 0..len {
                q.extend_from_slice(&row);
            }
        }
        let nq: usize = lens.iter().sum();
        let runs = QueryRuns::of(&q, nq, d);
        if opt_enabled("msda_runs") {
            let mut want = vec![0];
            for &len in &lens[..lens.len() - 1] {
                want.push(want.last().unwrap() + len);
            }
            assert_eq!(&*runs.starts, &want[..]);
        }
        // no repeats: no runs kept
        let distinct = probe(5 * d, 30);
        assert!(QueryRuns::of(&distinct, 5, d).starts.is_empty());
        for layer in &layers {
            for par in [Par::Seq, Par::Rayon(2)] {
                let want = layer.apply(&q, nq, par);
                let got = runs.project(layer, &q, par);
                assert_eq!(got.len(), want.len());
                let same = got
                    .iter()
                    .zip(&*want)
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{par:?}");
            }
        }
    }
}
