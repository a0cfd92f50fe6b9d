//! Best-of-N attention at the model's shapes beside the dispatched GEMM of
//! the same FLOPs (`q·Kᵀ` of 405×12288 as one `linear`, 405×256 · 256×12288,
//! counted twice), variants interleaved call by call:
//! `cargo run --release -p trackon-benches --example attention_probe [reps]`.
//! One shape beyond the model's: the cross-attention's 405 × 12288 with 4
//! heads of 64 instead of 8 of 32 (the same FLOPs), which shows what the
//! per-score work (scale, max, `exp2`, running sum) costs at head width 32.
#![forbid(unsafe_code)]

use trackon_benches::{ATTENTION_SHAPES, AttnCase, time};
use trackon_kernels::Par;
use trackon_kernels::attention::{attention, attention_avx2};
use trackon_kernels::gemm::{Act, linear};

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(7);
    println!("shape | threads | ours | avx2 | gemm of the same FLOPs  (GFLOP/s, best of {reps})");
    // the same FLOPs as the cross-attention at twice its head width
    let wide_heads = ("405x12288 (4 heads of 64)", 1, 405, 12288, 4, 64);
    for (name, batch, nq, nk, heads, dh) in ATTENTION_SHAPES.into_iter().chain([wide_heads]) {
        let AttnCase {
            q,
            k,
            v,
            mut out,
            shape: s,
            flops,
        } = AttnCase::new(batch, nq, nk, heads, dh);
        let d = heads * dh;
        // the same FLOPs as one GEMM: (batch·nq) × d times d × nk, twice
        let (gm, gk, gn) = (batch * nq, d, nk);
        let mut scores = vec![0.0f32; gm * gn];
        let fl = flops / 1e9;
        for (t, par) in [(1, Par::Seq), (2, Par::Rayon(2))] {
            let mut best = [f64::INFINITY; 3];
            for _ in 0..=reps {
                let times = [
                    time(|| attention(&q, &k, &v, None, &s, &mut out, par)),
                    time(|| {
                        attention_avx2(&q, &k, &v, None, &s, &mut out, par);
                    }),
                    2.0 * time(|| {
                        linear(
                            &q,
                            gm,
                            gk,
                            &k[..gn * gk],
                            gn,
                            None,
                            Act::None,
                            &mut scores,
                            par,
                        )
                    }),
                ];
                for (b, t) in best.iter_mut().zip(times) {
                    *b = b.min(t);
                }
            }
            println!(
                "{name} | {t} | {:.1} | {:.1} | {:.1}",
                fl / best[0],
                fl / best[1],
                fl / best[2]
            );
        }
    }
}
