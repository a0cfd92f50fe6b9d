//! numpy arrays in and out, checked with messages instead of crashes.

use crate::errors::input;
use numpy::ndarray::{ArrayView2, ArrayViewD, Axis};
use numpy::{PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use trackon_cli::queries::checked_query;

/// `dtype shape` of any object, for messages (`list`, `float64 (2, 3)`).
pub fn describe(obj: &Bound<'_, PyAny>) -> String {
    let dtype = obj
        .getattr("dtype")
        .and_then(|d| d.str().map(|s| s.to_string()));
    let shape = obj
        .getattr("shape")
        .and_then(|s| s.str().map(|s| s.to_string()));
    match (dtype, shape) {
        (Ok(d), Ok(s)) => format!("{d} array of shape {s}"),
        _ => obj
            .get_type()
            .name()
            .map_or("object".to_string(), |n| n.to_string()),
    }
}

/// A readonly `uint8` array of `ndim` dimensions whose last axis is 3
/// (`what` names it in the message: `frame`, `video`).
pub fn rgb_u8<'py>(
    obj: &Bound<'py, PyAny>,
    ndim: usize,
    what: &str,
    layout: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, u8>> {
    let bad = || {
        input(format!(
            "{what} must be a uint8 numpy array of shape {layout}, got {}",
            describe(obj)
        ))
    };
    let arr = obj.downcast::<PyArrayDyn<u8>>().map_err(|_| bad())?;
    let shape = arr.shape();
    if shape.len() != ndim || shape[ndim - 1] != 3 {
        return Err(bad());
    }
    if shape.contains(&0) {
        return Err(input(format!(
            "{what} of shape {shape:?} is empty: every side must be at least 1"
        )));
    }
    arr.try_readonly()
        .map_err(|e| input(format!("{what}: {e}")))
}

/// The bytes of an `(H, W, 3)` view in row-major order: borrowed when the
/// view is contiguous, copied otherwise (any strides work).
pub fn frame_bytes<'a>(view: &'a ArrayViewD<'_, u8>, copy: &'a mut Vec<u8>) -> &'a [u8] {
    if let Some(s) = view.as_slice() {
        return s;
    }
    copy.clear();
    copy.extend(view.iter().copied());
    copy
}

/// Frame `t` of a `(T, H, W, 3)` view, as an `(H, W, 3)` view.
pub fn frame_of<'a>(video: &'a ArrayViewD<'_, u8>, t: usize) -> ArrayViewD<'a, u8> {
    video.index_axis(Axis(0), t)
}

/// Query rows `[t, x, y]` of a float32 or float64 `(N, 3)` array, each
/// checked: finite, `t` a non-negative whole number. All are checked before
/// any is used.
pub fn query_rows(obj: &Bound<'_, PyAny>) -> PyResult<Vec<(usize, f32, f32)>> {
    let bad = || {
        input(format!(
            "queries must be a float32 numpy array of shape (N, 3) holding [t, x, y] rows, got {}",
            describe(obj)
        ))
    };
    let rows: Vec<[f64; 3]> = if let Ok(a) = obj.downcast::<numpy::PyArray2<f32>>() {
        let r = a
            .try_readonly()
            .map_err(|e| input(format!("queries: {e}")))?;
        collect_rows(r.as_array().mapv(|v| v as f64).view()).ok_or_else(bad)?
    } else if let Ok(a) = obj.downcast::<numpy::PyArray2<f64>>() {
        let r = a
            .try_readonly()
            .map_err(|e| input(format!("queries: {e}")))?;
        collect_rows(r.as_array()).ok_or_else(bad)?
    } else {
        return Err(bad());
    };
    rows.iter()
        .enumerate()
        .map(|(i, &[t, x, y])| query(t, x, y, &format!("query {i}")))
        .collect()
}

fn collect_rows(a: ArrayView2<'_, f64>) -> Option<Vec<[f64; 3]>> {
    if a.ncols() != 3 {
        return None;
    }
    Some(a.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

/// One query `(t, x, y)` checked as the CLI checks its query files
/// ([`trackon_cli::queries::checked_query`]); `at` names it in the message.
pub fn query(t: f64, x: f64, y: f64, at: &str) -> PyResult<(usize, f32, f32)> {
    let q = checked_query(t, x, y, at).map_err(|e| input(e.to_string()))?;
    Ok((q.t, q.x, q.y))
}
