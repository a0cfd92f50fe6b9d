//! Pillow's resampling of 8-bit images, reproduced bit for bit.
//!
//! The TAP-Vid protocol resizes every video to 256×256 with
//! `mediapy.resize_video`, which calls `PIL.Image.resize(...,
//! resample=LANCZOS)` on each uint8 RGB frame. Pillow's `ImagingResample`
//! (libImaging/Resample.c) is a separable, antialiased convolution: the
//! filter support is scaled by the downscale factor, the coefficients of
//! each output pixel are normalised to sum to one, converted to fixed point
//! with 22 fractional bits, and the image is resampled horizontally (into
//! an 8-bit intermediate, clipped) and then vertically. This module follows
//! that code step for step, so its output equals Pillow's exactly.

/// A Pillow resampling filter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Filter {
    /// `Image.LANCZOS` (support 3): what `mediapy.resize_video` uses, hence
    /// the TAP-Vid reference.
    Lanczos,
    /// `Image.BICUBIC` (support 2, a = −0.5).
    Bicubic,
    /// `Image.BILINEAR` (support 1), antialiased like every Pillow filter.
    Bilinear,
}

impl Filter {
    fn support(self) -> f64 {
        match self {
            Filter::Lanczos => 3.0,
            Filter::Bicubic => 2.0,
            Filter::Bilinear => 1.0,
        }
    }

    fn eval(self, x: f64) -> f64 {
        match self {
            Filter::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
            Filter::Bicubic => {
                const A: f64 = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * A
                } else {
                    0.0
                }
            }
            Filter::Bilinear => {
                let x = x.abs();
                if x < 1.0 { 1.0 - x } else { 0.0 }
            }
        }
    }

    /// `lanczos`, `bicubic` or `bilinear`.
    pub fn name(self) -> &'static str {
        match self {
            Filter::Lanczos => "lanczos",
            Filter::Bicubic => "bicubic",
            Filter::Bilinear => "bilinear",
        }
    }
}

impl std::str::FromStr for Filter {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lanczos" => Ok(Filter::Lanczos),
            "bicubic" => Ok(Filter::Bicubic),
            "bilinear" => Ok(Filter::Bilinear),
            _ => Err(format!(
                "unknown resize filter `{s}` (lanczos, bicubic or bilinear)"
            )),
        }
    }
}

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Per output pixel: first input index, the fixed-point weights.
struct Coeffs {
    bounds: Vec<(usize, usize)>,
    ksize: usize,
    k: Vec<i32>,
}

/// `precompute_coeffs` + `normalize_coeffs_8bpc` for the whole axis
/// (`box = (0, in_size)`).
fn coeffs(in_size: usize, out_size: usize, filter: Filter) -> Coeffs {
    // Pillow holds the box in floats: in1 - in0 = in_size (exact).
    let scale = (in_size as f32) as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filter.support() * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut k = vec![0i32; out_size * ksize];
    let mut w = vec![0.0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's `(int)` truncates toward zero; clamped to 0 just after.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut ww = 0.0;
        for (x, wx) in w.iter_mut().enumerate().take(n) {
            let v = filter.eval((x as f64 + xmin as f64 - center + 0.5) * ss);
            *wx = v;
            ww += v;
        }
        let row = &mut k[xx * ksize..(xx + 1) * ksize];
        for (x, kx) in row.iter_mut().enumerate().take(n) {
            let v = if ww != 0.0 { w[x] / ww } else { w[x] };
            let f = v * (1u32 << PRECISION_BITS) as f64;
            *kx = if v < 0.0 {
                (-0.5 + f) as i32
            } else {
                (0.5 + f) as i32
            };
        }
        bounds.push((xmin, n));
    }
    Coeffs { bounds, ksize, k }
}

