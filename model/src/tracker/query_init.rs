//! Query initialisation: raw → model coordinates, the support grid of extra
//! queries, and `q_init` sampled from the start frame's tokens.
//!
//! Reference: `TrackOn.inference` (scaling, `get_points_on_a_grid`) and
//! `Backbone.sample_queries_online` (`grid_sample`, bilinear, border
//! padding, align_corners=False, at `(x / Win)·2 − 1`, `(y / Hin)·2 − 1`).

use crate::tracker::query_decoder::DecoderDims;
use trackon_kernels::sample::{Padding, grid_sample_hwc};
use trackon_kernels::scratch::Buf;

/// Raw pixel `(x, y)` of a `raw_hw = (Hraw, Wraw)` frame → model pixels
/// of the `input_hw = (Hin, Win)` input: `(x / Wraw)·Win`, `(y / Hraw)·Hin`
/// (f32, in this order).
pub fn raw_to_model(p: [f32; 2], raw_hw: (usize, usize), input_hw: (usize, usize)) -> [f32; 2] {
    [
        (p[0] / raw_hw.1 as f32) * input_hw.1 as f32,
        (p[1] / raw_hw.0 as f32) * input_hw.0 as f32,
    ]
}

/// Model pixel `(x, y)` → raw pixels: `(x / Win)·Wraw`, `(y / Hin)·Hraw`.
pub fn model_to_raw(p: [f32; 2], raw_hw: (usize, usize), input_hw: (usize, usize)) -> [f32; 2] {
    [
        (p[0] / input_hw.1 as f32) * raw_hw.1 as f32,
        (p[1] / input_hw.0 as f32) * raw_hw.0 as f32,
    ]
}

/// `torch.linspace(start, end, n)` in f32 on the CPU: `step = (end −
/// start)/(n − 1)`; the first `n / 2` values are `start + i·step`, the rest
/// `end − (n − 1 − i)·step`, each a fused multiply-add (one rounding), as
/// PyTorch's compiled kernel does: the golden support grid differs by 1 ulp
/// from the separately rounded form (y = 64.94737 at 96x128).
pub fn linspace(start: f32, end: f32, n: usize) -> Vec<f32> {
    match n {
        0 => Vec::new(),
        1 => vec![start],
        _ => {
            let step = (end - start) / (n - 1) as f32;
            let half = n / 2;
            (0..n)
                .map(|i| {
                    if i < half {
                        step.mul_add(i as f32, start)
                    } else {
                        (-step).mul_add((n - 1 - i) as f32, end)
                    }
                })
                .collect()
        }
    }
}

/// The reference's (CoTracker's) `get_points_on_a_grid(k, (Hin, Win))`:
/// `(k², 2)` model-pixel `(x, y)` points, y outer / x inner, margin
/// `Win / 64` on both axes, `linspace(margin, H − margin, k)` for y and
/// likewise for x; `k = 1` gives the centre `(Win/2, Hin/2)`.
pub fn support_grid(k: usize, input_hw: (usize, usize)) -> Vec<f32> {
    let (h, w) = (input_hw.0 as f64, input_hw.1 as f64);
    if k == 1 {
        return vec![(w / 2.0) as f32, (h / 2.0) as f32];
    }
    // The ranges are Python float (f64) arithmetic, then cast to f32.
    let margin = w / 64.0;
    let (cy, cx) = (h / 2.0, w / 2.0);
    let ys = linspace(
        (margin - h / 2.0 + cy) as f32,
        (h / 2.0 + cy - margin) as f32,
        k,
    );
    let xs = linspace(
        (margin - w / 2.0 + cx) as f32,
        (w / 2.0 + cx - margin) as f32,
        k,
    );
    ys.iter()
        .flat_map(|&y| xs.iter().flat_map(move |&x| [x, y]))
        .collect()
}

/// The query list as the model uses it: user queries `(t, x, y)` in raw
/// pixels rescaled to model pixels, then (if `grid_k > 0`) the `grid_k²`
/// support-grid points at `t = 0`; returns `(N_user + grid_k², 3)`.
pub fn model_queries(
    user: &[f32],
    raw_hw: (usize, usize),
    input_hw: (usize, usize),
    grid_k: usize,
) -> Vec<f32> {
    let mut out: Vec<f32> = user
        .chunks_exact(3)
        .flat_map(|q| {
            let [x, y] = raw_to_model([q[1], q[2]], raw_hw, input_hw);
            [q[0], x, y]
        })
        .collect();
    if grid_k > 0 {
        let g = support_grid(grid_k, input_hw);
        out.extend(g.chunks_exact(2).flat_map(|p| [0.0, p[0], p[1]]));
    }
    out
}

/// Samples initial query features from a frame's tokens.
#[derive(Clone, Debug)]
pub struct QueryInit {
    /// Width `D`.
    dim: usize,
    /// Token grid `(H', W')`.
    grid_hw: (usize, usize),
    /// Model input `(Hin, Win)`.
    input_hw: (usize, usize),
}

impl QueryInit {
    /// Sizes from the decoder dims (no weights).
    pub fn new(dims: &DecoderDims) -> Self {
        Self {
            dim: dims.dim,
            grid_hw: (dims.h_prime(), dims.w_prime()),
            input_hw: dims.input_hw,
        }
    }

    /// Sampling of a `(grid_hw, dim)` map at points given in an `extent_hw`
    /// pixel frame (Track-On2 samples `f_fused` at raw-frame points:
    /// `x / W_raw`, `Predictor.init_queries` of `model/trackon_predictor.py`).
    pub fn with_extent(dim: usize, grid_hw: (usize, usize), extent_hw: (usize, usize)) -> Self {
        Self {
            dim,
            grid_hw,
            input_hw: extent_hw,
        }
    }

    /// `q_init (n, D)`: bilinear samples (border padding, align_corners
    /// False) of `f_t (P, D)` viewed as an `(H', W')` map at the model-pixel
    /// positions `points (n, 2)` = `(x, y)`, normalised as
    /// `(x / Win)·2 − 1`, `(y / Hin)·2 − 1`.
    pub fn sample(&self, f_t: &[f32], points: &[f32]) -> Buf<f32> {
        let (hp, wp) = self.grid_hw;
        let (h, w) = (self.input_hw.0 as f32, self.input_hw.1 as f32);
        assert_eq!(f_t.len(), hp * wp * self.dim, "query init: f_t shape");
        // (n, 2) normalised grid
        let grid: Vec<f32> = points
            .chunks_exact(2)
            .flat_map(|p| [(p[0] / w) * 2.0 - 1.0, (p[1] / h) * 2.0 - 1.0])
            .collect();
        let mut out = Buf::<f32>::zeros(grid.len() / 2 * self.dim);
        grid_sample_hwc(f_t, hp, wp, self.dim, &grid, Padding::Border, &mut out);
        out
    }
}
