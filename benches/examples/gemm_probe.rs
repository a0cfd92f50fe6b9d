//! Best-of-N timing of our blocked GEMM (widest tile, and the AVX2 tile),
//! the dispatched `linear` and faer at the model's shapes, beside the FMA
//! peak probe: a quick, contention-robust check
//! (`cargo run --release -p trackon-benches --example gemm_probe [reps]`).
//! The variants run interleaved, one call each per round, so that a burst
//! of contention on the shared host slows all of them alike.
#![forbid(unsafe_code)]

use trackon_benches::{rand_vec, time};
use trackon_kernels::Par;
use trackon_kernels::gemm::{
    Act, MatMut, MatRef, gemm_blocked, gemm_blocked_avx2, gemm_faer, linear,
};

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    for t in [1usize, 2] {
        let p = (0..5)
            .map(|_| trackon_benches::peak::fma_peak_gflops(t, 20_000_000).unwrap_or(0.0))
            .fold(0.0, f64::max);
        println!("peak avx2 fma, {t} thread(s): {p:.1} GFLOP/s");
        if let Some(p512) = (0..5)
            .map(|_| trackon_benches::peak::fma512_peak_gflops(t, 20_000_000))
            .try_fold(0.0f64, |a, x| x.map(|x| a.max(x)))
        {
            println!("peak avx-512 fma, {t} thread(s): {p512:.1} GFLOP/s");
        }
    }
    println!(
        "shape (m x k x n) | threads | ours | ours avx2 | dispatched | faer  (GFLOP/s, best of {reps})"
    );
    for (m, k, n) in [
        (12288, 384, 256),
        (973, 384, 1152),
        (973, 1536, 384),
        (4032, 384, 384),
        (19845, 256, 1024),
        (405, 256, 256),
        // Track-On2's memory attention: 405 queries x 73 rows, D = 256
        (29565, 256, 768),
        (29565, 256, 1024),
        (29565, 1024, 256),
    ] {
        let x = rand_vec(m * k, 1);
        let w = rand_vec(n * k, 2);
        let mut y = vec![0.0f32; m * n];
        let fl = 2.0 * (m * n * k) as f64 / 1e9;
        for (t, par) in [(1, Par::Seq), (2, Par::Rayon(2))] {
            let a = MatRef::row_major(&x, m, k);
            let b = MatRef::row_major(&w, n, k).t();
            let mut best = [f64::INFINITY; 4];
            for _ in 0..=reps {
                let times = [
                    time(|| gemm_blocked(1.0, a, b, 0.0, MatMut::row_major(&mut y, m, n), par)),
                    time(|| {
                        gemm_blocked_avx2(1.0, a, b, 0.0, MatMut::row_major(&mut y, m, n), par)
                    }),
                    time(|| linear(&x, m, k, &w, n, None, Act::None, &mut y, par)),
                    time(|| gemm_faer(1.0, a, b, 0.0, MatMut::row_major(&mut y, m, n), par)),
                ];
                for (b, t) in best.iter_mut().zip(times) {
                    *b = b.min(t);
                }
            }
            println!(
                "{m}x{k}x{n} | {t} | {:.1} | {:.1} | {:.1} | {:.1}",
                fl / best[0],
                fl / best[1],
                fl / best[2],
                fl / best[3]
            );
        }
    }
}
