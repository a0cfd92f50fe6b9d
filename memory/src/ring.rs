//! The ring buffer of per-query memory slots.

use alloc::vec::Vec;
use trackon_kernels::Par;
use trackon_kernels::cpu::opt_enabled;
use trackon_kernels::par::run_bands_mut;

/// Per-query ring buffer of `capacity` slots of `dim` floats plus the
/// `past_mask` / `past_occ` flags.
///
/// Layout: `data` is `(n_queries, capacity, dim)` by *physical* slot; the
/// slot written by the next [`push`](Self::push) is `head`. An empty slot
/// holds zeros with both flags `true`, which is exactly the reference's
/// initial memory (zeros, mask true, occlusion true).
#[derive(Clone, Debug)]
pub struct QueryRing {
    capacity: usize,
    dim: usize,
    n: usize,
    head: usize,
    pushes: u64,
    data: Vec<f32>,
    past_mask: Vec<bool>,
    past_occ: Vec<bool>,
}

impl QueryRing {
    /// An empty memory for zero queries with `capacity` slots of `dim` floats.
    ///
    /// # Panics
    /// If `capacity` or `dim` is zero.
    pub fn new(capacity: usize, dim: usize) -> Self {
        assert!(
            capacity > 0 && dim > 0,
            "QueryRing: capacity and dim must be positive"
        );
        Self {
            capacity,
            dim,
            n: 0,
            head: 0,
            pushes: 0,
            data: Vec::new(),
            past_mask: Vec::new(),
            past_occ: Vec::new(),
        }
    }

    /// Slots per query.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Floats per slot.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of queries held.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when no query is held.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Number of frames pushed so far.
    pub fn frames_pushed(&self) -> u64 {
        self.pushes
    }

    /// Adds `count` queries with empty memories (zeros, masked, occluded).
    /// This allocates; call it when queries start, not per frame.
    pub fn add_queries(&mut self, count: usize) {
        self.n += count;
        self.data.resize(self.n * self.capacity * self.dim, 0.0);
        self.past_mask.resize(self.n * self.capacity, true);
        self.past_occ.resize(self.n * self.capacity, true);
    }

    /// Adds `count` queries whose every slot holds `fill (dim)`, masked and
    /// occluded: for a ring kept beside another that holds a function of
    /// each slot (what that function gives for an empty, all-zero slot).
    /// This allocates, as [`add_queries`](Self::add_queries) does.
    ///
    /// # Panics
    /// If `fill` is not `dim` floats.
    pub fn add_queries_filled(&mut self, count: usize, fill: &[f32]) {
        assert_eq!(fill.len(), self.dim, "QueryRing::add_queries_filled: fill");
        let old = self.data.len();
        self.add_queries(count);
        for slot in self.data[old..].chunks_exact_mut(self.dim) {
            slot.copy_from_slice(fill);
        }
    }

    /// Pushes one frame: for every query `q`, the newest slot becomes
    /// `features[q·dim..(q+1)·dim]` with flags `mask[q]`, `occ[q]`; the oldest
    /// slot is overwritten once the ring is full.
    ///
    /// # Panics
    /// If the slices do not hold `len()` rows.
    pub fn push(&mut self, features: &[f32], mask: &[bool], occ: &[bool]) {
        assert_eq!(
            features.len(),
            self.n * self.dim,
            "QueryRing::push: features"
        );
        assert_eq!(mask.len(), self.n, "QueryRing::push: mask");
        assert_eq!(occ.len(), self.n, "QueryRing::push: occ");
        let (c, d, h) = (self.capacity, self.dim, self.head);
        for q in 0..self.n {
            let dst = (q * c + h) * d;
            self.data[dst..dst + d].copy_from_slice(&features[q * d..(q + 1) * d]);
            self.past_mask[q * c + h] = mask[q];
            self.past_occ[q * c + h] = occ[q];
        }
        self.head = (h + 1) % c;
        self.pushes += 1;
    }

    /// The last `k` slots of every query, oldest first.
    ///
    /// # Panics
    /// If `k` is zero or exceeds the capacity.
    pub fn view(&self, k: usize) -> RingView<'_> {
        assert!(
            k > 0 && k <= self.capacity,
            "QueryRing::view: k = {k} outside 1..={}",
            self.capacity
        );
        RingView {
            ring: self,
            k,
            first: (self.head + self.capacity - k) % self.capacity,
        }
    }
}

/// A chronological window over the last `k` slots of a [`QueryRing`]:
/// slot `j = 0` is the oldest, `j = k − 1` the newest.
#[derive(Clone, Copy, Debug)]
pub struct RingView<'a> {
    ring: &'a QueryRing,
    k: usize,
    first: usize,
}

impl<'a> RingView<'a> {
    /// Window length.
    pub fn len(&self) -> usize {
        self.k
    }

