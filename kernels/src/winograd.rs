//! Dense 3×3, stride-1, padding-1 convolution by Winograd's minimal
//! filtering F(2×2, 3×3) (Lavin & Gray, "Fast Algorithms for Convolutional
//! Neural Networks", 2016): each 2×2 block of outputs ("tile") of each
//! (input, output) channel pair takes 16 products instead of 36.
//!
//! With `d` the tile's 4×4 input patch and `g` the 3×3 filter,
//! `Y = Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A`, where
//!
//! ```text
//! Bᵀ = [1  0 −1  0]   G = [1    0    0 ]   Aᵀ = [1  1  1  0]
//!      [0  1  1  0]       [1/2  1/2  1/2]        [0  1 −1 −1]
//!      [0 −1  1  0]       [1/2 −1/2  1/2]
//!      [0  1  0 −1]       [0    0    1 ]
//! ```
//!
//! The sum over input channels moves inside the transforms: for each of
//! the 16 transform positions `ξ`, `M_ξ (cout, tiles) = U_ξ (cout, cin) ·
//! V_ξ (cin, tiles)`, a GEMM, with `U = G g Gᵀ` the transformed weight and
//! `V = Bᵀ d B` the transformed input. The result is the convolution's
//! exactly in real arithmetic and differs from the direct sum in float
//! rounding only (the transforms add and subtract inputs before the
//! products); [`crate::conv::conv2d`] takes this path where
//! `TRACKON_NO_OPT=winograd` does not turn it off.

use crate::gemm::{CPtr, Epilogue, MatRef, Tile, gemm_cptr_seq, gemm_seq_scratch_len};
use crate::scratch::Buf;

/// Transform positions of F(2×2, 3×3): a 4×4 patch per tile.
const XI: usize = 16;

/// Bytes of the transformed input and output blocks (`V` and `M`) one band
/// holds; one band per thread at a time.
const BAND_BYTES: usize = 4 << 20;

/// Whether [`conv3x3_s1`] serves a convolution with these channel counts:
/// few channels leave the transforms, not the products, as the cost.
pub(crate) fn serves(cin: usize, cout: usize) -> bool {
    cin >= 32 && cout >= 32
}

