//! Recycled scratch buffers: a process-wide pool of `Vec`s, so that a
//! computation repeated with the same shapes (one tracker frame after
//! another) stops touching the heap once the pool holds its working set.
//!
//! [`Buf<T>`] is a `Vec<T>` taken from the pool ([`Buf::zeros`],
//! [`Buf::with_capacity`], [`Buf::from_slice`], [`Buf::scratch`]) and given
//! back when it is dropped. A request for `n` elements is served by the
//! smallest free buffer whose capacity is at least `n` and at most
//! `2n + 1024` (so that a small
//! request never pins a large buffer); otherwise a buffer of exactly `n` is
//! allocated, and it joins the pool when dropped. With the same sequence of
//! requests, the second pass therefore allocates nothing; with threads the
//! order of requests varies a little and the pool settles after a few
//! passes. The pool keeps what it is given (at most the largest set of
//! buffers that were alive at once, plus the slack of the 2× rule) until
//! [`release`] frees it.
//!
//! Without the `std` feature there is no pool: a `Buf` allocates and frees
//! like a `Vec`.

use alloc::vec::Vec;
use core::ops::{Deref, DerefMut};

/// Element types with a pool (plain-old-data numbers the kernels use).
pub trait Pooled: Copy + Default + Send + 'static {
    /// The pool of this element type.
    fn pool() -> &'static Pool<Self>;
}

/// Free buffers of one element type, sorted by capacity.
pub struct Pool<T> {
    #[cfg(feature = "std")]
    free: std::sync::Mutex<Vec<Vec<T>>>,
    #[cfg(not(feature = "std"))]
    _t: core::marker::PhantomData<T>,
}

impl<T> Pool<T> {
    /// An empty pool.
    pub const fn new() -> Self {
        Self {
            #[cfg(feature = "std")]
            free: std::sync::Mutex::new(Vec::new()),
            #[cfg(not(feature = "std"))]
            _t: core::marker::PhantomData,
        }
    }
}

impl<T> Default for Pool<T> {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(feature = "std")]
impl<T> Pool<T> {
    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Vec<T>>> {
        // A panic while holding the lock leaves the list valid (every
        // operation on it is a single insert or remove).
        self.free.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A vector with capacity of at least `n`: empty, or with `keep` as
    /// its last user left it (initialised values).
    fn take(&self, n: usize, keep: bool) -> Vec<T> {
        if n == 0 {
            return Vec::new();
        }
        let mut free = self.lock();
        let i = free.partition_point(|v| v.capacity() < n);
        if i < free.len() && free[i].capacity() <= 2 * n + 1024 {
            let mut v = free.remove(i);
            if !keep {
                v.clear();
            }
            return v;
        }
        drop(free);
        Vec::with_capacity(n)
    }

    fn give(&self, v: Vec<T>) {
        if v.capacity() == 0 {
            return;
        }
        let mut free = self.lock();
        let i = free.partition_point(|w| w.capacity() < v.capacity());
        free.insert(i, v);
    }

    fn release(&self) {
        let mut free = self.lock();
        *free = Vec::new();
    }

    fn retained_bytes(&self) -> usize {
        self.lock().iter().map(|v| v.capacity()).sum::<usize>() * core::mem::size_of::<T>()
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

    fn release(&self) {}

    fn retained_bytes(&self) -> usize {
        0
    }
}

macro_rules! pooled {
    ($($t:ty => $name:ident),* $(,)?) => {$(
        static $name: Pool<$t> = Pool::new();
        impl Pooled for $t {
            fn pool() -> &'static Pool<$t> {
                &$name
            }
        }
    )*};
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
    f32::pool().release();
    usize::pool().release();
    u32::pool().release();
    bool::pool().release();
    u8::pool().release();
    crate::sample::Level::pool().release();
}

/// Bytes the pools hold in free buffers.
pub fn retained_bytes() -> usize {
    f32::pool().retained_bytes()
        + usize::pool().retained_bytes()
        + u32::pool().retained_bytes()
        + bool::pool().retained_bytes()
        + u8::pool().retained_bytes()
        + crate::sample::Level::pool().retained_bytes()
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
        core::mem::take(&mut self.v)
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
        assert_eq!(pool.retained_bytes(), 4 * (5000 + 10));
        // The 10-element buffer serves a request of 8, the large one 3000.
        assert_eq!(pool.take(8, false).capacity(), 10);
        let big = pool.take(3000, false);
        assert_eq!(big.as_ptr(), p);
        pool.give(big);
        pool.release();
        assert_eq!(pool.retained_bytes(), 0);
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
