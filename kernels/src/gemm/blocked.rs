//! Cache-blocked GEMM driver around a register-tile micro-kernel: B is
//! packed into `KC × NR` panels (all of `k` for a column block, L2
//! resident), A into one `MR × KC` panel at a time (L1 resident), and each
//! `MR × NR` tile of C is computed by one micro-kernel call (see
//! [`gemm_seq`] for the loop order).
//!
//! The driver is written once; the micro-kernel is a type parameter
//! ([`MicroKernel`]): an AVX2+FMA 6×16 tile or a portable 4×8 tile.

use super::{Act, MatRef};

/// Depth of one packed block (the `k` extent of one A panel in L1).
pub(crate) const KC: usize = 256;
/// Rows of C per row block at most.
pub(crate) const MC: usize = 144;
/// Columns of B packed per block.
pub(crate) const NC: usize = 3072;

/// What happens to a finished element of C after `alpha·AB + beta·C`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Epilogue<'a> {
    /// Per-column bias `(n)` added last (before the activation).
    pub bias: Option<&'a [f32]>,
    /// Activation applied last.
    pub act: Act,
}

impl Epilogue<'_> {
    /// No bias, no activation.
    pub const NONE: Epilogue<'static> = Epilogue {
        bias: None,
        act: Act::None,
    };
}

/// A register-tile kernel: `tile = Σ_p a[p·MR + i] · b[p·NR + j]` over `kc`
/// packed steps, then `C = alpha·tile + beta·C (+ bias) (relu)` on an
/// `MR × NR` row-major block of C with unit column stride.
pub(crate) trait MicroKernel: Sync {
    /// Tile rows.
    const MR: usize;
    /// Tile columns.
    const NR: usize;
    /// Which tile this is (`"avx512"`, `"avx2"`, `"portable"`): weights
    /// packed for one tile ([`crate::gemm::PackedWeight`]) are only read by
    /// the same tile.
    const NAME: &'static str;
    /// Runs the kernel.
    ///
    /// # Safety
    /// `a` must address `kc·MR` floats and `b` `kc·NR` floats (b 64-byte
    /// aligned for SIMD kernels); `c` must address an `MR × NR` block with row
    /// stride `rs_c` (column stride 1), valid for reads unless `beta == 0`
    /// and for writes; `bias` is null or addresses `NR` floats. The CPU must
    /// support the kernel's instruction set.
    #[allow(clippy::too_many_arguments)]
    unsafe fn run(
        &self,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        rs_c: usize,
        alpha: f32,
        beta: f32,
        bias: *const f32,
        relu: bool,
    );
    /// Exact GELU over a contiguous run (used for the GELU epilogue).
    fn gelu(&self, x: &mut [f32]);
    /// Depth of one packed block for this tile (its `MR × KC` A panel stays
    /// in L1 while `KC × NR` B panels stream past it).
    const KC: usize = KC;
    /// Rows of C per row block at most for this tile.
    const MC: usize = MC;
    /// Whether [`gemm_seq`] keeps one A panel in L1 and streams the B panels
    /// past it (true), or keeps one B panel in L1 and streams the A panels
    /// (false, the BLIS order). Measured per tile: the AVX-512 tile's
    /// 32 KiB B panels crowd L1 (its A-outer order was 2–14 % faster at the
    /// model's shapes); the AVX2 tile was 3–5 % faster B-outer.
    const A_PANEL_OUTER: bool = false;
    /// Packs one full panel of a row-major A: `dst[p·MR + i] = src[i·rs + p]`
    /// for `i < MR`, `p < kc` (by default [`pack_rows`]).
    fn pack_a_panel(&self, src: &[f32], rs: usize, kc: usize, dst: &mut [f32]) {
        pack_rows(src, rs, Self::MR, Self::MR, kc, dst);
    }
    /// Packs one full panel of a B whose columns are contiguous (`Wᵀ` of a
    /// linear layer's weight): `dst[p·NR + j] = src[j·cs + p]` for `j < NR`,
    /// `p < kc` (by default [`pack_rows`]).
    fn pack_b_panel(&self, src: &[f32], cs: usize, kc: usize, dst: &mut [f32]) {
        pack_rows(src, cs, Self::NR, Self::NR, kc, dst);
    }
}

/// Raw destination of a GEMM: element `(i, j)` at `ptr + i·rs + j·cs`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct CPtr {
    /// Element (0, 0).
    pub ptr: *mut f32,
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

// SAFETY: a CPtr is only handed to jobs that write pairwise disjoint element
// sets of one exclusively borrowed C (checked by the caller), so sending it to
// another thread cannot create a data race.
unsafe impl Send for CPtr {}
// SAFETY: as above; shared access is only used to derive disjoint sub-views.
unsafe impl Sync for CPtr {}

