//! Resizing with PyTorch `F.interpolate` semantics (no antialias).

/// Source coordinate of destination index `d` for `align_corners=False`
/// (PyTorch `area_pixel_compute_source_index`, cubic = no clamp at 0).
#[inline]
fn src_index(scale: f32, d: usize, cubic: bool) -> f32 {
    let s = scale * (d as f32 + 0.5) - 0.5;
    if !cubic && s < 0.0 { 0.0 } else { s }
}

/// The two source indices and the weight of the second for destination
/// index `d` of an axis resized from `inp` to `outp` (see
/// [`resize_bilinear`] for `align_corners`).
#[inline]
fn bilinear_taps(align_corners: bool, inp: usize, outp: usize, d: usize) -> (usize, usize, f32) {
    let s = if align_corners {
        let scale = if outp > 1 {
            (inp - 1) as f32 / (outp - 1) as f32
        } else {
            0.0
        };
        scale * d as f32
    } else {
        src_index(inp as f32 / outp as f32, d, false)
    };
    let i0 = (s as usize).min(inp - 1);
    let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
    (i0, i1, s - i0 as f32)
}

/// Bilinear resize of a channel-major map `x (c, h, w)` to `out (c, ho, wo)`.
/// `align_corners=false`: half-pixel centres, negative source clamped to 0;
/// `true`: corners aligned, scale `(in−1)/(out−1)`.
#[allow(clippy::too_many_arguments)]
pub fn resize_bilinear(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    align_corners: bool,
    out: &mut [f32],
) {
    let axis = |inp: usize, outp: usize, d: usize| bilinear_taps(align_corners, inp, outp, d);
    if ho == 0 || wo == 0 {
        return;
    }
    if !crate::cpu::opt_enabled("resize_rows") {
        return resize_bilinear_pixel_major(x, c, h, w, ho, wo, align_corners, out);
    }
    // Channel by channel within blocks of output columns whose source
    // columns are computed once (a stack table), so that reads and writes
    // run along rows: the same formula gives the same values.
    const XB: usize = 256;
    let mut xt = [(0usize, 0usize, 0.0f32); XB];
    for xb in (0..wo).step_by(XB) {
        let nx = (wo - xb).min(XB);
        for (i, t) in xt[..nx].iter_mut().enumerate() {
            *t = axis(w, wo, xb + i);
        }
        for ch in 0..c {
            let m = &x[ch * h * w..(ch + 1) * h * w];
            let o = &mut out[ch * ho * wo..(ch + 1) * ho * wo];
            for (yo, orow) in o.chunks_exact_mut(wo).enumerate() {
                let (y0, y1, ly) = axis(h, ho, yo);
                let (r0, r1) = (&m[y0 * w..(y0 + 1) * w], &m[y1 * w..(y1 + 1) * w]);
                for (ov, &(x0, x1, lx)) in orow[xb..xb + nx].iter_mut().zip(&xt[..nx]) {
                    *ov = (1.0 - ly) * ((1.0 - lx) * r0[x0] + lx * r0[x1])
                        + ly * ((1.0 - lx) * r1[x0] + lx * r1[x1]);
                }
            }
        }
    }
}

