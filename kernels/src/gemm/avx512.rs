//! AVX-512F 12×32 GEMM micro-kernel and its packers.
//!
//! The tile keeps 24 zmm accumulators; one depth step loads two B vectors
//! and broadcasts twelve A values, 24 FMAs for 14 loads, which keeps both
//! 512-bit FMA units of the core busy. (Folding the broadcasts into the
//! FMAs as `{1to16}` memory operands, 26 loads a step, measured ~8 % slower.)
//! The packers transpose 8 columns at a time in registers instead of
//! scattering one float at a time, and prefetch the next panel's rows.

use super::blocked::MicroKernel;
use crate::simd::avx2::{transpose4x8, transpose8};
use core::arch::x86_64::*;

/// The 12×32 AVX-512F tile. Only constructed after AVX-512F (with AVX2+FMA)
/// was detected.
pub(crate) struct Avx512Kernel;

/// Tile rows.
const MR: usize = 12;
/// Tile columns (two 16-lane vectors).
const NR: usize = 32;

impl MicroKernel for Avx512Kernel {
    const MR: usize = MR;
    const NAME: &'static str = "avx512";
    const NR: usize = NR;
    // A depth of 256 keeps k = 256 products in one pass over C (measured
    // 30 % faster at 19845×256×1024 than 2 × 128); the A panel (12 KiB)
    // stays in the 48 KiB L1 while the B panels stream from L2 (2 MiB).
    const KC: usize = 256;
    const MC: usize = 288;
    const A_PANEL_OUTER: bool = true;
    #[inline]
    unsafe fn run(
        &self,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        rs_c: usize,
        alpha: f32,
        beta: f32,
        bias: *const f32,
        relu: bool,
    ) {
        // SAFETY: forwarded contract of `MicroKernel::run` (AVX-512F present).
        unsafe { kernel_12x32(kc, a, b, c, rs_c, alpha, beta, bias, relu) }
    }
    #[inline]
    fn gelu(&self, x: &mut [f32]) {
        crate::simd::gelu_slice(x);
    }
    #[inline]
    fn pack_a_panel(&self, src: &[f32], rs: usize, kc: usize, dst: &mut [f32]) {
        // SAFETY: AVX2 is present (implied by the constructor's check).
        unsafe { pack_rows_simd::<MR>(src, rs, kc, dst) };
    }
    #[inline]
    fn pack_b_panel(&self, src: &[f32], cs: usize, kc: usize, dst: &mut [f32]) {
        // SAFETY: AVX2 is present (implied by the constructor's check).
        unsafe { pack_rows_simd::<NR>(src, cs, kc, dst) };
    }
}

/// The micro-kernel body.
///
/// # Safety
/// As [`MicroKernel::run`]: `a` addresses `12·kc` floats, `b` `32·kc` floats,
/// `c` a 12×32 block with row stride `rs_c` (read unless `beta == 0`),
/// `bias` null or 32 floats; AVX-512F must be available.
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_12x32(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rs_c: usize,
    alpha: f32,
    beta: f32,
    bias: *const f32,
    relu: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    let mut ap = a;
    let mut bp = b;
    // The C tile (written once at the end) is prefetched one line at a
    // time, spread over the loop: 24 prefetches at once would hold the line
    // fill buffers that the A stream from L2 needs. Prefetch never faults.
    let lines = 2 * MR;
    let step = kc / lines;
    for l in 0..lines {
        let line = c.wrapping_add((l / 2) * rs_c + (l % 2) * 16) as *const i8;
        _mm_prefetch::<_MM_HINT_T0>(line);
        for _ in 0..step {
            // SAFETY: fewer than kc steps in all, so ap/bp stay inside the
            // packed panels.
            unsafe { fma_step(&mut acc, ap, bp) };
            ap = ap.wrapping_add(MR);
            bp = bp.wrapping_add(NR);
        }
    }
    for _ in lines * step..kc {
        // SAFETY: as above.
        unsafe { fma_step(&mut acc, ap, bp) };
        ap = ap.wrapping_add(MR);
        bp = bp.wrapping_add(NR);
    }
    let va = _mm512_set1_ps(alpha);
    let vb = _mm512_set1_ps(beta);
    let zero = _mm512_setzero_ps();
    for (i, row) in acc.iter().enumerate() {
        for (h, &v) in row.iter().enumerate() {
            // SAFETY: row i, columns 16h..16h+16 are inside the 12×32 block;
            // bias (non-null) holds 32 floats.
            unsafe {
                let p = c.add(i * rs_c + 16 * h);
                let mut r = _mm512_mul_ps(va, v);
                if beta != 0.0 {
                    r = _mm512_fmadd_ps(vb, _mm512_loadu_ps(p), r);
                }
                if !bias.is_null() {
                    r = _mm512_add_ps(r, _mm512_loadu_ps(bias.add(16 * h)));
                }
                if relu {
                    r = _mm512_max_ps(r, zero);
                }
                _mm512_storeu_ps(p, r);
            }
        }
    }
}