impl CPtr {
    /// The same view starting `n` elements further.
    #[inline]
    pub fn offset(self, n: usize) -> CPtr {
        CPtr {
            ptr: self.ptr.wrapping_add(n),
            ..self
        }
    }
    #[inline]
    fn at(self, i: usize, j: usize) -> *mut f32 {
        self.ptr.wrapping_add(i * self.rs + j * self.cs)
    }
}

/// Packs `a[i0.., p0..]` (`mc × kc`) into MR-row panels `[panel][p][i]`,
/// zero-padding the last panel (`mc ≤ MR` packs one panel).
fn pack_a<K: MicroKernel>(
    kern: &K,
    a: &MatRef<'_>,
    i0: usize,
    mc: usize,
    p0: usize,
    kc: usize,
    dst: &mut [f32],
) {
    let mr = K::MR;
    if a.cs != 1 {
        return pack_a_any(a, i0, mc, p0, kc, mr, dst);
    }
    let full = mc / mr;
    for pi in 0..full {
        let src = &a.data[(i0 + pi * mr) * a.rs + p0..];
        kern.pack_a_panel(src, a.rs, kc, &mut dst[pi * mr * kc..(pi + 1) * mr * kc]);
    }
    if full * mr < mc {
        let off = full * mr * kc;
        pack_a_any(
            a,
            i0 + full * mr,
            mc - full * mr,
            p0,
            kc,
            mr,
            &mut dst[off..],
        );
    }
}

/// `dst[p·w + i] = src[i·stride + p]` for `i < rows ≤ w`, `p < kc`: `rows`
/// strided runs of `kc` floats side by side, one run at a time.
pub(crate) fn pack_rows(
    src: &[f32],
    stride: usize,
    rows: usize,
    w: usize,
    kc: usize,
    dst: &mut [f32],
) {
    for i in 0..rows {
        let run = &src[i * stride..i * stride + kc];
        for (p, &v) in run.iter().enumerate() {
            dst[p * w + i] = v;
        }
    }
}

/// [`pack_rows`] of a full panel for a compile-time panel height: the `R`
/// runs are read side by side and the panel written contiguously.
pub(crate) fn pack_rows_fixed<const R: usize>(
    src: &[f32],
    stride: usize,
    kc: usize,
    dst: &mut [f32],
) {
    let rows: [&[f32]; R] = core::array::from_fn(|i| &src[i * stride..i * stride + kc]);
    for (p, col) in dst[..R * kc].chunks_exact_mut(R).enumerate() {
        for (c, r) in col.iter_mut().zip(&rows) {
            *c = r[p];
        }
    }
}

/// [`pack_a`] for any panel height and strides.
fn pack_a_any(
    a: &MatRef<'_>,
    i0: usize,
    mc: usize,
    p0: usize,
    kc: usize,
    mr: usize,
    dst: &mut [f32],
) {
    let panels = mc.div_ceil(mr);
    let by_columns = a.rs == 1 && a.cs != 1 && crate::cpu::opt_enabled("pack_a_cols");
    for pi in 0..panels {
        let rows = (mc - pi * mr).min(mr);
        let d = &mut dst[pi * mr * kc..(pi + 1) * mr * kc];
        if rows < mr {
            d.fill(0.0);
        }
        if a.cs == 1 {
            let src = &a.data[(i0 + pi * mr) * a.rs + p0..];
            pack_rows(src, a.rs, rows, mr, kc, d);
            continue;
        }
        if by_columns {
            // column-major A (a channel-major map read as tokens): each
            // depth step's `rows` values lie side by side, so copy them as
            // runs instead of gathering one row at a time across columns
            // `cs` floats apart (the same values in the same places)
            let first = i0 + pi * mr;
            for (p, run) in d.chunks_exact_mut(mr).take(kc).enumerate() {
                let col = (p0 + p) * a.cs + first;
                run[..rows].copy_from_slice(&a.data[col..col + rows]);
            }
            continue;
        }
        for i in 0..rows {
            let base = (i0 + pi * mr + i) * a.rs + p0 * a.cs;
            for p in 0..kc {
                d[p * mr + i] = a.data[base + p * a.cs];
            }
        }
    }
}

