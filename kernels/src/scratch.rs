//! Recycled scratch buffers: a process-wide pool of `Vec`s, so that a
//! computation repeated with the same shapes (one tracker frame after
//! another) stops touching the heap once the pool holds its working set.
//!
//! [`Buf<T>`] is a `Vec<T>` taken from the pool ([`Buf::zeros`],
//! [`Buf::with_capacity`], [`Buf::from_slice`], [`Buf::scratch`]) and given
//! back when it is dropped. A request for `n` elements is served by the
//! smallest free buffer whose capacity is at least `n` and at most
//! `2n + 1024` (at most `4n` for large requests, of 1 MiB or more), so that
//! a small request never pins a large buffer. Otherwise a buffer of `n`
//! rounded up to its [`size_class`] (8 classes per octave, so that sizes
//! varying a little with the data share buffers) is allocated and joins
//! the pool when dropped; for a large
//! request, the largest smaller large free buffer is freed in exchange, so
//! that the large buffers stay as few as the most that were alive at once.
//! Repeating the same requests therefore stops allocating after a pass or
//! two (sequentially: once the pass has been seen with the pool as it is;
//! with threads the order varies a little and the pool settles after a few
//! passes).
//!
//! Resident memory: a free buffer keeps its pages, which is what makes
//! reuse cheap, but a pool that held every idle buffer resident would add
//! the idle set to the process's peak. Each pool therefore counts the
//! bytes of its large buffers in use and their high-water mark (the
//! working set), and keeps the resident large buffers, in use and idle
//! together, within that mark plus [`idle_budget`] ([`default_idle_budget`],
//! [`set_idle_budget`]). A buffer given back stays resident (the total does
//! not change); when a request grows the total past the bound (a new
//! allocation, or a buffer whose pages were given back), the largest idle
//! buffers give their pages back to the kernel (Linux,
//! `madvise(MADV_DONTNEED)`) until it fits: they stay allocated, and
//! their next user page-faults fresh zero pages in. So the peak stays that
//! of the working set plus the budget, while the buffers of one stage stay
//! resident for the next stage and the next frame wherever the working set
//! leaves room, and a frame repeated with the same shapes page-faults
//! little. `TRACKON_NO_OPT=pool_peak` ([`crate::cpu::opt_enabled`],
//! [`peak_policy`]) restores the earlier rule (a buffer given back over
//! the budget of idle bytes released at once). Large buffers also ask for
//! transparent huge pages (`MADV_HUGEPAGE`), which makes faults and the
//! TLB cheaper.
//!
//! Without the `std` feature there is no pool: a `Buf` allocates and frees
//! like a `Vec`.

use alloc::vec::Vec;
use core::ops::{Deref, DerefMut};

/// Element types with a pool (plain-old-data numbers the kernels use).
///
/// # Safety
/// The all-zero bit pattern must be a valid value of the type: the pages of
/// an idle buffer may be replaced by zero pages, and [`Buf::scratch`]
/// exposes whatever the buffer then holds.
pub unsafe trait Pooled: Copy + Default + Send + 'static {
    /// The pool of this element type.
    fn pool() -> &'static Pool<Self>;
}

/// Free buffers of one element type, sorted by capacity.
pub struct Pool<T> {
    #[cfg(feature = "std")]
    state: std::sync::Mutex<PoolState<T>>,
    #[cfg(not(feature = "std"))]
    _t: core::marker::PhantomData<T>,
}

/// The free list and how much of it is resident.
#[cfg(feature = "std")]
struct PoolState<T> {
    /// Free buffers, ascending capacity.
    free: Vec<Free<T>>,
    /// Bytes of the free buffers whose pages are resident.
    idle_resident: usize,
    /// Bytes of large buffers taken and not yet given back.
    in_use: usize,
    /// High-water mark of `in_use`.
    peak_in_use: usize,
    /// High-water mark of `in_use` since the last
    /// [`take_stage_peak_bytes`] (a measurement only; the residency rule
    /// reads `peak_in_use`).
    stage_peak: usize,
    /// [`peak_policy`] and [`idle_budget`] for this pool (`None`: the
    /// process's; tests set them).
    rule: Option<(bool, usize)>,
}

