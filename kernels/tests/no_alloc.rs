//! Steady-state kernels do not touch the heap: each kernel is warmed once
//! (which fills the scratch pool, and starts rayon's threads), then the
//! identical call runs under a counting global allocator that must see no
//! `alloc`, `alloc_zeroed` or `realloc` on a counted thread.
//!
//! Only the test's thread and the workers of its rayon pool are counted
//! (the test harness's own thread allocates while the test starts), and
//! everything is checked from one `#[test]`, so that no other test of this
//! binary runs on the counted threads.
//!
//! With the `rayon` feature the checks run inside a 2-thread pool
//! (`install`), as the engine's frame loop should: a join started from a
//! thread outside the pool is injected through rayon's global queue, which
//! allocates a new block every 63 jobs (measured: 17 allocations in 1000
//! threaded GEMMs called from outside the pool, none from inside). Each
//! worker first runs one faer-sized product, since faer's x86 kernels
//! allocate a per-thread packing buffer on a thread's first call.

mod common;

use common::rand_vec;
use trackon_kernels::Par;
use trackon_kernels::activation::{gelu, softmax_rows};
use trackon_kernels::alloc_count::{CountingAlloc, tag_thread, tagged_allocations};
use trackon_kernels::conv::{Conv2d, conv_transpose2x2_s2, conv2d};
use trackon_kernels::gemm::{Act, MatMut, MatRef, gemm, gemm_blocked, linear};
use trackon_kernels::norm::{layer_norm, layer_norm_to};
use trackon_kernels::sample::{Level, Padding, grid_sample_hwc, msda_sample};

/// The kernels' counting allocator; the test's thread and its pool's
/// workers are tagged, and only their allocations are read.
#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Runs `f` `warm` times, then once more counting allocations; returns a
/// failure line if that last run allocated.
fn check(name: &str, warm: usize, mut f: impl FnMut()) -> Option<String> {
    for _ in 0..warm {
        f();
    }
    let (a0, b0) = tagged_allocations();
    f();
    let (a1, b1) = tagged_allocations();
    let (n, bytes) = (a1 - a0, b1 - b0);
    (n > 0).then(|| format!("{name}: {n} allocations ({bytes} bytes)"))
}

#[test]
fn steady_state_kernels_do_not_allocate() {
    tag_thread();
    #[cfg(feature = "rayon")]
    rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .start_handler(|_| tag_thread())
        .build()
        .expect("rayon pool")
        .install(|| {
            rayon::broadcast(|_| warm_faer_thread());
            all_checks()
        });
    #[cfg(not(feature = "rayon"))]
    all_checks();
}

/// One faer-dispatched product on the current thread (allocates faer's
/// per-thread buffer; our blocked path where faer is not preferred).
#[cfg(feature = "rayon")]
fn warm_faer_thread() {
    let (m, k, n) = (128, 128, 128);
    let a = rand_vec(m * k, 1);
    let mut c = vec![0.0f32; m * n];
    gemm(
        1.0,
        MatRef::row_major(&a, m, k),
        MatRef::row_major(&a, k, n),
        0.0,
        MatMut::row_major(&mut c, m, n),
        Par::Seq,
    );
}

