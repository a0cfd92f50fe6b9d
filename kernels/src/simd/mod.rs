//! Run-time dispatch of the element-wise and row kernels between their
//! AVX2+FMA bodies ([`avx2`]) and their scalar twins.

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;

/// Exact GELU in place (dispatched).
#[inline]
pub(crate) fn gelu_slice(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { avx2::gelu(x) };
    }
    crate::activation::gelu_slice_scalar(x);
}

/// `y += alpha·x` (dispatched).
#[inline]
pub(crate) fn axpy(alpha: f32, x: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { avx2::axpy(alpha, x, y) };
    }
    for (d, s) in y.iter_mut().zip(x) {
        *d += alpha * s;
    }
}