/// `out (c, ho, wo) += weight · up`, `up` being [`resize_bilinear`]`(x (c,
/// h, w))`: bit for bit `resize_bilinear` into a map followed by
/// `*o += weight * v`, without the map. Separable: every source row an
/// output row needs is interpolated along x once (`(1 − lx)·r[x0] +
/// lx·r[x1]`, the two inner terms of `resize_bilinear`'s formula) and kept
/// while output rows use it; each output row then blends its two rows,
/// `(1 − ly)·h0 + ly·h1`, in one contiguous (vectorised) pass. The same
/// operations on the same values, so the same bits; on an upsample by `f`
/// a source row serves `f` output rows, and the four gathers and ten
/// operations per output value become about three.
///
/// # Panics
/// If the slices are short.
#[allow(clippy::too_many_arguments)]
pub fn add_resize_bilinear_scaled(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    align_corners: bool,
    weight: f32,
    out: &mut [f32],
) {
    assert!(
        x.len() >= c * h * w && out.len() >= c * ho * wo,
        "add_resize_bilinear_scaled: shapes"
    );
    if c == 0 || ho == 0 || wo == 0 {
        return;
    }
    let taps = |inp: usize, outp: usize, d: usize| bilinear_taps(align_corners, inp, outp, d);
    // (wo) source columns and weight of every output column, each column's
    // taps computed once
    let mut x0s = crate::scratch::Buf::<usize>::with_capacity(wo);
    let mut x1s = crate::scratch::Buf::<usize>::with_capacity(wo);
    let mut lxs = crate::scratch::Buf::<f32>::with_capacity(wo);
    for xo in 0..wo {
        let (x0, x1, lx) = taps(w, wo, xo);
        x0s.push(x0);
        x1s.push(x1);
        lxs.push(lx);
    }
    // (2, wo) two x-interpolated source rows; `held[s]` is the source row
    // in slot s
    let mut hr = crate::scratch::Buf::<f32>::for_overwrite(2 * wo);
    for ch in 0..c {
        let m = &x[ch * h * w..(ch + 1) * h * w];
        let o = &mut out[ch * ho * wo..(ch + 1) * ho * wo];
        let mut held = [usize::MAX; 2];
        for (yo, orow) in o.chunks_exact_mut(wo).enumerate() {
            let (y0, y1, ly) = taps(h, ho, yo);
            let mut slot = [0usize; 2];
            for (k, y) in [y0, y1].into_iter().enumerate() {
                slot[k] = match held.iter().position(|&hy| hy == y) {
                    Some(s) => s,
                    None => {
                        // keep the slot the other row of this pair is in
                        let s = match k {
                            0 => usize::from(held[0] == y1),
                            _ => 1 - slot[0],
                        };
                        let r = &m[y * w..(y + 1) * w];
                        let hv = &mut hr[s * wo..(s + 1) * wo];
                        let cols = x0s.iter().zip(x1s.iter()).zip(lxs.iter());
                        for (v, ((&x0, &x1), &lx)) in hv.iter_mut().zip(cols) {
                            *v = (1.0 - lx) * r[x0] + lx * r[x1];
                        }
                        held[s] = y;
                        s
                    }
                };
            }
            let (h0, h1) = (&hr[slot[0] * wo..][..wo], &hr[slot[1] * wo..][..wo]);
            let gy = 1.0 - ly;
            for ((ov, &a), &b) in orow.iter_mut().zip(h0).zip(h1) {
                *ov += weight * (gy * a + ly * b);
            }
        }
    }
}

/// [`resize_bilinear`]'s earlier loop order (`TRACKON_NO_OPT=resize_rows`):
/// pixel by pixel with the channels innermost, one source coordinate pair
/// per pixel (every channel's read strides a whole plane). The same
/// formula: the same values, bit for bit.
#[allow(clippy::too_many_arguments)]
fn resize_bilinear_pixel_major(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    align_corners: bool,
    out: &mut [f32],
) {
    let axis = |inp: usize, outp: usize, d: usize| bilinear_taps(align_corners, inp, outp, d);
    for yo in 0..ho {
        let (y0, y1, ly) = axis(h, ho, yo);
        for xo in 0..wo {
            let (x0, x1, lx) = axis(w, wo, xo);
            for ch in 0..c {
                let m = &x[ch * h * w..];
                let v = (1.0 - ly) * ((1.0 - lx) * m[y0 * w + x0] + lx * m[y0 * w + x1])
                    + ly * ((1.0 - lx) * m[y1 * w + x0] + lx * m[y1 * w + x1]);
                out[ch * ho * wo + yo * wo + xo] = v;
            }
        }
    }
}

#[inline]
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let c1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)]
}