/// Packs `b[p0.., j0..]` (`kc × nc`) into NR-column panels `[panel][p][j]`,
/// zero-padding the last panel.
#[allow(clippy::too_many_arguments)]
fn pack_b<K: MicroKernel>(
    kern: &K,
    b: &MatRef<'_>,
    p0: usize,
    kc: usize,
    j0: usize,
    nc: usize,
    dst: &mut [f32],
) {
    let nr = K::NR;
    let panels = nc.div_ceil(nr);
    for pj in 0..panels {
        let cols = (nc - pj * nr).min(nr);
        let d = &mut dst[pj * nr * kc..(pj + 1) * nr * kc];
        if cols == nr && b.cs != 1 && b.rs == 1 {
            let src = &b.data[(j0 + pj * nr) * b.cs + p0..];
            kern.pack_b_panel(src, b.cs, kc, d);
            continue;
        }
        if cols < nr {
            d.fill(0.0);
        }
        if b.cs == 1 {
            // rows of B contiguous: copy `cols` values per k step
            for p in 0..kc {
                let base = (p0 + p) * b.rs + j0 + pj * nr;
                d[p * nr..p * nr + cols].copy_from_slice(&b.data[base..base + cols]);
            }
        } else if b.rs == 1 {
            // columns of B contiguous (e.g. Wᵀ of a PyTorch linear weight)
            let src = &b.data[(j0 + pj * nr) * b.cs + p0..];
            pack_rows(src, b.cs, cols, nr, kc, d);
        } else {
            for p in 0..kc {
                for j in 0..cols {
                    d[p * nr + j] = b.data[(p0 + p) * b.rs + (j0 + pj * nr + j) * b.cs];
                }
            }
        }
    }
}

/// Floats of packed B one column block may hold (4 MiB): all of `k` is
/// packed for `nc` columns at once, `k · nc ≤ B_BLOCK`.
const B_BLOCK: usize = 1 << 20;
/// Floats of C one row block should span (512 KiB, L2 resident while the
/// `k` loop runs over it): `mc · nc ≤ C_BLOCK` where the tile allows and
/// `k` takes more than one depth block.
const C_BLOCK: usize = 1 << 17;

/// Block sizes of an `m × n × k` product with micro-kernel `K`:
/// `(kc_max, mc_max, nc_max)`, balanced (k = 384 runs as 2 × 192 rather
/// than 256 + 128).
pub(crate) fn blocks<K: MicroKernel>(m: usize, n: usize, k: usize) -> (usize, usize, usize) {
    let (mr, nr) = (K::MR, K::NR);
    let kc_max = k.div_ceil(k.div_ceil(K::KC));
    let nc_cap = (B_BLOCK / k.max(1)).clamp(nr, NC) / nr * nr;
    let nc_max = n.div_ceil(n.div_ceil(nc_cap)).div_ceil(nr) * nr;
    // With one depth block C is touched once: no need to keep it in L2.
    let mc_cap = if kc_max >= k {
        K::MC
    } else {
        (C_BLOCK / nc_max).clamp(mr, K::MC)
    };
    let mc_max = m.div_ceil(m.div_ceil(mc_cap)).div_ceil(mr) * mr;
    (kc_max, mc_max, nc_max)
}

/// Floats of packing scratch [`gemm_seq`] needs for an `m × n × k` product
/// with micro-kernel `K`: packed B for all of `k`, 16 spare floats to align
/// it, and packed A (one `MR × kc` panel, or a row block of `MC` rows for
/// kernels that hold B panels in L1). None of it depends on `m`, so a
/// layer's products ask for one size however many rows the data gives them
/// (active queries vary frame to frame) and the scratch pool serves them
/// all from one buffer.
pub(crate) fn scratch_len<K: MicroKernel>(m: usize, n: usize, k: usize) -> usize {
    if m == 0 || n == 0 || k == 0 {
        return 0;
    }
    let (_, _, nc_max) = blocks::<K>(m, n, k);
    k * nc_max + 16 + a_pack_len::<K>(m, n, k)
}

/// Rows of packed A [`gemm_seq`] holds at once: one panel when the kernel
/// packs A panel by panel, else the largest row block.
fn a_rows<K: MicroKernel>() -> usize {
    if K::A_PANEL_OUTER {
        K::MR
    } else {
        K::MC.div_ceil(K::MR) * K::MR
    }
}

