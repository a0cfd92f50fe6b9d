//! Shared helpers of the trackon criterion benchmarks (`benches/*.rs`) and
//! probes (`examples/*.rs`): deterministic inputs, the attention cases, a
//! one-call timer and the machine's FMA peak probe.
#![forbid(unsafe_code)]

pub mod peak;

/// Deterministic pseudo-random values in [-1, 1).
pub fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Wall seconds one call of `f` takes.
pub fn time<F: FnOnce()>(f: F) -> f64 {
    let t = std::time::Instant::now();
    f();
    t.elapsed().as_secs_f64()
}

/// The attention shapes of the model, `(name, batch, nq, nk, heads, dh)`:
/// the query decoder's cross-attention (405 × 12288, 8 heads of 32), the
/// rerank blocks' 405 sequences of 49 tokens, the ViT self-attention
/// (973 × 973, 6 heads of 64).
pub const ATTENTION_SHAPES: [(&str, usize, usize, usize, usize, usize); 3] = [
    ("405x12288", 1, 405, 12288, 8, 32),
    ("405x(49x49)", 405, 49, 49, 8, 32),
    ("vit973x973", 1, 973, 973, 6, 64),
];

/// Inputs and output of one attention benchmark: contiguous `(batch·n, D)`
/// rows, `D = heads·dh`, scale `1/√dh`.
pub struct AttnCase {
    /// Queries `(batch·nq, D)`.
    pub q: Vec<f32>,
    /// Keys `(batch·nk, D)`.
    pub k: Vec<f32>,
    /// Values `(batch·nk, D)`.
    pub v: Vec<f32>,
    /// Output `(batch·nq, D)`.
    pub out: Vec<f32>,
    /// The shape handed to the kernels.
    pub shape: trackon_kernels::attention::AttnShape,
    /// `4·batch·nq·nk·D`.
    pub flops: f64,
}

impl AttnCase {
    /// Deterministic inputs for one shape of [`ATTENTION_SHAPES`].
    pub fn new(batch: usize, nq: usize, nk: usize, heads: usize, dh: usize) -> Self {
        let d = heads * dh;
        Self {
            q: rand_vec(batch * nq * d, 1),
            k: rand_vec(batch * nk * d, 2),
            v: rand_vec(batch * nk * d, 3),
            out: vec![0.0; batch * nq * d],
            shape: trackon_kernels::attention::AttnShape {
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
            },
            flops: 4.0 * (batch * nq * nk * d) as f64,
        }
    }
}
