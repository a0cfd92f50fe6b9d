//! Frame preprocessing: raw RGB bytes to the normalised model input.

use trackon_kernels::resize::resize_bilinear;
use trackon_kernels::scratch::Buf;

/// Raw RGB `u8` frame `(hraw, wraw, 3)` → `(3, hin, win)` model input:
/// `/255`, bilinear resize (`align_corners=False`, no antialias), then
/// `(x − mean) / std` per channel.
///
/// Panics if `raw.len() != hraw·wraw·3`.
pub fn preprocess(
    raw: &[u8],
    hraw: usize,
    wraw: usize,
    (hin, win): (usize, usize),
    mean: &[f32; 3],
    std: &[f32; 3],
) -> Buf<f32> {
    assert_eq!(
        raw.len(),
        hraw * wraw * 3,
        "preprocess: frame is not {hraw}x{wraw}x3"
    );
    // (3, hraw, wraw) in [0, 1]
    let plane = hraw * wraw;
    let mut chw = Buf::<f32>::zeros(3 * plane);
    for (i, px) in raw.chunks_exact(3).enumerate() {
        for (ch, &v) in px.iter().enumerate() {
            chw[ch * plane + i] = v as f32 / 255.0;
        }
    }
    // (3, hin, win)
    let mut out = Buf::<f32>::zeros(3 * hin * win);
    resize_bilinear(&chw, 3, hraw, wraw, hin, win, false, &mut out);
    for (ch, plane) in out.chunks_exact_mut(hin * win).enumerate() {
        for v in plane {
            *v = (*v - mean[ch]) / std[ch];
        }
    }
    out
}