    /// Always false (a window has at least one slot).
    pub fn is_empty(&self) -> bool {
        false
    }

    #[inline]
    fn phys(&self, j: usize) -> usize {
        assert!(
            j < self.k,
            "RingView: slot {j} outside window of {}",
            self.k
        );
        (self.first + j) % self.ring.capacity
    }

    /// Features `(dim)` of query `q` at chronological slot `j`.
    pub fn slot(&self, q: usize, j: usize) -> &'a [f32] {
        let r = self.ring;
        let at = (q * r.capacity + self.phys(j)) * r.dim;
        &r.data[at..at + r.dim]
    }

    /// `past_mask` of query `q` at slot `j`.
    pub fn mask(&self, q: usize, j: usize) -> bool {
        self.ring.past_mask[q * self.ring.capacity + self.phys(j)]
    }

    /// `past_occ` of query `q` at slot `j`.
    pub fn occ(&self, q: usize, j: usize) -> bool {
        self.ring.past_occ[q * self.ring.capacity + self.phys(j)]
    }

    /// Copies the window of query `q` into `feat (k, dim)`, `mask (k)` and
    /// `occ (k)`, oldest first.
    pub fn gather(&self, q: usize, feat: &mut [f32], mask: &mut [bool], occ: &mut [bool]) {
        self.copy_window(q, &mut feat[..self.k * self.ring.dim]);
        for j in 0..self.k {
            mask[j] = self.mask(q, j);
            occ[j] = self.occ(q, j);
        }
    }

    /// The windows of the queries `rows`, in that order, into
    /// `feat (rows.len(), K, dim)` and `flags (rows.len(), K)`: `past_mask`,
    /// or `past_mask | past_occ` with `with_occ` (the spatial read's ignore
    /// flags). Every element of both is written. The features are copied in
    /// row bands on `par`'s threads (`TRACKON_NO_OPT=gather_par`: on the
    /// calling thread): the same copies either way.
    ///
    /// # Panics
    /// If `feat` or `flags` is not that size, or a row is not a query.
    pub fn gather_rows(
        &self,
        rows: &[usize],
        with_occ: bool,
        feat: &mut [f32],
        flags: &mut [bool],
        par: Par,
    ) {
        let (k, win) = (self.k, self.k * self.ring.dim);
        assert_eq!(feat.len(), rows.len() * win, "gather_rows: feat shape");
        assert_eq!(flags.len(), rows.len() * k, "gather_rows: flags shape");
        for (f, &q) in flags.chunks_exact_mut(k).zip(rows) {
            for (j, flag) in f.iter_mut().enumerate() {
                *flag = self.mask(q, j) || (with_occ && self.occ(q, j));
            }
        }
        let t = if opt_enabled("gather_par") {
            par.threads().min(rows.len())
        } else {
            1
        };
        // (rows of one band, that band's windows)
        let band = |b: usize, per: usize, w: &mut [f32]| {
            for (i, win) in w.chunks_exact_mut(win).enumerate() {
                self.copy_window(rows[b * per + i], win);
            }
        };
        if t <= 1 {
            return band(0, rows.len(), feat);
        }
        let per = rows.len().div_ceil(t);
        par.install(|| run_bands_mut(feat, per * win, &|b, w| band(b, per, w)));
    }

    /// Query `q`'s window into `w (K, dim)`, oldest first.
    fn copy_window(&self, q: usize, w: &mut [f32]) {
        for (j, s) in w.chunks_exact_mut(self.ring.dim).enumerate() {
            s.copy_from_slice(self.slot(q, j));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::collections::VecDeque;
    use alloc::vec;

    fn frame(n: usize, d: usize, t: usize) -> Vec<f32> {
        (0..n * d).map(|i| (t * 1000 + i) as f32).collect()
    }

    #[test]
    fn empty_slots_are_masked_zeros() {
        let mut r = QueryRing::new(4, 3);
        r.add_queries(2);
        let v = r.view(4);
        for q in 0..2 {
            for j in 0..4 {
                assert_eq!(v.slot(q, j), &[0.0; 3]);
                assert!(v.mask(q, j) && v.occ(q, j));
            }
        }
    }

    /// `gather_rows` gives each listed query's `gather` (features, and the
    /// mask or mask | occ flags) on one and several threads, with the ring
    /// wrapped and rows out of order, repeated or left out.
    #[test]
    fn gather_rows_matches_gather_per_row() {
        let (n, d, cap) = (7, 3, 5);
        let mut r = QueryRing::new(cap, d);
        r.add_queries(n);
        for t in 0..8 {
            let m: Vec<bool> = (0..n).map(|q| (q + t) % 2 == 0).collect();
            let o: Vec<bool> = (0..n).map(|q| (q + t) % 3 == 0).collect();
            r.push(&frame(n, d, t), &m, &o);
        }
        let rows = [6usize, 0, 3, 3, 1, 5];
        for k in [1, 3, cap] {
            let v = r.view(k);
            let (mut f1, mut m1, mut o1) = (vec![0.0; k * d], vec![false; k], vec![false; k]);
            for with_occ in [false, true] {
                for par in [Par::Seq, Par::Rayon(2), Par::Rayon(3)] {
                    let mut feat = vec![f32::NAN; rows.len() * k * d];
                    let mut flags = vec![!with_occ; rows.len() * k];
                    v.gather_rows(&rows, with_occ, &mut feat, &mut flags, par);
                    for (a, &q) in rows.iter().enumerate() {
                        v.gather(q, &mut f1, &mut m1, &mut o1);
                        assert_eq!(&feat[a * k * d..(a + 1) * k * d], &f1[..], "k {k} row {a}");
                        for j in 0..k {
                            let want = m1[j] || (with_occ && o1[j]);
                            assert_eq!(flags[a * k + j], want, "k {k} row {a} slot {j}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn wrap_around_matches_a_deque_for_every_window() {
        let (n, d, cap) = (3, 2, 5);
        let mut r = QueryRing::new(cap, d);
        r.add_queries(n);
        let mut model: VecDeque<(Vec<f32>, Vec<bool>, Vec<bool>)> = VecDeque::new();
        for _ in 0..cap {
            model.push_back((vec![0.0; n * d], vec![true; n], vec![true; n]));
        }
        for t in 0..17 {
            let f = frame(n, d, t);
            let m: Vec<bool> = (0..n).map(|q| (q + t) % 2 == 0).collect();
            let o: Vec<bool> = (0..n).map(|q| (q + t) % 3 == 0).collect();
            r.push(&f, &m, &o);
            model.pop_front();
            model.push_back((f, m, o));
            for k in 1..=cap {
                let v = r.view(k);
                for j in 0..k {
                    let (mf, mm, mo) = &model[cap - k + j];
                    for q in 0..n {
                        assert_eq!(v.slot(q, j), &mf[q * d..(q + 1) * d], "t={t} k={k} j={j}");
                        assert_eq!(v.mask(q, j), mm[q]);
                        assert_eq!(v.occ(q, j), mo[q]);
                    }
                }
            }
        }
        assert_eq!(r.frames_pushed(), 17);
    }

    #[test]
    fn queries_added_later_start_empty() {
        let mut r = QueryRing::new(3, 1);
        r.add_queries(1);
        r.push(&[1.0], &[false], &[false]);
        r.add_queries(1);
        r.push(&[2.0, 20.0], &[false, false], &[false, true]);
        let v = r.view(3);
        assert_eq!((v.slot(0, 1), v.slot(0, 2)), (&[1.0][..], &[2.0][..]));
        assert_eq!(v.slot(1, 1), &[0.0]);
        assert!(v.mask(1, 1) && !v.mask(1, 2) && v.occ(1, 2));
        let (mut f, mut m, mut o) = (vec![0.0; 3], vec![false; 3], vec![false; 3]);
        v.gather(1, &mut f, &mut m, &mut o);
        assert_eq!(f, vec![0.0, 0.0, 20.0]);
        assert_eq!(m, vec![true, true, false]);
        assert_eq!(o, vec![true, true, true]);
    }

    #[test]
    fn queries_added_filled_hold_the_fill_in_every_slot() {
        let mut r = QueryRing::new(3, 2);
        r.add_queries_filled(1, &[5.0, -0.0]);
        r.push(&[1.0, 2.0], &[false], &[false]);
        r.add_queries_filled(2, &[7.0, 8.0]);
        let v = r.view(3);
        assert_eq!(v.slot(0, 0), &[5.0, -0.0]);
        assert_eq!(v.slot(0, 0)[1].to_bits(), (-0.0f32).to_bits());
        assert_eq!(v.slot(0, 2), &[1.0, 2.0]);
        for q in 1..3 {
            for j in 0..3 {
                assert_eq!(v.slot(q, j), &[7.0, 8.0]);
                assert!(v.mask(q, j) && v.occ(q, j));
            }
        }
    }

    #[test]
    fn storage_is_constant_over_a_long_stream() {
        let mut r = QueryRing::new(4, 8);
        r.add_queries(5);
        let cap = (r.data.capacity(), r.past_mask.capacity());
        let f = vec![1.0; 40];
        for _ in 0..10_000 {
            r.push(&f, &[false; 5], &[false; 5]);
        }
        assert_eq!((r.data.capacity(), r.past_mask.capacity()), cap);
    }

    #[test]
    #[should_panic(expected = "outside")]
    fn window_larger_than_capacity_is_refused() {
        let r = QueryRing::new(2, 1);
        let _ = r.view(3);
    }
}
