//! Multi-head scaled dot-product attention on projected q, k, v.

use crate::Par;

/// Shapes and strides of a batched multi-head attention call.
///
/// For batch `b`, query row `i` starts at `q[b·nq·ldq + i·ldq]`, key row `j` at
/// `k[b·nk·ldk + j·ldk]`, value row at `v[b·nk·ldv + j·ldv]`, output row at
/// `out[b·nq·ldo + i·ldo]`; head `h` owns columns `[h·dh, (h+1)·dh)` of each
/// row. This lets q/k/v be column blocks of one packed `(n, 3D)` projection.
#[derive(Clone, Copy, Debug)]
pub struct AttnShape {
    /// Independent sequences.
    pub batch: usize,
    /// Queries per sequence.
    pub nq: usize,
    /// Keys (= values) per sequence.
    pub nk: usize,
    /// Number of heads.
    pub heads: usize,
    /// Width of one head.
    pub dh: usize,
    /// Row strides of q, k, v, out.
    pub ldq: usize,
    /// Row stride of k.
    pub ldk: usize,
    /// Row stride of v.
    pub ldv: usize,
    /// Row stride of out.
    pub ldo: usize,
    /// Multiplier of `q·k` (usually `dh^-0.5`).
    pub scale: f32,
}

/// `out = softmax(scale · q kᵀ, masked) v` per batch and head.
///
/// `key_mask`, if given, is `(batch, nk)`; `true` means "ignore this key"
/// (PyTorch `key_padding_mask`). A query whose every key is masked gets an
/// all-zero output row (PyTorch would produce NaN); callers that must
/// detect this check the mask themselves.
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &mut [f32],
    par: Par,
) {
    let _ = par;
    attention_scalar(q, k, v, key_mask, s, out);
}

/// Portable reference attention (same contract as [`attention`]).
pub fn attention_scalar(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &mut [f32],
) {
    let mut scores = alloc::vec![0.0f32; s.nk];
    for b in 0..s.batch {
        let mask = key_mask.map(|m| &m[b * s.nk..(b + 1) * s.nk]);
        for h in 0..s.heads {
            let c0 = h * s.dh;
            for i in 0..s.nq {
                let qr = &q[b * s.nq * s.ldq + i * s.ldq + c0..][..s.dh];
                let mut mx = f32::NEG_INFINITY;
                for j in 0..s.nk {
                    if mask.is_some_and(|m| m[j]) {
                        scores[j] = f32::NEG_INFINITY;
                        continue;
                    }
                    let kr = &k[b * s.nk * s.ldk + j * s.ldk + c0..][..s.dh];
                    let d: f32 = qr.iter().zip(kr).map(|(a, c)| a * c).sum();
                    scores[j] = d * s.scale;
                    mx = mx.max(scores[j]);
                }
                let o = &mut out[b * s.nq * s.ldo + i * s.ldo + c0..][..s.dh];
                o.fill(0.0);
                if mx == f32::NEG_INFINITY {
                    continue;
                }
                let mut sum = 0.0;
                for sc in scores.iter_mut() {
                    *sc = libm::expf(*sc - mx);
                    sum += *sc;
                }
                for (j, &p) in scores.iter().enumerate() {
                    if p == 0.0 {
                        continue;
                    }
                    let vr = &v[b * s.nk * s.ldv + j * s.ldv + c0..][..s.dh];
                    for (oo, vv) in o.iter_mut().zip(vr) {
                        *oo += p / sum * vv;
                    }
                }
            }
        }
    }
}
