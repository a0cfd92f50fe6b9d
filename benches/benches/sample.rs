//! Deformable sampling: 6480 queries (405 × 16 rerank copies), 8 heads,
//! 4 levels × 4 points over the four levels of a 96×128 map (D = 256),
//! ours vs the scalar twin; throughput in gathered bytes (4 taps × dh floats
//! per (query, head, level, point)) beside a memcpy of the value pyramid.
#![forbid(unsafe_code)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::time::Duration;
use trackon_benches::rand_vec;
use trackon_kernels::sample::{Level, msda_sample, msda_sample_scalar};

fn bench(c: &mut Criterion) {
    let (heads, dh, points) = (8usize, 32usize, 4usize);
    let ld = heads * dh;
    let (h, w) = (96usize, 128usize);
    let mut levels = Vec::new();
    let mut start = 0;
    for k in [1usize, 2, 4, 8] {
        levels.push(Level {
            h: h / k,
            w: w / k,
            start,
        });
        start += (h / k) * (w / k);
    }
    let nq = 6480;
    let value = rand_vec(start * ld, 1);
    let n = nq * heads * levels.len() * points;
    // as in the model: each query samples around its own reference point
    // (offsets of a few cells), reference points spread over the map
    let refs = rand_vec(2 * nq, 4);
    let offs = rand_vec(2 * n, 2);
    let per_q = heads * levels.len() * points;
    let loc: Vec<f32> = (0..n)
        .flat_map(|i| {
            let q = i / per_q;
            let (rx, ry) = (0.5 + 0.45 * refs[2 * q], 0.5 + 0.45 * refs[2 * q + 1]);
            [
                rx + offs[2 * i] * 4.0 / w as f32,
                ry + offs[2 * i + 1] * 4.0 / h as f32,
            ]
        })
        .collect();
    let attn: Vec<f32> = rand_vec(n, 3).iter().map(|x| x.abs() / 16.0).collect();
    let mut out = vec![0.0f32; nq * ld];
    let bytes = (n * 4 * dh * 4) as u64;
    let mut g = c.benchmark_group("msda_sample");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function(BenchmarkId::new("ours", "6480q_4lvl_96x128"), |b| {
        b.iter(|| {
            msda_sample(
                &value, &levels, heads, dh, points, nq, &loc, &attn, &mut out,
            )
        })
    });
    g.bench_function(BenchmarkId::new("scalar", "6480q_4lvl_96x128"), |b| {
        b.iter(|| {
            msda_sample_scalar(
                &value, &levels, heads, dh, points, nq, &loc, &attn, &mut out,
            )
        })
    });
    // memcpy baseline: copying the whole value pyramid (streaming bandwidth)
    let mut dst = vec![0.0f32; value.len()];
    g.throughput(Throughput::Bytes((value.len() * 4) as u64));
    g.bench_function(BenchmarkId::new("memcpy", "value_pyramid"), |b| {
        b.iter(|| dst.copy_from_slice(&value))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
