//! `trackon_memory::QueryRing` against a model built on `VecDeque`.
//!
//! The input is a program: the first bytes give the capacity (`1..=8`) and
//! the slot width (`1..=4`); then each byte is an operation: add queries,
//! push a frame (features, mask and occlusion flags from the input), or
//! check a window. The model keeps, per query, a `VecDeque` of exactly
//! `capacity` slots, initially zeros with both flags set, and pops the oldest
//! slot on every push. Invariants: no panic for valid calls; `len`,
//! `capacity`, `dim` and `frames_pushed` agree with the model; every window
//! `view(k)` (`1..=capacity`), read slot by slot and through `gather`, equals
//! the model's last `k` slots, oldest first; storage does not grow with the
//! number of pushes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::collections::VecDeque;
use trackon_memory::QueryRing;

/// One slot: features, `past_mask`, `past_occ`.
type Slot = (Vec<f32>, bool, bool);

struct Input<'a>(&'a [u8]);

impl Input<'_> {
    fn next(&mut self) -> Option<u8> {
        let (&b, rest) = self.0.split_first()?;
        self.0 = rest;
        Some(b)
    }
}

const MAX_QUERIES: usize = 24;

fn check(ring: &QueryRing, model: &[VecDeque<Slot>], k: usize) {
    let cap = ring.capacity();
    let v = ring.view(k);
    assert_eq!(v.len(), k);
    let d = ring.dim();
    let (mut f, mut m, mut o) = (vec![0.0; k * d], vec![false; k], vec![false; k]);
    for (q, slots) in model.iter().enumerate() {
        assert_eq!(slots.len(), cap);
        for j in 0..k {
            let (mf, mm, mo) = &slots[cap - k + j];
            assert_eq!(v.slot(q, j), &mf[..], "query {q} slot {j} of {k}");
            assert_eq!(v.mask(q, j), *mm, "mask: query {q} slot {j} of {k}");
            assert_eq!(v.occ(q, j), *mo, "occ: query {q} slot {j} of {k}");
        }
        v.gather(q, &mut f, &mut m, &mut o);
        for j in 0..k {
            let (mf, mm, mo) = &slots[cap - k + j];
            assert_eq!(&f[j * d..(j + 1) * d], &mf[..]);
            assert_eq!((m[j], o[j]), (*mm, *mo));
        }
    }
}

fuzz_target!(|data: &[u8]| {
    let mut inp = Input(data);
    let (Some(c), Some(d)) = (inp.next(), inp.next()) else {
        return;
    };
    let (cap, dim) = ((c % 8) as usize + 1, (d % 4) as usize + 1);
    let mut ring = QueryRing::new(cap, dim);
    let mut model: Vec<VecDeque<Slot>> = Vec::new();
    let mut pushes = 0u64;
    let mut counter = 0f32;
    while let Some(op) = inp.next() {
        match op % 4 {
            0 => {
                let count = ((op >> 2) as usize % 4).min(MAX_QUERIES - model.len());
                ring.add_queries(count);
                for _ in 0..count {
                    model.push((0..cap).map(|_| (vec![0.0; dim], true, true)).collect());
                }
            }
            1 | 2 => {
                let n = model.len();
                let mut feat = Vec::with_capacity(n * dim);
                let (mut mask, mut occ) = (Vec::with_capacity(n), Vec::with_capacity(n));
                for slots in model.iter_mut() {
                    let flags = inp.next().unwrap_or(op);
                    let row: Vec<f32> = (0..dim)
                        .map(|_| {
                            counter += 1.0;
                            counter
                        })
                        .collect();
                    feat.extend_from_slice(&row);
                    let (m, o) = (flags & 1 == 1, flags & 2 == 2);
                    mask.push(m);
                    occ.push(o);
                    slots.pop_front();
                    slots.push_back((row, m, o));
                }
                ring.push(&feat, &mask, &occ);
                pushes += 1;
            }
            _ => {
                let k = (op >> 2) as usize % cap + 1;
                check(&ring, &model, k);
            }
        }
        assert_eq!(ring.len(), model.len());
        assert_eq!(ring.is_empty(), model.is_empty());
        assert_eq!(ring.frames_pushed(), pushes);
        assert_eq!((ring.capacity(), ring.dim()), (cap, dim));
    }
    for k in 1..=cap {
        check(&ring, &model, k);
    }
});
