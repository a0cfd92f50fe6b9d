//! f32 GEMM `C = alpha·A·B + beta·C` with strides, and the `linear` layer
//! built on it.
//!
//! Paths: a cache-blocked driver (`blocked`) around a register tile chosen
//! at run time: AVX-512F 12×32, AVX2+FMA 6×16, or a portable 4×8 tile (the
//! scalar path, also under `TRACKON_FORCE_SCALAR=1`). On this project's
//! machine the AVX-512 tile measured at least as fast as faer's own matmul
//! at every model shape (`benches/README.md`), so faer is not dispatched to;
//! the AVX2 tile reaches 85–94 % of the AVX2 FMA peak there. Under
//! [`Par::Rayon`] threads split C into column or row bands, each computed
//! sequentially (so that a repeated call allocates nothing: packing scratch
//! comes from [`crate::scratch`]). [`gemm_faer`] is plain faer with its own
//! threading (the benchmark baseline); [`gemm_scalar`] is the naive
//! reference.

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
mod blocked;

use crate::Par;
use crate::scratch::Buf;
use blocked::MicroKernel;
pub(crate) use blocked::{CPtr, Epilogue};
pub use prepacked::{PackedWeight, linear_prepacked};

/// A read-only strided matrix view: element `(i, j)` is
/// `data[i * rs + j * cs]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a> {
    /// Backing data; must hold every addressed element.
    pub data: &'a [f32],
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// Row stride in elements.
    pub rs: usize,
    /// Column stride in elements.
    pub cs: usize,
}

impl<'a> MatRef<'a> {
    /// Rows `[lo, hi)` of this view.
    fn rows_range(&self, lo: usize, hi: usize) -> MatRef<'a> {
        MatRef {
            data: &self.data[lo * self.rs..],
            rows: hi - lo,
            cols: self.cols,
            rs: self.rs,
            cs: self.cs,
        }
    }

    /// A contiguous row-major `(rows, cols)` view.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
    /// The transpose of this view (no copy).
    pub fn t(self) -> Self {
        Self {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
    #[inline]
    fn at(&self, i: usize, j: usize) -> f32 {
        self.data[i * self.rs + j * self.cs]
    }
}

/// A mutable strided matrix view: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Debug)]
pub struct MatMut<'a> {
    /// Backing data; must hold every addressed element.
    pub data: &'a mut [f32],
    /// Number of rows.
    pub rows: usize,
    /// Number of columns.
    pub cols: usize,
    /// Row stride in elements.
    pub rs: usize,
    /// Column stride in elements.
    pub cs: usize,
}

impl<'a> MatMut<'a> {
    /// A contiguous row-major `(rows, cols)` view.
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }
}

/// `C (m×n) = alpha · A (m×k) · B (k×n) + beta · C`.
///
/// Contract: `a.rows == c.rows`, `a.cols == b.rows`, `b.cols == c.cols`
/// (panics otherwise, and when a view addresses data outside its slice). If
/// `beta == 0`, `C` is not read (NaN in `C` is overwritten). Views must not
/// alias.
pub fn gemm(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    gemm_tile(alpha, a, b, beta, c, par, Tile::Best);
}

/// The same contract as [`gemm`], always on our blocked driver with the
/// widest tile the CPU has (AVX-512F, AVX2+FMA, or portable; never faer):
/// for tests and benchmarks of the micro-kernels themselves.
pub fn gemm_blocked(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    gemm_tile(alpha, a, b, beta, c, par, Tile::Best);
}

/// [`gemm_blocked`] on the AVX2+FMA 6×16 tile even where AVX-512F is
/// present (the portable tile without AVX2+FMA): lets the tests compare
/// that path with its scalar twin on an AVX-512 machine.
#[doc(hidden)]
pub fn gemm_blocked_avx2(
    alpha: f32,
    a: MatRef<'_>,
    b: MatRef<'_>,
    beta: f32,
    c: MatMut<'_>,
    par: Par,
) {
    gemm_tile(alpha, a, b, beta, c, par, Tile::Avx2);
}

