//! `torch.nn.MultiheadAttention` and the reference's post-norm `MHA_Block`
//! built on it (attention, then a ReLU feed-forward, each followed by a
//! residual add and LayerNorm).

use crate::layers::linear::Linear;
use crate::layers::norm::LayerNorm;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::attention::{AttnShape, attention};
use trackon_kernels::gemm::Act;
use trackon_kernels::scratch::Buf;

/// LayerNorm epsilon of `MHA_Block` (PyTorch's default).
pub const MHA_BLOCK_LN_EPS: f32 = 1e-5;

/// Hidden width multiplier of the `MHA_Block` feed-forward (`4·D`).
pub const MHA_BLOCK_FFN_MULT: usize = 4;

/// `torch.nn.MultiheadAttention` (batch-first, eval) with a packed
/// `in_proj` `[Wq; Wk; Wv]` and `out_proj`.
#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    /// `D → 3D` packed in-projection: weight rows `[0, D)` project
    /// queries, `[D, 2D)` keys, `[2D, 3D)` values (`in_proj_weight`,
    /// `in_proj_bias`).
    in_proj: Linear,
    /// `(D, D)` output projection with bias.
    out_proj: Linear,
    /// Model width `D`.
    dim: usize,
    /// Number of heads (`D` must be a multiple of it).
    heads: usize,
}

impl MultiheadAttention {
    /// Loads `{prefix}.in_proj_weight (3D, D)`, `{prefix}.in_proj_bias (3D)`
    /// and `{prefix}.out_proj.{weight (D, D), bias (D)}`.
    ///
    /// `dim` must be a positive multiple of `heads`.
    pub fn new(w: &Weights, prefix: &str, dim: usize, heads: usize) -> Result<Self, WeightError> {
        if heads == 0 || dim == 0 || !dim.is_multiple_of(heads) {
            return Err(WeightError::Other(format!(
                "{prefix}: width {dim} is not a positive multiple of {heads} heads"
            )));
        }
        Ok(Self {
            in_proj: Linear::from_parts(
                w.get(&format!("{prefix}.in_proj_weight"), &[3 * dim, dim])?
                    .to_vec(),
                Some(
                    w.get(&format!("{prefix}.in_proj_bias"), &[3 * dim])?
                        .to_vec(),
                ),
                dim,
                3 * dim,
            ),
            out_proj: Linear::new(w, &format!("{prefix}.out_proj"), dim, dim)?,
            dim,
            heads,
        })
    }

    /// Model width `D`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of heads.
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// Projects `x (m, D)` with the in-projection rows `[r0·D, r1·D)`,
    /// giving `(m, (r1 − r0)·D)`.
    fn project(&self, x: &[f32], m: usize, r0: usize, r1: usize, par: Par) -> Buf<f32> {
        let d = self.dim;
        let n = (r1 - r0) * d;
        let mut y = Buf::<f32>::for_overwrite(m * n);
        self.in_proj
            .forward_rows(x, m, r0 * d, r1 * d, Act::None, &mut y, par);
        y
    }

    /// The value projection `x (m, D) → (m, D)` (in-projection rows
    /// `[2D, 3D)`): the bits [`forward`](Self::forward) computes for those
    /// rows as values, whatever rows share the call (a GEMM row does not
    /// depend on the others), so a caller may keep them
    /// ([`Values::Projected`]).
    pub fn values(&self, x: &[f32], m: usize, par: Par) -> Buf<f32> {
        self.project(x, m, 2, 3, par)
    }

