//! Peak-FLOPs probe: independent chains of 256-bit FMAs (AVX2+FMA,
//! `trackon_kernels::cpu::fma_chains_avx2`), on 1..n threads.

use std::time::Instant;

/// Single-precision FLOP/s reached by `threads` threads each running
/// `iters` rounds of 12 independent 8-lane FMA chains (2 FLOPs per lane).
/// Returns `None` without AVX2+FMA.
pub fn fma_peak_gflops(threads: usize, iters: u64) -> Option<f64> {
    trackon_kernels::cpu::fma_chains_avx2(1)?;
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(move || std::hint::black_box(trackon_kernels::cpu::fma_chains_avx2(iters)));
        }
    });
    let secs = t0.elapsed().as_secs_f64();
    let flops = threads as f64 * iters as f64 * 12.0 * 8.0 * 2.0;
    Some(flops / secs / 1e9)
}

/// [`fma_peak_gflops`] with 512-bit FMAs (16 chains of 16 lanes); `None`
/// without AVX-512F.
pub fn fma512_peak_gflops(threads: usize, iters: u64) -> Option<f64> {
    trackon_kernels::cpu::fma_chains_avx512(1)?;
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(move || std::hint::black_box(trackon_kernels::cpu::fma_chains_avx512(iters)));
        }
    });
    let secs = t0.elapsed().as_secs_f64();
    let flops = threads as f64 * iters as f64 * 16.0 * 16.0 * 2.0;
    Some(flops / secs / 1e9)
}
