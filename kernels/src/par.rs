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
