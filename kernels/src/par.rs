//! Parallelism is an argument, not a global.

/// How many threads a kernel may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Par {
    /// Run on the calling thread only.
    #[default]
    Seq,
    /// Use up to `n` threads of the current rayon pool (sequential without
    /// the `rayon` feature).
    Rayon(usize),
}

impl Par {
    /// Number of threads this setting allows (at least 1).
    pub fn threads(self) -> usize {
        match self {
            Par::Seq => 1,
            Par::Rayon(n) => {
                if cfg!(feature = "rayon") {
                    n.max(1)
                } else {
                    1
                }
            }
        }
    }

    /// Runs `f` on a worker thread of the current rayon pool when this
    /// setting allows threads and the caller is not a worker, otherwise
    /// here. The kernels' fan-outs inside then queue their halves on that
    /// worker's own deque: called from outside, every fan-out goes through
    /// the pool's shared injector queue, which allocates a block every 63
    /// jobs. Wrapping a whole frame makes that one job per frame.
    pub fn install<R: Send>(self, f: impl FnOnce() -> R + Send) -> R {
        #[cfg(feature = "rayon")]
        if self.threads() > 1 && rayon::current_thread_index().is_none() {
            return rayon::join(f, || ()).0;
        }
        f()
    }
}

/// Calls `job(i)` for every `i` in `0..n`, spread over the current rayon
/// pool by recursive `rayon::join` (no heap allocation, unlike
/// `rayon::scope`'s boxed spawns); `job(0)` runs on the calling thread.
/// Sequential without the `rayon` feature.
pub fn run_indexed(n: usize, job: &(dyn Fn(usize) + Sync)) {
    fn split(lo: usize, hi: usize, job: &(dyn Fn(usize) + Sync)) {
        match hi - lo {
            0 => {}
            1 => job(lo),
            len => {
                let mid = lo + len / 2;
                #[cfg(feature = "rayon")]
                rayon::join(|| split(lo, mid, job), || split(mid, hi, job));
                #[cfg(not(feature = "rayon"))]
                {
                    split(lo, mid, job);
                    split(mid, hi, job);
                }
            }
        }
    }
    split(0, n, job);
}

/// Calls `job(i, chunk)` for every `i` in `0..n`, `chunk` being the `i`-th
/// run of `len` elements of `data` (so that each job owns its own slice of a
/// scratch buffer taken once by the caller), spread like [`run_indexed`]
/// (no heap allocation). Panics if `data` holds fewer than `n · len`.
pub fn run_chunks_mut<T: Send>(
    n: usize,
    data: &mut [T],
    len: usize,
    job: &(dyn Fn(usize, &mut [T]) + Sync),
) {
    let total = n
        .checked_mul(len)
        .expect("run_chunks_mut: n · len overflows");
    split_chunks(0, n, &mut data[..total], len, job);
}

/// [`run_chunks_mut`] on `par`'s threads: in the current rayon pool when
/// `par` allows more than one thread, else one chunk after another on the
/// calling thread (`rayon::join` outside a pool would use the global one).
pub fn run_chunks_on<T: Send>(
    par: Par,
    n: usize,
    data: &mut [T],
    len: usize,
    job: &(dyn Fn(usize, &mut [T]) + Sync),
) {
    if par.threads() > 1 {
        par.install(|| run_chunks_mut(n, data, len, job));
    } else {
        for (i, chunk) in data[..n * len].chunks_mut(len.max(1)).take(n).enumerate() {
            job(i, chunk);
        }
    }
}

/// Calls `job(i, band)` for every band of `data`: runs of `len` elements,
/// the last one shorter when `len` does not divide `data.len()` (rows of a
/// map dealt out to threads, `len` = rows per band × row length), spread
/// like [`run_chunks_mut`]. Panics if `len` is 0 and `data` is not empty.
pub fn run_bands_mut<T: Send>(data: &mut [T], len: usize, job: &(dyn Fn(usize, &mut [T]) + Sync)) {
    if data.is_empty() {
        return;
    }
    assert!(len > 0, "run_bands_mut: empty bands");
    split_chunks(0, data.len().div_ceil(len), data, len, job);
}

/// A job of [`run_bands_scratch_mut`]: `(band index, band, its scratch)`.
pub type BandScratchJob<'a, T, S> = dyn Fn(usize, &mut [T], &mut [S]) + Sync + 'a;

/// [`run_bands_mut`] with a scratch run per band: `job(i, band, scratch)`
/// gets band `i` of `data` (runs of `len` elements, the last one shorter)
/// and the `i`-th run of `slen` elements of `scratch`, a buffer the caller
/// took once (so that no job allocates). Panics if `len` is 0 and `data` is
/// not empty, or if `scratch` holds fewer than `bands · slen` elements.
pub fn run_bands_scratch_mut<T: Send, S: Send>(
    data: &mut [T],
    len: usize,
    scratch: &mut [S],
    slen: usize,
    job: &BandScratchJob<'_, T, S>,
) {
    if data.is_empty() {
        return;
    }
    assert!(len > 0, "run_bands_scratch_mut: empty bands");
    let bands = data.len().div_ceil(len);
    let total = bands
        .checked_mul(slen)
        .expect("run_bands_scratch_mut: bands · slen overflows");
    assert!(
        scratch.len() >= total,
        "run_bands_scratch_mut: scratch shorter than bands · slen"
    );
    split_pairs(0, bands, data, len, &mut scratch[..total], slen, job);
}

