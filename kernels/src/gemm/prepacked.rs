//! Linear-layer weights packed once, at load, for the micro-kernel the CPU
//! dispatches to, and the `linear` that reads them.
//!
//! [`super::linear`] packs its weight into the kernel's `KC × NR` panels on
//! every call. For the layers that run once per chunk of queries (memory
//! attention, deformable blocks: dozens of small products per frame on the
//! same weights) that packing was 5 % of a Track-On frame. A
//! [`PackedWeight`] holds exactly what that packing produces, so
//! [`linear_prepacked`] gives the same bits as [`super::linear`] on the
//! unpacked matrix (the same panels, the same loops; tested).

use super::blocked::{self, MicroKernel, PackedCols};
use super::{Act, CPtr, Epilogue, MatRef, PAR_MIN_FLOPS, Tile};
#[cfg(target_arch = "x86_64")]
use super::{avx2, avx512};
use crate::Par;
use crate::scratch::Buf;
use alloc::vec;
use alloc::vec::Vec;

/// One cache line of floats: the unit [`PackedWeight`] stores, so that its
/// panels start 64-byte aligned wherever the vector lands (a clone too).
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; 16]);

/// Where a [`PackedWeight`]'s panels live.
enum Store {
    /// A model weight's own vector, packed at load.
    Lines(Vec<Line>),
    /// A per-frame operand's pooled buffer ([`PackedWeight::pooled`]),
    /// its panels from float `off` (the first 64-byte boundary) on.
    Pooled { buf: Buf<f32>, off: usize },
}

/// A `(n, k)` row-major weight (PyTorch's `nn.Linear` layout) packed as the
/// GEMM's B (`Wᵀ`, `k × n`) for the micro-kernel that was dispatched to when
/// it was made. Its size is that of the weight, rounded up to whole panels.
pub struct PackedWeight {
    /// The packed panels (`blocked::pack_b_part`'s layout).
    store: Store,
    /// Output features (rows of W, columns of B).
    n: usize,
    /// Input features (columns of W, rows of B).
    k: usize,
    /// Floats of the store that hold panels.
    len: usize,
    /// The micro-kernel it was packed for (`MicroKernel::NAME`).
    kernel: &'static str,
    /// The kernel's panel width `NR`.
    nr: usize,
    /// Depth of one packed block.
    kc_max: usize,
    /// Columns per column block.
    nc_max: usize,
}

impl Clone for PackedWeight {
    fn clone(&self) -> Self {
        let store = match &self.store {
            Store::Lines(l) => Store::Lines(l.clone()),
            // (a copy lands on its own alignment: the panels move with it)
            Store::Pooled { .. } => {
                let mut buf = Buf::<f32>::scratch(self.len + 16);
                let off = blocked::to_line(&buf);
                buf[off..off + self.len].copy_from_slice(self.floats());
                Store::Pooled { buf, off }
            }
        };
        Self {
            store,
            n: self.n,
            k: self.k,
            len: self.len,
            kernel: self.kernel,
            nr: self.nr,
            kc_max: self.kc_max,
            nc_max: self.nc_max,
        }
    }
}

impl core::fmt::Debug for PackedWeight {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("PackedWeight")
            .field("n", &self.n)
            .field("k", &self.k)
            .field("kernel", &self.kernel)
            .finish_non_exhaustive()
    }
}

/// The name of the micro-kernel `kern` is.
fn name_of<K: MicroKernel>(_kern: &K) -> &'static str {
    K::NAME
}

impl PackedWeight {
    /// Packs `w (n, k)` (row-major) for the widest micro-kernel the CPU has.
    ///
    /// Panics if `w` holds fewer than `n·k` floats.
    pub fn new(w: &[f32], n: usize, k: usize) -> Self {
        assert!(w.len() >= n * k, "PackedWeight: weight shorter than (n, k)");
        with_kernel!(Tile::Best, kern => Self::pack_for(kern, w, n, k))
    }

    /// Packs `w (n, k)` (row-major) like [`PackedWeight::new`], into a
    /// buffer of the scratch pool, its panels shared out over up to
    /// `par.threads()` threads: for an operand made once per frame and
    /// multiplied by many products (no heap allocation once the pool holds
    /// such a buffer; the same packing, so the same products, as `new`).
    ///
    /// Panics if `w` holds fewer than `n·k` floats.
    pub fn pooled(w: &[f32], n: usize, k: usize, par: Par) -> Self {
        assert!(w.len() >= n * k, "PackedWeight: weight shorter than (n, k)");
        with_kernel!(Tile::Best, kern => Self::pack_pooled(kern, w, n, k, par))
    }

