//! f32 GEMM `C = alpha·A·B + beta·C` with strides, and the `linear` layer
//! built on it.

use crate::Par;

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
        Self { data, rows, cols, rs: cols, cs: 1 }
    }
    /// The transpose of this view (no copy).
    pub fn t(self) -> Self {
        Self { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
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
        Self { data, rows, cols, rs: cols, cs: 1 }
    }
}

/// `C (m×n) = alpha · A (m×k) · B (k×n) + beta · C`.
///
/// Contract: `a.rows == c.rows`, `a.cols == b.rows`, `b.cols == c.cols`
/// (panics otherwise). If `beta == 0`, `C` is not read (NaN in `C` is
/// overwritten). Views must not alias.
pub fn gemm(alpha: f32, a: MatRef<'_>, b: MatRef<'_>, beta: f32, c: MatMut<'_>, par: Par) {
    assert_eq!(a.rows, c.rows, "gemm: A rows != C rows");
    assert_eq!(a.cols, b.rows, "gemm: A cols != B rows");
    assert_eq!(b.cols, c.cols, "gemm: B cols != C cols");
    let _ = par;
    gemm_scalar(alpha, a, b, beta, c);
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
            *dst = if beta == 0.0 { alpha * s } else { alpha * s + beta * *dst };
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
    assert!(x.len() >= m * k && w.len() >= n * k && y.len() >= m * n, "linear: slice too short");
    gemm(
        1.0,
        MatRef::row_major(x, m, k),
        MatRef::row_major(w, n, k).t(),
        0.0,
        MatMut::row_major(&mut y[..m * n], m, n),
        par,
    );
    if let Some(b) = bias {
        for row in y[..m * n].chunks_exact_mut(n) {
            for (v, bb) in row.iter_mut().zip(b) {
                *v += bb;
            }
        }
    }
    match act {
        Act::None => {}
        Act::Relu => crate::activation::relu(&mut y[..m * n]),
        Act::Gelu => crate::activation::gelu(&mut y[..m * n]),
    }
}
