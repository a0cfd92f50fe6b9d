//! Re-ranking module (reference `Rerank_Module`): refine each query with
//! its `K` best-correlated patches.
//!
//! The `K` highest raw entries of `c1` per query (`torch.topk`, not NMS)
//! give patch centres; every (query, patch) pair runs the deformable patch
//! encoder over the `h_t` pyramid at its centre, starting from a copy of the
//! query; `s = sample_projection([q, patch])`, per-patch uncertainty logits
//! `sample_uncertainty(s)`; the fusion MHA blocks attend from the query (one
//! token) to its `K` projected patches (no mask); finally
//! `q = sample_query_fusion([q, fused])`.
//!
//! Reference quirk (kept: checkpoints were trained with it): the module
//! builds its own 4-level value pyramid, and its coarsest level is pooled
//! *after* the level-0 map was reshaped to tokens, i.e. `avg_pool2d(8)`
//! runs over the `(P, D)` token matrix itself and the `(P/8, D/8)` result
//! is reinterpreted as `(D, P/64)` and transposed. See [`rerank_pyramid`].

use crate::layers::deform_block::DeformBlock;
use crate::layers::linear::Linear;
use crate::layers::mha::MhaBlock;
use crate::layers::parallel::opt_enabled;
use crate::tracker::levels::{HeadDims, Pyramid, concat_rows};
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::sample::Level;
use trackon_kernels::scratch::Buf;
use trackon_kernels::select::topk_desc;

/// Rows of `[q, patch]` pairs built and projected at a time
/// ([`Rerank::forward_topk`]): 1 MiB of pairs at D = 256.
const PAIR_CHUNK: usize = 512;

/// `lin` of the `(n·K, 2D)` pairs `[q_i, local_r]` (`[local_r, q_i]`
/// unless `query_first`) of each query row `q_i (n, D)`, repeated `k`
/// times, and the rows `local (n·K, D)` (row `r` pairs with `i = r / k`)
/// → `(n·K, d_out)`. The pairs are built and projected `chunk` rows at a
/// time, so that neither the whole `(n·K, 2D)` matrix (13 MiB at 405 × 16
/// queries) nor the repeated queries exist at once. A GEMM row does not
/// depend on the other rows: the same bits for any `chunk`.
pub fn project_pairs(
    lin: &Linear,
    q: &[f32],
    local: &[f32],
    k: usize,
    query_first: bool,
    chunk: usize,
    par: Par,
) -> Buf<f32> {
    let d = lin.d_in / 2;
    let nk = local.len() / d.max(1);
    assert_eq!(q.len() * k, nk * d, "project_pairs: shapes");
    let (dout, chunk) = (lin.d_out, chunk.max(1));
    let mut out = Buf::<f32>::for_overwrite(nk * dout);
    for (c, y) in out.chunks_mut(chunk * dout).enumerate() {
        let (r0, rows) = (c * chunk, y.len() / dout);
        // (rows, 2D) this chunk's pairs
        let mut pairs = Buf::with_capacity(rows * 2 * d);
        for r in r0..r0 + rows {
            let (qr, pr) = (&q[(r / k) * d..(r / k + 1) * d], &local[r * d..(r + 1) * d]);
            let (first, second) = if query_first { (qr, pr) } else { (pr, qr) };
            pairs.extend_from_slice(first);
            pairs.extend_from_slice(second);
        }
        lin.forward(&pairs, rows, y, par);
    }
    out
}

/// Levels of the re-ranking pyramid in the reference (`num_level = 4`);
/// its coarsest one carries the token-matrix pooling quirk.
const QUIRK_LEVELS: usize = 4;

/// Whether the reference's coarsest re-ranking level exists for these
/// sizes: `(P/k)·(D/k) == D·(H'/k)·(W'/k)` with `k = 2^(levels−1)`, else the
/// reference's `view` fails.
fn quirk_level_fits(dims: &HeadDims) -> bool {
    let k = 1usize << (dims.levels - 1);
    (dims.p() / k) * (dims.dim / k) == dims.dim * (dims.h_prime() / k) * (dims.w_prime() / k)
}