/// Sequential blocked GEMM on an `m × n` block of C:
/// `C = alpha·A·B + beta·C`, then the epilogue. `A` is `m × k`, `B` `k × n`.
/// If `beta == 0`, C is not read. `scratch` holds at least
/// [`scratch_len`]`::<K>(m, n, k)` floats of any value (the packed panels;
/// taken by the caller, so that threads do not race for pool buffers).
///
/// Loop order: for each column block (`nc` columns, B packed for all of
/// `k`), for each row block (`mc` rows, so that its `mc × nc` block of C
/// stays in L2 across the depth blocks), for each depth block (`kc`): with
/// [`MicroKernel::A_PANEL_OUTER`], for each row panel (`MR` rows) pack that
/// `MR × kc` panel of A (it then stays in L1) and run the micro-kernel along
/// the row, streaming the packed `kc × nc` B block from L2 in order;
/// otherwise pack the `mc × kc` block of A and run B panel by B panel (each
/// `kc × NR` panel stays in L1 while the A panels stream from L2: the BLIS
/// order).
///
/// # Safety
/// `c` must address every `(i, j)`, `i < m`, `j < n`, for reads and writes,
/// with no other live access to those elements; `epi.bias`, if given, holds
/// at least `n` values. The CPU must support `K`'s instruction set.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_seq<K: MicroKernel>(
    kern: &K,
    alpha: f32,
    a: &MatRef<'_>,
    b: &MatRef<'_>,
    beta: f32,
    c: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    scratch: &mut [f32],
) {
    let k = a.cols;
    let nr = K::NR;
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        for i in 0..m {
            for j in 0..n {
                let p = c.at(i, j);
                // SAFETY: (i, j) is inside the block the caller gave us.
                unsafe {
                    let old = if beta == 0.0 { 0.0 } else { beta * *p };
                    *p = finish(old, j, epi);
                }
            }
        }
        return;
    }
    let (kc_max, _, nc_max) = blocks::<K>(m, n, k);
    // Packing scratch, contents stale: pack_a / pack_b write every element
    // the micro-kernel then reads. The packed B block starts 64-byte (cache
    // line) aligned, so that no 512-bit load of B straddles two lines: 16
    // spare floats let it start at the first aligned one.
    let blen = k * nc_max;
    assert!(
        scratch.len() >= blen + 16 + a_rows::<K>() * kc_max,
        "gemm: scratch too short"
    );
    let (bbuf, apack) = scratch.split_at_mut(blen + 16);
    let boff = to_line(bbuf);
    let bpack = &mut bbuf[boff..boff + blen];

    for jc in (0..n).step_by(nc_max) {
        let nc = (n - jc).min(nc_max);
        // B[.., jc..jc+nc] as depth blocks: block pc at offset pc·ncp holds
        // its kc × ncp panels (ncp = nc rounded up to whole panels).
        let ncp = nc.div_ceil(nr) * nr;
        for pc in (0..k).step_by(kc_max) {
            let kc = (k - pc).min(kc_max);
            pack_b(
                kern,
                b,
                pc,
                kc,
                jc,
                nc,
                &mut bpack[pc * ncp..(pc + kc) * ncp],
            );
        }
        // SAFETY: forwarded contract; bpack holds this column block packed.
        unsafe { column_block(kern, alpha, a, bpack, ncp, 0, beta, c, m, n, jc, epi, apack) };
    }
}

/// Floats from the start of `buf` to its first 64-byte (cache line)
/// aligned element (0–15).
pub(crate) fn to_line(buf: &[f32]) -> usize {
    ((buf.as_ptr() as usize).wrapping_neg() & 63) / 4
}

/// Floats of the B that [`pack_b_part`] packs for every thread of a
/// row-banded product at once (all of `k × n`, in whole panels), plus 16 to
/// align it.
pub(crate) fn shared_b_len<K: MicroKernel>(n: usize, k: usize) -> usize {
    k * n.div_ceil(K::NR) * K::NR + 16
}

/// Floats of A-packing scratch an `m × n × k` product needs (the tail of
/// [`scratch_len`]; all of a band's scratch in [`gemm_seq_shared_b`]).
pub(crate) fn a_pack_len<K: MicroKernel>(m: usize, n: usize, k: usize) -> usize {
    if m == 0 || n == 0 || k == 0 {
        return 0;
    }
    let (kc_max, _, _) = blocks::<K>(m, n, k);
    a_rows::<K>() * kc_max
}

