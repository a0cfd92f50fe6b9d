//! Convolutions and pooling on channel-major `(C, H, W)` maps, plus
//! average pooling of channel-last token maps.
//!
//! Paths: dense convolutions (`groups == 1`) run as GEMM, `1x1` stride 1
//! directly on the map and others through im2col in bands of output rows
//! (bounded scratch); depthwise stride-1 convolutions as vector `axpy` over
//! rows; the transposed 2x2/s2 convolution as one GEMM and a scatter.
//! [`conv2d_scalar`] is the naive twin and the path for other group counts.

use crate::Par;
use crate::gemm::{MatMut, MatRef, gemm};
use crate::scratch::Buf;

/// Geometry of a 2-D convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2d {
    /// Input channels.
    pub cin: usize,
    /// Output channels.
    pub cout: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both axes).
    pub pad: usize,
    /// Groups (`cin` and `cout` divisible by it; `groups == cin` is depthwise).
    pub groups: usize,
}

impl Conv2d {
    /// Output `(ho, wo)` for an `(h, w)` input.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad - self.kh) / self.stride + 1,
            (w + 2 * self.pad - self.kw) / self.stride + 1,
        )
    }
}

/// `out (cout, ho, wo) = conv(x (cin, h, w), weight (cout, cin/groups, kh, kw)) + bias`
/// (PyTorch `F.conv2d` cross-correlation).
#[allow(clippy::too_many_arguments)]
pub fn conv2d(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    par: Par,
) {
    let (ho, wo) = cv.out_size(h, w);
    assert!(x.len() >= cv.cin * h * w, "conv2d: input too short");
    assert!(out.len() >= cv.cout * ho * wo, "conv2d: output too short");
    assert!(
        weight.len() >= cv.cout * (cv.cin / cv.groups) * cv.kh * cv.kw,
        "conv2d: weight too short"
    );
    if cv.groups == 1 {
        return conv2d_gemm(x, h, w, cv, weight, bias, out, par);
    }
    if cv.groups == cv.cin && cv.cout == cv.cin && cv.stride == 1 {
        return conv2d_depthwise_s1(x, h, w, cv, weight, bias, out);
    }
    conv2d_scalar(x, h, w, cv, weight, bias, out);
}

/// Bytes of im2col scratch one band may use.
const IM2COL_BYTES: usize = 4 << 20;

/// Dense convolution as `out (cout, pixels) = W (cout, cin·kh·kw) · col`.
#[allow(clippy::too_many_arguments)]
fn conv2d_gemm(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    par: Par,
) {
    let (ho, wo) = cv.out_size(h, w);
    let kk = cv.cin * cv.kh * cv.kw;
    let plane = ho * wo;
    // bias first, then accumulate (beta = 1)
    for o in 0..cv.cout {
        out[o * plane..(o + 1) * plane].fill(bias.map_or(0.0, |b| b[o]));
    }
    let wmat = MatRef::row_major(&weight[..cv.cout * kk], cv.cout, kk);
    if cv.kh == 1 && cv.kw == 1 && cv.stride == 1 && cv.pad == 0 {
        // (cin, h·w) is already the column matrix
        let xm = MatRef::row_major(&x[..cv.cin * plane], cv.cin, plane);
        gemm(
            1.0,
            wmat,
            xm,
            1.0,
            MatMut::row_major(&mut out[..cv.cout * plane], cv.cout, plane),
            par,
        );
        return;
    }
    let band = (IM2COL_BYTES / 4 / (kk * wo).max(1)).clamp(1, ho);
    // pooled, contents stale: every element of the band's `kk × ncol` block
    // is written below before the GEMM reads it
    let mut col = Buf::<f32>::scratch(kk * band * wo);
    for y0 in (0..ho).step_by(band) {
        let rows = (ho - y0).min(band);
        let ncol = rows * wo;
        // col (kk, rows·wo): row (c, ky, kx), column (y − y0)·wo + xo
        for c in 0..cv.cin {
            for ky in 0..cv.kh {
                for kx in 0..cv.kw {
                    let r = (c * cv.kh + ky) * cv.kw + kx;
                    let dst = &mut col[r * ncol..(r + 1) * ncol];
                    for yy in 0..rows {
                        let yi = ((y0 + yy) * cv.stride + ky) as isize - cv.pad as isize;
                        let d = &mut dst[yy * wo..(yy + 1) * wo];
                        if yi < 0 || yi >= h as isize {
                            d.fill(0.0);
                            continue;
                        }
                        let src = &x[(c * h + yi as usize) * w..][..w];
                        // valid outputs: 0 ≤ xo·stride + kx − pad < w
                        let (st, off) = (cv.stride, kx as isize - cv.pad as isize);
                        let xs = if off >= 0 {
                            0
                        } else {
                            ((-off) as usize).div_ceil(st).min(wo)
                        };
                        let xe = if (w as isize) <= off {
                            0
                        } else {
                            ((w as isize - off) as usize).div_ceil(st).min(wo)
                        };
                        let xe = xe.max(xs);
                        d[..xs].fill(0.0);
                        d[xe..].fill(0.0);
                        let i0 = (xs as isize * st as isize + off) as usize;
                        if st == 1 {
                            d[xs..xe].copy_from_slice(&src[i0..i0 + (xe - xs)]);
                        } else {
                            for (t, dv) in d[xs..xe].iter_mut().enumerate() {
                                *dv = src[i0 + t * st];
                            }
                        }
                    }
                }
            }
        }
        let cm = MatRef::row_major(&col[..kk * ncol], kk, ncol);
        let dst = MatMut {
            data: &mut out[y0 * wo..],
            rows: cv.cout,
            cols: ncol,
            rs: plane,
            cs: 1,
        };
        gemm(1.0, wmat, cm, 1.0, dst, par);
    }
}

