//! Peak-FLOPs probes: independent chains of FMAs (`trackon_kernels::cpu`'s
//! `fma_chains_avx2` and `fma_chains_avx512`), on 1..n threads.

use std::time::Instant;

/// Single-precision FLOP/s reached by `threads` threads each running
/// `iters` rounds of 12 independent 8-lane FMA chains (2 FLOPs per lane).
/// Returns `None` without AVX2+FMA.
pub fn fma_peak_gflops(threads: usize, iters: u64) -> Option<f64> {
    probe_gflops(
        threads,
        iters,
        12 * 8 * 2,
        trackon_kernels::cpu::fma_chains_avx2,
    )
}

/// [`fma_peak_gflops`] with 512-bit FMAs (16 chains of 16 lanes); `None`
/// without AVX-512F.
pub fn fma512_peak_gflops(threads: usize, iters: u64) -> Option<f64> {
    probe_gflops(
        threads,
        iters,
        16 * 16 * 2,
        trackon_kernels::cpu::fma_chains_avx512,
    )
}

/// GFLOP/s of `threads` threads each running `chains(iters)`, which does
/// `flops_per_iter` FLOPs a round (`None` if the probe cannot run here).
fn probe_gflops(
    threads: usize,
    iters: u64,
    flops_per_iter: u64,
    chains: fn(u64) -> Option<f32>,
) -> Option<f64> {
    chains(1)?;
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(move || std::hint::black_box(chains(iters)));
        }
    });
    let secs = t0.elapsed().as_secs_f64();
    let flops = threads as f64 * iters as f64 * flops_per_iter as f64;
    Some(flops / secs / 1e9)
}
