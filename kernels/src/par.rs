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
}
