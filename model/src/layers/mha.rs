//! `torch.nn.MultiheadAttention` and the reference's post-norm `MHA_Block`
//! built on it (attention, then a ReLU feed-forward, each followed by a
//! residual add and LayerNorm).

use crate::layers::linear::Linear;
use crate::layers::norm::LayerNorm;
use crate::weights::{WeightError, Weights};
use trackon_kernels::Par;
use trackon_kernels::attention::{AttnShape, attention};
use trackon_kernels::cpu::opt_enabled;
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

    /// [`project`](Self::project) of only the rows `rows` (ascending) of
    /// `x (m, D)`, or of all of them (`None`): `(m, (r1 − r0)·D)` with the
    /// other rows zero. A GEMM row does not depend on the rows sharing the
    /// call, so a listed row gets the bits of projecting all of them.
    fn project_rows(
        &self,
        x: &[f32],
        m: usize,
        rows: Option<&[usize]>,
        r0: usize,
        r1: usize,
        par: Par,
    ) -> Buf<f32> {
        let Some(rows) = rows else {
            return self.project(x, m, r0, r1, par);
        };
        let (d, w) = (self.dim, (r1 - r0) * self.dim);
        // (rows, w) the listed rows' projections
        let ys = self.project(&gather_rows(x, rows, d), rows.len(), r0, r1, par);
        let mut y = Buf::<f32>::zeros(m * w);
        for (&r, row) in rows.iter().zip(ys.chunks_exact(w)) {
            y[r * w..(r + 1) * w].copy_from_slice(row);
        }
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
        let all = Selected { q: None, k: None };
        self.forward_selected(q, k, v, batch, nq, nk, key_padding_mask, all, par)
    }

    /// [`forward_values`](Self::forward_values) computing only the query
    /// rows `q_rows` (ascending indices into `batch·nq`) and projecting only
    /// the keys and values [`live_rows`] keeps of `key_padding_mask (batch,
    /// nk)`: `(q_rows.len(), D)`, the bits the full call gives those rows. A
    /// masked key's row is never read by the attention kernels, so it need
    /// not be projected; with the mask marking the rows of a self-attention
    /// whose outputs nobody reads (not-yet-written, not-yet-started or
    /// occluded memory slots) and `q_rows` = [`live_rows`] of it, the work
    /// shrinks with the live rows.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_live(
        &self,
        q: &[f32],
        k: &[f32],
        v: Values<'_>,
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: &[bool],
        q_rows: &[usize],
        par: Par,
    ) -> Buf<f32> {
        let (mq, mk) = (batch * nq, batch * nk);
        assert!(
            key_padding_mask.len() >= mk,
            "mha: key_padding_mask shorter than (batch, nk)"
        );
        debug_assert!(q_rows.windows(2).all(|w| w[0] < w[1]), "mha: q_rows order");
        assert!(q_rows.last().is_none_or(|&r| r < mq), "mha: q_rows range");
        let mask = &key_padding_mask[..mk];
        let k_rows = live_rows(mask);
        let sel = Selected {
            q: (q_rows.len() < mq).then_some(q_rows),
            k: (k_rows.len() < mk).then_some(&k_rows[..]),
        };
        self.forward_selected(q, k, v, batch, nq, nk, Some(mask), sel, par)
    }

    /// The attention of [`forward_values`](Self::forward_values) projecting
    /// only the rows `sel` lists (the others zero), with `out_proj` on the
    /// selected query rows: `(sel.q.len(), D)`, or `(batch·nq, D)` when
    /// `sel.q` is `None`. The in-projection GEMMs group their rows as in the
    /// full call (one packed `[q | k]` or `[q | k | v]` where the inputs are
    /// shared), so every computed row has the full call's bits.
    #[allow(clippy::too_many_arguments)]
    fn forward_selected(
        &self,
        q: &[f32],
        k: &[f32],
        v: Values<'_>,
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: Option<&[bool]>,
        sel: Selected<'_>,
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
        let (qs, ks) = (sel.q, sel.k);
        // Rows of a shared [q | k] projection: the live rows of a
        // self-attention (the same list on both sides), else all of them.
        let qks = match (qs, ks) {
            (Some(a), Some(b)) if a == b => Some(a),
            _ => None,
        };
        // Projects the selected rows of `x (m, D)` with in-projection rows
        // [r0·D, r1·D).
        let proj = |x: &[f32], m: usize, rows: Option<&[usize]>, r0: usize, r1: usize| {
            self.project_rows(x, m, rows, r0, r1, par)
        };
        match v {
            Values::Projected(vp) => {
                if shared_qk {
                    // (n, 2D) packed [q | k], the values as given
                    let qk = proj(q, mq, qks, 0, 2);
                    let s = shape(2 * d, 2 * d, d);
                    attention(&qk, &qk[d..], vp, mask, &s, &mut attn, par);
                } else {
                    let qp = proj(q, mq, qs, 0, 1); // (nq, D)
                    let kp = proj(k, mk, ks, 1, 2); // (nk, D)
                    let s = shape(d, d, d);
                    attention(&qp, &kp, vp, mask, &s, &mut attn, par);
                }
            }
            Values::Raw(v) if shared_qk && std::ptr::eq(k, v) => {
                // (n, 3D) packed [q | k | v]
                let qkv = proj(q, mq, qks, 0, 3);
                let s = shape(3 * d, 3 * d, 3 * d);
                attention(&qkv, &qkv[d..], &qkv[2 * d..], mask, &s, &mut attn, par);
            }
            Values::Raw(v) if shared_qk => {
                // (n, 2D) packed [q | k], (n, D) values
                let qk = proj(q, mq, qks, 0, 2);
                let vp = proj(v, mk, ks, 2, 3);
                let s = shape(2 * d, 2 * d, d);
                attention(&qk, &qk[d..], &vp, mask, &s, &mut attn, par);
            }
            Values::Raw(v) if std::ptr::eq(k, v) => {
                // (nq, D) queries, (nk, 2D) packed [k | v]
                let qp = proj(q, mq, qs, 0, 1);
                let kv = proj(k, mk, ks, 1, 3);
                let s = shape(d, 2 * d, 2 * d);
                attention(&qp, &kv, &kv[d..], mask, &s, &mut attn, par);
            }
            Values::Raw(v) => {
                let qp = proj(q, mq, qs, 0, 1); // (nq, D)
                let kp = proj(k, mk, ks, 1, 2); // (nk, D)
                let vp = proj(v, mk, ks, 2, 3); // (nk, D)
                let s = shape(d, d, d);
                attention(&qp, &kp, &vp, mask, &s, &mut attn, par);
            }
        }
        match qs {
            None => self.out_proj.apply(&attn, mq, par),
            Some(rows) => self
                .out_proj
                .apply(&gather_rows(&attn, rows, d), rows.len(), par),
        }
    }
}