/// `U (16, cout, cin)`, the transformed weight `G g Gᵀ` of
/// `weight (cout, cin, 3, 3)`.
fn transform_weight(weight: &[f32], cin: usize, cout: usize, u: &mut [f32]) {
    let plane = cout * cin;
    for (oc, g) in weight.chunks_exact(9).take(cout * cin).enumerate() {
        // G g: 4 rows of 3
        let mut t = [[0.0f32; 3]; 4];
        for k in 0..3 {
            let (g0, g1, g2) = (g[k], g[3 + k], g[6 + k]);
            t[0][k] = g0;
            t[1][k] = 0.5 * (g0 + g1 + g2);
            t[2][k] = 0.5 * (g0 - g1 + g2);
            t[3][k] = g2;
        }
        // (G g) Gᵀ: 4 × 4
        for (r, row) in t.iter().enumerate() {
            let (a, b, c) = (row[0], row[1], row[2]);
            let v = [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
            for (l, &vl) in v.iter().enumerate() {
                u[(r * 4 + l) * plane + oc] = vl;
            }
        }
    }
}

/// `V (16, cin, nt)` of tile rows `ti0 .. ti0 + rows` (`nt = rows · tw`):
/// `Bᵀ d B` of every tile's 4×4 patch of `x (cin, h, w)` (zero outside the
/// map). `tmp` holds at least `8 · (2·tw + 2)` floats.
#[allow(clippy::too_many_arguments)]
fn transform_input(
    x: &[f32],
    h: usize,
    w: usize,
    cin: usize,
    tw: usize,
    ti0: usize,
    rows: usize,
    v: &mut [f32],
    tmp: &mut [f32],
) {
    let nt = rows * tw;
    let wp = 2 * tw + 2;
    // (4, wp) the patch rows zero-bordered, then (4, wp) Bᵀ d
    let (p, t) = tmp[..8 * wp].split_at_mut(4 * wp);
    p.fill(0.0);
    for c in 0..cin {
        for i in 0..rows {
            // input rows 2(ti0 + i) − 1 ..= 2(ti0 + i) + 2 at columns −1 ..
            let y0 = 2 * (ti0 + i) as isize - 1;
            for (k, pr) in p.chunks_exact_mut(wp).enumerate() {
                let yi = y0 + k as isize;
                if yi < 0 || yi >= h as isize {
                    pr.fill(0.0);
                } else {
                    pr[1..=w].copy_from_slice(&x[(c * h + yi as usize) * w..][..w]);
                }
            }
            let (p0, rest) = p.split_at(wp);
            let (p1, rest) = rest.split_at(wp);
            let (p2, p3) = rest.split_at(wp);
            let (t0, rest) = t.split_at_mut(wp);
            let (t1, rest) = rest.split_at_mut(wp);
            let (t2, t3) = rest.split_at_mut(wp);
            for q in 0..wp {
                t0[q] = p0[q] - p2[q];
                t1[q] = p1[q] + p2[q];
                t2[q] = p2[q] - p1[q];
                t3[q] = p1[q] - p3[q];
            }
            // (Bᵀ d) B by columns, tile j at columns 2j .. 2j + 4
            // positions ξ = 4m .. 4m + 4 lie `cin · nt` apart
            let stride = cin * nt;
            for (m, tm) in t.chunks_exact(wp).enumerate() {
                let from = (m * 4 * cin + c) * nt + i * tw;
                let (v01, v23) = v[from..].split_at_mut(2 * stride);
                let (v0, v1) = v01.split_at_mut(stride);
                let (v2, v3) = v23.split_at_mut(stride);
                let (v0, v1, v2, v3) = (&mut v0[..tw], &mut v1[..tw], &mut v2[..tw], &mut v3[..tw]);
                for j in 0..tw {
                    v0[j] = tm[2 * j] - tm[2 * j + 2];
                    v1[j] = tm[2 * j + 1] + tm[2 * j + 2];
                    v2[j] = tm[2 * j + 2] - tm[2 * j + 1];
                    v3[j] = tm[2 * j + 1] - tm[2 * j + 3];
                }
            }
        }
    }
}

/// `Aᵀ M A` (+ bias) of `m (16, cout, nt)` for tile rows `ti0 .. ti0 +
/// rows`, written into output rows `2·ti0 ..` of every plane of `out (cout,
/// h, w)` through `out` (rows past `h` and columns past `w` dropped).
/// `tmp` holds at least `12 · tw` floats.
///
/// # Safety
/// `out` addresses `cout · h · w` floats written by no one else while this
/// runs within output rows `2·ti0 .. 2·(ti0 + rows)`.
#[allow(clippy::too_many_arguments)]
unsafe fn transform_output(
    m: &[f32],
    cout: usize,
    h: usize,
    w: usize,
    tw: usize,
    ti0: usize,
    rows: usize,
    bias: Option<&[f32]>,
    out: CPtr,
    tmp: &mut [f32],
) {
    let nt = rows * tw;
    let (s, y) = tmp[..12 * tw].split_at_mut(8 * tw);
    for o in 0..cout {
        let b = bias.map_or(0.0, |b| b[o]);
        for i in 0..rows {
            let mm = |xi: usize| &m[(xi * cout + o) * nt + i * tw..][..tw];
            // Aᵀ M by rows: s0 = m0 + m1 + m2, s1 = m1 − m2 − m3 (rows of 4)
            for l in 0..4 {
                let (m0, m1, m2, m3) = (mm(l), mm(4 + l), mm(8 + l), mm(12 + l));
                let (s0, s1) = s[2 * l * tw..(2 * l + 2) * tw].split_at_mut(tw);
                for j in 0..tw {
                    s0[j] = m0[j] + m1[j] + m2[j];
                    s1[j] = m1[j] - m2[j] - m3[j];
                }
            }
            // (Aᵀ M) A by columns, then the bias
            let sv = |l: usize, r: usize| &s[(2 * l + r) * tw..][..tw];
            for r in 0..2 {
                let (a0, a1, a2, a3) = (sv(0, r), sv(1, r), sv(2, r), sv(3, r));
                let (y0, y1) = y[2 * r * tw..(2 * r + 2) * tw].split_at_mut(tw);
                for j in 0..tw {
                    y0[j] = a0[j] + a1[j] + a2[j] + b;
                    y1[j] = a1[j] - a2[j] - a3[j] + b;
                }
            }
            for r in 0..2 {
                let yo = 2 * (ti0 + i) + r;
                if yo >= h {
                    break;
                }
                let (y0, y1) = (&y[2 * r * tw..][..tw], &y[(2 * r + 1) * tw..][..tw]);
                // SAFETY: row `yo < h` of plane `o < cout`, `w` floats inside
                // `out` (the caller's contract), ours alone meanwhile.
                let dst =
                    unsafe { core::slice::from_raw_parts_mut(out.offset((o * h + yo) * w).ptr, w) };
                for (j, pair) in dst.chunks_mut(2).enumerate() {
                    pair[0] = y0[j];
                    if let Some(d1) = pair.get_mut(1) {
                        *d1 = y1[j];
                    }
                }
            }
        }
    }
}

/// `out (cout, h, w) = conv3x3(x (cin, h, w), weight (cout, cin, 3, 3)) +
/// bias`, stride 1, padding 1, by F(2×2, 3×3) on `threads` threads: the
/// tile rows are dealt out in bands, each band transformed, multiplied (16
/// one-thread GEMMs) and transformed back by one worker in its own part of
/// one scratch buffer taken here. `threads ≥ 1`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv3x3_s1(
    x: &[f32],
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    threads: usize,
) {
    let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
    if th == 0 || tw == 0 {
        return;
    }
    let per_row = XI * (cin + cout) * tw * 4;
    let band = (BAND_BYTES / per_row.max(1)).clamp(1, th);
    let (band, bands, t, last) = crate::conv::band_rounds(th, band, threads);
    let nt = band * tw;
    let gemm_len = gemm_seq_scratch_len(cout, nt, cin, Tile::Best).max(gemm_seq_scratch_len(
        cout,
        last * tw,
        cin,
        Tile::Best,
    ));
    let (v_len, m_len, tmp_len) = (
        XI * cin * nt,
        XI * cout * nt,
        (8 * (2 * tw + 2)).max(12 * tw),
    );
    let chunk = v_len + m_len + tmp_len + gemm_len;
    let u_len = XI * cout * cin;
    // pooled, contents stale: U is written in full below, each worker's V
    // and M in full before they are read, and the padding rows are zeroed
    let mut buf = Buf::<f32>::scratch(u_len + t * chunk);
    let (u, work) = buf.split_at_mut(u_len);
    transform_weight(weight, cin, cout, u);
    let u: &[f32] = u;
    let out_ptr = CPtr {
        ptr: out.as_mut_ptr(),
        rs: 0,
        cs: 1,
    };
    let job = |idx: usize, chunk: &mut [f32]| {
        let (v, rest) = chunk.split_at_mut(v_len);
        let (m, rest) = rest.split_at_mut(m_len);
        let (tmp, pack) = rest.split_at_mut(tmp_len);
        for bi in bands * idx / t..bands * (idx + 1) / t {
            let ti0 = bi * band;
            let rows = (th - ti0).min(band);
            let n = rows * tw;
            transform_input(x, h, w, cin, tw, ti0, rows, v, tmp);
            for xi in 0..XI {
                let a = MatRef::row_major(&u[xi * cout * cin..][..cout * cin], cout, cin);
                let b = MatRef::row_major(&v[xi * cin * n..][..cin * n], cin, n);
                let c = CPtr {
                    ptr: m[xi * cout * n..][..cout * n].as_mut_ptr(),
                    rs: n,
                    cs: 1,
                };
                // SAFETY: C is this worker's own `cout × n` block of `m`
                // (row stride `n`), exclusively borrowed here; β = 0, so it
                // is written, not read.
                unsafe {
                    gemm_cptr_seq(
                        1.0,
                        &a,
                        &b,
                        0.0,
                        c,
                        cout,
                        n,
                        &Epilogue::NONE,
                        Tile::Best,
                        pack,
                    )
                };
            }
            // SAFETY: `out` holds `cout · h · w` floats (asserted by
            // conv2d) and is exclusively borrowed for the whole call; this
            // band's output rows are written by this worker only.
            unsafe { transform_output(m, cout, h, w, tw, ti0, rows, bias, out_ptr, tmp) };
        }
    };
    crate::par::run_chunks_mut(t, work, chunk, &job);
}