/// Which register tile [`gemm_tile`] may use.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Tile {
    /// The widest the CPU supports.
    Best,
    /// At most the AVX2+FMA tile.
    Avx2,
}

/// [`gemm`] on the widest tile `tile` allows.
fn gemm_tile(
    alpha: f32,
    a: MatRef<'_>,
    b: MatRef<'_>,
    beta: f32,
    c: MatMut<'_>,
    par: Par,
    tile: Tile,
) {
    check_shapes(&a, &b, &c);
    gemm_epilogue(alpha, &a, &b, beta, c, &Epilogue::NONE, par, tile);
}

fn check_shapes(a: &MatRef<'_>, b: &MatRef<'_>, c: &MatMut<'_>) {
    assert_eq!(a.rows, c.rows, "gemm: A rows != C rows");
    assert_eq!(a.cols, b.rows, "gemm: A cols != B rows");
    assert_eq!(b.cols, c.cols, "gemm: B cols != C cols");
    assert!(
        fits(a.data.len(), a.rows, a.cols, a.rs, a.cs),
        "gemm: A view outside its data"
    );
    assert!(
        fits(b.data.len(), b.rows, b.cols, b.rs, b.cs),
        "gemm: B view outside its data"
    );
    assert!(
        fits(c.data.len(), c.rows, c.cols, c.rs, c.cs),
        "gemm: C view outside its data"
    );
}

/// Whether every element of a `rows × cols` view with strides `(rs, cs)`
/// lies inside `len` elements.
fn fits(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    rows == 0 || cols == 0 || (rows - 1) * rs + (cols - 1) * cs < len
}

/// Whether distinct elements of the view are distinct memory (so that
/// disjoint tiles may be written from different threads).
fn no_self_overlap(rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    rows <= 1 && (cols <= 1 || cs > 0)
        || cols <= 1 && rs > 0
        || (cs > 0 && rs >= cs * cols)
        || (rs > 0 && cs >= rs * rows)
}

/// Minimum `m·n·k` for which a GEMM is split over threads.
const PAR_MIN_FLOPS: usize = 1 << 21;

/// The GEMM with a fused epilogue on our blocked driver, with the widest
/// register tile `tile` allows (shapes already checked).
#[allow(clippy::too_many_arguments)]
fn gemm_epilogue(
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    c: MatMut<'_>,
    epi: &Epilogue<'_>,
    par: Par,
    tile: Tile,
) {
    let (m, n, k) = (c.rows, c.cols, a.cols);
    if m == 0 || n == 0 {
        return;
    }
    if let Some(bias) = epi.bias {
        assert!(bias.len() >= n, "gemm: bias shorter than n");
    }
    let cp = CPtr {
        ptr: c.data.as_mut_ptr(),
        rs: c.rs,
        cs: c.cs,
    };
    let threads = if m * n * k.max(1) >= PAR_MIN_FLOPS && no_self_overlap(m, n, c.rs, c.cs) {
        par.threads()
    } else {
        1
    };
    // SAFETY: `cp` addresses all m×n elements of the exclusively borrowed C
    // (checked by the callers, with check_shapes).
    unsafe { gemm_cptr(alpha, a, b, beta, cp, m, n, epi, threads, tile) }
}

/// Evaluates `$body` with `$kern` bound to the widest micro-kernel that
/// `$tile` allows and the CPU supports: AVX-512F (only for [`Tile::Best`]),
/// else AVX2 + FMA, else the portable one. The one place the GEMM's
/// micro-kernel is chosen; `$body` is instantiated once per kernel type.
macro_rules! with_kernel {
    ($tile:expr, $kern:ident => $body:expr) => {
        'dispatch: {
            let tile: Tile = $tile;
            #[cfg(target_arch = "x86_64")]
            {
                if tile == Tile::Best && crate::cpu::has_avx512f() {
                    let $kern = &avx512::Avx512Kernel;
                    break 'dispatch $body;
                }
                if crate::cpu::avx2() {
                    let $kern = &avx2::Avx2Kernel::new();
                    break 'dispatch $body;
                }
            }
            let _ = tile;
            let $kern = &blocked::Portable;
            $body
        }
    };
}