    /// Floats of packed panels of a `(n, k)` weight on kernel `K`.
    fn packed_len<K: MicroKernel>(n: usize, k: usize) -> usize {
        if n == 0 || k == 0 {
            0
        } else {
            blocked::shared_b_len::<K>(n, k) - 16
        }
    }

    /// This packing's description, around `store`.
    fn described<K: MicroKernel>(store: Store, n: usize, k: usize, len: usize) -> Self {
        let (kc_max, _, nc_max) = blocked::blocks::<K>(1, n, k);
        Self {
            store,
            n,
            k,
            len,
            kernel: K::NAME,
            nr: K::NR,
            kc_max,
            nc_max,
        }
    }

    fn pack_for<K: MicroKernel>(kern: &K, w: &[f32], n: usize, k: usize) -> Self {
        let len = Self::packed_len::<K>(n, k);
        let mut lines = vec![Line([0.0; 16]); len.div_ceil(16)];
        let b = MatRef::row_major(&w[..n * k], n, k).t();
        // SAFETY: `lines` is 64-byte aligned (Line's alignment) and holds at
        // least `len` = shared_b_len − 16 floats; one part packs them all,
        // with nothing else touching them.
        unsafe { blocked::pack_b_part(kern, &b, n, lines.as_mut_ptr().cast::<f32>(), 0, 1) };
        Self::described::<K>(Store::Lines(lines), n, k, len)
    }

    fn pack_pooled<K: MicroKernel>(kern: &K, w: &[f32], n: usize, k: usize, par: Par) -> Self {
        let len = Self::packed_len::<K>(n, k);
        let mut buf = Buf::<f32>::scratch(len + 16);
        let off = blocked::to_line(&buf);
        let t = par.threads().min(n.div_ceil(K::NR)).max(1);
        let b = MatRef::row_major(&w[..n * k], n, k).t();
        let dst = CPtr {
            ptr: buf[off..].as_mut_ptr(),
            rs: 0,
            cs: 0,
        };
        let pack = |part: usize| {
            // SAFETY: dst is 64-byte aligned (`off`) with `len` = shared_b_len
            // − 16 floats after it; the parts write disjoint panels (every
            // float of them, padding included) and nothing else touches the
            // buffer until they are done. (`dst.offset(0)` captures the Sync
            // CPtr rather than its raw pointer field.)
            unsafe { blocked::pack_b_part(kern, &b, n, dst.offset(0).ptr, part, t) };
        };
        // (one part runs here, on the calling thread)
        crate::par::run_indexed(t, &pack);
        Self::described::<K>(Store::Pooled { buf, off }, n, k, len)
    }

    /// The packed floats.
    fn floats(&self) -> &[f32] {
        match &self.store {
            // SAFETY: Line is repr(C) around [f32; 16] with no padding (64
            // bytes at 64-byte alignment), so `l` is 16·len() initialised
            // floats, of which `self.len` are used.
            Store::Lines(l) => unsafe {
                core::slice::from_raw_parts(l.as_ptr().cast::<f32>(), self.len)
            },
            Store::Pooled { buf, off } => &buf[*off..*off + self.len],
        }
    }

    /// Output features `n`.
    pub fn rows(&self) -> usize {
        self.n
    }

    /// Input features `k`.
    pub fn cols(&self) -> usize {
        self.k
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        match &self.store {
            Store::Lines(l) => 64 * l.len(),
            Store::Pooled { buf, .. } => 4 * buf.len(),
        }
    }

    /// Whether [`linear_prepacked`] can compute output features `[r0, r1)`
    /// from this packing: the CPU dispatches to the kernel it was packed
    /// for, and the range is all of it, or starts on a panel boundary of a
    /// packing that is one column block (every in-projection slice of the
    /// model's attention layers is).
    pub fn covers(&self, r0: usize, r1: usize) -> bool {
        let kernel = with_kernel!(Tile::Best, kern => name_of(kern));
        kernel == self.kernel
            && r0 < r1
            && r1 <= self.n
            && ((r0 == 0 && r1 == self.n) || (self.n <= self.nc_max && r0.is_multiple_of(self.nr)))
    }

