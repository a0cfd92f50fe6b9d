//! Run-time dispatch of the element-wise and row kernels between their
//! AVX2+FMA bodies ([`avx2`]) and their scalar twins.

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;

/// Exact GELU in place (dispatched; the `erf` form as
/// `TRACKON_NO_OPT=erf_fused` says).
#[inline]
pub(crate) fn gelu_slice(x: &mut [f32]) {
    gelu_slice_with(x, crate::cpu::erf_fused());
}

/// [`gelu_slice`] with the `erf` form chosen by the caller (`fused`: the
/// one-rational [`avx2::erf_ps_fused`], else the blended
/// [`avx2::erf_ps_blend`]), for the test that compares the two bit for bit;
/// the scalar twin without AVX2.
#[inline]
pub(crate) fn gelu_slice_with(x: &mut [f32], fused: bool) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { avx2::gelu(x, fused) };
    }
    let _ = fused;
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
