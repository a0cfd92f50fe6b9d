//! Cache-blocked GEMM driver (BLIS loop order) around a register-tile
//! micro-kernel: B is packed into `KC × NR` panels, A into `MR × KC` panels,
//! and each `MR × NR` tile of C is computed by one micro-kernel call.
//!
//! The driver is written once; the micro-kernel is a type parameter
//! ([`MicroKernel`]): an AVX2+FMA 6×16 tile or a portable 4×8 tile.

use super::{Act, MatRef};

/// Depth of one packed block (the `k` extent held in L1 per panel).
pub(crate) const KC: usize = 256;
/// Rows of A packed per block (L2 resident).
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
    /// Runs the kernel.
    ///
    /// # Safety
    /// `a` must address `kc·MR` floats and `b` `kc·NR` floats (b 32-byte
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
/// zero-padding the last panel.
fn pack_a(a: &MatRef<'_>, i0: usize, mc: usize, p0: usize, kc: usize, mr: usize, dst: &mut [f32]) {
    match mr {
        6 => pack_a_fixed::<6>(a, i0, mc, p0, kc, dst),
        4 => pack_a_fixed::<4>(a, i0, mc, p0, kc, dst),
        _ => pack_a_any(a, i0, mc, p0, kc, mr, dst),
    }
}

/// [`pack_a`] for a compile-time panel height: full panels of a row-major
/// A read `MR` rows side by side and write the panel contiguously.
fn pack_a_fixed<const MR: usize>(
    a: &MatRef<'_>,
    i0: usize,
    mc: usize,
    p0: usize,
    kc: usize,
    dst: &mut [f32],
) {
    let full = mc / MR;
    if a.cs != 1 {
        return pack_a_any(a, i0, mc, p0, kc, MR, dst);
    }
    for pi in 0..full {
        let rows: [&[f32]; MR] = core::array::from_fn(|i| {
            let base = (i0 + pi * MR + i) * a.rs + p0;
            &a.data[base..base + kc]
        });
        let d = &mut dst[pi * MR * kc..(pi + 1) * MR * kc];
        for (p, col) in d.chunks_exact_mut(MR).enumerate() {
            for (c, r) in col.iter_mut().zip(&rows) {
                *c = r[p];
            }
        }
    }
    if full * MR < mc {
        let off = full * MR * kc;
        pack_a_any(
            a,
            i0 + full * MR,
            mc - full * MR,
            p0,
            kc,
            MR,
            &mut dst[off..],
        );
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
    for pi in 0..panels {
        let rows = (mc - pi * mr).min(mr);
        let d = &mut dst[pi * mr * kc..(pi + 1) * mr * kc];
        if rows < mr {
            d.fill(0.0);
        }
        for i in 0..rows {
            let base = (i0 + pi * mr + i) * a.rs + p0 * a.cs;
            if a.cs == 1 {
                let src = &a.data[base..base + kc];
                for (p, &v) in src.iter().enumerate() {
                    d[p * mr + i] = v;
                }
            } else {
                for p in 0..kc {
                    d[p * mr + i] = a.data[base + p * a.cs];
                }
            }
        }
    }
}

/// Packs `b[p0.., j0..]` (`kc × nc`) into NR-column panels `[panel][p][j]`,
/// zero-padding the last panel.
fn pack_b(b: &MatRef<'_>, p0: usize, kc: usize, j0: usize, nc: usize, nr: usize, dst: &mut [f32]) {
    let panels = nc.div_ceil(nr);
    for pj in 0..panels {
        let cols = (nc - pj * nr).min(nr);
        let d = &mut dst[pj * nr * kc..(pj + 1) * nr * kc];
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
            for j in 0..cols {
                let base = (j0 + pj * nr + j) * b.cs + p0;
                let src = &b.data[base..base + kc];
                for (p, &v) in src.iter().enumerate() {
                    d[p * nr + j] = v;
                }
            }
        } else {
            for p in 0..kc {
                for j in 0..cols {
                    d[p * nr + j] = b.data[(p0 + p) * b.rs + (j0 + pj * nr + j) * b.cs];
                }
            }
        }
    }
}

/// Block sizes of an `m × n × k` product with an `mr × nr` tile:
/// `(kc_max, mc_max, nc_max)`, balanced (k = 384 runs as 2 × 192 rather
/// than 256 + 128).
fn blocks(m: usize, n: usize, k: usize, mr: usize, nr: usize) -> (usize, usize, usize) {
    let kc_max = k.div_ceil(k.div_ceil(KC));
    let nc_max = n.div_ceil(n.div_ceil(NC)).div_ceil(nr) * nr;
    let mc_max = m.div_ceil(m.div_ceil(MC)).div_ceil(mr) * mr;
    (kc_max, mc_max, nc_max)
}

