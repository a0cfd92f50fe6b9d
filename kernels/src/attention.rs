//! Multi-head scaled dot-product attention on projected q, k, v.
//!
//! Paths: AVX2+FMA tiled online softmax (`flash`: K and V tiles packed once
//! per (batch, head), 6-query × 16-key register tiles for `q·Kᵀ` and
//! 6-query × 16-column tiles for `P·V`, one max / rescale per query and key
//! tile, `O(nq·dh + KB·dh)` memory) used for every shape and head width, from
//! 405 queries × 12288 keys to thousands of 49-token sequences; work is split
//! over (batch, head, query block) jobs under [`Par::Rayon`]. On CPUs with
//! AVX-512F the same algorithm runs with 16-lane vectors (`flash512`:
//! 32-key K blocks, 12-query × 32-key/column register tiles), for every
//! shape: measured in one process, interleaved, it is at least as fast as
//! the AVX2 path on every shape tried (49×49 sequences, 9×9, dh 7/8/16/32/
//! 64, 405 × 12288), ~1.4× on the long and ViT shapes. Both are instances
//! of one body (`flash_body::flash_kernel!`, over the vector type, lane
//! count, query-tile height and intrinsics), so a further width is one
//! more small module. The scalar
//! twin [`attention_scalar`] is the portable path. Working memory comes
//! from the [`crate::scratch`] pool, so repeated calls with the same shapes
//! make no heap allocation.

#[cfg(target_arch = "x86_64")]
mod flash;
#[cfg(target_arch = "x86_64")]
mod flash512;
#[cfg(target_arch = "x86_64")]
mod flash_body;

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
    if !attention_path(q, k, v, key_mask, s, out, par, crate::cpu::has_avx512f()) {
        attention_scalar(q, k, v, key_mask, s, out);
    }
}

/// The AVX2+FMA path of [`attention`] (same contract), for tests and
/// benchmarks; returns `false`, touching nothing, when the CPU (or
/// `TRACKON_FORCE_SCALAR`) rules it out.
#[doc(hidden)]
pub fn attention_avx2(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &mut [f32],
    par: Par,
) -> bool {
    attention_path(q, k, v, key_mask, s, out, par, false)
}

/// The AVX-512F path of [`attention`] (same contract), for tests and
/// benchmarks; returns `false`, touching nothing, when the CPU lacks
/// AVX-512F (or `TRACKON_FORCE_SCALAR` is set).
#[doc(hidden)]
pub fn attention_avx512(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &mut [f32],
    par: Par,
) -> bool {
    attention_path(q, k, v, key_mask, s, out, par, true)
}

/// One tiled path of [`attention`], if the CPU has it: AVX-512F when
/// `wide` (which implies AVX2+FMA, see [`crate::cpu::has_avx512f`]), else
/// AVX2+FMA. Returns whether it ran.
#[allow(clippy::too_many_arguments)]
fn attention_path(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &mut [f32],
    par: Par,
    wide: bool,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() && (!wide || crate::cpu::has_avx512f()) {
        attention_flash(q, k, v, key_mask, s, out, par, wide);
        return true;
    }
    let _ = (q, k, v, key_mask, s, out, par, wide);
    false
}

/// Checks that every row `s` addresses lies inside the slices.
fn check_bounds(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &[f32],
) {
    let w = s.heads * s.dh;
    let need = |rows: usize, ld: usize| if rows == 0 { 0 } else { (rows - 1) * ld + w };
    assert!(
        q.len() >= need(s.batch * s.nq, s.ldq),
        "attention: q too short"
    );
    assert!(
        k.len() >= need(s.batch * s.nk, s.ldk),
        "attention: k too short"
    );
    assert!(
        v.len() >= need(s.batch * s.nk, s.ldv),
        "attention: v too short"
    );
    assert!(
        out.len() >= need(s.batch * s.nq, s.ldo),
        "attention: out too short"
    );
    if let Some(m) = key_mask {
        assert!(m.len() >= s.batch * s.nk, "attention: key_mask too short");
    }
}

/// The tiled paths: AVX-512F (`wide`, which the caller must have detected)
/// or AVX2+FMA (detected by the caller too).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn attention_flash(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    key_mask: Option<&[bool]>,
    s: &AttnShape,
    out: &mut [f32],
    par: Par,
    wide: bool,
) {
    check_bounds(q, k, v, key_mask, s, out);
    if s.batch == 0 || s.nq == 0 || s.heads == 0 || s.dh == 0 {
        return;
    }
    // Output rows of distinct queries must not overlap for parallel writes.
    let threads = if s.ldo >= s.heads * s.dh {
        par.threads()
    } else {
        1
    };
    let units = s.batch * s.heads;
    // query blocks: whole sequences when there are many (batch, head) units
    let qb = if units >= 4 * threads {
        s.nq
    } else {
        s.nq.div_ceil(4 * threads / units.max(1)).max(1)
    };
    let nblk = s.nq.div_ceil(qb);
    let jobs = units * nblk;
    let optr = flash::OutPtr(out.as_mut_ptr());
    let job = |idx: usize, scratch: &mut flash::FlashScratch<'_>| {
        let (u, blk) = (idx / nblk, idx % nblk);
        let (b, h) = (u / s.heads, u % s.heads);
        let i0 = blk * qb;
        let i1 = (i0 + qb).min(s.nq);
        // SAFETY: AVX2+FMA (and AVX-512F when `wide`) were detected by the
        // caller; bounds were checked above; job idx alone writes rows
        // [i0, i1) of batch b, columns of head h; scratch is for qb rows.
        unsafe {
            if wide {
                flash512::head_block(q, k, v, key_mask, s, b, h, i0, i1, optr, scratch)
            } else {
                flash::head_block(q, k, v, key_mask, s, b, h, i0, i1, optr, scratch)
            }
        };
    };
    let t = threads.min(jobs).max(1);
    let per = flash::FlashScratch::len(qb, s.dh);
    // One pooled buffer for every worker's scratch, taken here on the
    // calling thread: requests made inside the jobs would depend on how many
    // ran at once (a steady state could still miss the pool).
    let mut scratch = crate::scratch::Buf::<f32>::scratch(per * t);
    // Worker w runs jobs [jobs·w/t, jobs·(w+1)/t) with its own scratch.
    let range = |w: usize, buf: &mut [f32]| {
        let mut sc = flash::FlashScratch::carve(buf, qb, s.dh);
        (jobs * w / t..jobs * (w + 1) / t).for_each(|i| job(i, &mut sc));
    };
    // (one worker: `range` runs here, on the calling thread)
    crate::par::run_chunks_mut(t, &mut scratch, per, &range);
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
    let mut scores = crate::scratch::Buf::<f32>::zeros(s.nk);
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