/// The value pyramid the re-ranking module samples from `h_t (P, D)`.
///
/// Levels `0..L−1` are the usual grid and avg-pools (2, 4); with the
/// reference's 4 levels the last one reproduces its quirk: the `(P, D)`
/// token matrix `X` is average-pooled in `k×k` blocks (`k = 8`,
/// `Y[i][j] = mean X[k·i + a][k·j + b]`, `(P/k, D/k)` row-major), that
/// buffer is read as `(D, P_L)` (`P_L` = cells of the coarsest grid) and
/// transposed into `P_L` tokens of width `D`. The usual levels are pooled
/// on `par`'s threads.
pub fn rerank_pyramid(h_t: &[f32], dims: &HeadDims, par: Par) -> Pyramid {
    let mut pyr = Pyramid::of_map(h_t, dims, par);
    let _plain = to_rerank_levels(&mut pyr, dims);
    pyr
}

/// Turns the plain pyramid of `h_t` ([`Pyramid::of_map`], which holds
/// `h_t` as its level 0) into the re-ranker's in place
/// ([`rerank_pyramid`]): the coarsest level becomes the quirk's. Returns
/// the plain level's `(P_L, D)` tokens, for [`to_plain_levels`], or `None`
/// when no quirk applies (the plain pyramid is then the re-ranker's). The
/// tracker shares one pyramid between the re-ranker and the heads this way
/// instead of holding two (and `h_t` beside them).
pub fn to_rerank_levels(pyr: &mut Pyramid, dims: &HeadDims) -> Option<Buf<f32>> {
    if dims.levels != QUIRK_LEVELS {
        return None;
    }
    assert!(
        quirk_level_fits(dims),
        "rerank pyramid: sizes the reference cannot reshape"
    );
    let (p, d) = (dims.p(), dims.dim);
    assert!(
        pyr.levels.len() == dims.levels && pyr.tokens.len() >= p * d && pyr.pooled[dims.levels - 1],
        "rerank pyramid: not the plain pyramid of a (P, D) map"
    );
    let h_t = &pyr.tokens[..p * d];
    let k = 1usize << (dims.levels - 1);
    let (rows, cols) = (p / k, d / k);
    let inv = (k * k) as f32;
    // (P/k · D/k) block means of the token matrix, row-major
    let mut y = Buf::<f32>::zeros(rows * cols);
    for i in 0..rows {
        for j in 0..cols {
            let mut s = 0.0f32;
            for a in 0..k {
                for b in 0..k {
                    s += h_t[(k * i + a) * d + k * j + b];
                }
            }
            y[i * cols + j] = s / inv;
        }
    }
    let last: Level = pyr.levels[dims.levels - 1];
    let pl = last.h * last.w;
    pyr.pooled[dims.levels - 1] = false;
    let out = &mut pyr.tokens[last.start * d..(last.start + pl) * d];
    let plain = Buf::from_slice(out);
    // (P_L, D) tokens: token q, channel c = y[c·P_L + q]
    for q in 0..pl {
        for c in 0..d {
            out[q * d + c] = y[c * pl + q];
        }
    }
    Some(plain)
}

/// Undoes [`to_rerank_levels`] with the tokens it returned: the plain
/// pyramid again, bit for bit.
pub fn to_plain_levels(pyr: &mut Pyramid, plain: Option<Buf<f32>>) {
    let Some(plain) = plain else { return };
    let l = pyr.levels.len() - 1;
    let (last, d) = (pyr.levels[l], pyr.dim);
    pyr.tokens[last.start * d..(last.start + last.h * last.w) * d].copy_from_slice(&plain);
    pyr.pooled[l] = true;
}

/// Results of [`Rerank::forward`] for `n` queries.
#[derive(Clone, Debug, PartialEq)]
pub struct RerankOut {
    /// `(n, K)` patch indices, highest `c1` first.
    pub topk_idx: Buf<usize>,
    /// `(n, K, 2)` patch centres `(x, y)` in model pixels.
    pub topk_coords: Buf<f32>,
    /// `(n, K)` per-patch uncertainty logits.
    pub topk_unc: Buf<f32>,
    /// `(n, D)` re-ranked queries.
    pub q: Buf<f32>,
}