/// A free buffer and whether its pages are (assumed) resident.
#[cfg(feature = "std")]
struct Free<T> {
    v: Vec<T>,
    resident: bool,
}

#[cfg(feature = "std")]
impl<T> PoolState<T> {
    /// Whether this pool bounds residency by the in-use peak.
    fn peak_rule(&self) -> bool {
        self.rule.map_or_else(peak_policy, |r| r.0)
    }

    /// This pool's [`idle_budget`].
    fn budget(&self) -> usize {
        self.rule.map_or_else(idle_budget, |r| r.1)
    }

    /// A large buffer of `bytes` goes into use; `grows` when its pages are
    /// not resident yet (a new allocation, or pages given back), so the
    /// resident total grows. Under [`peak_policy`], idle buffers then give
    /// their pages back, largest first, until the resident large bytes fit
    /// within the in-use peak plus the budget.
    fn note_taken(&mut self, bytes: usize, grows: bool) {
        self.in_use += bytes;
        self.peak_in_use = self.peak_in_use.max(self.in_use);
        self.stage_peak = self.stage_peak.max(self.in_use);
        if !grows || !self.peak_rule() {
            return;
        }
        let bound = self.peak_in_use.saturating_add(self.budget());
        let mut k = self.free.len();
        while self.in_use + self.idle_resident > bound && k > 0 {
            k -= 1;
            let f = &mut self.free[k];
            if f.resident && f.bytes() >= LARGE_BYTES {
                release_pages(&f.v);
                f.resident = false;
                self.idle_resident -= f.bytes();
            }
        }
    }
}

#[cfg(feature = "std")]
impl<T> Free<T> {
    fn bytes(&self) -> usize {
        self.v.capacity() * core::mem::size_of::<T>()
    }
}

impl<T> Pool<T> {
    /// An empty pool.
    pub const fn new() -> Self {
        Self {
            #[cfg(feature = "std")]
            state: std::sync::Mutex::new(PoolState {
                free: Vec::new(),
                idle_resident: 0,
                in_use: 0,
                peak_in_use: 0,
                stage_peak: 0,
                rule: None,
            }),
            #[cfg(not(feature = "std"))]
            _t: core::marker::PhantomData,
        }
    }
}

/// Requests of at least this many bytes are "large": served within 4×,
/// exchanged on a miss, and their idle pages can go back to the kernel.
pub const LARGE_BYTES: usize = 1 << 20;

/// [`IDLE_BUDGET`] before [`set_idle_budget`] is called: the default.
#[cfg(feature = "std")]
const BUDGET_UNSET: usize = usize::MAX - 1;

#[cfg(feature = "std")]
static IDLE_BUDGET: core::sync::atomic::AtomicUsize =
    core::sync::atomic::AtomicUsize::new(BUDGET_UNSET);

/// The default [`idle_budget`]: 16 MiB of slack above the working set's
/// peak under [`peak_policy`] (measured at the official configuration: no
/// more than 6 k page faults a frame, peak RSS 374 MiB; 32 MiB there went
/// over 400 MiB), 32 MiB of idle bytes under the earlier rule.
pub fn default_idle_budget() -> usize {
    if peak_policy() { 16 << 20 } else { 32 << 20 }
}

/// Bytes of resident slack each pool keeps: above the peak of its large
/// buffers in use under [`peak_policy`] (the default), else of idle large
/// buffers ([`default_idle_budget`] until [`set_idle_budget`]).
pub fn idle_budget() -> usize {
    #[cfg(feature = "std")]
    {
        match IDLE_BUDGET.load(core::sync::atomic::Ordering::Relaxed) {
            BUDGET_UNSET => default_idle_budget(),
            b => b,
        }
    }
    #[cfg(not(feature = "std"))]
    {
        0
    }
}

/// Sets [`idle_budget`]: `usize::MAX` keeps every idle buffer resident
/// (fewest page faults, highest peak memory), 0 releases the pages of every
/// idle large buffer (lowest peak memory).
pub fn set_idle_budget(bytes: usize) {
    #[cfg(feature = "std")]
    IDLE_BUDGET.store(bytes, core::sync::atomic::Ordering::Relaxed);
    #[cfg(not(feature = "std"))]
    let _ = bytes;
}

