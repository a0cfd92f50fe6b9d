//! Deformable attention block (`DMSMHA_Block` of the reference):
//! post-norm MSDA cross-attention followed by a post-norm ReLU FFN.
//!
//! `q = LN1(q + MSDA(q, values, ref))`; since the mmcv MSDA already adds
//! its query this is `LN1(2q + attn)`. Then `q = LN2(q + W2·relu(W1·q))`.

use crate::layers::linear::Linear;
use crate::layers::msda::Msda;
use crate::layers::norm::LayerNorm;
use crate::layers::parallel::map_query_chunks;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::gemm::Act;
use trackon_kernels::sample::Level;
use trackon_kernels::scratch::Buf;

/// Sizes of a [`DeformBlock`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DeformDims {
    /// Embedding width `D`.
    pub dim: usize,
    /// MSDA heads.
    pub heads: usize,
    /// MSDA feature levels.
    pub levels: usize,
    /// MSDA points per head and level.
    pub points: usize,
    /// FFN hidden width (`4·D` in Track-On).
    pub hidden: usize,
    /// LayerNorm epsilon.
    pub eps: f32,
}

/// One deformable block: `{prefix}.mha` (MSDA), `.linear1/2`, `.norm1/2`.
#[derive(Clone, Debug)]
pub struct DeformBlock {
    /// Deformable cross-attention (returns `attn + q`).
    pub mha: Msda,
    /// FFN up-projection `D → hidden`.
    pub linear1: Linear,
    /// FFN down-projection `hidden → D`.
    pub linear2: Linear,
    /// Post-attention norm.
    pub norm1: LayerNorm,
    /// Post-FFN norm.
    pub norm2: LayerNorm,
}

impl DeformBlock {
    /// Loads the block under `prefix`.
    pub fn new(w: &Weights, prefix: &str, d: &DeformDims) -> Result<Self, WeightError> {
        let mut block = Self {
            mha: Msda::new(
                w,
                &format!("{prefix}.mha"),
                d.dim,
                d.heads,
                d.levels,
                d.points,
            )?,
            linear1: Linear::new(w, &format!("{prefix}.linear1"), d.dim, d.hidden)?,
            linear2: Linear::new(w, &format!("{prefix}.linear2"), d.hidden, d.dim)?,
            norm1: LayerNorm::new(w, &format!("{prefix}.norm1"), d.dim, d.eps)?,
            norm2: LayerNorm::new(w, &format!("{prefix}.norm2"), d.dim, d.eps)?,
        };
        // The FFN runs once per chunk of queries: packed once here, not per
        // chunk (the MSDA packs its own query-side projections).
        for l in [&mut block.linear1, &mut block.linear2] {
            l.prepack();
        }
        Ok(block)
    }

    /// Embedding width.
    pub fn dim(&self) -> usize {
        self.mha.dim
    }

    /// Projects the value tokens `(nv, D)` with this block's MSDA
    /// `value_proj` (to share between several [`DeformBlock::forward_projected`] calls).
    pub fn project_value(&self, value: &[f32], nv: usize, par: Par) -> Buf<f32> {
        self.mha.project_value(value, nv, None, par)
    }