/// Bicubic resize (A = −0.75, `align_corners=False`, taps clamped to the
/// border) of `x (c, h, w)` to `out (c, ho, wo)`, as PyTorch.
#[allow(clippy::too_many_arguments)]
pub fn resize_bicubic(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    out: &mut [f32],
) {
    let sy = h as f32 / ho as f32;
    let sx = w as f32 / wo as f32;
    for yo in 0..ho {
        let fy = src_index(sy, yo, true);
        let iy = libm::floorf(fy);
        let wy = cubic_weights(fy - iy);
        for xo in 0..wo {
            let fx = src_index(sx, xo, true);
            let ix = libm::floorf(fx);
            let wx = cubic_weights(fx - ix);
            for ch in 0..c {
                let m = &x[ch * h * w..];
                let mut acc = 0.0;
                for (a, wya) in wy.iter().enumerate() {
                    let yy = (iy as isize - 1 + a as isize).clamp(0, h as isize - 1) as usize;
                    let mut row = 0.0;
                    for (b, wxb) in wx.iter().enumerate() {
                        let xx = (ix as isize - 1 + b as isize).clamp(0, w as isize - 1) as usize;
                        row += wxb * m[yy * w + xx];
                    }
                    acc += wya * row;
                }
                out[ch * ho * wo + yo * wo + xo] = acc;
            }
        }
    }
}

/// 1-D linear interpolation with `align_corners=True` of `x (c, n)` to
/// `out (c, m)` (PyTorch `F.interpolate(mode="linear", align_corners=True)`).
pub fn interp_linear_1d_ac(x: &[f32], c: usize, n: usize, m: usize, out: &mut [f32]) {
    resize_bilinear(x, c, 1, n, 1, m, true, out);
}

/// Nearest-neighbour resize of `x (c, h, w)` to `out (c, ho, wo)` (PyTorch
/// `F.interpolate(mode="nearest")` with a `size`): source index
/// `min(⌊d · in/out⌋, in − 1)`, the scale computed in f32.
///
/// # Panics
/// If the slices are short.
#[allow(clippy::too_many_arguments)]
pub fn resize_nearest(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    out: &mut [f32],
) {
    assert!(
        x.len() >= c * h * w && out.len() >= c * ho * wo,
        "resize_nearest: shapes"
    );
    let (sh, sw) = (h as f32 / ho as f32, w as f32 / wo as f32);
    let src = |scale: f32, d: usize, n: usize| ((scale * d as f32) as usize).min(n - 1);
    for ch in 0..c {
        for y in 0..ho {
            let sy = src(sh, y, h);
            for xo in 0..wo {
                out[(ch * ho + y) * wo + xo] = x[(ch * h + sy) * w + src(sw, xo, w)];
            }
        }
    }
}