#[inline]
fn clip8(ss: i64) -> u8 {
    (ss >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes an 8-bit image of `channels` interleaved channels from
/// `in_w × in_h` to `out_w × out_h` exactly as Pillow's
/// `Image.resize((out_w, out_h), resample=filter)` does for an `L`, `RGB`
/// or `RGBA` image (no alpha premultiplication: callers pass RGB).
///
/// Returns `None` when a size is zero or `src` does not hold
/// `in_w·in_h·channels` bytes.
pub fn resize_u8(
    src: &[u8],
    in_w: usize,
    in_h: usize,
    channels: usize,
    out_w: usize,
    out_h: usize,
    filter: Filter,
) -> Option<Vec<u8>> {
    if in_w == 0 || in_h == 0 || out_w == 0 || out_h == 0 || channels == 0 {
        return None;
    }
    if src.len() != in_w.checked_mul(in_h)?.checked_mul(channels)? {
        return None;
    }
    let need_h = out_w != in_w;
    let need_v = out_h != in_h;
    let vert = coeffs(in_h, out_h, filter);
    let half: i64 = 1 << (PRECISION_BITS - 1);

    // Horizontal pass over the rows the vertical pass will read.
    let (ybox_first, ybox_last) = {
        let (f, _) = vert.bounds[0];
        let (l, n) = vert.bounds[out_h - 1];
        (f, l + n)
    };
    let (tmp, tmp_w, row0) = if need_h {
        let hor = coeffs(in_w, out_w, filter);
        let rows = ybox_last - ybox_first;
        let mut out = vec![0u8; rows * out_w * channels];
        for y in 0..rows {
            let srow =
                &src[(y + ybox_first) * in_w * channels..(y + ybox_first + 1) * in_w * channels];
            let drow = &mut out[y * out_w * channels..(y + 1) * out_w * channels];
            for xx in 0..out_w {
                let (xmin, n) = hor.bounds[xx];
                let k = &hor.k[xx * hor.ksize..xx * hor.ksize + n];
                for c in 0..channels {
                    let mut ss = half;
                    for (x, &kx) in k.iter().enumerate() {
                        ss += srow[(x + xmin) * channels + c] as i64 * kx as i64;
                    }
                    drow[xx * channels + c] = clip8(ss);
                }
            }
        }
        (std::borrow::Cow::Owned(out), out_w, ybox_first)
    } else {
        (std::borrow::Cow::Borrowed(src), in_w, 0)
    };
    if !need_v {
        // No vertical pass: the (possibly resampled) rows as they are.
        return Some(tmp.into_owned());
    }
    let stride = tmp_w * channels;
    let mut out = vec![0u8; out_h * stride];
    for yy in 0..out_h {
        let (ymin, n) = vert.bounds[yy];
        let ymin = ymin - row0;
        let k = &vert.k[yy * vert.ksize..yy * vert.ksize + n];
        let drow = &mut out[yy * stride..(yy + 1) * stride];
        for (i, d) in drow.iter_mut().enumerate() {
            let mut ss = half;
            for (y, &ky) in k.iter().enumerate() {
                ss += tmp[(y + ymin) * stride + i] as i64 * ky as i64;
            }
            *d = clip8(ss);
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_copies() {
        let src: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8).collect();
        assert_eq!(
            resize_u8(&src, 2, 3, 3, 2, 3, Filter::Lanczos).unwrap(),
            src
        );
    }

    #[test]
    fn constant_stays_constant() {
        let src = vec![77u8; 40 * 30 * 3];
        for f in [Filter::Lanczos, Filter::Bicubic, Filter::Bilinear] {
            let out = resize_u8(&src, 40, 30, 3, 256, 256, f).unwrap();
            assert!(out.iter().all(|&v| v == 77), "{f:?}");
            let out = resize_u8(&src, 40, 30, 3, 7, 5, f).unwrap();
            assert!(out.iter().all(|&v| v == 77), "{f:?}");
        }
    }

    #[test]
    fn rejects_bad_sizes() {
        assert!(resize_u8(&[0; 5], 2, 1, 3, 4, 4, Filter::Lanczos).is_none());
        assert!(resize_u8(&[0; 6], 2, 1, 3, 0, 4, Filter::Lanczos).is_none());
    }
}
