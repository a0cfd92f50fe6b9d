//! Peak-FLOPs probe: independent chains of 256-bit FMAs (AVX2+FMA), enough
//! of them to cover the FMA latency × throughput product, on 1..n threads.

use std::time::Instant;

/// Single-precision FLOP/s reached by `threads` threads each running
/// `iters` rounds of 12 independent 8-lane FMA chains (2 FLOPs per lane).
/// Returns `None` without AVX2+FMA.
pub fn fma_peak_gflops(threads: usize, iters: u64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return None;
        }
        let t0 = Instant::now();
        std::thread::scope(|s| {
            for _ in 0..threads {
                // SAFETY: AVX2+FMA were detected above.
                s.spawn(move || std::hint::black_box(unsafe { fma_chains(iters) }));
            }
        });
        let secs = t0.elapsed().as_secs_f64();
        let flops = threads as f64 * iters as f64 * 12.0 * 8.0 * 2.0;
        Some(flops / secs / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (threads, iters);
        None
    }
}

/// # Safety
/// Requires AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let a = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(1.0); 12];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    let mut out = [0.0f32; 8];
    // SAFETY: out holds 8 floats.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out.iter().sum()
}