/// The rows of one attention call that [`MultiheadAttention`] projects:
/// every row (`None`) or the listed ones, ascending.
#[derive(Clone, Copy, Debug)]
struct Selected<'a> {
    /// Query rows (into `batch·nq`) computed through `out_proj`.
    q: Option<&'a [usize]>,
    /// Key / value rows (into `batch·nk`) projected.
    k: Option<&'a [usize]>,
}

/// The rows of a self-attention over `key_padding_mask`'s sequences that
/// any live row reads: the unmasked ones, ascending. A masked row is a
/// masked key, so only its own output depends on it.
/// `TRACKON_NO_OPT=live_rows`: every row, as the reference computes.
pub fn live_rows(key_padding_mask: &[bool]) -> Buf<usize> {
    let skip = opt_enabled("live_rows");
    (0..key_padding_mask.len())
        .filter(|&r| !(skip && key_padding_mask[r]))
        .collect()
}

/// `(rows.len(), d)`: the rows `rows` of `x (·, d)`, in that order.
fn gather_rows(x: &[f32], rows: &[usize], d: usize) -> Buf<f32> {
    let mut y = Buf::with_capacity(rows.len() * d);
    for &r in rows {
        y.extend_from_slice(&x[r * d..(r + 1) * d]);
    }
    y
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
        let m = batch * nq;
        // (m, D) attention
        let x = self
            .mha
            .forward_values(q, k, v, batch, nq, nk, key_padding_mask, par);
        self.residual_ffn(x, &q[..m * self.dim()], par)
    }

    /// [`forward_values`](Self::forward_values) of only the query rows
    /// `q_rows` (ascending indices into `batch·nq`), projecting only the
    /// keys and values [`live_rows`] keeps of `key_padding_mask (batch, nk)`
    /// ([`MultiheadAttention::forward_live`]): `(q_rows.len(), D)`, the
    /// bits the full block gives those rows (every step after the attention
    /// is row by row). For a memory self-attention whose masked slots no
    /// live row reads, `q_rows` = [`live_rows`] of the mask skips the masked
    /// slots' projections, `out_proj`, LayerNorms and feed-forward
    /// (`TRACKON_NO_OPT=live_rows`: every row, as the reference).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_live(
        &self,
        q: &[f32],
        k: &[f32],
        v: Values<'_>,
        batch: usize,
        nq: usize,
        nk: usize,
        key_padding_mask: &[bool],
        q_rows: &[usize],
        par: Par,
    ) -> Buf<f32> {
        let d = self.dim();
        let m = batch * nq;
        // (rows, D) attention of the rows
        let x = self
            .mha
            .forward_live(q, k, v, batch, nq, nk, key_padding_mask, q_rows, par);
        if q_rows.len() == m {
            self.residual_ffn(x, &q[..m * d], par)
        } else {
            self.residual_ffn(x, &gather_rows(q, q_rows, d), par)
        }
    }

    /// `x (m, D)` attention outputs with their residual rows `q (m, D)`:
    /// `LN2(x' + W2·relu(W1·x'))` with `x' = LN1(q + x)`, row by row.
    fn residual_ffn(&self, mut x: Buf<f32>, q: &[f32], par: Par) -> Buf<f32> {
        let m = q.len() / self.dim();
        self.norm1.add_forward_par(&mut x, q, par);
        // (m, 4D) hidden
        let mut h = Buf::<f32>::for_overwrite(m * self.linear1.d_out);
        self.linear1.forward_act(&x, m, Act::Relu, &mut h, par);
        // (m, D) feed-forward output
        let y = self.linear2.apply(&h, m, par);
        self.norm2.add_forward_par(&mut x, &y, par);
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::memory_attention::tests::block;

    /// `n` deterministic values in about [−0.5, 0.5).
    fn probe(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + 17 * seed) * 7919) % 1009) as f32 / 1009.0 - 0.5)
            .collect()
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The live rows of a self-attention (masked slots skipped) and of a
    /// cross-attention (masked keys not projected) get the bits of the full
    /// block, on every projection grouping (packed `[q | k | v]`, `[q | k]`
    /// with raw and with projected values, `[k | v]`, all separate), with
    /// sparse and dense masks, a sequence with a single live row, and on 1
    /// and 2 threads.
    #[test]
    fn live_rows_give_the_full_blocks_bits() {
        let (d, heads, batch, n) = (32, 4, 5, 7);
        let b = block(d, heads);
        let x = probe(batch * n * d, 1);
        let v_raw = probe(batch * n * d, 2);
        let v_proj = b.mha().values(&v_raw, batch * n, Par::Seq);
        let masks: [Vec<bool>; 3] = [
            // every other slot, the last of each sequence live
            (0..batch * n)
                .map(|i| i % n != n - 1 && i % 2 == 0)
                .collect(),
            // sequence 2 with a single live row
            (0..batch * n)
                .map(|i| (i / n == 2 && i % n != 3) || (i * 5) % 7 == 0 && i % n != 0)
                .collect(),
            // nothing masked (the full path)
            vec![false; batch * n],
        ];
        for mask in &masks {
            let live: Vec<usize> = (0..batch * n).filter(|&r| !mask[r]).collect();
            for par in [Par::Seq, Par::Rayon(2)] {
                // self-attention: q = k, raw values distinct, equal and projected
                for v in [
                    Values::Raw(&v_raw),
                    Values::Raw(&x),
                    Values::Projected(&v_proj),
                ] {
                    let full = b.forward_values(&x, &x, v, batch, n, n, Some(mask), par);
                    let want = gather_rows(&full, &live, d);
                    let got = b.forward_live(&x, &x, v, batch, n, n, mask, &live, par);
                    assert_eq!(bits(&got), bits(&want), "self-attention, {par:?}");
                    assert!(got.iter().all(|v| v.is_finite()));
                }
                // cross-attention of one query per sequence: keys distinct
                // from values, and keys = values
                let q1 = probe(batch * d, 3);
                let rows: Vec<usize> = (0..batch).collect();
                for v in [Values::Raw(&v_raw), Values::Raw(&x)] {
                    let full = b.forward_values(&q1, &x, v, batch, 1, n, Some(mask), par);
                    let got = b.forward_live(&q1, &x, v, batch, 1, n, mask, &rows, par);
                    assert_eq!(bits(&got), bits(&full), "cross-attention, {par:?}");
                }
                // a subset of the query rows of a cross-attention
                let sub = [1usize, 4];
                let full =
                    b.forward_values(&q1, &x, Values::Raw(&v_raw), batch, 1, n, Some(mask), par);
                let got =
                    b.forward_live(&q1, &x, Values::Raw(&v_raw), batch, 1, n, mask, &sub, par);
                assert_eq!(
                    bits(&got),
                    bits(&gather_rows(&full, &sub, d)),
                    "query subset"
                );
            }
        }
    }
}