// (after the macro, which it uses)
mod prepacked;

/// `C = alpha·A·B + beta·C` (then the epilogue) on `threads` bands, into a
/// raw destination: the body of [`gemm_epilogue`], for callers that own
/// disjoint parts of one buffer from several threads (the banded
/// convolutions).
///
/// # Safety
/// `c` must address every `(i, j)`, `i < m`, `j < n`, valid for reads and
/// writes, with no other live access to those elements while this runs, and
/// distinct `(i, j)` must be distinct memory when `threads > 1`; `a` is
/// `m × k`, `b` is `k × n`; `epi.bias`, if given, holds at least `n` values.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_cptr(
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    cp: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    threads: usize,
    tile: Tile,
) {
    with_kernel!(tile, kern => split_run(kern, alpha, a, b, beta, cp, m, n, epi, threads))
}

/// Floats of scratch [`gemm_cptr_seq`] needs for an `m × n × k` product
/// (for the micro-kernel that `tile` and the CPU select).
pub(crate) fn gemm_seq_scratch_len(m: usize, n: usize, k: usize, tile: Tile) -> usize {
    /// [`blocked::scratch_len`] for the kernel `kern` is.
    fn len_for<K: MicroKernel>(_kern: &K, m: usize, n: usize, k: usize) -> usize {
        blocked::scratch_len::<K>(m, n, k)
    }
    with_kernel!(tile, kern => len_for(kern, m, n, k))
}

/// [`gemm_cptr`] with one thread, packing into the caller's `scratch` (at
/// least [`gemm_seq_scratch_len`] floats, any contents) instead of a pooled
/// buffer: for callers that run several products at once on pool threads
/// (the banded convolution), which take every band's scratch up front on
/// the calling thread, so that the pool sees the same requests whatever
/// the threads' timing (and steady state allocates nothing).
///
/// # Safety
/// As [`gemm_cptr`] with `threads == 1`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_cptr_seq(
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    cp: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    tile: Tile,
    scratch: &mut [f32],
) {
    // SAFETY: the caller's contract (C addressed and exclusively ours);
    // `with_kernel!` binds only a kernel the CPU supports.
    with_kernel!(tile, kern => unsafe {
        blocked::gemm_seq(kern, alpha, a, b, beta, cp, m, n, epi, scratch)
    })
}

