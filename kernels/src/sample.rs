//! Bilinear sampling with PyTorch `grid_sample` semantics
//! (`align_corners=False`) and the sampling core of multi-scale deformable
//! attention (MSDA).
//!
//! Paths: [`msda_sample`] runs an AVX2+FMA body (`msda_avx2`) when
//! available, [`msda_sample_scalar`] otherwise; the per-tap channel loops of
//! [`grid_sample_hwc`] use the dispatched vector `axpy`.

#[cfg(target_arch = "x86_64")]
mod msda_avx2;

/// Out-of-range policy of [`grid_sample_hwc`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    /// Taps outside the map read 0.
    Zeros,
    /// Coordinates are clamped into the map first.
    Border,
}

/// Bilinear sample of a channel-last map `input (h, w, c)` at `n` points
/// `grid (n, 2)` given as normalised `(x, y)` in `[-1, 1]` (PyTorch
/// `grid_sample`, `align_corners=False`: pixel `x = ((g+1)·w − 1)/2`),
/// writing `out (n, c)`.
pub fn grid_sample_hwc(
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    grid: &[f32],
    padding: Padding,
    out: &mut [f32],
) {
    grid_sample_impl(input, h, w, c, grid, padding, out, true);
}

/// Scalar twin of [`grid_sample_hwc`].
pub fn grid_sample_hwc_scalar(
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    grid: &[f32],
    padding: Padding,
    out: &mut [f32],
) {
    grid_sample_impl(input, h, w, c, grid, padding, out, false);
}

#[allow(clippy::too_many_arguments)]
fn grid_sample_impl(
    input: &[f32],
    h: usize,
    w: usize,
    c: usize,
    grid: &[f32],
    padding: Padding,
    out: &mut [f32],
    simd: bool,
) {
    let n = grid.len() / 2;
    for p in 0..n {
        let gx = grid[2 * p];
        let gy = grid[2 * p + 1];
        let mut ix = ((gx + 1.0) * w as f32 - 1.0) / 2.0;
        let mut iy = ((gy + 1.0) * h as f32 - 1.0) / 2.0;
        if padding == Padding::Border {
            ix = ix.clamp(0.0, (w - 1) as f32);
            iy = iy.clamp(0.0, (h - 1) as f32);
        }
        let o = &mut out[p * c..(p + 1) * c];
        o.fill(0.0);
        accumulate_bilinear(input, h, w, c, c, 0, ix, iy, 1.0, o, simd);
    }
}

/// The four bilinear taps `(x, y, weight)` of pixel coordinates `(ix, iy)`
/// on a `w × h` grid, in the reference's order (x0 y0, x1 y0, x0 y1, x1 y1),
/// `None` for a tap outside the grid (zero padding); all `None` when a
/// coordinate is not finite.
#[inline]
pub(crate) fn bilinear_taps(
    ix: f32,
    iy: f32,
    w: usize,
    h: usize,
) -> [Option<(usize, usize, f32)>; 4] {
    if !(ix.is_finite() && iy.is_finite()) {
        return [None; 4];
    }
    let x0 = libm::floorf(ix);
    let y0 = libm::floorf(iy);
    let fx = ix - x0;
    let fy = iy - y0;
    [
        (x0, y0, (1.0 - fx) * (1.0 - fy)),
        (x0 + 1.0, y0, fx * (1.0 - fy)),
        (x0, y0 + 1.0, (1.0 - fx) * fy),
        (x0 + 1.0, y0 + 1.0, fx * fy),
    ]
    .map(|(tx, ty, tw)| {
        let inside = tx >= 0.0 && ty >= 0.0 && tx < w as f32 && ty < h as f32;
        inside.then_some((tx as usize, ty as usize, tw))
    })
}

/// Adds `weight ·` the bilinear sample at pixel coordinates `(ix, iy)` of
/// channels `[c0, c0 + o.len())` of the `(h, w, ld)` row map `input` to `o`;
/// taps outside the map contribute 0.
#[allow(clippy::too_many_arguments)]
#[inline]
fn accumulate_bilinear(
    input: &[f32],
    h: usize,
    w: usize,
    _c: usize,
    ld: usize,
    c0: usize,
    ix: f32,
    iy: f32,
    weight: f32,
    o: &mut [f32],
    simd: bool,
) {
    for (tx, ty, tw) in bilinear_taps(ix, iy, w, h).into_iter().flatten() {
        let row = (ty * w + tx) * ld + c0;
        let src = &input[row..row + o.len()];
        if simd {
            crate::simd::axpy(tw * weight, src, o);
        } else {
            let f = tw * weight;
            for (d, s) in o.iter_mut().zip(src) {
                *d += f * s;
            }
        }
    }
}

/// One level of an MSDA value pyramid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Level {
    /// Grid height.
    pub h: usize,
    /// Grid width.
    pub w: usize,
    /// First row of this level in the value token list.
    pub start: usize,
}

/// MSDA sampling core (mmcv `multi_scale_deformable_attn_pytorch`).
///
/// * `value`: `(sum_l h_l·w_l, heads·dh)` token rows, levels concatenated,
///   level `l` starting at row `levels[l].start`, row-major `y·w + x`.
/// * `loc`: `(nq, heads, L, points, 2)` sampling locations, normalised
///   `(x, y)` in `[0, 1]` (sampled at `grid_sample(2·loc − 1)`, zero padding,
///   `align_corners=False`).
/// * `attn`: `(nq, heads, L, points)` weights (already softmaxed).
/// * `out`: `(nq, heads·dh)`, overwritten: per head the weighted sum of the
///   samples of its channel block.
#[allow(clippy::too_many_arguments)]
pub fn msda_sample(
    value: &[f32],
    levels: &[Level],
    heads: usize,
    dh: usize,
    points: usize,
    nq: usize,
    loc: &[f32],
    attn: &[f32],
    out: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2+FMA were detected.
        return unsafe {
            msda_avx2::msda_sample(value, levels, heads, dh, points, nq, loc, attn, out)
        };
    }
    msda_sample_scalar(value, levels, heads, dh, points, nq, loc, attn, out);
}

/// Scalar twin of [`msda_sample`] (same arguments and contract).
#[allow(clippy::too_many_arguments)]
pub fn msda_sample_scalar(
    value: &[f32],
    levels: &[Level],
    heads: usize,
    dh: usize,
    points: usize,
    nq: usize,
    loc: &[f32],
    attn: &[f32],
    out: &mut [f32],
) {
    let nl = levels.len();
    let ld = heads * dh;
    for q in 0..nq {
        for hd in 0..heads {
            let o = &mut out[q * ld + hd * dh..q * ld + (hd + 1) * dh];
            o.fill(0.0);
            for (l, lv) in levels.iter().enumerate() {
                let lvl_val = &value[lv.start * ld..(lv.start + lv.h * lv.w) * ld];
                for p in 0..points {
                    let i = ((q * heads + hd) * nl + l) * points + p;
                    let gx = 2.0 * loc[2 * i] - 1.0;
                    let gy = 2.0 * loc[2 * i + 1] - 1.0;
                    let ix = ((gx + 1.0) * lv.w as f32 - 1.0) / 2.0;
                    let iy = ((gy + 1.0) * lv.h as f32 - 1.0) / 2.0;
                    accumulate_bilinear(
                        lvl_val,
                        lv.h,
                        lv.w,
                        ld,
                        ld,
                        hd * dh,
                        ix,
                        iy,
                        attn[i],
                        o,
                        false,
                    );
                }
            }
        }
    }
}