    /// Block forward with an already-projected value `(nv, D)`:
    /// `q (nq, D)`, `ref_points (nq, ref_levels, 2)` normalised `(x, y)`;
    /// returns the updated queries `(nq, D)`.
    ///
    /// Queries are independent: with several threads they run in chunks
    /// (of at most 256), chunks in parallel, each single-threaded (the
    /// sampling kernel is sequential, and the chunk's working set stays
    /// small).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_projected(
        &self,
        q: &[f32],
        nq: usize,
        value_proj: &[f32],
        levels: &[Level],
        ref_points: &[f32],
        ref_levels: usize,
        par: Par,
    ) -> Buf<f32> {
        map_query_chunks(
            par,
            q,
            nq,
            self.dim(),
            ref_points,
            ref_levels * 2,
            (16, 256),
            "deformable block",
            |q, refs, c, inner| {
                self.forward_projected_seq(q, c, value_proj, levels, refs, ref_levels, inner)
            },
        )
    }

    /// [`DeformBlock::forward_projected`] on the calling thread's chunking
    /// (the kernels split by `par` themselves).
    #[allow(clippy::too_many_arguments)]
    fn forward_projected_seq(
        &self,
        q: &[f32],
        nq: usize,
        value_proj: &[f32],
        levels: &[Level],
        ref_points: &[f32],
        ref_levels: usize,
        par: Par,
    ) -> Buf<f32> {
        // (nq, D) attn + q
        let mut x = self
            .mha
            .forward_projected(q, nq, value_proj, levels, ref_points, ref_levels, par);
        for (a, b) in x.iter_mut().zip(q) {
            *a += b;
        }
        self.norm1.forward_inplace(&mut x);
        self.ffn_inplace(&mut x, nq, par);
        x
    }

    /// Block forward on raw value tokens `value (nv, D)` (projected here).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        q: &[f32],
        nq: usize,
        value: &[f32],
        levels: &[Level],
        ref_points: &[f32],
        ref_levels: usize,
        par: Par,
    ) -> Buf<f32> {
        let nv = value.len() / self.dim();
        let v = self.project_value(value, nv, par);
        self.forward_projected(q, nq, &v, levels, ref_points, ref_levels, par)
    }

    /// `x = LN2(x + W2·relu(W1·x))` on `x (m, D)`, in place.
    fn ffn_inplace(&self, x: &mut [f32], m: usize, par: Par) {
        // (m, hidden)
        let mut h = Buf::<f32>::for_overwrite(m * self.linear1.d_out);
        self.linear1.forward_act(x, m, Act::Relu, &mut h, par);
        // (m, D)
        let y = self.linear2.apply(&h, m, par);
        for (a, b) in x.iter_mut().zip(&y) {
            *a += b;
        }
        self.norm2.forward_inplace(x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::Tensor;

    /// `n` deterministic values in about [−0.5, 0.5).
    fn probe(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + 41 * seed) * 7919) % 1013) as f32 / 1013.0 - 0.5)
            .collect()
    }

    /// Chunks of queries one after the other on one thread, in parallel on
    /// two, and one call on everything give the same bits.
    #[test]
    fn chunked_queries_equal_one_call() {
        let d = DeformDims {
            dim: 32,
            heads: 4,
            levels: 2,
            points: 2,
            hidden: 64,
            eps: 1e-5,
        };
        let hlp = d.heads * d.levels * d.points;
        let mut w = Weights::new();
        let mut seed = 0;
        let mut put = |name: &str, shape: Vec<usize>| {
            seed += 1;
            let n = shape.iter().product();
            w.insert(format!("b.{name}"), Tensor::new(shape, probe(n, seed)));
        };
        for (name, out, inp) in [
            ("mha.sampling_offsets", hlp * 2, d.dim),
            ("mha.attention_weights", hlp, d.dim),
            ("mha.value_proj", d.dim, d.dim),
            ("mha.output_proj", d.dim, d.dim),
            ("linear1", d.hidden, d.dim),
            ("linear2", d.dim, d.hidden),
        ] {
            put(&format!("{name}.weight"), vec![out, inp]);
            put(&format!("{name}.bias"), vec![out]);
        }
        for name in ["norm1", "norm2"] {
            put(&format!("{name}.weight"), vec![d.dim]);
            put(&format!("{name}.bias"), vec![d.dim]);
        }
        let block = DeformBlock::new(&w, "b", &d).expect("block");
        let levels = [
            Level {
                h: 8,
                w: 8,
                start: 0,
            },
            Level {
                h: 4,
                w: 4,
                start: 64,
            },
        ];
        let v = block.project_value(&probe(80 * d.dim, 20), 80, Par::Seq);
        let nq = 600; // chunks of 150 on one thread, of 75 on two
        let q = probe(nq * d.dim, 21);
        let refs: Vec<f32> = probe(nq * 2, 22).iter().map(|x| x + 0.5).collect();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let one = block.forward_projected_seq(&q, nq, &v, &levels, &refs, 1, Par::Seq);
        assert!(one.iter().all(|x| x.is_finite()));
        for par in [Par::Seq, Par::Rayon(2)] {
            let got = block.forward_projected(&q, nq, &v, &levels, &refs, 1, par);
            assert_eq!(bits(&got), bits(&one), "{par:?}");
        }
    }
}
