//! AVX2+FMA 6×16 GEMM micro-kernel: 12 ymm accumulators, two B vectors and
//! one broadcast A value per step.

use super::blocked::MicroKernel;
use core::arch::x86_64::*;

/// The 6×16 AVX2+FMA tile. Only constructed after AVX2+FMA were detected.
pub(crate) struct Avx2Kernel;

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
        unsafe { kernel_6x16(kc, a, b, c, rs_c, alpha, beta, bias, relu) }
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

/// The micro-kernel body.
///
/// # Safety
/// As [`MicroKernel::run`]: `a` addresses `6·kc` floats, `b` `16·kc` floats,
/// `c` a 6×16 block with row stride `rs_c` (read unless `beta == 0`),
/// `bias` null or 16 floats; AVX2 and FMA must be available.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_6x16(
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
    for _ in 0..kc {
        // SAFETY: p < kc, so ap/bp stay inside the packed panels.
        unsafe {
            let b0 = _mm256_loadu_ps(bp);
            let b1 = _mm256_loadu_ps(bp.add(8));
            for (i, row) in acc.iter_mut().enumerate() {
                let av = _mm256_broadcast_ss(&*ap.add(i));
                row[0] = _mm256_fmadd_ps(av, b0, row[0]);
                row[1] = _mm256_fmadd_ps(av, b1, row[1]);
            }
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
