//! AVX2+FMA 6×16 GEMM micro-kernel: 12 ymm accumulators, two B vectors and
//! one broadcast A value per step.
//!
//! The depth loop is unrolled by four and the C tile's rows are prefetched
//! before it. `TRACKON_NO_OPT=gemm_avx2_unroll` runs the plain loop (one
//! step per iteration, no hint); both do the same FMAs in the same order
//! per accumulator, so the same bits. A software prefetch of the packed A
//! stream as well (4, 8, 16 steps ahead; the AVX-512 tile prefetches its
//! B stream) measured 2–5 % slower than leaving A to the hardware
//! prefetcher (`benches/README.md` round 18).

use super::blocked::MicroKernel;
use core::arch::x86_64::*;

/// The 6×16 AVX2+FMA tile. Only constructed after AVX2+FMA were detected.
pub(crate) struct Avx2Kernel {
    /// Run [`kernel_6x16`]'s unrolled depth loop; false: the plain one.
    unrolled: bool,
}

impl Avx2Kernel {
    /// The tile, with the unrolled loop unless
    /// `TRACKON_NO_OPT=gemm_avx2_unroll`.
    pub(crate) fn new() -> Self {
        Self {
            unrolled: crate::cpu::gemm_avx2_unroll(),
        }
    }
}

impl MicroKernel for Avx2Kernel {
    const MR: usize = 6;
    const NAME: &'static str = "avx2";
    const NR: usize = 16;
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
        // SAFETY: forwarded contract of `MicroKernel::run` (AVX2+FMA present).
        unsafe {
            if self.unrolled {
                kernel_6x16::<true>(kc, a, b, c, rs_c, alpha, beta, bias, relu)
            } else {
                kernel_6x16::<false>(kc, a, b, c, rs_c, alpha, beta, bias, relu)
            }
        }
    }
    #[inline]
    fn gelu(&self, x: &mut [f32]) {
        crate::simd::gelu_slice(x);
    }
    #[inline]
    fn pack_a_panel(&self, src: &[f32], rs: usize, kc: usize, dst: &mut [f32]) {
        super::blocked::pack_rows_fixed::<6>(src, rs, kc, dst);
    }
}

/// The micro-kernel body. With `UNROLLED` its depth loop runs four steps
/// per iteration and the C tile's rows are prefetched before it (C is
/// read, unless `beta == 0`, and written after the loop); without, one
/// step per iteration and no hint. Either way the same FMAs in the same
/// order per accumulator.
///
/// # Safety
/// As [`MicroKernel::run`]: `a` addresses `6·kc` floats, `b` `16·kc` floats,
/// `c` a 6×16 block with row stride `rs_c` (read unless `beta == 0`),
/// `bias` null or 16 floats; AVX2 and FMA must be available.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_6x16<const UNROLLED: bool>(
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
    let mut acc = [[_mm256_setzero_ps(); 2]; 6];
    let mut ap = a;
    let mut bp = b;
    let mut left = kc;
    if UNROLLED {
        for i in 0..6 {
            // A hint, never a fault; the address is only formed.
            _mm_prefetch::<_MM_HINT_T0>(c.wrapping_add(i * rs_c) as *const i8);
        }
        while left >= 4 {
            // SAFETY: at least four depth steps remain, so ap/bp and the
            // three steps after them stay inside the packed panels.
            unsafe {
                fma_step(&mut acc, ap, bp);
                fma_step(&mut acc, ap.add(6), bp.add(16));
                fma_step(&mut acc, ap.add(12), bp.add(32));
                fma_step(&mut acc, ap.add(18), bp.add(48));
                ap = ap.add(24);
                bp = bp.add(64);
            }
            left -= 4;
        }
    }
    for _ in 0..left {
        // SAFETY: a depth step remains, so ap/bp stay inside the panels.
        unsafe {
            fma_step(&mut acc, ap, bp);
            ap = ap.add(6);
            bp = bp.add(16);
        }
    }
    let va = _mm256_set1_ps(alpha);
    let vb = _mm256_set1_ps(beta);
    let zero = _mm256_setzero_ps();
    for (i, row) in acc.iter().enumerate() {
        for (h, &v) in row.iter().enumerate() {
            // SAFETY: row i, columns 8h..8h+8 are inside the 6×16 block;
            // bias (non-null) holds 16 floats.
            unsafe {
                let p = c.add(i * rs_c + 8 * h);
                let mut r = _mm256_mul_ps(va, v);
                if beta != 0.0 {
                    r = _mm256_fmadd_ps(vb, _mm256_loadu_ps(p), r);
                }
                if !bias.is_null() {
                    r = _mm256_add_ps(r, _mm256_loadu_ps(bias.add(8 * h)));
                }
                if relu {
                    r = _mm256_max_ps(r, zero);
                }
                _mm256_storeu_ps(p, r);
            }
        }
    }
}

/// One depth step of the tile: `acc[i] += a[i] · b[0..16]`.
///
/// # Safety
/// `a` addresses 6 floats and `b` 16; AVX2 and FMA must be available.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn fma_step(acc: &mut [[__m256; 2]; 6], a: *const f32, b: *const f32) {
    // SAFETY: as the caller promised.
    unsafe {
        let b0 = _mm256_loadu_ps(b);
        let b1 = _mm256_loadu_ps(b.add(8));
        for (i, row) in acc.iter_mut().enumerate() {
            let av = _mm256_broadcast_ss(&*a.add(i));
            row[0] = _mm256_fmadd_ps(av, b0, row[0]);
            row[1] = _mm256_fmadd_ps(av, b1, row[1]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;

    /// `n` deterministic values in about [−1, 1).
    fn probe(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(12_345);
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// The unrolled loop gives the plain loop's bits: every depth
    /// remainder mod 4, with and without beta, bias and ReLU, and a row
    /// stride wider than the tile.
    #[test]
    fn unrolled_loop_matches_plain_loop_bitwise() {
        if !crate::cpu::avx2() {
            return;
        }
        let rs_c = 21;
        for kc in [0usize, 1, 2, 3, 4, 5, 7, 8, 63, 192, 257] {
            let a = probe(6 * kc, 1);
            let b = probe(16 * kc, 2);
            let bias = probe(16, 3);
            let c0 = probe(6 * rs_c, 4);
            for (beta, with_bias, relu) in [
                (0.0f32, false, false),
                (1.0, true, false),
                (0.5, false, true),
                (1.0, true, true),
            ] {
                let bias_ptr = if with_bias {
                    bias.as_ptr()
                } else {
                    core::ptr::null()
                };
                let (mut plain, mut unrolled) = (c0.clone(), c0.clone());
                // SAFETY: AVX2+FMA checked above; a/b hold 6·kc / 16·kc
                // floats, C 6 rows of stride rs_c ≥ 16, bias 16 floats.
                unsafe {
                    kernel_6x16::<false>(
                        kc,
                        a.as_ptr(),
                        b.as_ptr(),
                        plain.as_mut_ptr(),
                        rs_c,
                        1.25,
                        beta,
                        bias_ptr,
                        relu,
                    );
                    kernel_6x16::<true>(
                        kc,
                        a.as_ptr(),
                        b.as_ptr(),
                        unrolled.as_mut_ptr(),
                        rs_c,
                        1.25,
                        beta,
                        bias_ptr,
                        relu,
                    );
                }
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&plain), bits(&unrolled), "kc {kc} beta {beta}");
                assert_ne!(bits(&plain), bits(&c0), "kc {kc}: tile not written");
            }
        }
    }
}
