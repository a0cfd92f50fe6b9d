//! A memory ring with, beside it, the first memory-attention layer's value
//! projection of every slot it holds.
//!
//! The first layer that reads a memory (v1's `memory_to_query.0`,
//! Track-On2's `memory_attention.0`; v1's spatial `memory_to_memory.0`
//! would too, but its ring would take v1 over its memory bound) takes the slots
//! themselves as its values, without the temporal embedding (which goes to
//! the q and k sides only). A slot does not change once written, so its
//! value projection does not either: the reference projects all `K` slots of
//! every query every frame, this ring projects each slot once, when it is
//! written (one `(n, D)` product per frame instead of `(n·K, D)`). A GEMM row
//! does not depend on the rows beside it, so the kept rows are the bits the
//! layer would compute. Cost: one more `(n, capacity, D)` ring of f32.
//! `TRACKON_NO_OPT=value_cache` keeps no projection (the layer projects the
//! values itself).

use crate::layers::mha::MultiheadAttention;
use crate::layers::parallel::opt_enabled;
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;
use trackon_memory::{QueryRing, RingView};

/// A [`QueryRing`] of memory slots and, optionally, the ring of their value
/// projections by one attention layer, pushed in step with it.
#[derive(Clone, Debug)]
pub struct ValuedRing {
    /// `(n, capacity, D)` the memory slots and their flags.
    memory: QueryRing,
    /// `(n, capacity, D)` each slot's value projection (flags unused).
    values: Option<QueryRing>,
}

impl ValuedRing {
    /// An empty ring of `capacity` slots of `dim` floats; it keeps the
    /// value projections of `layer` when one is given (and `value_cache` is
    /// not switched off). Every later call must then pass that layer.
    pub fn new(capacity: usize, dim: usize, layer: Option<&MultiheadAttention>) -> Self {
        let keep = layer.is_some() && opt_enabled("value_cache");
        Self {
            memory: QueryRing::new(capacity, dim),
            values: keep.then(|| QueryRing::new(capacity, dim)),
        }
    }

    /// The memory slots.
    pub fn memory(&self) -> &QueryRing {
        &self.memory
    }

    /// Whether value projections are kept.
    pub fn keeps_values(&self) -> bool {
        self.values.is_some()
    }

    /// The value projections of the last `k` slots of every query (oldest
    /// first, as [`QueryRing::view`]), when kept.
    pub fn values(&self, k: usize) -> Option<RingView<'_>> {
        self.values.as_ref().map(|v| v.view(k))
    }

    /// Adds `count` queries with empty memories; their kept values are
    /// `mha`'s value projection of an all-zero slot.
    ///
    /// # Panics
    /// If values are kept and `mha` is `None`.
    pub fn add_queries(&mut self, count: usize, mha: Option<&MultiheadAttention>) {
        self.memory.add_queries(count);
        if let Some(v) = &mut self.values {
            let mha = mha.expect("ValuedRing: kept values need their layer");
            let zero = Buf::<f32>::zeros(mha.dim());
            v.add_queries_filled(count, &mha.values(&zero, 1, Par::Seq));
        }
    }

    /// Pushes one frame (as [`QueryRing::push`]) and, when kept, its rows'
    /// value projections by `mha` (the layer given to
    /// [`add_queries`](Self::add_queries)).
    ///
    /// # Panics
    /// As [`QueryRing::push`]; and if values are kept and `mha` is `None`.
    pub fn push(
        &mut self,
        features: &[f32],
        mask: &[bool],
        occ: &[bool],
        mha: Option<&MultiheadAttention>,
        par: Par,
    ) {
        self.memory.push(features, mask, occ);
        if let Some(v) = &mut self.values {
            let mha = mha.expect("ValuedRing: kept values need their layer");
            let n = features.len() / mha.dim();
            v.push(&mha.values(features, n, par), mask, occ);
        }
    }

    /// Bytes held by the kept value projections (0 when none are).
    pub fn value_bytes(&self) -> usize {
        self.values
            .as_ref()
            .map_or(0, |v| 4 * v.len() * v.capacity() * v.dim())
    }
}

/// Kept value projections for one memory read: sequence `a`, whose query
/// row is `i`, takes slot `j`'s values from `view.slot(rows[i], j)`.
#[derive(Clone, Copy, Debug)]
pub struct CachedValues<'a> {
    /// The window of value projections (the slots read, oldest first).
    pub view: RingView<'a>,
    /// Ring row of each query row of the read.
    pub rows: &'a [usize],
}

impl CachedValues<'_> {
    /// Appends the `(K, D)` kept values of query row `i` to `out`.
    pub fn extend_row(&self, i: usize, out: &mut Buf<f32>) {
        let r = self.rows[i];
        for j in 0..self.view.len() {
            out.extend_from_slice(self.view.slot(r, j));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mha(d: usize) -> MultiheadAttention {
        crate::layers::memory_attention::tests::block(d, 4)
            .mha()
            .clone()
    }

    /// Every kept slot holds exactly the projection of the memory slot
    /// beside it (empty slots included), after queries join late and the
    /// ring wraps, on one and two threads.
    #[test]
    fn kept_values_are_the_projections_of_the_slots() {
        let (d, cap) = (32, 4);
        let a = mha(d);
        for par in [Par::Seq, Par::Rayon(2)] {
            let mut r = ValuedRing::new(cap, d, Some(&a));
            if !r.keeps_values() {
                return; // switched off
            }
            r.add_queries(2, Some(&a));
            for t in 0..7 {
                if t == 3 {
                    r.add_queries(3, Some(&a));
                }
                let n = r.memory().len();
                let f: Vec<f32> = (0..n * d)
                    .map(|i| ((i * 31 + t * 7) % 29) as f32 * 0.1 - 1.4)
                    .collect();
                let flags = vec![t % 2 == 0; n];
                r.push(&f, &flags, &flags, Some(&a), par);
                for k in [1, cap] {
                    let (mv, vv) = (r.memory().view(k), r.values(k).unwrap());
                    for q in 0..n {
                        for j in 0..k {
                            let want = a.values(mv.slot(q, j), 1, Par::Seq);
                            let got = vv.slot(q, j);
                            assert_eq!(
                                want.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                                got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                                "t {t} k {k} q {q} j {j}"
                            );
                        }
                    }
                }
            }
            assert_eq!(r.value_bytes(), 4 * 5 * cap * d);
        }
    }
}