/// Whether the pool bounds its resident bytes by the working set's peak
/// plus the budget (the default) rather than bounding the idle bytes alone:
/// off when `TRACKON_NO_OPT` names `pool_peak` (or is `all`).
pub fn peak_policy() -> bool {
    crate::cpu::opt_enabled("pool_peak")
}

/// `n` rounded up to its size class: 8 classes per octave above 64
/// elements (at most 12.5% more), so that requests of nearly the same size
/// — shapes that vary with the data, like the number of active queries —
/// share buffers.
pub fn size_class(n: usize) -> usize {
    if n <= 64 {
        return n;
    }
    let shift = usize::BITS - 1 - n.leading_zeros() - 3;
    n.div_ceil(1 << shift) << shift
}

/// The page-aligned interior `(start, len)` of a buffer's allocation.
#[cfg(all(feature = "std", target_os = "linux"))]
fn interior<T>(v: &Vec<T>, align: usize) -> Option<(usize, usize)> {
    let a = v.as_ptr() as usize;
    let start = a.next_multiple_of(align);
    let end = (a + v.capacity() * core::mem::size_of::<T>()) & !(align - 1);
    (end > start).then(|| (start, end - start))
}

/// Gives the pages of a free buffer back to the kernel (Linux; elsewhere a
/// no-op, so the buffer stays resident).
#[cfg(feature = "std")]
fn release_pages<T>(v: &Vec<T>) {
    #[cfg(target_os = "linux")]
    if let Some((start, len)) = interior(v, 4096) {
        // SAFETY: [start, start + len) lies inside `v`'s allocation, which
        // the pool owns with no outstanding reference; MADV_DONTNEED on the
        // private anonymous memory the system allocator hands out only
        // drops the pages (later reads see zeros, valid for every `Pooled`
        // type); the allocation itself is untouched.
        unsafe {
            libc::madvise(start as *mut libc::c_void, len, libc::MADV_DONTNEED);
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = v;
}

/// Asks for transparent huge pages on a new large buffer (Linux; a hint).
#[cfg(feature = "std")]
fn hint_huge_pages<T>(v: &Vec<T>) {
    #[cfg(target_os = "linux")]
    if let Some((start, len)) = interior(v, 2 << 20) {
        // SAFETY: the range lies inside `v`'s fresh allocation, owned by the
        // caller; MADV_HUGEPAGE only changes how its pages are backed.
        unsafe {
            libc::madvise(start as *mut libc::c_void, len, libc::MADV_HUGEPAGE);
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = v;
}

impl<T> Default for Pool<T> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(feature = "std")]
impl<T> Pool<T> {
    fn lock(&self) -> std::sync::MutexGuard<'_, PoolState<T>> {
        // A panic while holding the lock leaves the state valid (every
        // operation on it is a single insert or remove plus its count).
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A vector with capacity of at least `n`: empty, or with `keep` as
    /// its last user left it (initialised values).
    fn take(&self, n: usize, keep: bool) -> Vec<T> {
        if n == 0 {
            return Vec::new();
        }
        let size = core::mem::size_of::<T>().max(1);
        let large = n * size >= LARGE_BYTES;
        let limit = if large { 4 * n } else { 2 * n + 1024 };
        let mut st = self.lock();
        let i = st.free.partition_point(|f| f.v.capacity() < n);
        if i < st.free.len() && st.free[i].v.capacity() <= limit.max(size_class(n)) {
            let f = st.free.remove(i);
            let bytes = f.bytes();
            if f.resident {
                st.idle_resident -= bytes;
            }
            if bytes >= LARGE_BYTES {
                st.note_taken(bytes, !f.resident);
            }
            let mut v = f.v;
            if !keep {
                v.clear();
            }
            return v;
        }
        // A miss. For a large request, free the largest smaller large
        // buffer in exchange (the large set does not grow past need).
        let old = (large && i > 0 && st.free[i - 1].bytes() >= LARGE_BYTES).then(|| {
            let f = st.free.remove(i - 1);
            if f.resident {
                st.idle_resident -= f.bytes();
            }
            f
        });
        let v = Vec::<T>::with_capacity(size_class(n));
        let bytes = v.capacity() * size;
        if bytes >= LARGE_BYTES {
            st.note_taken(bytes, true);
        }
        drop(st);
        drop(old);
        if large {
            hint_huge_pages(&v);
        }
        v
    }

    fn give(&self, v: Vec<T>) {
        if v.capacity() == 0 {
            return;
        }
        let bytes = v.capacity() * core::mem::size_of::<T>();
        let mut st = self.lock();
        let resident = if bytes < LARGE_BYTES {
            true
        } else if st.peak_rule() {
            // It was resident while in use: keeping it changes no total.
            st.in_use = st.in_use.saturating_sub(bytes);
            true
        } else {
            st.in_use = st.in_use.saturating_sub(bytes);
            st.idle_resident + bytes <= st.budget()
        };
        if resident {
            st.idle_resident += bytes;
        } else {
            release_pages(&v);
        }
        let i = st.free.partition_point(|f| f.v.capacity() < v.capacity());
        st.free.insert(i, Free { v, resident });
    }

    /// A private pool under the given residency rule (tests).
    #[cfg(test)]
    fn with_rule(peak: bool, budget: usize) -> Self {
        let p = Self::new();
        p.lock().rule = Some((peak, budget));
        p
    }

    /// A large buffer of `bytes` leaves the pool for good ([`Buf::into_vec`]).
    fn forget(&self, bytes: usize) {
        if bytes >= LARGE_BYTES {
            let mut st = self.lock();
            st.in_use = st.in_use.saturating_sub(bytes);
        }
    }

    fn release(&self) {
        let mut st = self.lock();
        st.free = Vec::new();
        st.idle_resident = 0;
        // The buffers in use stay counted; the mark restarts from them.
        st.peak_in_use = st.in_use;
    }

    fn retained_bytes(&self) -> usize {
        self.lock().free.iter().map(Free::bytes).sum()
    }

    fn idle_resident_bytes(&self) -> usize {
        self.lock().idle_resident
    }

    /// This pool's large bytes in use at most since the last call, then
    /// the mark restarts from what is in use now.
    fn take_stage_peak(&self) -> usize {
        let mut st = self.lock();
        let peak = st.stage_peak.max(st.in_use);
        st.stage_peak = st.in_use;
        peak
    }
}

#[cfg(not(feature = "std"))]
impl<T> Pool<T> {
    fn take(&self, n: usize, _keep: bool) -> Vec<T> {
        Vec::with_capacity(n)
    }

    fn give(&self, v: Vec<T>) {
        drop(v);
    }

    fn forget(&self, _bytes: usize) {}

    fn release(&self) {}

    fn retained_bytes(&self) -> usize {
        0
    }

    fn idle_resident_bytes(&self) -> usize {
        0
    }

    fn take_stage_peak(&self) -> usize {
        0
    }
}

/// The type-erased pool operations [`release`] and the byte counts run
/// over every pool.
trait AnyPool: Sync {
    fn release(&self);
    fn retained_bytes(&self) -> usize;
    fn idle_resident_bytes(&self) -> usize;
    fn take_stage_peak(&self) -> usize;
}

impl<T: Send + Sync> AnyPool for Pool<T> {
    fn release(&self) {
        Pool::release(self)
    }
    fn retained_bytes(&self) -> usize {
        Pool::retained_bytes(self)
    }
    fn idle_resident_bytes(&self) -> usize {
        Pool::idle_resident_bytes(self)
    }
    fn take_stage_peak(&self) -> usize {
        Pool::take_stage_peak(self)
    }
}

macro_rules! pooled {
    ($($t:ty => $name:ident),* $(,)?) => {
        $(
            static $name: Pool<$t> = Pool::new();
            // SAFETY: a plain number (or struct of them): all-zero is valid.
            unsafe impl Pooled for $t {
                fn pool() -> &'static Pool<$t> {
                    &$name
                }
            }
        )*
        /// Every pool, for the functions over all of them.
        static ALL_POOLS: &[&dyn AnyPool] = &[$(&$name),*];
    };
}

pooled!(
    f32 => POOL_F32,
    usize => POOL_USIZE,
    u32 => POOL_U32,
    bool => POOL_BOOL,
    u8 => POOL_U8,
    crate::sample::Level => POOL_LEVEL,
);

/// Frees every buffer the pools hold (buffers in use are unaffected and
/// return to the pool when dropped).
pub fn release() {
    ALL_POOLS.iter().for_each(|p| p.release());
}

/// Bytes the pools hold in free buffers.
pub fn retained_bytes() -> usize {
    ALL_POOLS.iter().map(|p| p.retained_bytes()).sum()
}

/// The most bytes of large buffers in use since the last call (summed over
/// the pools, each pool's own high-water mark, so an upper bound when the
/// pools peak at different moments); the marks then restart from what is
/// in use now. A measurement for `TRACKON_PROFILE_RSS` (which stage's
/// working set sets the process's resident size); it changes nothing the
/// pools do. 0 without `std`.
pub fn take_stage_peak_bytes() -> usize {
    ALL_POOLS.iter().map(|p| p.take_stage_peak()).sum()
}

/// Bytes of idle buffers the pools keep resident.
pub fn idle_resident_bytes() -> usize {
    ALL_POOLS.iter().map(|p| p.idle_resident_bytes()).sum()
}

/// A `Vec<T>` borrowed from the pool of `T`, given back on drop. Derefs to
/// the `Vec` (push and extend within the capacity do not allocate).
pub struct Buf<T: Pooled> {
    v: Vec<T>,
}

impl<T: Pooled> Buf<T> {
    /// An empty buffer with capacity for at least `n` elements.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            v: T::pool().take(n, false),
        }
    }

    /// `n` elements of unspecified value: what the recycled buffer's last
    /// user left there, `T::default()` beyond what it held. For scratch that
    /// is written before it is read; saves the fill of [`Buf::zeros`].
    pub fn scratch(n: usize) -> Self {
        let mut v = T::pool().take(n, true);
        if v.len() >= n {
            v.truncate(n);
        } else {
            v.resize(n, T::default());
        }
        Self { v }
    }

    /// `n` elements for an output the caller overwrites in full before
    /// reading it (a GEMM with `beta = 0`, a kernel that writes every
    /// element): [`Buf::scratch`], which skips the zero fill of a recycled
    /// buffer, or [`Buf::zeros`] when `TRACKON_NO_OPT` names `overwrite`.
    pub fn for_overwrite(n: usize) -> Self {
        if crate::cpu::opt_enabled("overwrite") {
            Self::scratch(n)
        } else {
            Self::zeros(n)
        }
    }

    /// `n` copies of `T::default()` (zeros).
    pub fn zeros(n: usize) -> Self {
        Self::filled(n, T::default())
    }

    /// `n` copies of `x`.
    pub fn filled(n: usize, x: T) -> Self {
        let mut b = Self::with_capacity(n);
        b.v.resize(n, x);
        b
    }

    /// A copy of `s`.
    pub fn from_slice(s: &[T]) -> Self {
        let mut b = Self::with_capacity(s.len());
        b.v.extend_from_slice(s);
        b
    }

    /// The elements of `it`, which yields about `n` of them (more than `n`
    /// grows the buffer like a `Vec`).
    pub fn collect(n: usize, it: impl IntoIterator<Item = T>) -> Self {
        let mut b = Self::with_capacity(n);
        b.v.extend(it);
        b
    }

    /// Takes the vector out; it is not given back to the pool.
    pub fn into_vec(mut self) -> Vec<T> {
        let v = core::mem::take(&mut self.v);
        T::pool().forget(v.capacity() * core::mem::size_of::<T>());
        v
    }
}

