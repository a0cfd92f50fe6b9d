//! Element-wise activations and row softmax (AVX2+FMA dispatched, with
//! scalar twins `*_scalar`).

/// Exact GELU `0.5·x·(1 + erf(x/√2))`, in place. The AVX2 path evaluates
/// `erf` with libm's own algorithm (within 1e-6 relative of `erff`).
pub fn gelu(x: &mut [f32]) {
    crate::simd::gelu_slice(x);
}

/// [`gelu`] with its `erf` form chosen here rather than by
/// `TRACKON_NO_OPT=erf_fused`: `fused` picks the one-rational form (the
/// default), else the form that evaluates every range and blends. The two
/// agree bit for bit (tested); without AVX2 both are the scalar twin.
pub fn gelu_erf_form(x: &mut [f32], fused: bool) {
    crate::simd::gelu_slice_with(x, fused);
}

/// Scalar twin of [`gelu`] (libm `erff`).
pub fn gelu_slice_scalar(x: &mut [f32]) {
    for v in x {
        *v = gelu_scalar(*v);
    }
}

/// Exact (erf) GELU of one value.
#[inline]
pub fn gelu_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * core::f32::consts::FRAC_1_SQRT_2))
}

/// `max(x, 0)`, in place.
pub fn relu(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { crate::simd::avx2::relu(x) };
    }
    relu_scalar(x);
}

/// Scalar twin of [`relu`].
pub fn relu_scalar(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// SwiGLU's gated product `h ← h · silu(g) = h · g / (1 + e^(−g))`,
/// element by element over `min(h.len(), g.len())` values (AVX2+FMA
/// dispatched; the AVX2 `e^x` is within about 1 ulp of libm's, and for
/// `g < −87.3`, where its range ends, the product is `±0` instead of a
/// value under 1e-36).
pub fn silu_mul(h: &mut [f32], g: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { crate::simd::avx2::silu_mul(h, g) };
    }
    silu_mul_scalar(h, g);
}

/// Scalar twin of [`silu_mul`] (libm `expf`).
pub fn silu_mul_scalar(h: &mut [f32], g: &[f32]) {
    for (hi, &gi) in h.iter_mut().zip(g) {
        *hi *= gi / (1.0 + libm::expf(-gi));
    }
}

/// `tanh`, in place.
pub fn tanh(x: &mut [f32]) {
    for v in x {
        *v = libm::tanhf(*v);
    }
}

/// Logistic sigmoid of one value.
#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

/// Softmax over each row of `n` values of `x` (`x.len()` a multiple of `n`),
/// in place, max-subtracted.
pub fn softmax_rows(x: &mut [f32], n: usize) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { crate::simd::avx2::softmax_rows(x, n) };
    }
    softmax_rows_scalar(x, n);
}

/// Scalar twin of [`softmax_rows`].
pub fn softmax_rows_scalar(x: &mut [f32], n: usize) {
    for row in x.chunks_exact_mut(n) {
        let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut s = 0.0;
        for v in row.iter_mut() {
            *v = libm::expf(*v - m);
            s += *v;
        }
        let inv = 1.0 / s;
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}