/// The re-ranking module's layers.
#[derive(Clone, Debug)]
pub struct Rerank {
    /// `{prefix}.local_patch_encoder.{i}`.
    pub encoder: Vec<DeformBlock>,
    /// `{prefix}.local_decoder.{i}`.
    pub decoder: Vec<MhaBlock>,
    /// `{prefix}.sample_projection`: `2D → D`.
    pub sample_projection: Linear,
    /// `{prefix}.sample_uncertainty`: `D → 1`.
    pub sample_uncertainty: Linear,
    /// `{prefix}.sample_query_fusion`: `2D → D`.
    pub sample_query_fusion: Linear,
    /// Sizes.
    pub dims: HeadDims,
    /// Whether the concatenations put the query first (`[q, patch]`,
    /// `[q, fused]`: v1) or second (`[patch, q]`, `[fused, q]`: Track-On2).
    pub query_first: bool,
}

/// Checkpoint names and concatenation order of a re-ranking module: the
/// computation of v1's `Rerank_Module` and Track-On2's (`model/reranking.py`)
/// is the same up to these.
#[derive(Clone, Debug, PartialEq)]
pub struct RerankLayout {
    /// Deformable patch encoder blocks: `{prefix}.{encoder}.{i}`.
    pub encoder: &'static str,
    /// Fusion MHA blocks, names under `{prefix}`.
    pub decoders: Vec<String>,
    /// `Linear(2D, D)` on the (query, patch) pairs.
    pub projection: &'static str,
    /// `Linear(D, 1)` per-patch uncertainty.
    pub uncertainty: &'static str,
    /// `Linear(2D, D)` on the (query, fused) pair.
    pub fusion: &'static str,
    /// See [`Rerank::query_first`].
    pub query_first: bool,
    /// Whether the v1 re-ranking pyramid quirk applies ([`rerank_pyramid`]).
    pub pyramid_quirk: bool,
}

impl RerankLayout {
    /// Track-On v1 (`rerank_module`).
    pub fn trackon(dims: &HeadDims) -> Self {
        Self {
            encoder: "local_patch_encoder",
            decoders: (0..dims.rerank_fusion_layers)
                .map(|i| format!("local_decoder.{i}"))
                .collect(),
            projection: "sample_projection",
            uncertainty: "sample_uncertainty",
            fusion: "sample_query_fusion",
            query_first: true,
            pyramid_quirk: true,
        }
    }

    /// Track-On2 (`reranking_head`, `model/reranking.py`): encoder
    /// `local_decoder`, one fusion block `fusion`, `fusion_layer([patch, q])`,
    /// `certainty_layer`, `final_projection_layer([fused, q])`; its
    /// `score_layer` is unused at inference. The pyramid is the four
    /// backbone levels themselves.
    pub fn trackon2() -> Self {
        Self {
            encoder: "local_decoder",
            decoders: vec!["fusion".into()],
            projection: "fusion_layer",
            uncertainty: "certainty_layer",
            fusion: "final_projection_layer",
            query_first: false,
            pyramid_quirk: false,
        }
    }
}

impl Rerank {
    /// Loads the module under `prefix` (`rerank_module` in the checkpoint).
    ///
    /// Fails when the sizes do not allow the reference's re-ranking pyramid
    /// (see [`rerank_pyramid`]).
    pub fn new(w: &Weights, prefix: &str, dims: &HeadDims) -> Result<Self, WeightError> {
        Self::with_layout(w, prefix, dims, &RerankLayout::trackon(dims))
    }