impl<T: Pooled> Drop for Buf<T> {
    fn drop(&mut self) {
        T::pool().give(core::mem::take(&mut self.v));
    }
}

impl<T: Pooled> Deref for Buf<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.v
    }
}

impl<T: Pooled> DerefMut for Buf<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.v
    }
}

impl<T: Pooled> Clone for Buf<T> {
    fn clone(&self) -> Self {
        Self::from_slice(&self.v)
    }
}

impl<T: Pooled + core::fmt::Debug> core::fmt::Debug for Buf<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        self.v.fmt(f)
    }
}

impl<T: Pooled> Default for Buf<T> {
    fn default() -> Self {
        Self { v: Vec::new() }
    }
}

impl<T: Pooled + PartialEq> PartialEq for Buf<T> {
    fn eq(&self, other: &Self) -> bool {
        self.v == other.v
    }
}

impl<'a, T: Pooled> IntoIterator for &'a Buf<T> {
    type Item = &'a T;
    type IntoIter = core::slice::Iter<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.v.iter()
    }
}

impl<'a, T: Pooled> IntoIterator for &'a mut Buf<T> {
    type Item = &'a mut T;
    type IntoIter = core::slice::IterMut<'a, T>;
    fn into_iter(self) -> Self::IntoIter {
        self.v.iter_mut()
    }
}

