//! Inference-time extension of a temporal embedding.

use alloc::vec;
use alloc::vec::Vec;
use trackon_kernels::resize::interp_linear_1d_ac;

/// Extends a temporal embedding `te (k + 1, d)` — `k` "past" rows then one
/// "now" row — to `(ki + 1, d)`: the past rows are linearly interpolated along
/// the slot axis to `ki` rows (`align_corners=True`, as the reference's
/// `F.interpolate(mode="linear")`), the "now" row is kept.
///
/// # Panics
/// If `te.len() != (k + 1)·d`, or `k` or `ki` is zero.
pub fn extend_time_embedding(te: &[f32], k: usize, d: usize, ki: usize) -> Vec<f32> {
    assert_eq!(te.len(), (k + 1) * d, "extend_time_embedding: shape");
    assert!(k > 0 && ki > 0, "extend_time_embedding: empty memory");
    // (k, d) rows -> (d, k) channels for the 1-D interpolation.
    let mut chans = vec![0.0f32; d * k];
    for j in 0..k {
        for c in 0..d {
            chans[c * k + j] = te[j * d + c];
        }
    }
    let mut out_chans = vec![0.0f32; d * ki];
    interp_linear_1d_ac(&chans, d, k, ki, &mut out_chans);
    let mut out = vec![0.0f32; (ki + 1) * d];
    for j in 0..ki {
        for c in 0..d {
            out[j * d + c] = out_chans[c * ki + j];
        }
    }
    out[ki * d..].copy_from_slice(&te[k * d..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_identity_and_now_row_is_kept() {
        let te: Vec<f32> = (0..5 * 3).map(|i| i as f32 * 0.5).collect();
        assert_eq!(extend_time_embedding(&te, 4, 3, 4), te);
        let ext = extend_time_embedding(&te, 4, 3, 7);
        assert_eq!(&ext[7 * 3..], &te[4 * 3..]);
        // Endpoints of the past rows are preserved (align_corners=True).
        assert_eq!(&ext[..3], &te[..3]);
        assert_eq!(&ext[6 * 3..7 * 3], &te[3 * 3..4 * 3]);
    }

    #[test]
    fn linear_rows_stay_linear() {
        // Past rows 0, 1, 2 (d = 1) extended to 5 rows: 0, .5, 1, 1.5, 2.
        let te = [0.0, 1.0, 2.0, 9.0];
        let ext = extend_time_embedding(&te, 3, 1, 5);
        for (a, b) in ext.iter().zip([0.0, 0.5, 1.0, 1.5, 2.0, 9.0]) {
            assert!((a - b).abs() < 1e-6, "{ext:?}");
        }
    }
}