/// `acc (c, ho, wo) += nearest(x (c, h, w))`, the FPN's top-down sum: the
/// values of [`resize_nearest`] followed by an elementwise add, bit for bit
/// (each sum is `acc + up`, as before), without the upsampled map. The
/// source columns are tabled once for all channels; the channels are spread
/// over `par`'s threads.
///
/// # Panics
/// If the slices are short.
#[allow(clippy::too_many_arguments)]
pub fn add_resize_nearest(
    x: &[f32],
    c: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    acc: &mut [f32],
    par: crate::Par,
) {
    assert!(
        x.len() >= c * h * w && acc.len() >= c * ho * wo,
        "add_resize_nearest: shapes"
    );
    if c == 0 || ho == 0 || wo == 0 {
        return;
    }
    let (sh, sw) = (h as f32 / ho as f32, w as f32 / wo as f32);
    let src = |scale: f32, d: usize, n: usize| ((scale * d as f32) as usize).min(n - 1);
    // (wo) source column of every output column
    let cols = crate::scratch::Buf::collect(wo, (0..wo).map(|xo| src(sw, xo, w)));
    let plane = |ch: usize, out: &mut [f32]| {
        let xp = &x[ch * h * w..(ch + 1) * h * w];
        for (y, row) in out.chunks_exact_mut(wo).enumerate() {
            let srow = &xp[src(sh, y, h) * w..][..w];
            for (a, &sx) in row.iter_mut().zip(cols.iter()) {
                *a += srow[sx];
            }
        }
    };
    crate::par::run_chunks_on(par, c, &mut acc[..c * ho * wo], ho * wo, &plane);
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec;
    use alloc::vec::Vec;

    /// `n` deterministic values in about [−5, 5.5).
    fn probe(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919) % 1013) as f32 / 97.0 - 5.0)
            .collect()
    }

    /// `n` deterministic values in about [−13, 15.3) for an accumulator to
    /// start from.
    fn start_values(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 104729) % 877) as f32 / 31.0 - 13.0)
            .collect()
    }

    /// Whether `a` and `b` hold the same bits.
    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// The row-major loop order gives the pixel-major one's values bit for
    /// bit (up, down, odd sizes, one row, wider than a column block).
    #[test]
    fn row_order_matches_pixel_order_bit_for_bit() {
        for (c, h, w, ho, wo) in [
            (3, 5, 7, 11, 13),
            (4, 24, 32, 96, 128),
            (2, 9, 6, 4, 3),
            (1, 1, 1, 2, 300),
            (2, 3, 301, 5, 517),
        ] {
            let x = probe(c * h * w);
            for ac in [false, true] {
                let mut got = vec![f32::NAN; c * ho * wo];
                resize_bilinear(&x, c, h, w, ho, wo, ac, &mut got);
                let mut want = vec![f32::NAN; c * ho * wo];
                resize_bilinear_pixel_major(&x, c, h, w, ho, wo, ac, &mut want);
                assert!(
                    same_bits(&got, &want),
                    "{c}x{h}x{w} -> {ho}x{wo}, align_corners {ac}"
                );
            }
        }
    }

    /// The fused bilinear add equals `resize_bilinear` then
    /// `+= weight · v`, bit for bit (up by 2, 4 and 8 as the correlation
    /// levels, uneven factors, down, one row or column, both corner modes).
    #[test]
    fn add_resize_bilinear_scaled_matches_resize_then_add() {
        for (c, h, w, ho, wo) in [
            (3, 24, 32, 48, 64),
            (2, 12, 16, 48, 64),
            (2, 6, 8, 48, 64),
            (3, 5, 7, 11, 13),
            (2, 9, 6, 4, 3),
            (1, 1, 1, 2, 300),
            (2, 1, 5, 3, 9),
            (2, 7, 1, 9, 3),
        ] {
            let x = probe(c * h * w);
            let base = start_values(c * ho * wo);
            for ac in [false, true] {
                for weight in [1.0f32, 0.37, -2.5] {
                    let mut up = vec![f32::NAN; c * ho * wo];
                    resize_bilinear(&x, c, h, w, ho, wo, ac, &mut up);
                    let mut want = base.clone();
                    for (o, v) in want.iter_mut().zip(&up) {
                        *o += weight * v;
                    }
                    let mut got = base.clone();
                    add_resize_bilinear_scaled(&x, c, h, w, ho, wo, ac, weight, &mut got);
                    assert!(
                        same_bits(&got, &want),
                        "{c}x{h}x{w} -> {ho}x{wo}, align_corners {ac}, weight {weight}"
                    );
                }
            }
        }
    }

    /// The fused nearest add equals `resize_nearest` then `+=`, bit for bit
    /// (up by 2, uneven factors, down, wider than the column table).
    #[test]
    fn add_resize_nearest_matches_resize_then_add() {
        for (c, h, w, ho, wo) in [
            (3, 4, 5, 8, 10),
            (2, 5, 7, 11, 13),
            (2, 9, 6, 4, 3),
            (1, 2, 3000, 3, 5000),
        ] {
            let x = probe(c * h * w);
            let base = start_values(c * ho * wo);
            let mut up = vec![f32::NAN; c * ho * wo];
            resize_nearest(&x, c, h, w, ho, wo, &mut up);
            let want: Vec<f32> = base.iter().zip(&up).map(|(a, b)| a + b).collect();
            for par in [crate::Par::Seq, crate::Par::Rayon(2)] {
                let mut got = base.clone();
                add_resize_nearest(&x, c, h, w, ho, wo, &mut got, par);
                assert!(same_bits(&got, &want), "{c}x{h}x{w} -> {ho}x{wo} {par:?}");
            }
        }
    }
}