/// Collects into a pooled buffer sized by the iterator's upper size hint
/// (its lower one when unbounded): exact for slices, ranges and their
/// maps, an upper bound through filters.
impl<T: Pooled> FromIterator<T> for Buf<T> {
    fn from_iter<I: IntoIterator<Item = T>>(it: I) -> Self {
        let it = it.into_iter();
        let (lo, hi) = it.size_hint();
        let mut b = Self::with_capacity(hi.unwrap_or(lo));
        b.v.extend(it);
        b
    }
}

impl<T: Pooled> From<Buf<T>> for Vec<T> {
    fn from(b: Buf<T>) -> Vec<T> {
        b.into_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(feature = "std")]
    #[test]
    fn pool_serves_best_fit_within_twice() {
        // A private pool: the global ones are shared with parallel tests.
        let pool = Pool::<u32>::new();
        let a = pool.take(5000, false);
        let p = a.as_ptr();
        pool.give(a);
        let b = pool.take(4000, false);
        assert_eq!(b.as_ptr(), p, "a free buffer within 2x is reused");
        assert!(b.is_empty() && b.capacity() >= 4000);
        let c = pool.take(10, false);
        assert_ne!(c.as_ptr(), p, "a small request does not pin a large buffer");
        pool.give(b);
        pool.give(c);
        assert_eq!(pool.retained_bytes(), 4 * (size_class(5000) + 10));
        // The 10-element buffer serves a request of 8, the large one 3000.
        assert_eq!(pool.take(8, false).capacity(), 10);
        let big = pool.take(3000, false);
        assert_eq!(big.as_ptr(), p);
        pool.give(big);
        pool.release();
        assert_eq!(pool.retained_bytes(), 0);
    }

