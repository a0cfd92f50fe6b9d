//! timm's load-time position-embedding resample (`resample_abs_pos_embed`):
//! torch's **antialiased** bicubic (`F.interpolate(mode="bicubic",
//! antialias=True)`), a separable cubic with a = −0.5.

/// Keys' cubic convolution with `a = −0.5` (torch's `aa_filter` of
/// `HelperInterpCubic`).
fn aa_cubic(x: f32) -> f32 {
    const A: f32 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

/// Taps of one output index along an axis: first input index and weights.
struct Taps {
    start: usize,
    weights: Vec<f32>,
}

/// Torch's `_compute_weights_aa` for `input → output` along one axis
/// (`align_corners=False`): `scale = in/out`, support `2·max(1, scale)`,
/// taps at `(j − centre + 0.5) / max(1, scale)` with
/// `centre = scale·(i + 0.5)`, weights normalised per output index; taps
/// outside the input are dropped (not clamped).
fn axis_taps(input: usize, output: usize) -> Vec<Taps> {
    let scale = input as f32 / output as f32;
    let support = if scale >= 1.0 {
        (4.0 * 0.5) * scale as f64
    } else {
        4.0 * 0.5
    };
    let invscale: f32 = if scale >= 1.0 { 1.0 / scale } else { 1.0 };
    (0..output)
        .map(|i| {
            let center = (scale as f64 * (i as f64 + 0.5)) as f32;
            let xmin = ((center as f64 - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center as f64 + support + 0.5) as i64).min(input as i64);
            let size = (xmax - xmin as i64).max(0) as usize;
            let mut weights: Vec<f32> = (0..size)
                .map(|j| {
                    let t = ((j + xmin) as f32 - center) as f64 + 0.5;
                    aa_cubic((t * invscale as f64) as f32)
                })
                .collect();
            let total: f32 = weights.iter().sum();
            if total != 0.0 {
                for w in &mut weights {
                    *w /= total;
                }
            }
            Taps {
                start: xmin,
                weights,
            }
        })
        .collect()
}

/// Antialiased bicubic resize of a channel-last grid `x (h·w, c)` to
/// `(ho·wo, c)`: the width pass first, then the height pass, each skipped
/// when its size is unchanged (torch's separable order).
pub fn resize_antialiased_bicubic(
    x: &[f32],
    (h, w): (usize, usize),
    c: usize,
    (ho, wo): (usize, usize),
) -> Vec<f32> {
    // (h, wo, c) after the width pass
    let horizontal = if w == wo {
        x.to_vec()
    } else {
        let taps = axis_taps(w, wo);
        let mut out = vec![0.0f32; h * wo * c];
        for y in 0..h {
            for (xo, t) in taps.iter().enumerate() {
                let dst = &mut out[(y * wo + xo) * c..][..c];
                for (j, &wt) in t.weights.iter().enumerate() {
                    let src = &x[(y * w + t.start + j) * c..][..c];
                    if j == 0 {
                        for (d, s) in dst.iter_mut().zip(src) {
                            *d = s * wt;
                        }
                    } else {
                        for (d, s) in dst.iter_mut().zip(src) {
                            *d += s * wt;
                        }
                    }
                }
            }
        }
        out
    };
    if h == ho {
        return horizontal;
    }
    // (ho, wo, c) after the height pass
    let taps = axis_taps(h, ho);
    let mut out = vec![0.0f32; ho * wo * c];
    for (yo, t) in taps.iter().enumerate() {
        let dst = &mut out[yo * wo * c..][..wo * c];
        for (j, &wt) in t.weights.iter().enumerate() {
            let src = &horizontal[(t.start + j) * wo * c..][..wo * c];
            if j == 0 {
                for (d, s) in dst.iter_mut().zip(src) {
                    *d = s * wt;
                }
            } else {
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += s * wt;
                }
            }
        }
    }
    out
}

/// The position embedding `pos (1, prefix + G², D)` for a `(hf, wf)` token
/// grid, as timm's `checkpoint_filter_fn` leaves it: unchanged when the
/// token counts already agree, else the `G × G` grid resampled and the
/// `prefix` rows kept as they are. Returns `(prefix + hf·wf, D)`.
pub fn resample_pos_embed(
    pos: &[f32],
    prefix: usize,
    grid: usize,
    d: usize,
    (hf, wf): (usize, usize),
) -> Vec<f32> {
    if grid * grid == hf * wf {
        return pos.to_vec();
    }
    let mut out = pos[..prefix * d].to_vec();
    out.extend(resize_antialiased_bicubic(
        &pos[prefix * d..],
        (grid, grid),
        d,
        (hf, wf),
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_identity_when_same_size() {
        for (i, o) in [(37, 32), (14, 16), (5, 3), (3, 7)] {
            for t in axis_taps(i, o) {
                let s: f32 = t.weights.iter().sum();
                assert!((s - 1.0).abs() < 1e-5, "{i}->{o}: {s}");
                assert!(t.start + t.weights.len() <= i);
            }
        }
        let x: Vec<f32> = (0..12).map(|v| v as f32).collect();
        assert_eq!(resize_antialiased_bicubic(&x, (3, 4), 1, (3, 4)), x);
    }

    #[test]
    fn constant_stays_constant() {
        let x = vec![2.5f32; 6 * 6 * 2];
        let y = resize_antialiased_bicubic(&x, (6, 6), 2, (4, 9));
        assert_eq!(y.len(), 4 * 9 * 2);
        assert!(y.iter().all(|v| (v - 2.5).abs() < 1e-5));
    }
}