fn all_checks() {
    let mut pars = vec![("seq", Par::Seq)];
    if cfg!(feature = "rayon") {
        pars.push(("rayon2", Par::Rayon(2)));
    }
    let mut fails = Vec::new();

    // GEMM: small (sequential, our tile), large (split over threads; faer on
    // AVX-512 CPUs, m·n·k ≥ 2^21 ≥ 2^18), large with a fused epilogue, and
    // our blocked driver alone at the large size. Even shapes, so that both
    // bands request the same scratch.
    for (m, k, n) in [(37usize, 29usize, 45usize), (384, 128, 96), (96, 160, 384)] {
        let a = rand_vec(m * k, 1);
        let w = rand_vec(n * k, 2);
        let bias = rand_vec(n, 3);
        let mut c = vec![0.0f32; m * n];
        for &(tag, par) in &pars {
            fails.extend(check(&format!("gemm {m}x{k}x{n} {tag}"), 1, || {
                gemm(
                    1.0,
                    MatRef::row_major(&a, m, k),
                    MatRef::row_major(&w, n, k).t(),
                    0.5,
                    MatMut::row_major(&mut c, m, n),
                    par,
                )
            }));
            fails.extend(check(&format!("gemm_blocked {m}x{k}x{n} {tag}"), 1, || {
                gemm_blocked(
                    1.0,
                    MatRef::row_major(&a, m, k),
                    MatRef::row_major(&w, n, k).t(),
                    0.0,
                    MatMut::row_major(&mut c, m, n),
                    par,
                )
            }));
            fails.extend(check(&format!("linear+gelu {m}x{k}x{n} {tag}"), 1, || {
                linear(&a, m, k, &w, n, Some(&bias), Act::Gelu, &mut c, par)
            }));
        }
    }

    // LayerNorm, in place and to another buffer.
    let (rows, d) = (50, 384);
    let gamma = rand_vec(d, 4);
    let beta = rand_vec(d, 5);
    let x0 = rand_vec(rows * d, 6);
    let mut x = x0.clone();
    let mut y = vec![0.0f32; rows * d];
    fails.extend(check("layer_norm", 1, || {
        x.copy_from_slice(&x0);
        layer_norm(&mut x, d, &gamma, &beta, 1e-5)
    }));
    fails.extend(check("layer_norm_to", 1, || {
        layer_norm_to(&x0, &mut y, d, &gamma, &beta, 1e-5)
    }));
    fails.extend(check("gelu + softmax_rows", 1, || {
        gelu(&mut y);
        softmax_rows(&mut y, d);
    }));

    // MSDA sampling: 3 levels, 4 points (12 items: one 8-wide group and a
    // scalar tail), dh = 44 (32 + 8 + 4 channel blocks).
    let levels = [
        Level {
            h: 8,
            w: 10,
            start: 0,
        },
        Level {
            h: 4,
            w: 5,
            start: 80,
        },
        Level {
            h: 2,
            w: 3,
            start: 100,
        },
    ];
    let (heads, dh, points, nq) = (2, 44, 4, 9);
    let value = rand_vec(106 * heads * dh, 7);
    let items = nq * heads * levels.len() * points;
    let loc: Vec<f32> = rand_vec(2 * items, 8)
        .iter()
        .map(|v| v * 0.7 + 0.5)
        .collect();
    let attn: Vec<f32> = rand_vec(items, 9).iter().map(|v| v.abs()).collect();
    let mut out = vec![0.0f32; nq * heads * dh];
    fails.extend(check("msda_sample", 1, || {
        msda_sample(
            &value, &levels, heads, dh, points, nq, &loc, &attn, &mut out,
        )
    }));
    let grid: Vec<f32> = rand_vec(2 * 30, 10).iter().map(|v| v * 1.2).collect();
    let mut gout = vec![0.0f32; 30 * 24];
    let gmap = rand_vec(7 * 9 * 24, 11);
    fails.extend(check("grid_sample_hwc", 1, || {
        grid_sample_hwc(&gmap, 7, 9, 24, &grid, Padding::Zeros, &mut gout)
    }));

    // Convolutions: 3x3 im2col (stride 1 and 2), 1x1, depthwise, and the
    // transposed 2x2/s2 convolution.
    let (cin, h, w) = (16, 20, 24);
    let xin = rand_vec(cin * h * w, 12);
    for (cv, tag) in [
        (
            Conv2d {
                cin,
                cout: 32,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
                groups: 1,
            },
            "3x3 s1",
        ),
        (
            Conv2d {
                cin,
                cout: 24,
                kh: 3,
                kw: 3,
                stride: 2,
                pad: 1,
                groups: 1,
            },
            "3x3 s2",
        ),
        (
            Conv2d {
                cin,
                cout: 32,
                kh: 1,
                kw: 1,
                stride: 1,
                pad: 0,
                groups: 1,
            },
            "1x1",
        ),
        (
            Conv2d {
                cin,
                cout: cin,
                kh: 3,
                kw: 3,
                stride: 1,
                pad: 1,
                groups: cin,
            },
            "depthwise",
        ),
    ] {
        let wt = rand_vec(cv.cout * (cin / cv.groups) * cv.kh * cv.kw, 13);
        let b = rand_vec(cv.cout, 14);
        let (ho, wo) = cv.out_size(h, w);
        let mut o = vec![0.0f32; cv.cout * ho * wo];
        for &(ptag, par) in &pars {
            fails.extend(check(&format!("conv2d {tag} {ptag}"), 1, || {
                conv2d(&xin, h, w, &cv, &wt, Some(&b), &mut o, par)
            }));
        }
    }
    let cout = 8;
    let wt = rand_vec(cin * cout * 4, 15);
    let b = rand_vec(cout, 16);
    let mut o = vec![0.0f32; cout * 4 * h * w];
    fails.extend(check("conv_transpose2x2_s2", 1, || {
        conv_transpose2x2_s2(&xin, cin, h, w, &wt, cout, Some(&b), &mut o)
    }));

    // The counter itself: an allocation on a counted thread (the test's,
    // and, with threads, a pool worker's) must be seen.
    let seen = |name: &str| check(name, 0, || drop(std::hint::black_box(vec![0u8; 64]))).is_some();
    assert!(seen("a Vec on the test's thread"), "counter inactive");
    #[cfg(feature = "rayon")]
    assert!(
        rayon::broadcast(|_| seen("a Vec on a pool worker"))
            .iter()
            .all(|&s| s),
        "counter inactive on the pool's workers"
    );
    assert!(fails.is_empty(), "kernels allocated:\n{}", fails.join("\n"));
}