/// Depthwise (`groups == cin == cout`) stride-1 convolution: per channel and
/// tap, a vector `axpy` of the valid span of each input row.
#[allow(clippy::too_many_arguments)]
fn conv2d_depthwise_s1(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (ho, wo) = cv.out_size(h, w);
    let pad = cv.pad as isize;
    for c in 0..cv.cin {
        let o = &mut out[c * ho * wo..(c + 1) * ho * wo];
        o.fill(bias.map_or(0.0, |b| b[c]));
        let m = &x[c * h * w..(c + 1) * h * w];
        for ky in 0..cv.kh {
            for kx in 0..cv.kw {
                let wt = weight[(c * cv.kh + ky) * cv.kw + kx];
                // output x range whose input column xo + kx − pad is inside
                let xs = (pad - kx as isize).max(0) as usize;
                let xe = ((w as isize + pad - kx as isize).min(wo as isize)).max(0) as usize;
                if xs >= xe {
                    continue;
                }
                for yo in 0..ho {
                    let yi = (yo + ky) as isize - pad;
                    if yi < 0 || yi >= h as isize {
                        continue;
                    }
                    let xi0 = (xs as isize + kx as isize - pad) as usize;
                    let src = &m[yi as usize * w + xi0..][..xe - xs];
                    crate::simd::axpy(wt, src, &mut o[yo * wo + xs..yo * wo + xe]);
                }
            }
        }
    }
}

/// Scalar twin of [`conv2d`] (naive loops; any groups).
#[allow(clippy::too_many_arguments)]
pub fn conv2d_scalar(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (ho, wo) = cv.out_size(h, w);
    let cig = cv.cin / cv.groups;
    let cog = cv.cout / cv.groups;
    for o in 0..cv.cout {
        let g = o / cog;
        let b = bias.map_or(0.0, |b| b[o]);
        for yo in 0..ho {
            for xo in 0..wo {
                let mut s = 0.0f32;
                for ci in 0..cig {
                    let c = g * cig + ci;
                    for ky in 0..cv.kh {
                        let yi = (yo * cv.stride + ky) as isize - cv.pad as isize;
                        if yi < 0 || yi >= h as isize {
                            continue;
                        }
                        for kx in 0..cv.kw {
                            let xi = (xo * cv.stride + kx) as isize - cv.pad as isize;
                            if xi < 0 || xi >= w as isize {
                                continue;
                            }
                            s += x[(c * h + yi as usize) * w + xi as usize]
                                * weight[((o * cig + ci) * cv.kh + ky) * cv.kw + kx];
                        }
                    }
                }
                out[(o * ho + yo) * wo + xo] = s + b;
            }
        }
    }
}

