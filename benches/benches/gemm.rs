//! GEMM (as `linear`: `y = x·Wᵀ`) at the model's shapes `m × k × n`: our
//! blocked driver with the widest tile the CPU has (`gemm_blocked`: the
//! AVX-512F 12×32 tile where present), with the AVX2+FMA 6×16 tile
//! (`gemm_blocked_avx2`, what an AVX2-only CPU runs), the dispatched
//! `linear`, and plain faer, 1 and 2 threads; throughput in FLOPs (2·m·n·k).
//! Group `prepacked`: `linear` (packs the weight on every call) against
//! `linear_prepacked` (weight packed once) at the per-chunk shapes of the
//! memory attention and deformable blocks, one thread (as the chunks run).
#![forbid(unsafe_code)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::time::Duration;
use trackon_benches::rand_vec;
use trackon_kernels::Par;
use trackon_kernels::gemm::{
    Act, MatMut, MatRef, PackedWeight, gemm_blocked, gemm_blocked_avx2, gemm_faer, linear,
    linear_prepacked,
};

/// (m, k, n): token projection, ViT qkv, ViT fc2, adapter tokens,
/// rerank FFN, query decoder projection.
const SHAPES: [(usize, usize, usize); 6] = [
    (12288, 384, 256),
    (973, 384, 1152),
    (973, 1536, 384),
    (4032, 384, 384),
    (19845, 256, 1024),
    (405, 256, 256),
];

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("gemm");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    for (m, k, n) in SHAPES {
        let x = rand_vec(m * k, 1);
        let w = rand_vec(n * k, 2);
        let mut y = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        let name = format!("{m}x{k}x{n}");
        for (tag, par) in [("t1", Par::Seq), ("t2", Par::Rayon(2))] {
            g.bench_function(BenchmarkId::new(format!("ours/{tag}"), &name), |bch| {
                bch.iter(|| {
                    gemm_blocked(
                        1.0,
                        MatRef::row_major(&x, m, k),
                        MatRef::row_major(&w, n, k).t(),
                        0.0,
                        MatMut::row_major(&mut y, m, n),
                        par,
                    )
                })
            });
            g.bench_function(BenchmarkId::new(format!("ours_avx2/{tag}"), &name), |bch| {
                bch.iter(|| {
                    gemm_blocked_avx2(
                        1.0,
                        MatRef::row_major(&x, m, k),
                        MatRef::row_major(&w, n, k).t(),
                        0.0,
                        MatMut::row_major(&mut y, m, n),
                        par,
                    )
                })
            });
            g.bench_function(
                BenchmarkId::new(format!("dispatched/{tag}"), &name),
                |bch| bch.iter(|| linear(&x, m, k, &w, n, None, Act::None, &mut y, par)),
            );
            g.bench_function(BenchmarkId::new(format!("faer/{tag}"), &name), |bch| {
                bch.iter(|| {
                    gemm_faer(
                        1.0,
                        MatRef::row_major(&x, m, k),
                        MatRef::row_major(&w, n, k).t(),
                        0.0,
                        MatMut::row_major(&mut y, m, n),
                        par,
                    )
                })
            });
        }
    }
    g.finish();
}

/// (m, k, n) of one chunk's products: 16 queries × (48 + 1) memory slots
/// through the q|k in-projection, the FFN up and down (D = 256); one
/// deformable-block chunk of 16 queries; Track-On2's FFN up (16 × 73 rows,
/// D = 384).
const CHUNK_SHAPES: [(usize, usize, usize); 5] = [
    (784, 256, 512),
    (784, 256, 1024),
    (784, 1024, 256),
    (16, 256, 256),
    (1168, 384, 1536),
];

fn bench_prepacked(c: &mut Criterion) {
    let mut g = c.benchmark_group("prepacked");
    g.sample_size(20)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    for (m, k, n) in CHUNK_SHAPES {
        let x = rand_vec(m * k, 1);
        let w = rand_vec(n * k, 2);
        let p = PackedWeight::new(&w, n, k);
        let mut y = vec![0.0f32; m * n];
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        let name = format!("{m}x{k}x{n}");
        g.bench_function(BenchmarkId::new("linear", &name), |bch| {
            bch.iter(|| linear(&x, m, k, &w, n, None, Act::None, &mut y, Par::Seq))
        });
        g.bench_function(BenchmarkId::new("prepacked", &name), |bch| {
            bch.iter(|| linear_prepacked(&x, m, &p, 0, n, None, Act::None, &mut y, Par::Seq))
        });
    }
    g.finish();
}

criterion_group!(benches, bench, bench_prepacked);
criterion_main!(benches);