    #[cfg(feature = "std")]
    #[test]
    fn large_requests_exchange_and_release_pages() {
        // The earlier rule: a buffer given back over the idle budget
        // releases its pages at once.
        let pool = Pool::<u32>::with_rule(false, 32 << 20);
        let mb = LARGE_BYTES / 4;
        // Within 4x for large requests.
        let a = pool.take(3 * mb, false);
        let p = a.as_ptr();
        pool.give(a);
        let b = pool.take(mb, false);
        assert_eq!(b.as_ptr(), p, "a large free buffer within 4x is reused");
        pool.give(b);
        // A miss exchanges the largest smaller large buffer.
        let c = pool.take(20 * mb, false);
        assert_eq!(pool.retained_bytes(), 0, "the 3 MiB buffer was freed");
        pool.give(c);
        assert_eq!(pool.retained_bytes(), 20 * LARGE_BYTES);
        // Over the idle budget: the pages go; the values read as zero.
        pool.lock().rule = Some((false, 0));
        let mut d = pool.take(20 * mb, false);
        d.resize(20 * mb, 7);
        pool.give(d);
        assert_eq!(pool.idle_resident_bytes(), 0);
        let e = pool.take(20 * mb, true);
        assert_eq!(e.len(), 20 * mb);
        if cfg!(target_os = "linux") {
            // The page-aligned interior was dropped to zero pages.
            assert_eq!(e[mb], 0);
        }
        pool.give(e);
        pool.lock().rule = Some((false, usize::MAX));
        let f = pool.take(20 * mb, false);
        pool.give(f);
        assert_eq!(pool.idle_resident_bytes(), 20 * LARGE_BYTES);
        pool.release();
        assert_eq!(pool.idle_resident_bytes(), 0);
    }

