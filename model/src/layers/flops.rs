//! A process-wide floating-point operation counter, bumped by the layers at
//! every GEMM (`2·m·n·k`), attention (`4·nq·nk·D` per sequence) and MSDA
//! sampling call, so that the engine can report the work of each stage
//! (`Tracker::stage_times`). One relaxed atomic add per kernel call: cheap
//! enough to leave always on. Concurrent trackers share the counter.

use std::sync::atomic::{AtomicU64, Ordering};

static FLOPS: AtomicU64 = AtomicU64::new(0);

/// Adds `n` operations.
#[inline]
pub fn add(n: u64) {
    FLOPS.fetch_add(n, Ordering::Relaxed);
}

/// Operations counted since the process started.
#[inline]
pub fn total() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// `2·m·n·k` for a GEMM `(m×k)·(k×n)`.
#[inline]
pub fn gemm(m: usize, n: usize, k: usize) {
    add(2 * (m as u64) * (n as u64) * (k as u64));
}

/// Attention of `batch` sequences, `nq` queries × `nk` keys of width `d`:
/// `q·kᵀ` and `p·v`, `4·batch·nq·nk·d`.
#[inline]
pub fn attention(batch: usize, nq: usize, nk: usize, d: usize) {
    add(4 * (batch as u64) * (nq as u64) * (nk as u64) * (d as u64));
}
