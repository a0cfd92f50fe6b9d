//! Exact GELU over one ViT-S MLP hidden layer (973 tokens × 1536): the
//! one-rational `erf` (the default), the blended form it replaces
//! (`TRACKON_NO_OPT=erf_fused`), and the libm scalar twin; throughput in
//! elements. Inputs spread over [-4, 4], where all four of `erf`'s ranges
//! occur.
#![forbid(unsafe_code)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::time::Duration;
use trackon_benches::rand_vec;
use trackon_kernels::activation::{gelu_erf_form, gelu_slice_scalar};

const SCALE: f32 = 4.0;

fn bench(c: &mut Criterion) {
    let n = 973 * 1536;
    let x: Vec<f32> = rand_vec(n, 9).iter().map(|v| v * SCALE).collect();
    let mut y = x.clone();
    let mut g = c.benchmark_group("gelu");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    g.throughput(Throughput::Elements(n as u64));
    for (name, fused) in [("fused_erf", true), ("blended_erf", false)] {
        g.bench_function(BenchmarkId::new(name, "973x1536"), |b| {
            b.iter(|| {
                y.copy_from_slice(&x);
                gelu_erf_form(&mut y, fused);
            })
        });
    }
    g.bench_function(BenchmarkId::new("scalar", "973x1536"), |b| {
        b.iter(|| {
            y.copy_from_slice(&x);
            gelu_slice_scalar(&mut y);
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