/// Part `part` of `parts` of packing all of B (`k × n`) for a product whose
/// row bands share it: column block `jc` (of [`gemm_seq`]'s width) at
/// `dst + jc·k`, laid out exactly as [`gemm_seq`] packs that block; this
/// part packs panels `[P·part/parts, P·(part+1)/parts)` of the `P` panels of
/// every block and depth block.
///
/// # Safety
/// `dst` must be 64-byte aligned and address [`shared_b_len`]` − 16`
/// floats, with no other access to this part's panels while it runs
/// (distinct parts write disjoint floats).
pub(crate) unsafe fn pack_b_part<K: MicroKernel>(
    kern: &K,
    b: &MatRef<'_>,
    n: usize,
    dst: *mut f32,
    part: usize,
    parts: usize,
) {
    let k = b.rows;
    let nr = K::NR;
    if n == 0 || k == 0 {
        return;
    }
    // (the depth and column blocks do not depend on the row count)
    let (kc_max, _, nc_max) = blocks::<K>(1, n, k);
    let panels = n.div_ceil(nr);
    let (g0, g1) = (panels * part / parts, panels * (part + 1) / parts);
    for jc in (0..n).step_by(nc_max) {
        let nc = (n - jc).min(nc_max);
        let ncp = nc.div_ceil(nr) * nr;
        let first = jc / nr;
        let (lo, hi) = (g0.max(first), g1.min(first + ncp / nr));
        if lo >= hi {
            continue;
        }
        let cols = (hi * nr).min(n) - lo * nr;
        for pc in (0..k).step_by(kc_max) {
            let kc = (k - pc).min(kc_max);
            let off = jc * k + pc * ncp + (lo - first) * nr * kc;
            // SAFETY: panels [lo, hi) of block (jc, pc) are this part's
            // alone and lie inside the buffer (the caller's contract).
            let d = unsafe { core::slice::from_raw_parts_mut(dst.add(off), (hi - lo) * nr * kc) };
            pack_b(kern, b, pc, kc, lo * nr, cols, d);
        }
    }
}

/// All of a `k × n` B packed by [`pack_b_part`] (64-byte aligned,
/// [`shared_b_len`]` − 16` floats), and which of its columns a product
/// reads: `[j0, j0 + n')` for the product's width `n'`.
#[derive(Clone, Copy)]
pub(crate) struct PackedCols<'a> {
    /// The packed floats.
    pub data: &'a [f32],
    /// Columns packed (`n` of the packed B).
    pub n: usize,
    /// First column the product reads.
    pub j0: usize,
}

/// [`gemm_seq`] on rows `m` of C with B already packed (`b`, by
/// [`pack_b_part`]): all of it (`b.j0 == 0`, `n == b.n`), or columns
/// `[b.j0, b.j0 + n)` of it, which needs the packed B to be one column block
/// (`b.n` within [`blocks`]' `nc_max`) and `b.j0` on a panel boundary (a
/// multiple of `NR`): a depth block's panels then lie side by side and the
/// slice's are a run of them. `apack` holds [`a_pack_len`] floats of any
/// value. Bit-identical to [`gemm_seq`] packing the same columns itself:
/// the panels hold the same values (a slice ending inside a panel reads
/// the columns after it where [`gemm_seq`] would read zeros, into edge
/// tiles that keep only the slice's columns), and the loops are the same.
///
/// # Safety
/// As [`gemm_seq`]; `b` was packed for this kernel from a `k × b.n` B.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm_seq_packed<K: MicroKernel>(
    kern: &K,
    alpha: f32,
    a: &MatRef<'_>,
    b: PackedCols<'_>,
    beta: f32,
    c: CPtr,
    m: usize,
    n: usize,
    epi: &Epilogue<'_>,
    apack: &mut [f32],
) {
    let k = a.cols;
    let nr = K::NR;
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    let (_, _, nc_max) = blocks::<K>(m, n, k);
    if b.j0 == 0 && n == b.n {
        for jc in (0..n).step_by(nc_max) {
            let ncp = (n - jc).min(nc_max).div_ceil(nr) * nr;
            // SAFETY: forwarded contract; block jc of the packed B starts at
            // jc·k, its depth blocks ncp panels wide.
            unsafe {
                column_block(
                    kern,
                    alpha,
                    a,
                    &b.data[jc * k..],
                    ncp,
                    0,
                    beta,
                    c,
                    m,
                    n,
                    jc,
                    epi,
                    apack,
                )
            };
        }
        return;
    }
    let (_, _, nc_full) = blocks::<K>(1, b.n, k);
    assert!(
        b.n <= nc_full && b.j0.is_multiple_of(nr) && b.j0 + n <= b.n,
        "gemm: packed column slice"
    );
    // The slice is one column block of its own (n ≤ b.n ≤ its nc_max).
    let ld = b.n.div_ceil(nr) * nr;
    // SAFETY: forwarded contract; depth block pc of the packed B starts at
    // pc·ld, and the slice's panels at panel j0/NR of it.
    unsafe {
        column_block(
            kern,
            alpha,
            a,
            b.data,
            ld,
            b.j0 / nr,
            beta,
            c,
            m,
            n,
            0,
            epi,
            apack,
        )
    };
}

