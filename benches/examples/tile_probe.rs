//! The AVX-512F 12×32 register tile's own ceiling (L1-resident panels, no
//! packing) beside the AVX-512 FMA peak, best of N, single thread:
//! `cargo run --release -p trackon-benches --example tile_probe [reps]`.
#![forbid(unsafe_code)]

use std::time::Instant;

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let Some(_) = trackon_kernels::gemm::avx512_tile_probe(8, 1) else {
        println!("no AVX-512F on this CPU");
        return;
    };
    let peak = (0..rounds)
        .filter_map(|_| trackon_benches::peak::fma512_peak_gflops(1, 20_000_000))
        .fold(0.0f64, f64::max);
    println!("peak avx-512 fma, 1 thread: {peak:.1} GFLOP/s");
    for kc in [128usize, 192, 256, 384] {
        let reps = 200_000_000 / (kc * 24);
        let best = (0..rounds)
            .map(|_| {
                let t = Instant::now();
                let x = trackon_kernels::gemm::avx512_tile_probe(kc, reps);
                std::hint::black_box(x);
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min);
        let g = (reps * kc * 12 * 32 * 2) as f64 / best / 1e9;
        println!(
            "tile 12x32, kc {kc}: {g:.1} GFLOP/s ({:.0} % of peak)",
            100.0 * g / peak
        );
    }
}