    /// Attention of `batch` independent sequences: `q (batch·nq, D)` attends
    /// to `k (batch·nk, D)` / `v (batch·nk, D)`; returns `(batch·nq, D)`
    /// after `out_proj` (no residual).
    ///
    /// `key_padding_mask`, if given, is `(batch, nk)` with `true` = ignore
    /// that key. A query whose keys are all masked gets `out_proj`'s bias
    /// (PyTorch would give NaN); callers skip such sequences.
    ///
    /// When `q`, `k` and `v` are the same slice the projection runs as one
    /// packed `(n, 3D)` GEMM; when only `q` and `k` (or only `k` and `v`)
    /// are, those two share one `(n, 2D)` GEMM.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: Option<&[bool]>,
        par: Par,
    ) -> Buf<f32> {
        self.forward_values(q, k, Values::Raw(v), batch, nq, nk, key_padding_mask, par)
    }

    /// [`forward`](Self::forward) with the values given raw (projected
    /// here) or already projected ([`values`](Self::values)): the same
    /// bits either way.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_values(
        &self,
        q: &[f32],
        k: &[f32],
        v: Values<'_>,
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: Option<&[bool]>,
        par: Par,
    ) -> Buf<f32> {
        let d = self.dim;
        let (mq, mk) = (batch * nq, batch * nk);
        let (Values::Raw(vs) | Values::Projected(vs)) = v;
        assert!(
            q.len() >= mq * d && k.len() >= mk * d && vs.len() >= mk * d,
            "mha: input too short"
        );
        if let Some(m) = key_padding_mask {
            assert!(
                m.len() >= mk,
                "mha: key_padding_mask shorter than (batch, nk)"
            );
        }
        if mq == 0 {
            return Buf::default();
        }
        let shape = |ldq, ldk, ldv| AttnShape {
            batch,
            nq,
            nk,
            heads: self.heads,
            dh: d / self.heads,
            ldq,
            ldk,
            ldv,
            ldo: d,
            scale: 1.0 / ((d / self.heads) as f32).sqrt(),
        };
        // (batch·nq, D) per-head attention outputs, heads concatenated
        let mut attn = Buf::<f32>::for_overwrite(mq * d);
        let mask = key_padding_mask.map(|m| &m[..mk]);
        crate::layers::flops::attention(batch, nq, nk, d);
        let shared_qk = std::ptr::eq(q, k) && nq == nk;
        let v = match v {
            Values::Projected(vp) => {
                if shared_qk {
                    // (n, 2D) packed [q | k], the values as given
                    let qk = self.project(q, mq, 0, 2, par);
                    let s = shape(2 * d, 2 * d, d);
                    attention(&qk, &qk[d..], vp, mask, &s, &mut attn, par);
                } else {
                    let qp = self.project(q, mq, 0, 1, par); // (nq, D)
                    let kp = self.project(k, mk, 1, 2, par); // (nk, D)
                    let s = shape(d, d, d);
                    attention(&qp, &kp, vp, mask, &s, &mut attn, par);
                }
                return self.out_proj.apply(&attn, mq, par);
            }
            Values::Raw(v) => v,
        };
        if shared_qk && std::ptr::eq(k, v) {
            // (n, 3D) packed [q | k | v]
            let qkv = self.project(q, mq, 0, 3, par);
            let s = shape(3 * d, 3 * d, 3 * d);
            attention(&qkv, &qkv[d..], &qkv[2 * d..], mask, &s, &mut attn, par);
        } else if shared_qk {
            // (n, 2D) packed [q | k], (n, D) values
            let qk = self.project(q, mq, 0, 2, par);
            let vp = self.project(v, mk, 2, 3, par);
            let s = shape(2 * d, 2 * d, d);
            attention(&qk, &qk[d..], &vp, mask, &s, &mut attn, par);
        } else if std::ptr::eq(k, v) {
            // (nq, D) queries, (nk, 2D) packed [k | v]
            let qp = self.project(q, mq, 0, 1, par);
            let kv = self.project(k, mk, 1, 3, par);
            let s = shape(d, 2 * d, 2 * d);
            attention(&qp, &kv, &kv[d..], mask, &s, &mut attn, par);
        } else {
            let qp = self.project(q, mq, 0, 1, par); // (nq, D)
            let kp = self.project(k, mk, 1, 2, par); // (nk, D)
            let vp = self.project(v, mk, 2, 3, par); // (nk, D)
            let s = shape(d, d, d);
            attention(&qp, &kp, &vp, mask, &s, &mut attn, par);
        }
        self.out_proj.apply(&attn, mq, par)
    }
}