/// Every row block and depth block of column block `jc` (of width
/// `min(n − jc, nc_max)`) of C, from its packed B `bpack` (depth block `pc`
/// at `pc·ld`, its panels from panel `panel0` on, 64-byte aligned): the
/// inner loops of [`gemm_seq`].
///
/// # Safety
/// As [`gemm_seq`].
#[allow(clippy::too_many_arguments)]
unsafe fn column_block<K: MicroKernel>(
    kern: &K,
    alpha: f32,
    a: &MatRef<'_>,
    bpack: &[f32],
    ld: usize,
    panel0: usize,
    beta: f32,
    c: CPtr,
    m: usize,
    n: usize,
    jc: usize,
    epi: &Epilogue<'_>,
    apack: &mut [f32],
) {
    let k = a.cols;
    let nr = K::NR;
    let (kc_max, mc_max, nc_max) = blocks::<K>(m, n, k);
    let nc = (n - jc).min(nc_max);
    for ic in (0..m).step_by(mc_max) {
        let mc = (m - ic).min(mc_max);
        for pc in (0..k).step_by(kc_max) {
            let kc = (k - pc).min(kc_max);
            if !K::A_PANEL_OUTER {
                pack_a(kern, a, ic, mc, pc, kc, apack);
            }
            let blk = Block {
                ic,
                mc,
                jc,
                nc,
                kc,
                first: pc == 0,
                last: pc + kc == k,
            };
            // SAFETY: forwarded contract; the packed B block (and the
            // A block, unless block_tiles packs A panel by panel) was
            // written.
            unsafe {
                block_tiles(
                    kern,
                    &blk,
                    a,
                    pc,
                    apack,
                    &bpack[pc * ld + panel0 * nr * kc..],
                    alpha,
                    beta,
                    c,
                    epi,
                )
            };
        }
    }
}

/// One `mc × nc` block of C at depth block `kc` (the first and/or last
/// along `k`).
struct Block {
    ic: usize,
    mc: usize,
    jc: usize,
    nc: usize,
    kc: usize,
    first: bool,
    last: bool,
}

/// Runs the micro-kernel over every `MR × NR` tile of block `blk` with the
/// packed B block `bpack` (`kc × nc`). With [`MicroKernel::A_PANEL_OUTER`]
/// it goes row panel by row panel, packing each `MR × kc` panel of `a`
/// (from column `pc`) into `apack` just before its row of tiles; otherwise
/// `apack` already holds the whole packed `mc × kc` block and it goes B
/// panel by B panel. The epilogue is applied on the last depth block.
///
/// # Safety
/// As [`gemm_seq`], for the block's elements of C.
#[allow(clippy::too_many_arguments)]
unsafe fn block_tiles<K: MicroKernel>(
    kern: &K,
    blk: &Block,
    a: &MatRef<'_>,
    pc: usize,
    apack: &mut [f32],
    bpack: &[f32],
    alpha: f32,
    beta: f32,
    c: CPtr,
    epi: &Epilogue<'_>,
) {
    let (mr, nr) = (K::MR, K::NR);
    let Block {
        ic, mc, jc, nc, kc, ..
    } = *blk;
    // 64-byte aligned (gemm_seq's boff); panels are nr·kc floats, nr a
    // multiple of 16 for the SIMD tiles, so each panel starts aligned too.
    let bptr = bpack.as_ptr();
    if K::A_PANEL_OUTER {
        for ir in (0..mc).step_by(mr) {
            let rows = (mc - ir).min(mr);
            pack_a(kern, a, ic + ir, rows, pc, kc, &mut apack[..mr * kc]);
            for jr in (0..nc).step_by(nr) {
                let cols = (nc - jr).min(nr);
                // SAFETY: B panel jr/nr of the packed block holds kc·nr floats.
                let bp = unsafe { bptr.add((jr / nr) * nr * kc) };
                // SAFETY: the tile lies inside the caller's block; the
                // packed A panel holds kc·mr floats.
                unsafe {
                    tile(
                        kern,
                        blk,
                        apack.as_ptr(),
                        bp,
                        ic + ir,
                        rows,
                        jc + jr,
                        cols,
                        alpha,
                        beta,
                        c,
                        epi,
                    )
                };
            }
        }
    } else {
        for jr in (0..nc).step_by(nr) {
            let cols = (nc - jr).min(nr);
            // SAFETY: B panel jr/nr of the packed block holds kc·nr floats.
            let bp = unsafe { bptr.add((jr / nr) * nr * kc) };
            for ir in (0..mc).step_by(mr) {
                let rows = (mc - ir).min(mr);
                let ap = apack[(ir / mr) * mr * kc..].as_ptr();
                // SAFETY: the tile lies inside the caller's block; A panel
                // ir/mr of the packed block holds kc·mr floats.
                unsafe {
                    tile(
                        kern,
                        blk,
                        ap,
                        bp,
                        ic + ir,
                        rows,
                        jc + jr,
                        cols,
                        alpha,
                        beta,
                        c,
                        epi,
                    )
                };
            }
        }
    }
}

