//! Machine FMA peak (AVX2: 12 independent 8-lane chains; AVX-512F where
//! present: 16 independent 16-lane chains), 1 and 2 threads.
#![forbid(unsafe_code)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::time::Duration;

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("fma_peak");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    let iters = 2_000_000u64;
    for t in [1usize, 2] {
        g.throughput(Throughput::Elements(t as u64 * iters * 12 * 8 * 2));
        g.bench_function(BenchmarkId::new("avx2_fma", format!("t{t}")), |b| {
            b.iter(|| trackon_benches::peak::fma_peak_gflops(t, iters))
        });
        if trackon_benches::peak::fma512_peak_gflops(1, 1).is_some() {
            g.throughput(Throughput::Elements(t as u64 * iters * 16 * 16 * 2));
            g.bench_function(BenchmarkId::new("avx512_fma", format!("t{t}")), |b| {
                b.iter(|| trackon_benches::peak::fma512_peak_gflops(t, iters))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