    /// Loads a re-ranking module of the given layout.
    pub fn with_layout(
        w: &Weights,
        prefix: &str,
        dims: &HeadDims,
        layout: &RerankLayout,
    ) -> Result<Self, WeightError> {
        if layout.pyramid_quirk && dims.levels == QUIRK_LEVELS && !quirk_level_fits(dims) {
            return Err(WeightError::Other(format!(
                "{prefix}: D = {} and a {}x{} grid do not fit the reference's re-ranking pyramid",
                dims.dim,
                dims.h_prime(),
                dims.w_prime()
            )));
        }
        let d = dims.dim;
        let dd = dims.deform_dims();
        let encoder = (0..dims.rerank_layers)
            .map(|i| DeformBlock::new(w, &format!("{prefix}.{}.{i}", layout.encoder), &dd))
            .collect::<Result<_, _>>()?;
        let decoder = layout
            .decoders
            .iter()
            .map(|name| MhaBlock::new(w, &format!("{prefix}.{name}"), d, dims.heads))
            .collect::<Result<_, _>>()?;
        let lin = |name: &str, din: usize, dout: usize| {
            Linear::new(w, &format!("{prefix}.{name}"), din, dout)
        };
        Ok(Self {
            encoder,
            decoder,
            sample_projection: lin(layout.projection, 2 * d, d)?,
            sample_uncertainty: lin(layout.uncertainty, d, 1)?,
            sample_query_fusion: lin(layout.fusion, 2 * d, d)?,
            dims: dims.clone(),
            query_first: layout.query_first,
        })
    }

    /// `sample_projection` of the `(n·K, 2D)` pairs of `q (n, D)` and the
    /// encoded patches `local (n·K, D)` ([`project_pairs`]), `PAIR_CHUNK`
    /// rows at a time (`TRACKON_NO_OPT=pair_chunks`: all at once).
    fn sample_projection_of(&self, q: &[f32], local: &[f32], nk: usize, par: Par) -> Buf<f32> {
        let chunk = if opt_enabled("pair_chunks") {
            PAIR_CHUNK
        } else {
            nk
        };
        project_pairs(
            &self.sample_projection,
            q,
            local,
            self.dims.top_k,
            self.query_first,
            chunk,
            par,
        )
    }

    /// The `K` best patches of each row of `c1 (n, P)`: `(n, K)` indices,
    /// descending (ties: lower index first).
    pub fn topk(&self, c1: &[f32], n: usize) -> Buf<usize> {
        let (p, k) = (self.dims.p(), self.dims.top_k);
        assert_eq!(c1.len(), n * p, "rerank: c1 shape");
        let mut idx = Buf::<usize>::zeros(n * k);
        for (row, out) in c1.chunks_exact(p).zip(idx.chunks_exact_mut(k)) {
            topk_desc(row, out);
        }
        idx
    }

    /// Full module: `q (n, D)` (= `projection1` output), `c1 (n, P)`,
    /// `h` the re-ranking pyramid of `h_t` from [`rerank_pyramid`] (not the
    /// plain [`Pyramid`] the other heads use).
    pub fn forward(&self, q: &[f32], n: usize, c1: &[f32], h: &Pyramid, par: Par) -> RerankOut {
        let idx = self.topk(c1, n);
        self.forward_topk(q, n, idx, h, par)
    }