/// One `rows × cols` tile of C at `(i, j)` from packed panels `ap`
/// (`MR × kc`) and `bp` (`kc × NR`): a full tile in place, an edge tile
/// through a stack buffer; the epilogue on the block's last depth block.
///
/// # Safety
/// As [`gemm_seq`], for the tile's elements of C; `ap`/`bp` address
/// `MR·kc` / `NR·kc` floats.
#[allow(clippy::too_many_arguments)]
#[inline]
unsafe fn tile<K: MicroKernel>(
    kern: &K,
    blk: &Block,
    ap: *const f32,
    bp: *const f32,
    i: usize,
    rows: usize,
    j: usize,
    cols: usize,
    alpha: f32,
    beta: f32,
    c: CPtr,
    epi: &Epilogue<'_>,
) {
    let (mr, nr) = (K::MR, K::NR);
    let (kc, last) = (blk.kc, blk.last);
    let beta_eff = if blk.first { beta } else { 1.0 };
    let gelu = epi.act == Act::Gelu;
    let relu = epi.act == Act::Relu;
    if rows == mr && cols == nr && c.cs == 1 {
        let bias_ptr = match (last, epi.bias) {
            (true, Some(bias)) => bias[j..j + nr].as_ptr(),
            _ => core::ptr::null(),
        };
        // SAFETY: full tile inside the caller's block, unit column stride;
        // packed panels sized as required.
        unsafe {
            kern.run(
                kc,
                ap,
                bp,
                c.at(i, j),
                c.rs,
                alpha,
                beta_eff,
                bias_ptr,
                last && relu,
            );
        }
        if last && gelu {
            for r in 0..mr {
                // SAFETY: row r of the tile, nr contiguous elements we
                // exclusively own.
                let row = unsafe { core::slice::from_raw_parts_mut(c.at(i + r, j), nr) };
                kern.gelu(row);
            }
        }
        return;
    }
    let mut tmp = [0.0f32; 384];
    debug_assert!(mr * nr <= tmp.len());
    // SAFETY: tmp holds mr·nr ≥ tile floats, row stride nr.
    unsafe {
        kern.run(
            kc,
            ap,
            bp,
            tmp.as_mut_ptr(),
            nr,
            1.0,
            0.0,
            core::ptr::null(),
            false,
        );
    }
    // Rows of C with unit column stride are finished a whole row at a time
    // (vectorisable loops, the same operations in the same order as the
    // element loop; `TRACKON_NO_OPT=edge_rows`: the element loop).
    let by_rows = c.cs == 1 && crate::cpu::opt_enabled("edge_rows");
    for r in 0..rows {
        if by_rows {
            // SAFETY: row i + r, columns [j, j + cols) are inside the block,
            // contiguous (unit column stride) and ours alone.
            let row = unsafe { core::slice::from_raw_parts_mut(c.at(i + r, j), cols) };
            let bias = match (last, epi.bias) {
                (true, Some(b)) => Some(&b[j..j + cols]),
                _ => None,
            };
            finish_edge_row(
                row,
                &tmp[r * nr..r * nr + cols],
                alpha,
                beta_eff,
                bias,
                last && relu,
            );
        } else {
            for cc in 0..cols {
                let p = c.at(i + r, j + cc);
                // SAFETY: (i+r, j+cc) is inside the block.
                unsafe {
                    let old = if beta_eff == 0.0 { 0.0 } else { beta_eff * *p };
                    let v = alpha * tmp[r * nr + cc] + old;
                    *p = if last {
                        finish_no_gelu(v, j + cc, epi)
                    } else {
                        v
                    };
                }
            }
        }
        if last && gelu {
            for cc in 0..cols {
                // SAFETY: as above.
                unsafe {
                    let p = c.at(i + r, j + cc);
                    *p = crate::activation::gelu_scalar(*p);
                }
            }
        }
    }
}

/// One row of an edge tile: `row = alpha·t + beta·row` (`beta == 0`: C is
/// not read), then `+ bias`, then ReLU — the element loop's operations in
/// its order, a pass each over the row.
#[inline]
fn finish_edge_row(
    row: &mut [f32],
    t: &[f32],
    alpha: f32,
    beta: f32,
    bias: Option<&[f32]>,
    relu: bool,
) {
    if beta == 0.0 {
        for (p, &x) in row.iter_mut().zip(t) {
            *p = alpha * x + 0.0;
        }
    } else {
        for (p, &x) in row.iter_mut().zip(t) {
            *p = alpha * x + beta * *p;
        }
    }
    if let Some(b) = bias {
        for (p, &bj) in row.iter_mut().zip(b) {
            *p += bj;
        }
    }
    if relu {
        for p in row.iter_mut() {
            *p = p.max(0.0);
        }
    }
}