/// Runs our blocked driver with micro-kernel `kern` on `threads` bands of
/// C (columns when C is at least as wide as tall, rows otherwise), each
/// band sequentially, fanned out with
/// [`crate::par::run_chunks_mut`] (no heap allocation). The bands' scratch
/// is one pooled buffer taken here, on the calling thread, so that the
/// pool sees the same request whatever the threads' timing.
#[allow(clippy::too_many_arguments)]
fn split_run<K: MicroKernel>(
    kern: &K,
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    c: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    threads: usize,
) {
    let by_cols = n >= m;
    let (len, unit) = if by_cols { (n, K::NR) } else { (m, K::MR) };
    let units = len.div_ceil(unit);
    let k = a.cols;
    let t = threads.min(units).max(1);
    if t == 1 {
        let mut scratch = Buf::<f32>::scratch(blocked::scratch_len::<K>(m, n, k));
        // SAFETY: the caller checked that C addresses all m×n elements and
        // holds the only access to them (exclusive borrow of `c.data`).
        unsafe { blocked::gemm_seq(kern, alpha, a, b, beta, c, m, n, epi, &mut scratch) };
        return;
    }
    let band = |idx: usize| band_of(len, unit, t, idx);
    if !by_cols && k > 0 && crate::cpu::gemm_shared_b() {
        // SAFETY: forwarded contract (C addressed, exclusively ours, no
        // self-overlap when t > 1).
        return unsafe { rows_shared_b(kern, alpha, a, b, beta, c, m, n, epi, t, &band) };
    }
    let per = (0..t)
        .map(|idx| {
            let (lo, hi) = band(idx);
            let w = hi.saturating_sub(lo);
            if by_cols {
                blocked::scratch_len::<K>(m, w, k)
            } else {
                blocked::scratch_len::<K>(w, n, k)
            }
        })
        .max()
        .unwrap_or(0);
    let mut scratch = Buf::<f32>::scratch(per * t);
    let job = |idx: usize, scratch: &mut [f32]| {
        let (lo, hi) = band(idx);
        if lo >= hi {
            return;
        }
        if by_cols {
            let bs = MatRef {
                data: &b.data[lo * b.cs..],
                rows: b.rows,
                cols: hi - lo,
                rs: b.rs,
                cs: b.cs,
            };
            let cs = c.offset(lo * c.cs);
            let e = Epilogue {
                bias: epi.bias.map(|x| &x[lo..]),
                act: epi.act,
            };
            // SAFETY: columns [lo, hi) of C; bands are disjoint and C does not
            // overlap itself (checked), so no other job touches them.
            unsafe { blocked::gemm_seq(kern, alpha, a, &bs, beta, cs, m, hi - lo, &e, scratch) };
        } else {
            let asub = a.rows_range(lo, hi);
            let cs = c.offset(lo * c.rs);
            // SAFETY: rows [lo, hi) of C; disjoint as above.
            unsafe { blocked::gemm_seq(kern, alpha, &asub, b, beta, cs, hi - lo, n, epi, scratch) };
        }
    };
    crate::par::run_chunks_mut(t, &mut scratch, per, &job);
}

/// Band `idx` of `t` over `len` rows (or columns) in whole units of
/// `unit` (the tile's MR or NR): `[lo, hi)`, the units dealt out as evenly
/// as they go, the last band ending at `len`.
fn band_of(len: usize, unit: usize, t: usize, idx: usize) -> (usize, usize) {
    let units = len.div_ceil(unit);
    let lo = units * idx / t * unit;
    let hi = (units * (idx + 1) / t * unit).min(len);
    (lo, hi)
}

/// [`split_run`]'s row bands with one packed B for all of them (each band
/// packing all of B itself costs `t` times the packing): the threads first
/// pack a share of B's panels each into one pooled buffer, then each runs
/// its band of rows against the whole of it. Bit-identical to the bands
/// packing B themselves (the same packed values, the same loops);
/// `TRACKON_NO_OPT=gemm_shared_b` turns it off.
///
/// # Safety
/// As [`gemm_cptr`] with `threads == t > 1`; `band(i)` gives disjoint row
/// ranges covering `0..m`.
#[allow(clippy::too_many_arguments)]
unsafe fn rows_shared_b<K: MicroKernel>(
    kern: &K,
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    c: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    t: usize,
    band: &(dyn Fn(usize) -> (usize, usize) + Sync),
) {
    let k = a.cols;
    let blen = blocked::shared_b_len::<K>(n, k);
    let alen = blocked::a_pack_len::<K>(m, n, k).max(1);
    // one buffer: the shared B, then each band's A-packing scratch
    let mut scratch = Buf::<f32>::scratch(blen + alen * t);
    let (bbuf, apacks) = scratch.split_at_mut(blen);
    let boff = blocked::to_line(bbuf);
    let bshared = &mut bbuf[boff..boff + blen - 16];
    let dst = CPtr {
        ptr: bshared.as_mut_ptr(),
        rs: 0,
        cs: 0,
    };
    let pack = |part: usize| {
        // (`dst.offset(0)` captures the whole CPtr, which is Sync, rather
        // than its raw pointer field.)
        // SAFETY: dst is 64-byte aligned and spans shared_b_len − 16 floats;
        // parts write disjoint panels.
        unsafe { blocked::pack_b_part(kern, b, n, dst.offset(0).ptr, part, t) };
    };
    crate::par::run_indexed(t, &pack);
    let packed = blocked::PackedCols {
        data: bshared,
        n,
        j0: 0,
    };
    // SAFETY: forwarded contract; bshared holds all of B packed (the pack
    // phase above has finished).
    unsafe {
        row_bands(
            kern, alpha, a, packed, beta, c, n, epi, t, band, apacks, alen,
        )
    };
}

