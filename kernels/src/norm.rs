//! LayerNorm, BatchNorm (inference) and L2 normalisation.

/// LayerNorm over each row of `d` values of `x`, in place:
/// `(x − mean)/sqrt(var + eps)·gamma + beta` with the biased variance.
pub fn layer_norm(x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32], eps: f32) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe { crate::simd::avx2::layer_norm_inplace(x, d, gamma, beta, eps) };
    }
    layer_norm_scalar(x, d, gamma, beta, eps);
}

/// Scalar twin of [`layer_norm`].
pub fn layer_norm_scalar(x: &mut [f32], d: usize, gamma: &[f32], beta: &[f32], eps: f32) {
    for row in x.chunks_exact_mut(d) {
        let mean = row.iter().sum::<f32>() / d as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
        let inv = 1.0 / libm::sqrtf(var + eps);
        for (i, v) in row.iter_mut().enumerate() {
            *v = (*v - mean) * inv * gamma[i] + beta[i];
        }
    }
}

/// LayerNorm of `x` (rows of `d`) written to `out` (same shape).
pub fn layer_norm_to(x: &[f32], out: &mut [f32], d: usize, gamma: &[f32], beta: &[f32], eps: f32) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        assert_eq!(
            x.len(),
            out.len(),
            "layer_norm_to: x and out differ in length"
        );
        // SAFETY: AVX2+FMA were detected.
        return unsafe { crate::simd::avx2::layer_norm_to(x, out, d, gamma, beta, eps) };
    }
    out.copy_from_slice(x);
    layer_norm_scalar(out, d, gamma, beta, eps);
}

/// Inference BatchNorm parameters.
#[derive(Clone, Copy, Debug)]
pub struct BatchNorm<'a> {
    /// Scale `(C)`.
    pub weight: &'a [f32],
    /// Shift `(C)`.
    pub bias: &'a [f32],
    /// Running mean `(C)`.
    pub mean: &'a [f32],
    /// Running variance `(C)`.
    pub var: &'a [f32],
    /// Epsilon added to the variance.
    pub eps: f32,
}

/// BatchNorm (eval) on a `(C, HW)` map, in place:
/// `(x − mean)/sqrt(var + eps)·w + b`.
pub fn batch_norm_chw(x: &mut [f32], c: usize, bn: &BatchNorm<'_>) {
    let hw = x.len() / c;
    for ch in 0..c {
        batch_norm_plane(&mut x[ch * hw..(ch + 1) * hw], ch, bn);
    }
}

/// [`batch_norm_chw`] of one channel's plane `x`, channel `ch`.
pub fn batch_norm_plane(x: &mut [f32], ch: usize, bn: &BatchNorm<'_>) {
    let inv = 1.0 / libm::sqrtf(bn.var[ch] + bn.eps);
    let (m, w, b) = (bn.mean[ch], bn.weight[ch], bn.bias[ch]);
    for v in x {
        *v = (*v - m) * inv * w + b;
    }
}

/// Divides each row of `d` values by `max(‖row‖₂, eps)` (PyTorch
/// `F.normalize`), in place.
pub fn l2_normalize_rows(x: &mut [f32], d: usize, eps: f32) {
    for row in x.chunks_exact_mut(d) {
        let n = libm::sqrtf(row.iter().map(|v| v * v).sum::<f32>()).max(eps);
        for v in row.iter_mut() {
            *v /= n;
        }
    }
}

/// GroupNorm on a `(C, HW)` map, in place (PyTorch `nn.GroupNorm`):
/// per group of `C / groups` channels, `(x − mean)/sqrt(var + eps)` with
/// the biased variance over the group's `C/groups · HW` values (accumulated
/// in f64), then `·gamma[c] + beta[c]`. The groups run on `par`'s threads,
/// each exactly as on one (`TRACKON_NO_OPT=gn_par`: one thread).
///
/// # Panics
/// If `c` is not a multiple of `groups` or the slices are short.
pub fn group_norm_chw(
    x: &mut [f32],
    c: usize,
    groups: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    par: crate::Par,
) {
    assert!(
        groups > 0 && c.is_multiple_of(groups) && gamma.len() >= c && beta.len() >= c,
        "group_norm_chw: shapes"
    );
    let hw = x.len() / c;
    let cg = c / groups;
    let group = |g: usize, block: &mut [f32]| {
        let n = block.len() as f64;
        let mean = block.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = block
            .iter()
            .map(|&v| {
                let d = v as f64 - mean;
                d * d
            })
            .sum::<f64>()
            / n;
        let inv = 1.0 / libm::sqrt(var + eps as f64);
        for (k, ch) in block.chunks_exact_mut(hw).enumerate() {
            let (w, b) = (gamma[g * cg + k], beta[g * cg + k]);
            for v in ch {
                *v = ((*v as f64 - mean) * inv) as f32 * w + b;
            }
        }
    };
    let par = if crate::cpu::opt_enabled("gn_par") {
        par
    } else {
        crate::Par::Seq
    };
    crate::par::run_chunks_on(par, groups, &mut x[..groups * cg * hw], cg * hw, &group);
}
