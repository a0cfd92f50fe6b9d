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
///
/// Dense 3×3 stride-1 padding-1 convolutions with 32 or more input and
/// output channels run by Winograd F(2×2, 3×3) (16 products per output
/// tile and channel pair instead of 36; its float32 error against a
/// float64 direct sum is below the direct float32 sum's, see
/// `tests/winograd.rs`); `TRACKON_NO_OPT=winograd` gives the tap-shifted
/// GEMMs instead.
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
    let threads = par.threads().min(ho);
    if cv.stride == 1
        && (cv.kh, cv.kw, cv.pad) == (3, 3, 1)
        && crate::winograd::serves(cv.cin, cv.cout)
        && crate::cpu::opt_enabled("winograd")
    {
        return crate::winograd::conv3x3_s1(
            x,
            h,
            w,
            cv.cin,
            cv.cout,
            weight,
            bias,
            out,
            threads.max(1),
        );
    }
    if cv.stride == 1 && cv.kh * cv.kw > 1 && plane > 0 && crate::cpu::opt_enabled("conv_taps") {
        return conv2d_taps(x, h, w, cv, weight, bias, out, threads.max(1));
    }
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
    // Banded only where the weight is small: every band packs it again.
    if threads > 1 && cv.cout * kk * 4 <= BAND_WEIGHT_BYTES && crate::cpu::opt_enabled("conv_bands")
    {
        return conv2d_gemm_bands(x, h, w, cv, &wmat, out, threads);
    }
    let band = (IM2COL_BYTES / 4 / (kk * wo).max(1)).clamp(1, ho);
    // pooled, contents stale: every element of the band's `kk × ncol` block
    // is written below before the GEMM reads it
    let mut col = Buf::<f32>::scratch(kk * band * wo);
    for y0 in (0..ho).step_by(band) {
        let rows = (ho - y0).min(band);
        let ncol = rows * wo;
        im2col_band(x, h, w, cv, y0, rows, wo, &mut col[..kk * ncol]);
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

/// Bytes of im2col scratch one band of [`conv2d_gemm_bands`] uses at most
/// (its column block then stays in L2 for the GEMM that reads it), unless
/// that is less than [`BAND_MIN_COLS`] output pixels.
const BAND_BYTES: usize = 256 << 10;
/// Output pixels a band of [`conv2d_gemm_bands`] has at least (where the
/// map has them): fewer make each band's GEMM too narrow for its packing.
const BAND_MIN_COLS: usize = 256;
/// Largest weight (bytes) for which [`conv2d`] runs banded: each band's
/// GEMM packs the whole weight again.
const BAND_WEIGHT_BYTES: usize = 320 << 10;

/// [`conv2d_gemm`] with the output rows dealt out to `threads` threads in
/// bands: each thread builds the im2col block of its own band (L2-sized)
/// and runs a one-thread GEMM into that band's rows, so the im2col runs in
/// parallel and its block is read from cache (`TRACKON_NO_OPT=conv_bands`:
/// one im2col block of 4 MiB at a time, on the calling thread, and a
/// threaded GEMM). `out` already holds the bias (the GEMM adds to it).
fn conv2d_gemm_bands(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    wmat: &MatRef<'_>,
    out: &mut [f32],
    threads: usize,
) {
    let (ho, wo) = cv.out_size(h, w);
    let kk = cv.cin * cv.kh * cv.kw;
    let plane = ho * wo;
    let by_bytes = BAND_BYTES / 4 / (kk * wo).max(1);
    let band = by_bytes.max(BAND_MIN_COLS.div_ceil(wo.max(1))).clamp(1, ho);
    let (band, bands, t, last) = band_rounds(ho, band, threads);
    let col_len = kk * band * wo;
    // Each band's GEMM packs into its own part of the one pooled buffer,
    // taken here: scratch taken inside the jobs would depend on how many
    // ran at once, and a pool warmed by jobs that happened to run one after
    // another would miss when they overlap.
    let gemm_len =
        crate::gemm::gemm_seq_scratch_len(cv.cout, band * wo, kk, crate::gemm::Tile::Best).max(
            crate::gemm::gemm_seq_scratch_len(cv.cout, last * wo, kk, crate::gemm::Tile::Best),
        );
    let chunk = col_len + gemm_len;
    // pooled, contents stale: each thread's im2col writes every element its
    // GEMM then reads, and the GEMM's packing writes what it reads
    let mut cols = Buf::<f32>::scratch(t * chunk);
    // (cout, plane) the whole output; each band writes its rows of it
    let c_all = crate::gemm::CPtr {
        ptr: out.as_mut_ptr(),
        rs: plane,
        cs: 1,
    };
    let job = |idx: usize, chunk: &mut [f32]| {
        let (col, pack) = chunk.split_at_mut(col_len);
        for bi in bands * idx / t..bands * (idx + 1) / t {
            let y0 = bi * band;
            let rows = (ho - y0).min(band);
            let ncol = rows * wo;
            im2col_band(x, h, w, cv, y0, rows, wo, &mut col[..kk * ncol]);
            let cm = MatRef::row_major(&col[..kk * ncol], kk, ncol);
            let c = c_all.offset(y0 * wo);
            // SAFETY: C is rows y0..y0+rows of every output plane
            // (`cout × ncol` at row stride `plane` from `y0·wo`), inside
            // `out` (`cout · plane` floats, asserted by conv2d); bands are
            // disjoint and each is written by one job only, and `out` is
            // exclusively borrowed for the whole call.
            unsafe {
                crate::gemm::gemm_cptr_seq(
                    1.0,
                    wmat,
                    &cm,
                    1.0,
                    c,
                    cv.cout,
                    ncol,
                    &crate::gemm::Epilogue::NONE,
                    crate::gemm::Tile::Best,
                    pack,
                )
            };
        }
    };
    crate::par::run_chunks_mut(t, &mut cols, chunk, &job);
}

/// Bands of at most `band` (≥ 1) of `ho` output rows for `threads` threads:
/// whole rounds of bands over the threads, then the rows spread evenly.
/// Returns `(band, bands, workers, rows of the last band)`.
pub(crate) fn band_rounds(ho: usize, band: usize, threads: usize) -> (usize, usize, usize, usize) {
    let bands = ho.div_ceil(band).div_ceil(threads) * threads;
    let band = ho.div_ceil(bands.min(ho));
    let bands = ho.div_ceil(band);
    (band, bands, threads.min(bands), ho - (bands - 1) * band)
}

/// Bytes of the wide output block one band of [`conv2d_taps`] accumulates
/// in (kept in L2 across the `kh·kw` tap products).
const TAPS_C_BYTES: usize = 512 << 10;

/// Stride-1 dense convolution as `kh·kw` shifted products, without im2col:
/// each band of output rows copies its input rows once, zero-padded, into
/// `xp (cin, rows + kh − 1, wp)` (`wp = w + 2·pad`, plus `kw − 1` floats of
/// slack), and accumulates `C (cout, rows·wp) += W_t (cout, cin) ·
/// xp[:, ky·wp + kx ..]` over the taps `t = (ky, kx)`: the column `y·wp + x`
/// of `C` is output pixel `(y0 + y, x)` for `x < wo`; the `kw − 1` columns
/// past `wo` of each row read across the row's end and are dropped. Every
/// valid output sums the same products as the im2col GEMM (over `cin`
/// within a tap, then tap by tap), so only the float summation order
/// differs. Bands are dealt out to `threads` threads, each with one-thread
/// GEMMs into its own L2-sized `C` (`TRACKON_NO_OPT=conv_taps`: the im2col
/// paths). Every output element is written (`C` starts from the bias).
#[allow(clippy::too_many_arguments)]
fn conv2d_taps(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    threads: usize,
) {
    let (ho, wo) = cv.out_size(h, w);
    let (cin, cout, taps) = (cv.cin, cv.cout, cv.kh * cv.kw);
    let plane = ho * wo;
    let wp = w + 2 * cv.pad;
    let by_bytes = TAPS_C_BYTES / 4 / (cout * wp).max(1);
    let (band, bands, t, last) = band_rounds(ho, by_bytes.clamp(1, ho), threads);
    let xp_plane = (band + cv.kh - 1) * wp;
    let xp_len = cin * xp_plane + cv.kw - 1;
    let c_len = cout * band * wp;
    let gemm_len =
        crate::gemm::gemm_seq_scratch_len(cout, band * wp, cin, crate::gemm::Tile::Best).max(
            crate::gemm::gemm_seq_scratch_len(cout, last * wp, cin, crate::gemm::Tile::Best),
        );
    let chunk = xp_len + c_len + gemm_len;
    // (taps, cout, cin) the weight tap-major, then every worker's scratch,
    // all taken here (requests inside the jobs would depend on how many ran
    // at once); pooled, contents stale: every element is written before it
    // is read (the slack is zeroed with the padding)
    let wt_len = taps * cout * cin;
    let mut buf = Buf::<f32>::scratch(wt_len + t * chunk);
    let (wt, work) = buf.split_at_mut(wt_len);
    for (o, wrow) in weight.chunks_exact(cin * taps).take(cout).enumerate() {
        for (c, wc) in wrow.chunks_exact(taps).enumerate() {
            for (tap, &v) in wc.iter().enumerate() {
                wt[(tap * cout + o) * cin + c] = v;
            }
        }
    }
    let wt: &[f32] = wt;
    let out_ptr = crate::gemm::CPtr {
        ptr: out.as_mut_ptr(),
        rs: plane,
        cs: 1,
    };
    let job = |idx: usize, chunk: &mut [f32]| {
        let (xp, rest) = chunk.split_at_mut(xp_len);
        let (cw, pack) = rest.split_at_mut(c_len);
        for bi in bands * idx / t..bands * (idx + 1) / t {
            let y0 = bi * band;
            let rows = (ho - y0).min(band);
            let hb = rows + cv.kh - 1;
            pad_rows(x, h, w, cin, cv.pad, y0, hb, xp_plane, &mut xp[..]);
            let ncol = rows * wp;
            // C starts from the bias
            for (o, crow) in cw[..cout * ncol].chunks_exact_mut(ncol).enumerate() {
                crow.fill(bias.map_or(0.0, |b| b[o]));
            }
            let c = crate::gemm::CPtr {
                ptr: cw.as_mut_ptr(),
                rs: ncol,
                cs: 1,
            };
            for tap in 0..taps {
                let (ky, kx) = (tap / cv.kw, tap % cv.kw);
                let a = MatRef::row_major(&wt[tap * cout * cin..(tap + 1) * cout * cin], cout, cin);
                let off = ky * wp + kx;
                let b = MatRef {
                    data: &xp[off..],
                    rows: cin,
                    cols: ncol,
                    rs: xp_plane,
                    cs: 1,
                };
                // SAFETY: C is this job's own `cw` block, `cout × ncol` at
                // row stride `ncol` (`c_len ≥ cout · ncol` floats),
                // exclusively borrowed here.
                unsafe {
                    crate::gemm::gemm_cptr_seq(
                        1.0,
                        &a,
                        &b,
                        1.0,
                        c,
                        cout,
                        ncol,
                        &crate::gemm::Epilogue::NONE,
                        crate::gemm::Tile::Best,
                        pack,
                    )
                };
            }
            for o in 0..cout {
                for y in 0..rows {
                    let src = &cw[o * ncol + y * wp..][..wo];
                    // SAFETY: row `y0 + y < ho` of plane `o < cout` of `out`
                    // (`cout · plane` floats, asserted by conv2d); bands are
                    // disjoint rows, each written by one job only, and `out`
                    // is exclusively borrowed for the whole call.
                    unsafe {
                        core::ptr::copy_nonoverlapping(
                            src.as_ptr(),
                            out_ptr.offset(o * plane + (y0 + y) * wo).ptr,
                            wo,
                        )
                    };
                }
            }
        }
    };
    crate::par::run_chunks_mut(t, work, chunk, &job);
}

/// Input rows `y0 − pad .. y0 − pad + hb` of every channel of `x (cin, h, w)`
/// into `xp`: channel `c` at `c · xp_plane`, rows of `w + 2·pad` with zero
/// borders, zero rows outside the map, and the tail of `xp` past the last
/// channel zeroed.
#[allow(clippy::too_many_arguments)]
fn pad_rows(
    x: &[f32],
    h: usize,
    w: usize,
    cin: usize,
    pad: usize,
    y0: usize,
    hb: usize,
    xp_plane: usize,
    xp: &mut [f32],
) {
    let wp = w + 2 * pad;
    for c in 0..cin {
        let dst = &mut xp[c * xp_plane..(c + 1) * xp_plane];
        for (r, d) in dst[..hb * wp].chunks_exact_mut(wp).enumerate() {
            let yi = (y0 + r) as isize - pad as isize;
            if yi < 0 || yi >= h as isize {
                d.fill(0.0);
                continue;
            }
            d[..pad].fill(0.0);
            d[pad + w..].fill(0.0);
            d[pad..pad + w].copy_from_slice(&x[(c * h + yi as usize) * w..][..w]);
        }
        dst[hb * wp..].fill(0.0);
    }
    xp[cin * xp_plane..].fill(0.0);
}

/// The im2col block of output rows `y0..y0+rows`: `col (kk, rows·wo)`,
/// row `(c, ky, kx)`, column `(y − y0)·wo + xo`, zeros where the tap falls
/// in the padding.
#[allow(clippy::too_many_arguments)]
fn im2col_band(
    x: &[f32],
    h: usize,
    w: usize,
    cv: &Conv2d,
    y0: usize,
    rows: usize,
    wo: usize,
    col: &mut [f32],
) {
    let ncol = rows * wo;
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

/// Depthwise 3x3 convolution, stride 1, zero padding 1, of a channel-last
/// map: `out (h·w, c) = bias + Σ_taps w[tap] ⊙ x[p + tap]` for
/// `x (h·w, c)` (row-major grid), `weight_t (9, c)` (tap `ky·3 + kx`
/// first: the PyTorch `(c, 1, 3, 3)` weight transposed) and `bias (c)`.
/// Each output starts from the bias and adds the in-bounds taps in
/// `(ky, kx)` order, as [`conv2d`] does on the channel-major map; the
/// channel loop is contiguous (vectorised by the compiler). Output rows are
/// dealt out to `par`'s threads.
#[allow(clippy::too_many_arguments)]
pub fn depthwise3x3_hwc(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    weight_t: &[f32],
    bias: &[f32],
    out: &mut [f32],
    par: Par,
) {
    let plane = h * w;
    assert!(
        x.len() >= plane * c
            && out.len() >= plane * c
            && weight_t.len() >= 9 * c
            && bias.len() >= c,
        "depthwise3x3_hwc: shapes"
    );
    if plane == 0 || c == 0 {
        return;
    }
    let row = |yo: usize, dst: &mut [f32]| {
        for xo in 0..w {
            let o = &mut dst[xo * c..(xo + 1) * c];
            o.copy_from_slice(&bias[..c]);
            for ky in 0..3 {
                let yi = yo as isize + ky as isize - 1;
                if yi < 0 || yi >= h as isize {
                    continue;
                }
                for kx in 0..3 {
                    let xi = xo as isize + kx as isize - 1;
                    if xi < 0 || xi >= w as isize {
                        continue;
                    }
                    let src = &x[(yi as usize * w + xi as usize) * c..][..c];
                    let wt = &weight_t[(ky * 3 + kx) * c..][..c];
                    for ((ov, &xv), &wv) in o.iter_mut().zip(src).zip(wt) {
                        *ov += wv * xv;
                    }
                }
            }
        }
    };
    let t = par.threads().min(h);
    if t > 1 {
        let band = h.div_ceil(t);
        let job = |i: usize, dst: &mut [f32]| {
            for (r, d) in dst.chunks_exact_mut(w * c).enumerate() {
                row(i * band + r, d);
            }
        };
        crate::par::run_bands_mut(&mut out[..plane * c], band * w * c, &job);
    } else {
        for (yo, dst) in out[..plane * c].chunks_exact_mut(w * c).enumerate() {
            row(yo, dst);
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
    let plane = ho * wo;
    for (o, dst) in out[..cout * plane].chunks_exact_mut(plane).enumerate() {
        scatter_2x2(&y, o, h, w, bias.map_or(0.0, |b| b[o]), dst);
    }
}

/// The output plane `dst (2h, 2w)` of channel `o` of a 2x2/s2 transposed
/// convolution from its GEMM rows `y (cout·4, h·w)` (row `o·4 + 2a + b`):
/// `dst[2i+a, 2j+b] = y[o·4 + 2a + b, i·w + j] + bo`.
fn scatter_2x2(y: &[f32], o: usize, h: usize, w: usize, bo: f32, dst: &mut [f32]) {
    let (hw, wo) = (h * w, 2 * w);
    for ab in 0..4 {
        let (a, bb) = (ab / 2, ab % 2);
        let src = &y[(o * 4 + ab) * hw..(o * 4 + ab + 1) * hw];
        for i in 0..h {
            let orow = &mut dst[(2 * i + a) * wo..][..wo];
            for j in 0..w {
                orow[2 * j + bb] = src[i * w + j] + bo;
            }
        }
    }
}

/// [`conv_transpose2x2_s2`] of channel-last tokens, with the sum and the
/// BatchNorm that follow it in the ViT-Adapter's `f1` head fused into the
/// scatter, on `par` threads:
/// `out (cout, 2h, 2w) = bn(convT(x) + bias + add)` for `x (h·w, cin)`
/// tokens (row-major grid), `add (cout, 2h, 2w)` and `bn` optional. Each
/// element takes the same operations in the same order as
/// `conv_transpose2x2_s2` of the transposed map, then `+= add`, then
/// [`crate::norm::batch_norm_chw`].
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2x2_s2_tokens(
    x: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    cout: usize,
    bias: Option<&[f32]>,
    add: Option<&[f32]>,
    bn: Option<&crate::norm::BatchNorm<'_>>,
    out: &mut [f32],
    par: Par,
) {
    let (ho, wo) = (2 * h, 2 * w);
    let hw = h * w;
    assert!(
        x.len() >= cin * hw && weight.len() >= cin * cout * 4 && out.len() >= cout * ho * wo,
        "conv_transpose2x2_s2_tokens: shapes"
    );
    assert!(
        add.is_none_or(|a| a.len() >= cout * ho * wo),
        "conv_transpose2x2_s2_tokens: addend too short"
    );
    if cout == 0 || hw == 0 {
        return;
    }
    // y (cout·4, h·w) = Wᵀ (cout·4, cin) · xᵀ (cin, h·w), row o·4 + 2a + b;
    // xᵀ is the token matrix read column-wise (no transposed copy).
    // pooled, contents stale: the GEMM (beta = 0) overwrites all of it
    let mut y = Buf::<f32>::scratch(cout * 4 * hw);
    let wt = MatRef {
        data: &weight[..cin * cout * 4],
        rows: cout * 4,
        cols: cin,
        rs: 1,
        cs: cout * 4,
    };
    let xt = MatRef {
        data: &x[..cin * hw],
        rows: cin,
        cols: hw,
        rs: 1,
        cs: cin,
    };
    gemm(
        1.0,
        wt,
        xt,
        0.0,
        MatMut::row_major(&mut y, cout * 4, hw),
        par,
    );
    let plane = ho * wo;
    let y = &y[..];
    let job = |o: usize, dst: &mut [f32]| {
        scatter_2x2(y, o, h, w, bias.map_or(0.0, |b| b[o]), dst);
        if let Some(add) = add {
            for (v, a) in dst.iter_mut().zip(&add[o * plane..(o + 1) * plane]) {
                *v += a;
            }
        }
        if let Some(bn) = bn {
            crate::norm::batch_norm_plane(dst, o, bn);
        }
    };
    if par.threads() > 1 {
        crate::par::run_chunks_mut(cout, &mut out[..cout * plane], plane, &job);
    } else {
        for (o, dst) in out[..cout * plane].chunks_exact_mut(plane).enumerate() {
            job(o, dst);
        }
    }
}

/// Max-pool 3x3, stride 2, padding 1 (padding acts as −inf) of
/// `x (c, h, w)` into `out (c, (h−1)/2+1, (w−1)/2+1)`, channels spread over
/// `par`'s threads, each output row from its three input rows without
/// per-tap bounds checks (switch `pool_rows`; off, the per-tap
/// [`max_pool3x3_s2_p1_scalar`]). Both take the taps in the same order
/// (row by row, left to right, from −inf), so they agree bit for bit.
pub fn max_pool3x3_s2_p1(x: &[f32], c: usize, h: usize, w: usize, out: &mut [f32], par: Par) {
    if h == 0 || w == 0 || c == 0 {
        return;
    }
    if !crate::cpu::opt_enabled("pool_rows") {
        return max_pool3x3_s2_p1_scalar(x, c, h, w, out);
    }
    let ho = (h - 1) / 2 + 1;
    let wo = (w - 1) / 2 + 1;
    assert!(x.len() >= c * h * w, "max_pool: input too short");
    assert!(out.len() >= c * ho * wo, "max_pool: output too short");
    let job = |ch: usize, o: &mut [f32]| {
        let plane = &x[ch * h * w..(ch + 1) * h * w];
        for (yo, orow) in o.chunks_exact_mut(wo).enumerate() {
            orow.fill(f32::NEG_INFINITY);
            // input rows 2yo−1, 2yo, 2yo+1 inside the map
            let lo = (2 * yo).saturating_sub(1);
            let hi = (2 * yo + 2).min(h);
            for row in plane[lo * w..hi * w].chunks_exact(w) {
                max3_s2_into(row, orow);
            }
        }
    };
    crate::par::run_chunks_on(par, c, &mut out[..c * ho * wo], ho * wo, &job);
}

/// `m[xo] ← max(m[xo], row[2xo−1], row[2xo], row[2xo+1])`, the taps inside
/// the row, left to right (`m.len() = (row.len()−1)/2+1`).
fn max3_s2_into(row: &[f32], m: &mut [f32]) {
    let w = row.len();
    let wo = m.len();
    m[0] = m[0].max(row[0]);
    if w > 1 {
        m[0] = m[0].max(row[1]);
    }
    // interior outputs 1..w/2: all three taps inside (2xo + 1 < w)
    let full = w / 2;
    for (xo, mv) in m.iter_mut().enumerate().take(full).skip(1) {
        let t = &row[2 * xo - 1..2 * xo + 2];
        *mv = mv.max(t[0]).max(t[1]).max(t[2]);
    }
    // odd w: the last output's right tap falls off the row
    if full < wo && wo > 1 {
        let xo = wo - 1;
        m[xo] = m[xo].max(row[2 * xo - 1]).max(row[2 * xo]);
    }
}

/// Per-tap max-pool 3x3, stride 2, padding 1: the reference the row-wise
/// [`max_pool3x3_s2_p1`] is tested against.
pub fn max_pool3x3_s2_p1_scalar(x: &[f32], c: usize, h: usize, w: usize, out: &mut [f32]) {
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
    avg_pool_hwc_rows(x, w, c, k, 0, &mut out[..ho * wo * c]);
}

/// [`avg_pool_hwc`] with its output rows dealt out in bands to `par`'s
/// threads (switch `pool_hwc_par`): each output is the same sum in the same
/// order, so the bits are those of the one-thread pool.
pub fn avg_pool_hwc_on(
    x: &[f32],
    h: usize,
    w: usize,
    c: usize,
    k: usize,
    out: &mut [f32],
    par: Par,
) {
    let (ho, wo) = (h / k, w / k);
    let row = wo * c;
    let t = par.threads().min(ho);
    if t <= 1 || row == 0 || !crate::cpu::opt_enabled("pool_hwc_par") {
        return avg_pool_hwc(x, h, w, c, k, out);
    }
    // bands of whole output rows, one per thread
    let rows_per = ho.div_ceil(t);
    let job = |band: usize, o: &mut [f32]| avg_pool_hwc_rows(x, w, c, k, band * rows_per, o);
    par.install(|| crate::par::run_bands_mut(&mut out[..ho * row], rows_per * row, &job));
}

/// Output rows `y0..` of [`avg_pool_hwc`] (as many as `out` holds, `out`
/// a whole number of `(w/k, c)` rows) from the `(·, w, c)` map `x`.
fn avg_pool_hwc_rows(x: &[f32], w: usize, c: usize, k: usize, y0: usize, out: &mut [f32]) {
    let wo = w / k;
    let inv = 1.0 / (k * k) as f32;
    if wo == 0 || c == 0 {
        return;
    }
    for (r, orow) in out.chunks_exact_mut(wo * c).enumerate() {
        let yo = y0 + r;
        for xo in 0..wo {
            let o = &mut orow[xo * c..][..c];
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
