//! Layout changes: the transpose between channel-last token lists
//! `(H·W, C)` and channel-major maps `(C, H, W)`.

use crate::Par;
use crate::scratch::Buf;

/// Side of the square tiles [`transpose`] moves at a time: a 32×32 tile of
/// f32 reads 32 rows of two cache lines and writes 32 rows of two lines, so
/// that both sides stay in L1.
const TILE: usize = 32;

/// Transpose of a row-major `(rows, cols)` matrix `x` → `(cols, rows)`.
///
/// Tiled (32 × 32 tiles), its output rows in bands over `par`'s threads;
/// bit-identical to [`transpose_naive`] (it only moves values), which
/// `TRACKON_NO_OPT=transpose_tiled` selects instead.
///
/// # Panics
/// If `x.len() != rows·cols`.
pub fn transpose(x: &[f32], rows: usize, cols: usize, par: Par) -> Buf<f32> {
    assert_eq!(x.len(), rows * cols, "transpose: x shape");
    if !crate::cpu::opt_enabled("transpose_tiled") {
        return transpose_naive(x, rows, cols);
    }
    let mut y = Buf::<f32>::for_overwrite(rows * cols);
    if rows == 0 || cols == 0 {
        return y;
    }
    // (cols, rows) bands of whole tiles of output rows (input columns),
    // about two per thread, so that uneven bands even out
    let threads = par.threads();
    let tiles = cols.div_ceil(TILE);
    let band_tiles = if threads > 1 && rows * cols >= 1 << 16 {
        tiles.div_ceil(2 * threads).max(1)
    } else {
        tiles
    };
    let band = band_tiles * TILE;
    let job = |b: usize, out: &mut [f32]| {
        let c0 = b * band;
        let nc = out.len() / rows;
        transpose_band(x, rows, cols, c0, nc, out);
    };
    if band_tiles < tiles {
        par.install(|| crate::par::run_bands_mut(&mut y, band * rows, &job));
    } else {
        job(0, &mut y);
    }
    y
}

/// Output rows `c0..c0 + nc` of the transpose of `x (rows, cols)` into
/// `out (nc, rows)`, tile by tile.
fn transpose_band(x: &[f32], rows: usize, cols: usize, c0: usize, nc: usize, out: &mut [f32]) {
    for r0 in (0..rows).step_by(TILE) {
        let r1 = (r0 + TILE).min(rows);
        for t0 in (0..nc).step_by(TILE) {
            let t1 = (t0 + TILE).min(nc);
            for r in r0..r1 {
                let src = &x[r * cols + c0 + t0..r * cols + c0 + t1];
                for (t, &v) in (t0..t1).zip(src) {
                    out[t * rows + r] = v;
                }
            }
        }
    }
}

/// The transpose one element at a time in input order: the reference of
/// [`transpose`] and its path under `TRACKON_NO_OPT=transpose_tiled`.
///
/// # Panics
/// If `x.len() != rows·cols`.
pub fn transpose_naive(x: &[f32], rows: usize, cols: usize) -> Buf<f32> {
    assert_eq!(x.len(), rows * cols, "transpose_naive: x shape");
    let mut y = Buf::<f32>::zeros(rows * cols);
    if cols == 0 {
        return y;
    }
    for (r, row) in x.chunks_exact(cols).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            y[c * rows + r] = v;
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;

    #[test]
    fn tiled_matches_naive_on_ragged_shapes() {
        for (rows, cols) in [
            (1, 1),
            (0, 5),
            (5, 0),
            (3, 70),
            (70, 3),
            (33, 65),
            (300, 257),
            (12, 4096),
        ] {
            let x: Vec<f32> = (0..rows * cols).map(|i| i as f32 * 0.5 - 7.0).collect();
            let want = transpose_naive(&x, rows, cols);
            for par in [Par::Seq, Par::Rayon(2), Par::Rayon(3)] {
                let got = transpose(&x, rows, cols, par);
                assert_eq!(&got[..], &want[..], "{rows}x{cols} {par:?}");
            }
            // and it is a transpose: element (r, c) lands at (c, r)
            if rows > 2 && cols > 1 {
                assert_eq!(want[(cols - 1) * rows], x[cols - 1]);
                assert_eq!(want[(cols - 1) * rows + 2], x[2 * cols + cols - 1]);
            }
        }
    }
}
