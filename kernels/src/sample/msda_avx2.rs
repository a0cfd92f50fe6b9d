//! AVX2+FMA MSDA sampling core: per (query, head) the bilinear taps of every
//! level and point are gathered first (row offset and weight), then each
//! 32-channel block of the head is accumulated in four ymm registers.

use super::Level;
use alloc::vec::Vec;
use core::arch::x86_64::*;

/// As [`super::msda_sample`] (same arguments and contract).
///
/// # Safety
/// AVX2 and FMA must be available. Slices are bounds-checked where taps are
/// formed (a tap row beyond `value` panics before any unchecked load).
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn msda_sample(
    value: &[f32],
    levels: &[Level],
    heads: usize,
    dh: usize,
    points: usize,
    nq: usize,
    loc: &[f32],
    attn: &[f32],
    out: &mut [f32],
) {
    let nl = levels.len();
    let ld = heads * dh;
    // (offset of the tap's head block in `value`, weight)
    let mut taps: Vec<(usize, f32)> = Vec::with_capacity(nl * points * 4);
    for q in 0..nq {
        for hd in 0..heads {
            taps.clear();
            for (l, lv) in levels.iter().enumerate() {
                for p in 0..points {
                    let i = ((q * heads + hd) * nl + l) * points + p;
                    let gx = 2.0 * loc[2 * i] - 1.0;
                    let gy = 2.0 * loc[2 * i + 1] - 1.0;
                    let ix = ((gx + 1.0) * lv.w as f32 - 1.0) / 2.0;
                    let iy = ((gy + 1.0) * lv.h as f32 - 1.0) / 2.0;
                    if !(ix.is_finite() && iy.is_finite()) {
                        continue;
                    }
                    let x0 = libm::floorf(ix);
                    let y0 = libm::floorf(iy);
                    let fx = ix - x0;
                    let fy = iy - y0;
                    let a = attn[i];
                    for (tx, ty, tw) in [
                        (x0, y0, (1.0 - fx) * (1.0 - fy)),
                        (x0 + 1.0, y0, fx * (1.0 - fy)),
                        (x0, y0 + 1.0, (1.0 - fx) * fy),
                        (x0 + 1.0, y0 + 1.0, fx * fy),
                    ] {
                        if tx < 0.0 || ty < 0.0 || tx >= lv.w as f32 || ty >= lv.h as f32 {
                            continue;
                        }
                        let row = lv.start + ty as usize * lv.w + tx as usize;
                        let off = row * ld + hd * dh;
                        assert!(off + dh <= value.len(), "msda_sample: tap outside value");
                        taps.push((off, tw * a));
                    }
                }
            }
            let o = &mut out[q * ld + hd * dh..q * ld + (hd + 1) * dh];
            let mut d0 = 0;
            while d0 + 32 <= dh {
                let mut acc = [_mm256_setzero_ps(); 4];
                for &(off, w) in &taps {
                    let wv = _mm256_set1_ps(w);
                    for (x, a) in acc.iter_mut().enumerate() {
                        // SAFETY: off + dh ≤ value.len() (asserted) and
                        // d0 + 8x + 8 ≤ dh.
                        *a = _mm256_fmadd_ps(wv, unsafe { _mm256_loadu_ps(value.as_ptr().add(off + d0 + 8 * x)) }, *a);
                    }
                }
                for (x, a) in acc.iter().enumerate() {
                    // SAFETY: d0 + 8x + 8 ≤ dh = o.len().
                    unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(d0 + 8 * x), *a) };
                }
                d0 += 32;
            }
            while d0 + 8 <= dh {
                let mut a = _mm256_setzero_ps();
                for &(off, w) in &taps {
                    // SAFETY: off + dh ≤ value.len(), d0 + 8 ≤ dh.
                    a = _mm256_fmadd_ps(_mm256_set1_ps(w), unsafe { _mm256_loadu_ps(value.as_ptr().add(off + d0)) }, a);
                }
                // SAFETY: d0 + 8 ≤ dh = o.len().
                unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(d0), a) };
                d0 += 8;
            }
            for (d, od) in o.iter_mut().enumerate().skip(d0) {
                let mut t = 0.0;
                for &(off, w) in &taps {
                    t += w * value[off + d];
                }
                *od = t;
            }
        }
    }
}