/// How far ahead (floats: 16 depth steps) [`fma_step`] prefetches B.
const B_AHEAD: usize = 16 * NR;

/// One depth step of the tile: `acc[i] += a[i] · b[0..32]`.
///
/// # Safety
/// `a` addresses 12 floats and `b` 32; AVX-512F must be available.
#[target_feature(enable = "avx512f,avx2,fma")]
#[inline]
unsafe fn fma_step(acc: &mut [[__m512; 2]; MR], a: *const f32, b: *const f32) {
    // The B panels stream from L2: fetch the two lines 16 steps ahead
    // (measured 4-8 % faster than leaving it to the hardware prefetcher).
    // Past the panel's end they are the next panel's first lines, which the
    // next tile reads. Prefetch never faults.
    _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(B_AHEAD) as *const i8);
    _mm_prefetch::<_MM_HINT_T0>(b.wrapping_add(B_AHEAD + 16) as *const i8);
    // SAFETY: as the caller promised.
    unsafe {
        let b0 = _mm512_loadu_ps(b);
        let b1 = _mm512_loadu_ps(b.add(16));
        for (i, row) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_ps(*a.add(i));
            row[0] = _mm512_fmadd_ps(av, b0, row[0]);
            row[1] = _mm512_fmadd_ps(av, b1, row[1]);
        }
    }
}

/// Packs `R` rows side by side: `dst[p·R + i] = src[i·stride + p]` for
/// `i < R`, `p < kc` (`R` a multiple of 4). Eight columns at a time go
/// through 8×8 (and one 4×8) register transposes; the tail is copied element
/// by element. The rows of the next panel (`R` rows further) are prefetched
/// on the way: twelve or more short row streams are too many for the
/// hardware prefetcher to pick up.
///
/// # Safety
/// AVX2 must be available.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_rows_simd<const R: usize>(
    src: &[f32],
    stride: usize,
    kc: usize,
    dst: &mut [f32],
) {
    const { assert!(R.is_multiple_of(4) && R <= 32) };
    assert!(
        kc == 0 || ((R - 1) * stride + kc <= src.len() && dst.len() >= R * kc),
        "pack_rows_simd: panel shape"
    );
    let next = src.as_ptr().wrapping_add(R * stride);
    let full = kc / 8 * 8;
    for p in (0..full).step_by(8) {
        if p % 16 == 0 {
            for i in 0..R {
                // Prefetch never faults, whatever the address.
                _mm_prefetch::<_MM_HINT_T0>(next.wrapping_add(i * stride + p) as *const i8);
            }
        }
        let mut g = 0;
        while g < R {
            let h = if R - g >= 8 { 8 } else { 4 };
            // SAFETY: rows g..g+h are below R, p + 8 <= kc, so every load
            // reads 8 floats of a row inside src (asserted above); every
            // store writes inside dst[p·R .. (p+8)·R].
            unsafe {
                let l: [__m256; 8] = core::array::from_fn(|i| {
                    if i < h {
                        _mm256_loadu_ps(src.as_ptr().add((g + i) * stride + p))
                    } else {
                        _mm256_setzero_ps()
                    }
                });
                let d = dst.as_mut_ptr().add(p * R + g);
                if h == 8 {
                    let t = transpose8(&l);
                    for (q, v) in t.iter().enumerate() {
                        _mm256_storeu_ps(d.add(q * R), *v);
                    }
                } else {
                    let t = transpose4x8(&l[..4]);
                    for (q, v) in t.iter().enumerate() {
                        _mm_storeu_ps(d.add(q * R), *v);
                    }
                }
            }
            g += h;
        }
    }
    for p in full..kc {
        for i in 0..R {
            dst[p * R + i] = src[i * stride + p];
        }
    }
}
