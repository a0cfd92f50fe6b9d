//! A global allocator that counts: the system allocator plus relaxed
//! atomic counters (allocations and bytes requested, reallocations
//! included; bytes freed, for [`live_bytes`]). A binary opts in with
//! `#[global_allocator] static A: CountingAlloc = CountingAlloc;` and reads
//! [`allocations`] around the work it measures (`trackon bench` reports
//! heap allocations per frame this way).
//!
//! [`allocations`] counts every thread of the process. Where other threads
//! allocate meanwhile (a test harness reporting a slow test), a measurement
//! tags the threads doing the work ([`tag_thread`], [`tag_rayon_workers`])
//! and reads [`tagged_allocations`], which counts only theirs.

use core::sync::atomic::{AtomicU64, Ordering};
use std::alloc::{GlobalAlloc, Layout, System};

static ALLOCS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);
static FREED: AtomicU64 = AtomicU64::new(0);
static TAGGED_ALLOCS: AtomicU64 = AtomicU64::new(0);
static TAGGED_BYTES: AtomicU64 = AtomicU64::new(0);

std::thread_local! {
    /// Whether this thread's allocations also go to the tagged counters
    /// (const-initialised and without a destructor: readable from the
    /// allocator at any point of a thread's life).
    static TAGGED: core::cell::Cell<bool> = const { core::cell::Cell::new(false) };
}

/// The counting wrapper around [`System`].
pub struct CountingAlloc;

fn count(bytes: usize) {
    ALLOCS.fetch_add(1, Ordering::Relaxed);
    BYTES.fetch_add(bytes as u64, Ordering::Relaxed);
    if TAGGED.try_with(|t| t.get()).unwrap_or(false) {
        TAGGED_ALLOCS.fetch_add(1, Ordering::Relaxed);
        TAGGED_BYTES.fetch_add(bytes as u64, Ordering::Relaxed);
    }
}

fn count_free(bytes: usize) {
    FREED.fetch_add(bytes as u64, Ordering::Relaxed);
}

// SAFETY: every method forwards its arguments unchanged to `System`, which
// upholds the `GlobalAlloc` contract; the counters do not allocate.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: the caller's contract for `alloc` is passed on as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count_free(layout.size());
        // SAFETY: `ptr` came from this allocator, i.e. from `System`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        count_free(layout.size());
        // SAFETY: `ptr` came from `System`; the caller's contract is passed on.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// `(allocations, bytes)` counted so far by [`CountingAlloc`] (zeros when
/// it is not the global allocator).
pub fn allocations() -> (u64, u64) {
    (
        ALLOCS.load(Ordering::Relaxed),
        BYTES.load(Ordering::Relaxed),
    )
}

/// Tags the calling thread: from now on its allocations also count in
/// [`tagged_allocations`].
pub fn tag_thread() {
    TAGGED.with(|t| t.set(true));
}

/// Tags every worker of the current rayon pool (the global one outside
/// any pool), with [`tag_thread`] run on each by `rayon::broadcast`.
#[cfg(feature = "rayon")]
pub fn tag_rayon_workers() {
    rayon::broadcast(|_| tag_thread());
}

/// `(allocations, bytes)` counted so far on tagged threads ([`tag_thread`]).
pub fn tagged_allocations() -> (u64, u64) {
    (
        TAGGED_ALLOCS.load(Ordering::Relaxed),
        TAGGED_BYTES.load(Ordering::Relaxed),
    )
}

/// Bytes allocated through [`CountingAlloc`] and not yet freed (a
/// reallocation counts as a free of the old block and an allocation of the
/// new one). Differences around a piece of work give the heap it keeps.
pub fn live_bytes() -> i64 {
    BYTES.load(Ordering::Relaxed) as i64 - FREED.load(Ordering::Relaxed) as i64
}