/// Jobs `lo..hi` over the bands of `data` and the runs of `scratch`,
/// halved by `rayon::join`.
fn split_pairs<T: Send, S: Send>(
    lo: usize,
    hi: usize,
    data: &mut [T],
    len: usize,
    scratch: &mut [S],
    slen: usize,
    job: &BandScratchJob<'_, T, S>,
) {
    match hi - lo {
        0 => {}
        1 => job(lo, data, scratch),
        cnt => {
            let mid = lo + cnt / 2;
            let (l, r) = data.split_at_mut((mid - lo) * len);
            let (ls, rs) = scratch.split_at_mut((mid - lo) * slen);
            #[cfg(feature = "rayon")]
            rayon::join(
                || split_pairs(lo, mid, l, len, ls, slen, job),
                || split_pairs(mid, hi, r, len, rs, slen, job),
            );
            #[cfg(not(feature = "rayon"))]
            {
                split_pairs(lo, mid, l, len, ls, slen, job);
                split_pairs(mid, hi, r, len, rs, slen, job);
            }
        }
    }
}

/// Jobs `lo..hi` over `data`, the runs of `len` elements from job `lo` on
/// (the last run may be shorter), halved by `rayon::join`: [`split_pairs`]
/// with no scratch.
fn split_chunks<T: Send>(
    lo: usize,
    hi: usize,
    data: &mut [T],
    len: usize,
    job: &(dyn Fn(usize, &mut [T]) + Sync),
) {
    split_pairs(lo, hi, data, len, &mut [(); 0], 0, &|i, d, _| job(i, d));
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn run_indexed_calls_each_index_once() {
        for n in [0usize, 1, 2, 3, 7, 64] {
            let hits: alloc::vec::Vec<AtomicUsize> = (0..n).map(|_| AtomicUsize::new(0)).collect();
            run_indexed(n, &|i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            });
            assert!(
                hits.iter().all(|h| h.load(Ordering::Relaxed) == 1),
                "n = {n}"
            );
        }
    }

    #[test]
    fn run_chunks_mut_hands_each_job_its_chunk() {
        for (n, len) in [(0usize, 3usize), (1, 4), (3, 0), (5, 3), (16, 2)] {
            let mut data = alloc::vec![0usize; n * len + 1];
            run_chunks_mut(n, &mut data, len, &|i, c| {
                assert_eq!(c.len(), len);
                c.fill(i + 1);
            });
            for (j, &v) in data[..n * len].iter().enumerate() {
                assert_eq!(v, j / len + 1, "n = {n}, len = {len}");
            }
            assert_eq!(data[n * len], 0, "past n · len untouched");
        }
    }

    #[test]
    fn run_bands_scratch_mut_pairs_each_band_with_its_own_scratch() {
        for (total, len, slen) in [
            (0usize, 3usize, 2usize),
            (1, 4, 1),
            (9, 3, 2),
            (10, 3, 0),
            (17, 5, 3),
        ] {
            let mut data = alloc::vec![0usize; total];
            let bands = total.div_ceil(len);
            let mut scratch = alloc::vec![0usize; bands * slen + 1];
            run_bands_scratch_mut(&mut data, len, &mut scratch, slen, &|i, c, s| {
                assert_eq!(c.len(), len.min(total - i * len), "band {i}");
                assert_eq!(s.len(), slen, "scratch of band {i}");
                c.fill(i + 1);
                s.fill(i + 1);
            });
            for (j, &v) in data.iter().enumerate() {
                assert_eq!(v, j / len + 1, "total = {total}, len = {len}");
            }
            for (j, &v) in scratch[..bands * slen].iter().enumerate() {
                assert_eq!(v, j / slen + 1, "scratch, total = {total}");
            }
            assert_eq!(scratch[bands * slen], 0, "past bands · slen untouched");
        }
    }

    #[test]
    fn run_bands_mut_hands_each_job_its_band_the_last_short() {
        for (total, len) in [
            (0usize, 0usize),
            (0, 3),
            (1, 4),
            (9, 3),
            (10, 3),
            (17, 5),
            (5, 8),
        ] {
            let mut data = alloc::vec![0usize; total];
            let calls = AtomicUsize::new(0);
            run_bands_mut(&mut data, len, &|i, c| {
                calls.fetch_add(1, Ordering::Relaxed);
                assert_eq!(c.len(), len.min(total - i * len), "band {i}");
                c.fill(i + 1);
            });
            for (j, &v) in data.iter().enumerate() {
                assert_eq!(v, j / len + 1, "total = {total}, len = {len}");
            }
            let bands = if total == 0 { 0 } else { total.div_ceil(len) };
            assert_eq!(
                calls.load(Ordering::Relaxed),
                bands,
                "total = {total}, len = {len}"
            );
        }
    }
}