    /// Writes rows `[r0, r1)` of the original `(n, k)` weight into
    /// `dst ((r1 − r0)·k)`: the packing undone, exactly.
    pub fn unpack_rows(&self, r0: usize, r1: usize, dst: &mut [f32]) {
        let (n, k, nr) = (self.n, self.k, self.nr);
        assert!(
            r0 <= r1 && r1 <= n && dst.len() >= (r1 - r0) * k,
            "PackedWeight::unpack_rows: range"
        );
        let f = self.floats();
        for j in r0..r1 {
            // column block, its panel width, and the column's panel in it
            let jc = j / self.nc_max * self.nc_max;
            let ncp = (n - jc).min(self.nc_max).div_ceil(nr) * nr;
            let (g, jl) = ((j - jc) / nr, (j - jc) % nr);
            let row = &mut dst[(j - r0) * k..(j - r0 + 1) * k];
            for pc in (0..k).step_by(self.kc_max) {
                let kc = (k - pc).min(self.kc_max);
                let base = jc * k + pc * ncp + g * nr * kc + jl;
                for (p, v) in row[pc..pc + kc].iter_mut().enumerate() {
                    *v = f[base + p * nr];
                }
            }
        }
    }
}

/// PyTorch `nn.Linear` on output features `[r0, r1)` of a packed weight:
/// `y (m, r1 − r0) = act(x (m, k) · W[r0..r1]ᵀ + bias)`, with `bias` already
/// the range's `(r1 − r0)` values. Bit-identical to [`super::linear`] on
/// those rows of the unpacked weight, on any number of threads: the
/// packing is the one it would make, and the threads split C into row bands
/// instead of packing B (no packing at all happens for B).
///
/// Panics unless [`PackedWeight::covers`]`(r0, r1)` and the slices hold
/// their shapes.
#[allow(clippy::too_many_arguments)]
pub fn linear_prepacked(
    x: &[f32],
    m: usize,
    w: &PackedWeight,
    r0: usize,
    r1: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    par: Par,
) {
    assert!(
        w.covers(r0, r1),
        "linear_prepacked: packing does not cover the range"
    );
    let (k, n) = (w.k, r1 - r0);
    assert!(
        x.len() >= m * k && y.len() >= m * n,
        "linear_prepacked: slice too short"
    );
    if let Some(bias) = bias {
        assert!(bias.len() >= n, "linear_prepacked: bias shorter than n");
    }
    if m == 0 {
        return;
    }
    let a = MatRef::row_major(x, m, k);
    let c = CPtr {
        ptr: y.as_mut_ptr(),
        rs: n,
        cs: 1,
    };
    let epi = Epilogue { bias, act };
    let threads = if m * n * k.max(1) >= PAR_MIN_FLOPS {
        par.threads()
    } else {
        1
    };
    let b = PackedCols {
        data: w.floats(),
        n: w.n,
        j0: r0,
    };
    with_kernel!(Tile::Best, kern => run(kern, &a, b, c, m, n, &epi, threads));
}

/// [`linear_prepacked`]'s product on kernel `kern` (the one `b` was packed
/// for: checked by `covers`), on up to `threads` row bands.
#[allow(clippy::too_many_arguments)]
fn run<K: MicroKernel>(
    kern: &K,
    a: &MatRef<'_>,
    b: PackedCols<'_>,
    c: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    threads: usize,
) {
    let k = a.cols;
    let units = m.div_ceil(K::MR);
    let t = threads.min(units).max(1);
    let alen = blocked::a_pack_len::<K>(m, n, k).max(1);
    let mut scratch = Buf::<f32>::scratch(alen * t);
    if t == 1 {
        // SAFETY: C is the caller's exclusively borrowed `y`, m × n
        // contiguous (checked); `b` holds the kernel's packing.
        unsafe { blocked::gemm_seq_packed(kern, 1.0, a, b, 0.0, c, m, n, epi, &mut scratch) };
        return;
    }
    // the row bands split_run would make
    let band = |idx: usize| super::band_of(m, K::MR, t, idx);
    // SAFETY: as above; the bands are disjoint rows covering 0..m, and the
    // contiguous C does not overlap itself.
    unsafe {
        super::row_bands(
            kern,
            1.0,
            a,
            b,
            0.0,
            c,
            n,
            epi,
            t,
            &band,
            &mut scratch,
            alen,
        )
    };
}