/// Runs the `t` row bands `band(0..t)` of C, each sequentially against the
/// already packed B `b` ([`blocked::gemm_seq_packed`]), band `i` packing
/// its A into `apacks[i·alen..]`, fanned out with
/// [`crate::par::run_chunks_mut`].
///
/// # Safety
/// As [`gemm_cptr`] with `threads > 1`; `band(i)` gives disjoint row ranges
/// covering `0..m`; `b` was packed for `kern`.
#[allow(clippy::too_many_arguments)]
unsafe fn row_bands<K: MicroKernel>(
    kern: &K,
    alpha: f32,
    a: &MatRef<'_>,
    b: blocked::PackedCols<'_>,
    beta: f32,
    c: CPtr,
    n: usize,
    epi: &Epilogue<'_>,
    t: usize,
    band: &(dyn Fn(usize) -> (usize, usize) + Sync),
    apacks: &mut [f32],
    alen: usize,
) {
    let job = |idx: usize, apack: &mut [f32]| {
        let (lo, hi) = band(idx);
        if lo >= hi {
            return;
        }
        let asub = a.rows_range(lo, hi);
        let cs = c.offset(lo * c.rs);
        // SAFETY: rows [lo, hi) of C, disjoint between bands.
        unsafe {
            blocked::gemm_seq_packed(kern, alpha, &asub, b, beta, cs, hi - lo, n, epi, apack)
        };
    };
    crate::par::run_chunks_mut(t, &mut apacks[..t * alen], alen, &job);
}

/// The same contract as [`gemm`], computed by faer's
/// `faer::linalg::matmul::matmul` with faer's own threading under `par`
/// (the benchmark baseline; unlike the dispatched [`gemm`], faer's parallel
/// path allocates on each call).
pub fn gemm_faer(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    check_shapes(&a, &b, &c);
    let (m, n) = (c.rows, c.cols);
    if m == 0 || n == 0 {
        return;
    }
    let fpar = match par.threads() {
        #[cfg(feature = "rayon")]
        t if t > 1 => faer::Par::Rayon(
            core::num::NonZeroUsize::new(t).unwrap_or(core::num::NonZeroUsize::MIN),
        ),
        _ => faer::Par::Seq,
    };
    let cp = CPtr {
        ptr: c.data.as_mut_ptr(),
        rs: c.rs,
        cs: c.cs,
    };
    // SAFETY: check_shapes verified that C addresses all m×n elements, and
    // `c.data` is borrowed exclusively.
    unsafe { faer_raw(alpha, &a, &b, beta, cp, m, n, fpar) };
}

/// faer's matmul `C = alpha·A·B + beta·C` on an `m × n` block of C
/// (`A` is `m × k`, `B` `k × n`, views checked by the caller).
///
/// # Safety
/// As [`blocked::gemm_seq`]; the views of `a` and `b` lie in their slices.
#[allow(clippy::too_many_arguments)]
unsafe fn faer_raw(
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    c: CPtr,
    m: usize,
    n: usize,
    fpar: faer::Par,
) {
    let k = a.cols;
    if m == 0 || n == 0 {
        return;
    }
    let accum = if beta == 0.0 {
        faer::Accum::Replace
    } else {
        if beta != 1.0 {
            for i in 0..m {
                for j in 0..n {
                    // SAFETY: (i, j) is inside the block, accessed only by us.
                    unsafe { *c.offset(i * c.rs + j * c.cs).ptr *= beta };
                }
            }
        }
        faer::Accum::Add
    };
    // SAFETY: the caller checked that every element of the A and B views lies
    // in its slice (A and B are only read) and gave us exclusive access to the
    // m×n block of C; strides fit isize because the allocations do.
    unsafe {
        let fa = faer::MatRef::<f32>::from_raw_parts(
            a.data.as_ptr(),
            m,
            k,
            a.rs as isize,
            a.cs as isize,
        );
        let fb = faer::MatRef::<f32>::from_raw_parts(
            b.data.as_ptr(),
            k,
            n,
            b.rs as isize,
            b.cs as isize,
        );
        let fc = faer::MatMut::<f32>::from_raw_parts_mut(c.ptr, m, n, c.rs as isize, c.cs as isize);
        faer::linalg::matmul::matmul(fc, accum, fa, fb, alpha, fpar);
    }
}

