//! Convolutions and pooling on channel-major `(C, H, W)` maps, plus
//! average pooling of channel-last token maps.

use crate::Par;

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
    let _ = par;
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
    for o in 0..cout {
        let b = bias.map_or(0.0, |b| b[o]);
        for i in 0..h {
            for j in 0..w {
                for a in 0..2 {
                    for bb in 0..2 {
                        let mut s = 0.0;
                        for c in 0..cin {
                            s += x[(c * h + i) * w + j] * weight[((c * cout + o) * 2 + a) * 2 + bb];
                        }
                        out[(o * ho + 2 * i + a) * wo + 2 * j + bb] = s + b;
                    }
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
                    for (a, b) in o.iter_mut().zip(s) {
                        *a += b;
                    }
                }
            }
            for a in o.iter_mut() {
                *a *= inv;
            }
        }
    }
}