/// Floats of packing scratch [`gemm_seq`] needs for an `m × n × k` product
/// with micro-kernel `K` (packed B, 8 spare floats to align it, packed A).
/// The packed-A part is sized for the largest row block (`MC`), whatever
/// `m`: a layer's products then ask for one size however many rows the
/// data gives them (active queries vary frame to frame), so the scratch
/// pool serves them all from one buffer.
pub(crate) fn scratch_len<K: MicroKernel>(m: usize, n: usize, k: usize) -> usize {
    if m == 0 || n == 0 || k == 0 {
        return 0;
    }
    let (kc_max, mc_max, nc_max) = blocks(m, n, k, K::MR, K::NR);
    let mc_bound = MC.div_ceil(K::MR) * K::MR;
    debug_assert!(mc_max <= mc_bound);
    kc_max * nc_max + 8 + kc_max * mc_bound
}

/// Sequential blocked GEMM on an `m × n` block of C:
/// `C = alpha·A·B + beta·C`, then the epilogue. `A` is `m × k`, `B` `k × n`.
/// If `beta == 0`, C is not read. `scratch` holds at least
/// [`scratch_len`]`::<K>(m, n, k)` floats of any value (the packed panels;
/// taken by the caller, so that threads do not race for pool buffers).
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
    let (mr, nr) = (K::MR, K::NR);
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
    let (kc_max, mc_max, nc_max) = blocks(m, n, k, mr, nr);
    // Packing scratch, contents stale: pack_a / pack_b write every element
    // the micro-kernel then reads. B panels start 32-byte aligned: 8 spare
    // floats let the packed block start at the first aligned one.
    let blen = kc_max * nc_max;
    assert!(
        scratch.len() >= blen + 8 + kc_max * mc_max,
        "gemm: scratch too short"
    );
    let (bbuf, apack) = scratch.split_at_mut(blen + 8);
    let boff = ((bbuf.as_ptr() as usize).wrapping_neg() & 31) / 4;
    let bpack = &mut bbuf[boff..boff + blen];
    let mut tmp = [0.0f32; 128];
    debug_assert!(mr * nr <= tmp.len());
    let gelu = epi.act == Act::Gelu;
    let relu = epi.act == Act::Relu;

    for jc in (0..n).step_by(nc_max) {
        let nc = (n - jc).min(nc_max);
        for pc in (0..k).step_by(kc_max) {
            let kc = (k - pc).min(kc_max);
            let first = pc == 0;
            let last = pc + kc == k;
            let beta_eff = if first { beta } else { 1.0 };
            pack_b(b, pc, kc, jc, nc, nr, bpack);
            // 32-byte aligned (boff above); panels are nr·kc floats, nr a
            // multiple of 8, so each panel starts aligned too.
            let bptr = bpack.as_ptr();
            for ic in (0..m).step_by(mc_max) {
                let mc = (m - ic).min(mc_max);
                pack_a(a, ic, mc, pc, kc, mr, apack);
                for jr in (0..nc).step_by(nr) {
                    let cols = (nc - jr).min(nr);
                    let j = jc + jr;
                    // SAFETY: panel jr/nr of the packed block holds kc·nr floats.
                    let bp = unsafe { bptr.add((jr / nr) * nr * kc) };
                    let bias_ptr = match (last, epi.bias) {
                        (true, Some(bias)) if cols == nr => bias[j..j + nr].as_ptr(),
                        _ => core::ptr::null(),
                    };
                    for ir in (0..mc).step_by(mr) {
                        let rows = (mc - ir).min(mr);
                        let i = ic + ir;
                        let ap = apack[(ir / mr) * mr * kc..].as_ptr();
                        if rows == mr && cols == nr && c.cs == 1 {
                            // SAFETY: full tile inside the caller's block, unit
                            // column stride; packed panels sized as required.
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
                                    // SAFETY: row r of the tile, nr contiguous
                                    // elements we exclusively own.
                                    let row = unsafe {
                                        core::slice::from_raw_parts_mut(c.at(i + r, j), nr)
                                    };
                                    kern.gelu(row);
                                }
                            }
                        } else {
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
                            for r in 0..rows {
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
                    }
                }
            }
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
}