    /// The module after top-k selection, from given `topk_idx (n, K)`;
    /// `h` from [`rerank_pyramid`].
    pub fn forward_topk(
        &self,
        q: &[f32],
        n: usize,
        topk_idx: Buf<usize>,
        h: &Pyramid,
        par: Par,
    ) -> RerankOut {
        let (d, k) = (self.dims.dim, self.dims.top_k);
        assert_eq!(q.len(), n * d, "rerank: query shape");
        assert_eq!(topk_idx.len(), n * k, "rerank: top-k shape");
        let nk = n * k;

        // (n·K, 2) patch centres and their (n·K, 1, 2) references
        let topk_coords = Buf::collect(
            nk * 2,
            topk_idx.iter().flat_map(|&i| self.dims.patch_centre(i)),
        );
        let refs = self.dims.ref_points(&topk_coords);

        // (n·K, D) one copy of each query per patch, the encoder's input
        let mut local = Buf::collect(
            nk * d,
            q.chunks_exact(d)
                .flat_map(|r| (0..k).flat_map(move |_| r.iter().copied())),
        );
        for block in &self.encoder {
            let v = h.project_value(&block.mha.value_proj, par);
            local = block.forward_projected(&local, nk, &v, &h.levels, &refs, 1, par);
        }

        // (n·K, D) s = sample_projection([q, patch])
        let s = self.sample_projection_of(q, &local, nk, par);
        drop(local);
        // (n·K) uncertainty logits
        let topk_unc = self.sample_uncertainty.apply(&s, nk, par);

        // (n, D) query attends to its K projected patches
        let mut fused = Buf::from_slice(q);
        for block in &self.decoder {
            fused = block.forward(&fused, &s, &s, n, 1, k, None, par);
        }

        // (n, D) sample_query_fusion([q, fused])
        let pair = if self.query_first {
            concat_rows(q, d, &fused, d, n)
        } else {
            concat_rows(&fused, d, q, d, n)
        };
        let q_out = self.sample_query_fusion.apply(&pair, n, par);
        RerankOut {
            topk_idx,
            topk_coords,
            topk_unc,
            q: q_out,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` deterministic values in about [−0.5, 0.5).
    fn probe(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + 37 * seed) * 7919) % 1013) as f32 / 1013.0 - 0.5)
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Pairs projected a chunk at a time give the bits of the whole
    /// `(n·K, 2D)` matrix through the layer, in both orders, for chunks
    /// that do and do not divide the rows, on 1 and 2 threads.
    #[test]
    fn pairs_projected_by_chunks_equal_the_whole_matrix() {
        let (d, k, n, dout) = (32, 16, 45, 24);
        let lin = Linear::from_parts(probe(dout * 2 * d, 1), Some(probe(dout, 2)), 2 * d, dout);
        let q = probe(n * d, 3);
        let local = probe(n * k * d, 4);
        for query_first in [true, false] {
            let q_rep: Vec<f32> = q
                .chunks_exact(d)
                .flat_map(|r| (0..k).flat_map(move |_| r.iter().copied()))
                .collect();
            let whole = if query_first {
                concat_rows(&q_rep, d, &local, d, n * k)
            } else {
                concat_rows(&local, d, &q_rep, d, n * k)
            };
            let want = lin.apply(&whole, n * k, Par::Seq);
            for (chunk, par) in [(PAIR_CHUNK, Par::Seq), (7, Par::Seq), (100, Par::Rayon(2))] {
                let got = project_pairs(&lin, &q, &local, k, query_first, chunk, par);
                assert_eq!(
                    bits(&got),
                    bits(&want),
                    "chunk {chunk}, q first {query_first}"
                );
            }
        }
    }

    /// The plain pyramid turned into the re-ranker's is [`rerank_pyramid`]
    /// bit for bit, and turned back it is the plain one again.
    #[test]
    fn the_shared_pyramid_switches_levels_exactly() {
        let dims = HeadDims {
            dim: 32,
            input_hw: (64, 64),
            ..HeadDims::official()
        };
        let h_t = probe(dims.p() * dims.dim, 5);
        let plain = Pyramid::of_map(&h_t, &dims, Par::Seq);
        let mut shared = Pyramid::of_map(&h_t, &dims, Par::Seq);
        let saved = to_rerank_levels(&mut shared, &dims);
        assert!(saved.is_some(), "four levels: the quirk applies");
        let rr = rerank_pyramid(&h_t, &dims, Par::Seq);
        assert_eq!(bits(&shared.tokens), bits(&rr.tokens), "re-ranker's levels");
        assert_eq!(&shared.pooled[..], &rr.pooled[..]);
        assert_ne!(
            bits(&shared.tokens),
            bits(&plain.tokens),
            "the quirk differs"
        );
        to_plain_levels(&mut shared, saved);
        assert_eq!(bits(&shared.tokens), bits(&plain.tokens), "plain again");
        assert_eq!(&shared.pooled[..], &plain.pooled[..]);
    }
}