    #[cfg(feature = "std")]
    #[test]
    fn peak_rule_keeps_idle_buffers_within_the_working_set() {
        let budget = 16 << 20;
        let pool = Pool::<u32>::with_rule(true, budget);
        let mb = LARGE_BYTES / 4;
        // Working set: two buffers of 8 budgets each at once.
        let n = 8 * budget / 4;
        let a = pool.take(n, false);
        let b = pool.take(n, false);
        let one = a.capacity() * 4;
        pool.give(a);
        pool.give(b);
        assert_eq!(pool.idle_resident_bytes(), 2 * one, "given back resident");
        // The same working set again: served resident, nothing released.
        let a = pool.take(n, true);
        let b = pool.take(n, true);
        assert_eq!(pool.idle_resident_bytes(), 0);
        pool.give(a);
        pool.give(b);
        assert_eq!(pool.idle_resident_bytes(), 2 * one);
        // A new, larger buffer in use alone: the peak grows to it, and idle
        // buffers give their pages back, largest first, until the resident
        // total fits within the peak plus the budget.
        let c = pool.take(5 * n / 2, false);
        let big = c.capacity() * 4;
        let st = pool.lock();
        assert!(st.in_use + st.idle_resident <= st.peak_in_use + budget);
        assert_eq!(st.peak_in_use, big.max(2 * one));
        drop(st);
        // The stage mark saw the same high water, and restarts from the
        // buffer still in use.
        assert_eq!(pool.take_stage_peak(), big.max(2 * one));
        assert_eq!(pool.take_stage_peak(), big);
        assert!(
            pool.idle_resident_bytes() < 2 * one,
            "some pages were released"
        );
        pool.give(c);
        // Leaving the pool for good is no longer counted as in use.
        let d = pool.take(mb, false);
        pool.forget(d.capacity() * 4);
        drop(d);
        assert_eq!(pool.lock().in_use, 0);
        pool.release();
        assert_eq!(pool.retained_bytes(), 0);
    }

    #[test]
    fn size_classes_round_up_by_at_most_an_eighth() {
        assert_eq!(size_class(0), 0);
        assert_eq!(size_class(64), 64);
        assert_eq!(size_class(65), 72);
        assert_eq!(size_class(1000), 1024);
        assert_eq!(size_class(1025), 1152);
        for n in [65usize, 97, 1023, 4097, 123_457, 10_000_019] {
            let c = size_class(n);
            assert!(c >= n && c - n <= n / 8, "{n} -> {c}");
            assert_eq!(size_class(c), c, "classes are fixed points");
        }
    }

    #[test]
    fn buf_constructors() {
        let mut a = Buf::<u32>::zeros(5000);
        assert!(a.iter().all(|&x| x == 0));
        a[0] = 7;
        drop(a);
        let b = Buf::<u32>::zeros(4000);
        assert_eq!(b.len(), 4000);
        assert!(b.iter().all(|&x| x == 0), "recycled buffers are zeroed");
        let d = Buf::<u32>::from_slice(&[1, 2, 3]);
        assert_eq!(&d[..], &[1, 2, 3]);
        let e = Buf::<u32>::collect(3, [4, 5, 6, 7]);
        assert_eq!(&e[..], &[4, 5, 6, 7]);
        assert_eq!(e.clone(), e);
        assert_eq!(Vec::from(d), alloc::vec![1, 2, 3]);
        assert_eq!(Buf::<f32>::filled(2, 1.5)[..], [1.5, 1.5]);
        let s = Buf::<u8>::scratch(300);
        assert_eq!(s.len(), 300);
    }

    #[cfg(feature = "std")]
    #[test]
    fn take_keep_leaves_contents() {
        let pool = Pool::<u32>::new();
        let mut a = pool.take(100, false);
        a.extend(0..100);
        let p = a.as_ptr();
        pool.give(a);
        let b = pool.take(60, true);
        assert_eq!(b.as_ptr(), p);
        assert_eq!(b.len(), 100, "kept as the last user left it");
        assert!(b.iter().copied().eq(0..100));
        pool.give(b);
        assert!(pool.take(60, false).is_empty());
    }
}
