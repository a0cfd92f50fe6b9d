//! One memory-attention layer of the query decoders, shared by Track-On's
//! `memory_to_query` (context memory, `model/query_decoder.py`) and
//! Track-On2's `memory_attention` (point memory, `model/trackon.py`
//! `track_frame`): every query's sequence `[mem_1 … mem_K, q]` plus the
//! temporal embedding (q and k sides only, the values without it) runs
//! through an [`MhaBlock`] as self-attention with key mask
//! `[slot masks…, false]`; the query takes the last output token and the
//! first `K` outputs replace its memory for the next layer (this frame
//! only).
//!
//! The sequences are independent, so they run per chunk of queries, the
//! chunks in parallel with one thread each: the working set stays
//! `O(chunk·(K+1)·9·D)` floats per thread whatever the number of queries,
//! instead of the whole batch's `(n·(K+1), 4D)` hidden layer (121 MB for
//! Track-On2's 405 queries × 73 rows) going through memory and threaded
//! GEMMs. Every row takes the same operations either way: a GEMM row, an
//! attention sequence and a LayerNorm row do not depend on which other rows
//! share the call. `TRACKON_NO_OPT=chunks` runs the whole batch as one
//! chunk on all threads.

use crate::layers::mha::{MhaBlock, Values, live_rows};
use crate::layers::parallel::for_each_rows_mut2;
use crate::layers::value_ring::CachedValues;
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;

/// What every memory-attention layer of one frame shares.
#[derive(Clone, Copy, Debug)]
pub struct MemorySeqs<'a> {
    /// `(K + 1, D)` temporal embedding, added to the q and k sides.
    pub time: &'a [f32],
    /// `(u, K + 1)` key padding mask of each sequence, `[slot masks…,
    /// false]` (`true` = ignored).
    pub mask: &'a [bool],
    /// Row of `q` that is sequence `a`'s query (`None`: row `a`).
    pub rows: Option<&'a [usize]>,
    /// Memory slots `K` per sequence.
    pub slots: usize,
    /// Model width `D`.
    pub dim: usize,
    /// Sequences per chunk.
    pub chunk: usize,
}

impl MemorySeqs<'_> {
    /// Number of sequences `u`.
    fn len(&self) -> usize {
        self.mask.len() / (self.slots + 1)
    }

    /// The query row of sequence `a`.
    fn row(&self, a: usize) -> usize {
        self.rows.map_or(a, |r| r[a])
    }
}

