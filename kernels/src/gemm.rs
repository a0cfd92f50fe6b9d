//! f32 GEMM `C = alpha·A·B + beta·C` with strides, and the `linear` layer
//! built on it.
//!
//! Paths: a cache-blocked driver (`blocked`) around an AVX2+FMA 6×16
//! register tile (chosen at run time) or a portable 4×8 tile (the scalar
//! path, also under `TRACKON_FORCE_SCALAR=1`); threads split C into column
//! or row bands under [`Par::Rayon`]. [`gemm_faer`] runs faer's matmul on the
//! same views (used where it is faster, and as the benchmark baseline);
//! [`gemm_scalar`] is the naive reference.

#[cfg(target_arch = "x86_64")]
mod avx2;
mod blocked;

use crate::Par;
use blocked::{CPtr, Epilogue, MicroKernel};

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
    check_shapes(&a, &b, &c);
    gemm_epilogue(alpha, &a, &b, beta, c, &Epilogue::NONE, par);
}

/// The same contract as [`gemm`], always on our blocked driver (AVX2+FMA
/// tile or portable tile, never faer): for tests and benchmarks of the
/// micro-kernel itself.
pub fn gemm_blocked(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    check_shapes(&a, &b, &c);
    let (m, n, k) = (c.rows, c.cols, a.cols);
    if m == 0 || n == 0 {
        return;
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
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        return split_run(
            &avx2::Avx2Kernel,
            alpha,
            &a,
            &b,
            beta,
            cp,
            m,
            n,
            &Epilogue::NONE,
            threads,
        );
    }
    split_run(
        &blocked::Portable,
        alpha,
        &a,
        &b,
        beta,
        cp,
        m,
        n,
        &Epilogue::NONE,
        threads,
    );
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

/// The dispatched GEMM with a fused epilogue (shapes already checked).
fn gemm_epilogue(
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    c: MatMut<'_>,
    epi: &Epilogue<'_>,
    par: Par,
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
    if prefer_faer(m, n, k) {
        let rs = c.rs;
        let cs = c.cs;
        let data = c.data;
        faer_matmul(
            alpha,
            a,
            b,
            beta,
            MatMut {
                data: &mut *data,
                rows: m,
                cols: n,
                rs,
                cs,
            },
            par,
        );
        apply_epilogue(data, m, n, rs, cs, epi);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        return split_run(&avx2::Avx2Kernel, alpha, a, b, beta, cp, m, n, epi, threads);
    }
    split_run(
        &blocked::Portable,
        alpha,
        a,
        b,
        beta,
        cp,
        m,
        n,
        epi,
        threads,
    );
}

/// Whether faer's matmul beats ours at this size on this CPU: with AVX-512
/// faer's kernels have twice our AVX2 tile's peak (measured: 150 vs 95
/// GFLOP/s single-thread at 4032×384×384, see `benches/README.md`); small
/// products stay with ours (no packing set-up cost, fused epilogue).
fn prefer_faer(m: usize, n: usize, k: usize) -> bool {
    m * n * k >= FAER_MIN_FLOPS && crate::cpu::has_avx512f()
}

/// Minimum `m·n·k` handed to faer on AVX-512 CPUs.
const FAER_MIN_FLOPS: usize = 1 << 18;

/// Bias and activation applied after a GEMM that had no fused epilogue.
fn apply_epilogue(c: &mut [f32], m: usize, n: usize, rs: usize, cs: usize, epi: &Epilogue<'_>) {
    if epi.bias.is_none() && epi.act == Act::None {
        return;
    }
    for i in 0..m {
        if cs == 1 {
            let row = &mut c[i * rs..i * rs + n];
            if let Some(b) = epi.bias {
                for (v, bb) in row.iter_mut().zip(b) {
                    *v += bb;
                }
            }
            match epi.act {
                Act::None => {}
                Act::Relu => crate::activation::relu(row),
                Act::Gelu => crate::activation::gelu(row),
            }
        } else {
            for j in 0..n {
                let v = &mut c[i * rs + j * cs];
                if let Some(b) = epi.bias {
                    *v += b[j];
                }
                *v = match epi.act {
                    Act::None => *v,
                    Act::Relu => v.max(0.0),
                    Act::Gelu => crate::activation::gelu_scalar(*v),
                };
            }
        }
    }
}

/// Runs the blocked GEMM on `threads` bands of C (columns when C is at least
/// as wide as tall, rows otherwise), each band sequentially.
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
    let t = threads.min(units).max(1);
    if t == 1 {
        // SAFETY: the caller checked that C addresses all m×n elements and
        // holds the only access to them (exclusive borrow of `c.data`).
        unsafe { blocked::gemm_seq(kern, alpha, a, b, beta, c, m, n, epi) };
        return;
    }
    let band = |idx: usize| -> (usize, usize) {
        let lo = units * idx / t * unit;
        let hi = (units * (idx + 1) / t * unit).min(len);
        (lo, hi)
    };
    let job = |idx: usize| {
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
            unsafe { blocked::gemm_seq(kern, alpha, a, &bs, beta, cs, m, hi - lo, &e) };
        } else {
            let asub = MatRef {
                data: &a.data[lo * a.rs..],
                rows: hi - lo,
                cols: a.cols,
                rs: a.rs,
                cs: a.cs,
            };
            let cs = c.offset(lo * c.rs);
            // SAFETY: rows [lo, hi) of C; disjoint as above.
            unsafe { blocked::gemm_seq(kern, alpha, &asub, b, beta, cs, hi - lo, n, epi) };
        }
    };
    #[cfg(feature = "rayon")]
    rayon::scope(|s| {
        for idx in 1..t {
            let job = &job;
            s.spawn(move |_| job(idx));
        }
        job(0);
    });
    #[cfg(not(feature = "rayon"))]
    for idx in 0..t {
        job(idx);
    }
}

/// The same contract as [`gemm`], computed by faer's
/// `faer::linalg::matmul::matmul` (with its own threading under `par`).
pub fn gemm_faer(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    check_shapes(&a, &b, &c);
    faer_matmul(alpha, &a, &b, beta, c, par);
}

/// faer's matmul on checked views.
fn faer_matmul(alpha: f32, a: &MatRef<'_>, b: &MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    let (m, n, k) = (c.rows, c.cols, a.cols);
    if m == 0 || n == 0 {
        return;
    }
    let accum = if beta == 0.0 {
        faer::Accum::Replace
    } else {
        if beta != 1.0 {
            for i in 0..m {
                for j in 0..n {
                    c.data[i * c.rs + j * c.cs] *= beta;
                }
            }
        }
        faer::Accum::Add
    };
    let fpar = match par.threads() {
        #[cfg(feature = "rayon")]
        t if t > 1 => faer::Par::Rayon(
            core::num::NonZeroUsize::new(t).unwrap_or(core::num::NonZeroUsize::MIN),
        ),
        _ => faer::Par::Seq,
    };
    // SAFETY: check_shapes verified that every element of each view lies in
    // its slice; `c` is borrowed exclusively and A, B only read; strides fit
    // isize because the slices do.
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
        let fc = faer::MatMut::<f32>::from_raw_parts_mut(
            c.data.as_mut_ptr(),
            m,
            n,
            c.rs as isize,
            c.cs as isize,
        );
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
    gemm_epilogue(1.0, &a, &b, 0.0, c, &Epilogue { bias, act }, par);
}
