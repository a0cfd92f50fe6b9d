//! Attention: 405 queries × 12288 keys (256 wide, 8 heads of 32; the query
//! decoder's cross-attention), 405 sequences of 49 tokens (the rerank
//! blocks' shape, 8 heads of 32) and the ViT self-attention (973 × 973, 384
//! wide, 6 heads of 64), ours (flash: AVX-512F where the CPU has it, else
//! AVX2), the AVX2 path alone (`avx2/t1`, `avx2/t2`, on AVX-512 CPUs) and the scalar
//! twin; FLOPs =
//! 4·nq·nk·D per sequence. Filter with e.g. `-- 405x12288` or `-- ours/t1`.
#![forbid(unsafe_code)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::time::Duration;
use trackon_benches::{ATTENTION_SHAPES, AttnCase};
use trackon_kernels::Par;
use trackon_kernels::attention::{attention, attention_avx2, attention_scalar};

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("attention");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    for (name, batch, nq, nk, heads, dh) in ATTENTION_SHAPES {
        let AttnCase {
            q,
            k,
            v,
            mut out,
            shape: s,
            flops,
        } = AttnCase::new(batch, nq, nk, heads, dh);
        let d = heads * dh;
        g.throughput(Throughput::Elements(flops as u64));
        for (tag, par) in [("t1", Par::Seq), ("t2", Par::Rayon(2))] {
            g.bench_function(BenchmarkId::new(format!("ours/{tag}"), name), |b| {
                b.iter(|| attention(&q, &k, &v, None, &s, &mut out, par))
            });
        }
        // the AVX2 path alone (the dispatched one may be AVX-512)
        if trackon_kernels::cpu::has_avx512f() {
            for (tag, par) in [("t1", Par::Seq), ("t2", Par::Rayon(2))] {
                g.bench_function(BenchmarkId::new(format!("avx2/{tag}"), name), |b| {
                    b.iter(|| attention_avx2(&q, &k, &v, None, &s, &mut out, par))
                });
            }
        }
        // the scalar twin on the long case takes seconds per call
        if batch * nq * nk * d <= 405 * 3000 * 256 {
            g.bench_function(BenchmarkId::new("scalar/t1", name), |b| {
                b.iter(|| attention_scalar(&q, &k, &v, None, &s, &mut out))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