/// The values of an attention call: raw rows, projected by the call, or
/// rows already projected by [`MultiheadAttention::values`].
#[derive(Clone, Copy, Debug)]
pub enum Values<'a> {
    /// `(batch·nk, D)` value inputs.
    Raw(&'a [f32]),
    /// `(batch·nk, D)` their value projections.
    Projected(&'a [f32]),
}

/// The reference's post-norm `MHA_Block`:
/// `q = LN1(q + MHA(q, k, v, mask))`, then `q = LN2(q + W2·relu(W1·q))`
/// with hidden width `4D` and LayerNorm eps `1e-5`.
#[derive(Clone, Debug)]
pub struct MhaBlock {
    /// `{prefix}.mha`.
    mha: MultiheadAttention,
    /// `{prefix}.linear1`: `D → 4D`.
    linear1: Linear,
    /// `{prefix}.linear2`: `4D → D`.
    linear2: Linear,
    /// `{prefix}.norm1`, after attention.
    norm1: LayerNorm,
    /// `{prefix}.norm2`, after the feed-forward.
    norm2: LayerNorm,
}

impl MhaBlock {
    /// Loads `{prefix}.mha.*`, `{prefix}.linear1/2` and `{prefix}.norm1/2`
    /// for width `dim` and `heads` heads.
    pub fn new(w: &Weights, prefix: &str, dim: usize, heads: usize) -> Result<Self, WeightError> {
        let hidden = MHA_BLOCK_FFN_MULT * dim;
        let mut block = Self {
            mha: MultiheadAttention::new(w, &format!("{prefix}.mha"), dim, heads)?,
            linear1: Linear::new(w, &format!("{prefix}.linear1"), dim, hidden)?,
            linear2: Linear::new(w, &format!("{prefix}.linear2"), hidden, dim)?,
            norm1: LayerNorm::new(w, &format!("{prefix}.norm1"), dim, MHA_BLOCK_LN_EPS)?,
            norm2: LayerNorm::new(w, &format!("{prefix}.norm2"), dim, MHA_BLOCK_LN_EPS)?,
        };
        // Every MHA_Block runs once per chunk of queries (memory attention,
        // re-rank): its weights are packed once here, not per chunk.
        for l in [
            &mut block.mha.in_proj,
            &mut block.mha.out_proj,
            &mut block.linear1,
            &mut block.linear2,
        ] {
            l.prepack();
        }
        Ok(block)
    }

    /// The attention part of the block.
    pub fn mha(&self) -> &MultiheadAttention {
        &self.mha
    }

    /// Model width `D`.
    pub fn dim(&self) -> usize {
        self.mha.dim
    }

    /// `q (batch·nq, D)`, `k (batch·nk, D)`, `v (batch·nk, D)` →
    /// `(batch·nq, D)`; the residual is `q`. `key_padding_mask (batch, nk)`,
    /// `true` = ignore. Pass the same slice as `q`, `k` and `v` for
    /// self-attention (one packed projection).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: Option<&[bool]>,
        par: Par,
    ) -> Buf<f32> {
        self.forward_values(q, k, Values::Raw(v), batch, nq, nk, key_padding_mask, par)
    }

    /// [`forward`](Self::forward) with the values raw or already projected
    /// ([`MultiheadAttention::values`]): the same bits either way.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_values(
        &self,
        q: &[f32],
        k: &[f32],
        v: Values<'_>,
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: Option<&[bool]>,
        par: Par,
    ) -> Buf<f32> {
        let d = self.dim();
        let m = batch * nq;
        // (m, D) attention + residual
        let mut x = self
            .mha
            .forward_values(q, k, v, batch, nq, nk, key_padding_mask, par);
        self.norm1.add_forward_par(&mut x, &q[..m * d], par);
        // (m, 4D) hidden
        let mut h = Buf::<f32>::for_overwrite(m * self.linear1.d_out);
        self.linear1.forward_act(&x, m, Act::Relu, &mut h, par);
        // (m, D) feed-forward output
        let y = self.linear2.apply(&h, m, par);
        self.norm2.add_forward_par(&mut x, &y, par);
        x
    }
}
