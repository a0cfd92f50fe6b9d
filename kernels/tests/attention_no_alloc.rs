//! `attention` makes no heap allocation once the scratch pool holds its
//! working set: a counting global allocator checks that the second of two
//! identical calls (with threads, the last of a few) allocates nothing, on
//! the model's shapes (reduced key counts), sequential and, with the `rayon`
//! feature, on two threads. One `#[test]` only: the pool and the counter
//! are process-wide.

mod common;

use common::rand_vec;
use trackon_kernels::Par;
use trackon_kernels::alloc_count::{CountingAlloc, tag_thread, tagged_allocations};
use trackon_kernels::attention::{AttnShape, attention};

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

#[test]
fn attention_second_call_allocates_nothing() {
    let mut pars = vec![Par::Seq];
    if cfg!(feature = "rayon") {
        pars.push(Par::Rayon(2));
    }
    // (batch, nq, nk, heads, dh, masked): query decoder cross-attention
    // (keys reduced), rerank blocks, ViT self-attention (reduced).
    let cases = [
        (1usize, 405usize, 768usize, 8usize, 32usize, false),
        (1, 405, 768, 8, 32, true),
        (50, 49, 49, 8, 32, false),
        (50, 49, 49, 8, 32, true),
        (1, 193, 193, 6, 64, false),
    ];
    let mut checked_counter = false;
    // Only this thread and the rayon workers are counted: the test harness
    // allocates on its own thread when it reports a test running over 60 s.
    tag_thread();
    for par in pars {
        // Start (and tag) every pool thread first: a worker still starting
        // up (its own allocations) must not land in a counted call.
        #[cfg(feature = "rayon")]
        if par != Par::Seq {
            trackon_kernels::alloc_count::tag_rayon_workers();
        }
        // Run inside the pool (as the engine's `Par::install` does): a
        // threaded call from outside queues its jobs on rayon's shared
        // injector, which allocates a block every 63 jobs.
        let checked = &mut checked_counter;
        par.install(|| {
            for (batch, nq, nk, heads, dh, masked) in cases {
                let d = heads * dh;
                let q = rand_vec(batch * nq * d, 1);
                let k = rand_vec(batch * nk * d, 2);
                let v = rand_vec(batch * nk * d, 3);
                let mask: Vec<bool> = (0..batch * nk).map(|i| i % 5 == 2).collect();
                let mask = masked.then_some(&mask[..]);
                let mut out = vec![0.0f32; batch * nq * d];
                let s = AttnShape {
                    batch,
                    nq,
                    nk,
                    heads,
                    dh,
                    ldq: d,
                    ldk: d,
                    ldv: d,
                    ldo: d,
                    scale: 1.0 / (dh as f32).sqrt(),
                };
                let start = tagged_allocations().0;
                attention(&q, &k, &v, mask, &s, &mut out, par);
                if !*checked {
                    // the pool starts empty: the counter must see the first call
                    assert!(tagged_allocations().0 > start, "counter inactive");
                    *checked = true;
                }
                // threads take pool buffers in a varying order: the pool
                // settles after a few passes (see `trackon_kernels::scratch`)
                if par != Par::Seq {
                    for _ in 0..4 {
                        attention(&q, &k, &v, mask, &s, &mut out, par);
                    }
                }
                let first = out.clone();
                let before = tagged_allocations().0;
                attention(&q, &k, &v, mask, &s, &mut out, par);
                let n = tagged_allocations().0 - before;
                assert_eq!(
                    n, 0,
                    "{n} allocations in the second call: b{batch} nq{nq} nk{nk} h{heads} dh{dh} masked={masked} {par:?}"
                );
                assert_eq!(out, first, "repeated call differs");
            }
        });
    }
}