/// Portable reference GEMM (same contract as [`gemm`]).
pub fn gemm_scalar(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>) {
    for i in 0..c.rows {
        for j in 0..c.cols {
            let mut s = 0.0f32;
            for p in 0..a.cols {
                s += a.at(i, p) * b.at(p, j);
            }
            let dst = &mut c.data[i * c.rs + j * c.cs];
            *dst = if beta == 0.0 {
                alpha * s
            } else {
                alpha * s + beta * *dst
            };
        }
    }
}

/// Activation fused after a linear layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Act {
    /// No activation.
    #[default]
    None,
    /// `max(x, 0)`.
    Relu,
    /// Exact erf GELU.
    Gelu,
}

/// PyTorch `nn.Linear`: `y (m, n) = act(x (m, k) · wᵀ + bias)`.
///
/// `x` is row-major `(m, k)`, `w` row-major `(n, k)` (PyTorch layout),
/// `bias` `(n)`, `y` row-major `(m, n)`, all contiguous.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    act: Act,
    y: &mut [f32],
    par: Par,
) {
    assert!(
        x.len() >= m * k && w.len() >= n * k && y.len() >= m * n,
        "linear: slice too short"
    );
    let a = MatRef::row_major(x, m, k);
    let b = MatRef::row_major(w, n, k).t();
    let c = MatMut::row_major(&mut y[..m * n], m, n);
    check_shapes(&a, &b, &c);
    if let Some(bias) = bias {
        assert!(bias.len() >= n, "linear: bias shorter than n");
    }
    gemm_epilogue(
        1.0,
        &a,
        &b,
        0.0,
        c,
        &Epilogue { bias, act },
        par,
        Tile::Best,
    );
}

/// Register-tile probe for the benches: runs the AVX-512F 12×32 micro-kernel
/// `reps` times over L1-resident panels of depth `kc` (`24·kc` FMAs of 16
/// lanes per run, no packing, C kept in L1), returning one element of C to
/// keep the work observable, or `None` without AVX-512F. Measures the
/// tile's own ceiling, beside the FMA peak of [`crate::cpu::fma_chains_avx512`].
#[doc(hidden)]
pub fn avx512_tile_probe(kc: usize, reps: usize) -> Option<f32> {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::has_avx512f() {
        use alloc::vec;
        let a = vec![0.5f32; 12 * kc];
        // 16 spare floats: the panel starts on a cache line, as in the driver.
        let b = vec![0.25f32; 32 * kc + 16];
        let boff = blocked::to_line(&b);
        let mut c = vec![0.0f32; 12 * 32];
        for _ in 0..reps {
            // SAFETY: AVX-512F was detected; `a` holds 12·kc floats, `b`
            // from `boff` 32·kc floats, `c` a 12×32 block of row stride 32.
            unsafe {
                avx512::Avx512Kernel.run(
                    kc,
                    a.as_ptr(),
                    b.as_ptr().add(boff),
                    c.as_mut_ptr(),
                    32,
                    1.0,
                    1.0,
                    core::ptr::null(),
                    false,
                )
            };
        }
        return Some(c[5]);
    }
    let _ = (kc, reps);
    None
}