/// Runs `block` over every sequence of `s`: `memory (u, K, D)` holds each
/// sequence's memory rows and `q (·, D)` the queries (sequence `a`'s at
/// row `s.rows[a]`). Returns the `(u, D)` new query tokens; unless `last`,
/// `memory` is overwritten with the transformed memory rows of the
/// unmasked slots (a masked slot's row is a masked key in every layer, so
/// only the live rows run through the block and the masked ones keep their
/// input: [`MhaBlock::forward_live`], `TRACKON_NO_OPT=live_rows` to
/// compute them all; the same bits for every row that is read). With `last`
/// (the last layer, whose memory rows the reference never reads) only the
/// query rows run through the block, as the only queries of their
/// sequences, against keys and values from all `K + 1` rows: every kept
/// output takes the same operations as in the full block.
///
/// `cached`, if given, holds the block's value projections of the `K`
/// memory rows of every sequence (the first layer's, whose memory rows are
/// the ring's slots, [`crate::layers::value_ring`]): only the query rows'
/// values are projected here. The same bits as projecting all of them.
pub fn memory_layer(
    block: &MhaBlock,
    s: &MemorySeqs<'_>,
    memory: &mut [f32],
    q: &[f32],
    last: bool,
    cached: Option<&CachedValues<'_>>,
    par: Par,
) -> Buf<f32> {
    let (k, d) = (s.slots, s.dim);
    let (u, n1) = (s.len(), k + 1);
    assert_eq!(memory.len(), u * k * d, "memory attention: memory shape");
    assert_eq!(s.time.len(), n1 * d, "memory attention: time embedding");
    if let Some(r) = s.rows {
        assert_eq!(r.len(), u, "memory attention: query rows");
    }
    if let Some(cv) = cached {
        assert_eq!(cv.view.len(), k, "memory attention: kept values window");
    }
    // (u, D) the new query tokens
    let mut q_out = Buf::<f32>::for_overwrite(u * d);
    if u == 0 {
        return q_out;
    }
    for_each_rows_mut2(
        par,
        memory,
        k * d,
        &mut q_out,
        d,
        s.chunk,
        |a0, mem, q_out, inner| {
            let c = q_out.len() / d;
            // (c, K + 1, D) values [mem…, q] and the q/k sides (+ time)
            let mut seq = Buf::with_capacity(c * n1 * d);
            for a in 0..c {
                let i = s.row(a0 + a);
                seq.extend_from_slice(&mem[a * k * d..(a + 1) * k * d]);
                seq.extend_from_slice(&q[i * d..(i + 1) * d]);
            }
            let mut qk = seq.clone();
            for row in qk.chunks_exact_mut(n1 * d) {
                for (x, g) in row.iter_mut().zip(s.time) {
                    *x += g;
                }
            }
            let cm = &s.mask[a0 * n1..(a0 + c) * n1];
            // (c, K + 1, D) projected values: the kept ones of the memory
            // rows, the query rows' projected now
            let projected = cached.map(|cv| {
                let rows = Buf::collect(
                    c * d,
                    (a0..a0 + c).flat_map(|a| q[s.row(a) * d..(s.row(a) + 1) * d].iter().copied()),
                );
                let qv = block.mha().values(&rows, c, inner);
                let mut vp = Buf::with_capacity(c * n1 * d);
                for (a, v) in qv.chunks_exact(d).enumerate() {
                    cv.extend_row(s.row(a0 + a), &mut vp);
                    vp.extend_from_slice(v);
                }
                vp
            });
            let values = match &projected {
                Some(vp) => Values::Projected(vp),
                None => Values::Raw(&seq),
            };
            if last {
                // (c, D) the query rows (+ time[K]) as the only queries
                let qlast = Buf::collect(
                    c * d,
                    qk.chunks_exact(n1 * d)
                        .flat_map(|r| r[k * d..].iter().copied()),
                );
                // keys and values of the masked slots are not projected
                let rows: Buf<usize> = (0..c).collect();
                let out = block.forward_live(&qlast, &qk, values, c, 1, n1, cm, &rows, inner);
                q_out.copy_from_slice(&out);
            } else {
                // Only the live rows (unmasked slots and the query rows) run
                // through the block: a masked slot is a masked key in every
                // layer, so no live row reads its output, and it keeps its
                // input (never read) instead.
                let live = live_rows(cm);
                let out = block.forward_live(&qk, &qk, values, c, n1, n1, cm, &live, inner);
                for (&r, o) in live.iter().zip(out.chunks_exact(d)) {
                    let (j, i) = (r / n1, r % n1);
                    let dst = if i < k {
                        &mut mem[(j * k + i) * d..(j * k + i + 1) * d]
                    } else {
                        &mut q_out[j * d..(j + 1) * d]
                    };
                    dst.copy_from_slice(o);
                }
            }
        },
    );
    q_out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::weights::{Tensor, Weights};

    /// `n` deterministic values in about [−0.5, 0.5).
    fn probe(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + 31 * seed) * 7919) % 1013) as f32 / 1013.0 - 0.5)
            .collect()
    }

    /// A block of width `d` with deterministic weights.
    pub(crate) fn block(d: usize, heads: usize) -> MhaBlock {
        let mut w = Weights::new();
        let mut put = |name: &str, shape: Vec<usize>, seed: usize| {
            let n = shape.iter().product();
            w.insert(format!("b.{name}"), Tensor::new(shape, probe(n, seed)));
        };
        put("mha.in_proj_weight", vec![3 * d, d], 1);
        put("mha.in_proj_bias", vec![3 * d], 2);
        put("mha.out_proj.weight", vec![d, d], 3);
        put("mha.out_proj.bias", vec![d], 4);
        put("linear1.weight", vec![4 * d, d], 5);
        put("linear1.bias", vec![4 * d], 6);
        put("linear2.weight", vec![d, 4 * d], 7);
        put("linear2.bias", vec![d], 8);
        put("norm1.weight", vec![d], 9);
        put("norm1.bias", vec![d], 10);
        put("norm2.weight", vec![d], 11);
        put("norm2.bias", vec![d], 12);
        MhaBlock::new(&w, "b", d, heads).expect("test block")
    }

    /// Chunked (small chunks, 1 and 2 threads) equals one chunk of the
    /// whole batch bit for bit, with and without `last`, with a query-row
    /// map and masked slots; and the rows agree with each sequence run
    /// alone through the block.
    #[test]
    fn chunks_equal_the_whole_batch_bit_for_bit() {
        let (d, heads, k, u) = (32, 4, 5, 11);
        let b = block(d, heads);
        let time = probe((k + 1) * d, 20);
        let mask: Vec<bool> = (0..u * (k + 1))
            .map(|i| i % (k + 1) != k && (i * 7) % 5 == 0)
            .collect();
        let rows: Vec<usize> = (0..u).map(|a| (a * 3) % (u + 2)).collect();
        let q = probe((u + 2) * d, 21);
        let mem0 = probe(u * k * d, 22);
        for last in [false, true] {
            let whole = MemorySeqs {
                time: &time,
                mask: &mask,
                rows: Some(&rows),
                slots: k,
                dim: d,
                chunk: u,
            };
            let mut mem_w = mem0.clone();
            let q_w = memory_layer(&b, &whole, &mut mem_w, &q, last, None, Par::Seq);
            for (chunk, par) in [
                (1, Par::Seq),
                (3, Par::Seq),
                (2, Par::Rayon(2)),
                (4, Par::Rayon(2)),
            ] {
                let s = MemorySeqs { chunk, ..whole };
                let mut mem = mem0.clone();
                let got = memory_layer(&b, &s, &mut mem, &q, last, None, par);
                let same = |a: &[f32], b: &[f32]| {
                    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
                };
                assert!(same(&got, &q_w), "q, chunk {chunk}, last {last}");
                assert!(same(&mem, &mem_w), "memory, chunk {chunk}, last {last}");
            }
            if last {
                assert_eq!(mem_w, mem0, "the last layer leaves the memory alone");
            } else {
                assert_ne!(mem_w, mem0, "the memory rows are transformed");
            }
            assert!(q_w.iter().all(|v| v.is_finite()));
        }
    }

    /// Values kept in a [`ValuedRing`](crate::layers::value_ring::ValuedRing)
    /// give the bits of projecting them here: with and without `last`,
    /// masked and empty slots, a query-row map and ring rows out of order,
    /// chunks on 1 and 2 threads.
    #[test]
    fn kept_values_give_the_same_bits() {
        use crate::layers::value_ring::ValuedRing;
        let (d, heads, k, n) = (32, 4, 5, 9);
        let b = block(d, heads);
        let mut ring = ValuedRing::new(k + 2, d, Some(b.mha()));
        if !ring.keeps_values() {
            return; // switched off
        }
        ring.add_queries(n - 2, Some(b.mha()));
        for t in 0..4 {
            if t == 2 {
                ring.add_queries(2, Some(b.mha())); // two with empty slots left
            }
            let m = ring.memory().len();
            let f = probe(m * d, 30 + t);
            let flags: Vec<bool> = (0..m).map(|i| (i + t) % 4 == 0).collect();
            ring.push(&f, &flags, &flags, Some(b.mha()), Par::Seq);
        }
        // sequences: query rows `rows`, whose ring rows are `ring_rows`
        let rows: Vec<usize> = vec![3, 0, 7, 1, 8, 5];
        let ring_rows: Vec<usize> = (0..n).map(|i| (i * 4) % n).collect();
        let u = rows.len();
        let mut mem0 = vec![0.0; u * k * d];
        let mut flags = vec![true; u * k];
        let order: Vec<usize> = rows.iter().map(|&i| ring_rows[i]).collect();
        ring.memory()
            .view(k)
            .gather_rows(&order, false, &mut mem0, &mut flags, Par::Seq);
        let mut mask = Vec::new();
        for f in flags.chunks_exact(k) {
            mask.extend_from_slice(f);
            mask.push(false);
        }
        let time = probe((k + 1) * d, 40);
        let q = probe(n * d, 41);
        let cv = CachedValues {
            view: ring.values(k).unwrap(),
            rows: &ring_rows,
        };
        for last in [false, true] {
            for (chunk, par) in [(u, Par::Seq), (2, Par::Seq), (2, Par::Rayon(2))] {
                let s = MemorySeqs {
                    time: &time,
                    mask: &mask,
                    rows: Some(&rows),
                    slots: k,
                    dim: d,
                    chunk,
                };
                let (mut m_raw, mut m_kept) = (mem0.clone(), mem0.clone());
                let q_raw = memory_layer(&b, &s, &mut m_raw, &q, last, None, par);
                let q_kept = memory_layer(&b, &s, &mut m_kept, &q, last, Some(&cv), par);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&q_raw), bits(&q_kept), "q, last {last}, chunk {chunk}");
                assert_eq!(
                    bits(&m_raw),
                    bits(&m_kept),
                    "memory, last {last}, chunk {chunk}"
                );
                assert!(q_raw.iter().all(|v| v.is_finite()));
            }
        }
    }
}