/// Transposed convolution, kernel 2, stride 2: `x (cin, h, w)`,
/// `weight (cin, cout, 2, 2)` (PyTorch layout), `out (cout, 2h, 2w)` with
/// `out[o, 2i+a, 2j+b] = bias[o] + Σ_c x[c,i,j]·w[c,o,a,b]`.
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2x2_s2(
    x: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    cout: usize,
    bias: Option<&[f32]>,
    out: &mut [f32],
) {
    let (ho, wo) = (2 * h, 2 * w);
    let hw = h * w;
    assert!(x.len() >= cin * hw && weight.len() >= cin * cout * 4 && out.len() >= cout * ho * wo);
    // y (cout·4, h·w) = Wᵀ (cout·4, cin) · x (cin, h·w), row o·4 + 2a + b
    // pooled, contents stale: the GEMM (beta = 0) overwrites all of it
    let mut y = Buf::<f32>::scratch(cout * 4 * hw);
    let wt = MatRef {
        data: &weight[..cin * cout * 4],
        rows: cout * 4,
        cols: cin,
        rs: 1,
        cs: cout * 4,
    };
    gemm(
        1.0,
        wt,
        MatRef::row_major(&x[..cin * hw], cin, hw),
        0.0,
        MatMut::row_major(&mut y, cout * 4, hw),
        Par::Seq,
    );
    for o in 0..cout {
        let bo = bias.map_or(0.0, |b| b[o]);
        for ab in 0..4 {
            let (a, bb) = (ab / 2, ab % 2);
            let src = &y[(o * 4 + ab) * hw..(o * 4 + ab + 1) * hw];
            for i in 0..h {
                let orow = &mut out[(o * ho + 2 * i + a) * wo..][..wo];
                for j in 0..w {
                    orow[2 * j + bb] = src[i * w + j] + bo;
                }
            }
        }
    }
}

/// Max-pool 3x3, stride 2, padding 1 (padding acts as −inf) of
/// `x (c, h, w)` into `out (c, (h−1)/2+1, (w−1)/2+1)`.
pub fn max_pool3x3_s2_p1(x: &[f32], c: usize, h: usize, w: usize, out: &mut [f32]) {
    let ho = (h - 1) / 2 + 1;
    let wo = (w - 1) / 2 + 1;
    for ch in 0..c {
        for yo in 0..ho {
            for xo in 0..wo {
                let mut m = f32::NEG_INFINITY;
                for ky in 0..3 {
                    let yi = (2 * yo + ky) as isize - 1;
                    if yi < 0 || yi >= h as isize {
                        continue;
                    }
                    for kx in 0..3 {
                        let xi = (2 * xo + kx) as isize - 1;
                        if xi < 0 || xi >= w as isize {
                            continue;
                        }
                        m = m.max(x[(ch * h + yi as usize) * w + xi as usize]);
                    }
                }
                out[(ch * ho + yo) * wo + xo] = m;
            }
        }
    }
}

/// Average pool with kernel = stride = `k` (floor: remainder dropped) of
/// `x (c, h, w)` into `out (c, h/k, w/k)`.
pub fn avg_pool_chw(x: &[f32], c: usize, h: usize, w: usize, k: usize, out: &mut [f32]) {
    let (ho, wo) = (h / k, w / k);
    let inv = 1.0 / (k * k) as f32;
    for ch in 0..c {
        for yo in 0..ho {
            for xo in 0..wo {
                let mut s = 0.0;
                for ky in 0..k {
                    for kx in 0..k {
                        s += x[(ch * h + yo * k + ky) * w + xo * k + kx];
                    }
                }
                out[(ch * ho + yo) * wo + xo] = s * inv;
            }
        }
    }
}

/// Average pool with kernel = stride = `k` (floor) of a channel-last token
/// map `x (h, w, c)` into `out (h/k, w/k, c)`.
pub fn avg_pool_hwc(x: &[f32], h: usize, w: usize, c: usize, k: usize, out: &mut [f32]) {
    let (ho, wo) = (h / k, w / k);
    let inv = 1.0 / (k * k) as f32;
    let _ = h;
    for yo in 0..ho {
        for xo in 0..wo {
            let o = &mut out[(yo * wo + xo) * c..][..c];
            o.fill(0.0);
            for ky in 0..k {
                for kx in 0..k {
                    let s = &x[((yo * k + ky) * w + xo * k + kx) * c..][..c];
                    crate::simd::axpy(1.0, s, o);
                }
            }
            for a in o.iter_mut() {
                *a *= inv;
            }
        }
    }
}
