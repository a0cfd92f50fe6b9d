//! 3x3 convolution 64→64, stride 1, pad 1 at 192×256 (the spatial prior
//! module's second and third convs at 384×512 input), ours (im2col + GEMM)
//! vs the naive scalar twin; FLOPs = 2·cout·cin·9·H·W.
#![forbid(unsafe_code)]

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::time::Duration;
use trackon_benches::rand_vec;
use trackon_kernels::Par;
use trackon_kernels::conv::{Conv2d, conv2d, conv2d_scalar};

fn bench(c: &mut Criterion) {
    let (cin, cout, h, w) = (64usize, 64usize, 192usize, 256usize);
    let cv = Conv2d {
        cin,
        cout,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
        groups: 1,
    };
    let x = rand_vec(cin * h * w, 1);
    let wt = rand_vec(cout * cin * 9, 2);
    let mut out = vec![0.0f32; cout * h * w];
    let mut g = c.benchmark_group("conv3x3");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    g.throughput(Throughput::Elements((2 * cout * cin * 9 * h * w) as u64));
    for (tag, par) in [("t1", Par::Seq), ("t2", Par::Rayon(2))] {
        g.bench_function(
            BenchmarkId::new(format!("ours/{tag}"), "64to64_192x256"),
            |b| b.iter(|| conv2d(&x, h, w, &cv, &wt, None, &mut out, par)),
        );
    }
    g.sample_size(10).measurement_time(Duration::from_secs(1));
    g.bench_function(BenchmarkId::new("scalar/t1", "64to64_192x256"), |b| {
        b.iter(|| conv2d_scalar(&x, h, w, &cv, &wt, None, &mut out))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