#[inline]
fn finish_no_gelu(v: f32, j: usize, epi: &Epilogue<'_>) -> f32 {
    let v = match epi.bias {
        Some(b) => v + b[j],
        None => v,
    };
    if epi.act == Act::Relu { v.max(0.0) } else { v }
}

#[inline]
fn finish(v: f32, j: usize, epi: &Epilogue<'_>) -> f32 {
    let v = finish_no_gelu(v, j, epi);
    if epi.act == Act::Gelu {
        crate::activation::gelu_scalar(v)
    } else {
        v
    }
}

/// Portable 4×8 register tile (the scalar path; plain Rust the compiler may
/// auto-vectorise with the baseline instruction set).
pub(crate) struct Portable;

impl MicroKernel for Portable {
    const MR: usize = 4;
    const NR: usize = 8;
    const NAME: &'static str = "portable";
    unsafe fn run(
        &self,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        rs_c: usize,
        alpha: f32,
        beta: f32,
        bias: *const f32,
        relu: bool,
    ) {
        // SAFETY: the caller guarantees kc·MR and kc·NR readable floats.
        let (a, b) = unsafe {
            (
                core::slice::from_raw_parts(a, kc * Self::MR),
                core::slice::from_raw_parts(b, kc * Self::NR),
            )
        };
        let mut acc = [[0.0f32; 8]; 4];
        for (ap, bp) in a.chunks_exact(4).zip(b.chunks_exact(8)) {
            for i in 0..4 {
                for j in 0..8 {
                    acc[i][j] += ap[i] * bp[j];
                }
            }
        }
        for (i, row) in acc.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                // SAFETY: (i, j) is inside the MR×NR block the caller gave us;
                // bias (if non-null) addresses NR floats.
                unsafe {
                    let p = c.add(i * rs_c + j);
                    let mut r = alpha * v;
                    if beta != 0.0 {
                        r += beta * *p;
                    }
                    if !bias.is_null() {
                        r += *bias.add(j);
                    }
                    *p = if relu { r.max(0.0) } else { r };
                }
            }
        }
    }
    fn gelu(&self, x: &mut [f32]) {
        crate::activation::gelu_slice_scalar(x);
    }
    fn pack_a_panel(&self, src: &[f32], rs: usize, kc: usize, dst: &mut [f32]) {
        pack_rows_fixed::<4>(src, rs, kc, dst);
    }
}

#[cfg(test)]
mod edge_row_tests {
    use super::*;

    /// The row pass gives the element loop's bits: both beta cases, with
    /// and without bias and ReLU, over NaN, ±inf, ±0 and ordinary values.
    #[test]
    fn finish_edge_row_matches_the_element_loop() {
        let special = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            0.0,
            -0.0,
            1e-39,
            -3.5,
        ];
        let val = |i: usize, s: usize| {
            if (i + s).is_multiple_of(5) {
                special[(i / 5 + s) % special.len()]
            } else {
                ((i * 37 + s * 11) % 97) as f32 / 13.0 - 3.7
            }
        };
        for cols in [1usize, 7, 16, 31, 32] {
            let t: alloc::vec::Vec<f32> = (0..cols).map(|i| val(i, 1)).collect();
            let c0: alloc::vec::Vec<f32> = (0..cols).map(|i| val(i, 2)).collect();
            let bias: alloc::vec::Vec<f32> = (0..cols).map(|i| val(i, 3)).collect();
            for (alpha, beta) in [(1.0f32, 0.0f32), (1.0, 1.0), (0.5, -2.0), (-1.5, 0.0)] {
                for with_bias in [false, true] {
                    for act in [Act::None, Act::Relu] {
                        let epi = Epilogue {
                            bias: with_bias.then_some(&bias[..]),
                            act,
                        };
                        let want: alloc::vec::Vec<u32> = (0..cols)
                            .map(|cc| {
                                let old = if beta == 0.0 { 0.0 } else { beta * c0[cc] };
                                finish_no_gelu(alpha * t[cc] + old, cc, &epi).to_bits()
                            })
                            .collect();
                        let mut row = c0.clone();
                        finish_edge_row(&mut row, &t, alpha, beta, epi.bias, act == Act::Relu);
                        let got: alloc::vec::Vec<u32> = row.iter().map(|v| v.to_bits()).collect();
                        assert_eq!(
                            got, want,
                            "cols {cols}, alpha {alpha}, beta {beta}, bias {with_bias}, {act:?}"
                        );
                    }
                }
            }
        }
    }
}
