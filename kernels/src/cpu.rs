//! Which instruction set the kernels use, decided once per process.
//!
//! Under `std` the CPU is probed at run time (`is_x86_feature_detected!`) and
//! the answer cached in an atomic; without `std` the compile-time target
//! features decide. Setting the environment variable
//! `TRACKON_FORCE_SCALAR=1` (read once, `std` only) forces every kernel onto
//! its portable scalar path.

use core::sync::atomic::{AtomicU8, Ordering};

/// An instruction-set tier a kernel can run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// Portable scalar code (any target).
    Scalar,
    /// x86-64 AVX2 + FMA (256-bit vectors, fused multiply-add).
    Avx2Fma,
}

const UNKNOWN: u8 = 0;
const SCALAR: u8 = 1;
const AVX2: u8 = 2;

static ISA: AtomicU8 = AtomicU8::new(UNKNOWN);

/// The tier every dispatched kernel uses in this process (probed on first
/// call, then cached).
#[inline]
pub fn isa() -> Isa {
    match ISA.load(Ordering::Relaxed) {
        SCALAR => Isa::Scalar,
        AVX2 => Isa::Avx2Fma,
        _ => {
            let v = detect();
            ISA.store(
                if v == Isa::Avx2Fma { AVX2 } else { SCALAR },
                Ordering::Relaxed,
            );
            v
        }
    }
}

/// True when the AVX2+FMA paths are in use.
#[inline]
pub fn avx2() -> bool {
    isa() == Isa::Avx2Fma
}

/// Whether `TRACKON_FORCE_SCALAR=1` is set (always false without `std`).
pub fn forced_scalar() -> bool {
    #[cfg(feature = "std")]
    {
        std::env::var_os("TRACKON_FORCE_SCALAR").is_some_and(|v| v == "1")
    }
    #[cfg(not(feature = "std"))]
    {
        false
    }
}

static WIDE: AtomicU8 = AtomicU8::new(UNKNOWN);

/// Whether the CPU has AVX-512F, and AVX2+FMA with it (run-time, `std`
/// only; false when scalar is forced). The attention kernel and the GEMM
/// have AVX-512F paths (a 12×32 register tile for the GEMM).
pub fn has_avx512f() -> bool {
    match WIDE.load(Ordering::Relaxed) {
        SCALAR => false,
        AVX2 => true,
        _ => {
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            let v = isa() == Isa::Avx2Fma && std::is_x86_feature_detected!("avx512f");
            #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
            let v = false;
            WIDE.store(if v { AVX2 } else { SCALAR }, Ordering::Relaxed);
            v
        }
    }
}

fn detect() -> Isa {
    if forced_scalar() {
        return Isa::Scalar;
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return Isa::Avx2Fma;
        }
        Isa::Scalar
    }
    #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
    {
        if cfg!(all(
            target_arch = "x86_64",
            target_feature = "avx2",
            target_feature = "fma"
        )) {
            Isa::Avx2Fma
        } else {
            Isa::Scalar
        }
    }
}

/// Peak-FLOPs probe for the benches: `iters` rounds of 12 independent
/// 8-lane FMA chains (AVX2+FMA; 192 FLOPs a round), enough to cover the
/// FMA latency × throughput product; returns their sum (to keep the work
/// observable), or `None` without AVX2+FMA. Ignores `TRACKON_FORCE_SCALAR`.
pub fn fma_chains_avx2(iters: u64) -> Option<f32> {
    #[cfg(all(target_arch = "x86_64", feature = "std"))]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        // SAFETY: AVX2 and FMA were detected just above.
        return Some(unsafe { fma_chains(iters) });
    }
    let _ = iters;
    None
}

/// # Safety
/// Requires AVX2 and FMA.
#[cfg(all(target_arch = "x86_64", feature = "std"))]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_chains(iters: u64) -> f32 {
    use core::arch::x86_64::*;
    let a = _mm256_set1_ps(0.999_999);
    let b = _mm256_set1_ps(1e-7);
    let mut acc = [_mm256_set1_ps(1.0); 12];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm256_setzero_ps();
    for v in acc {
        s = _mm256_add_ps(s, v);
    }
    let mut out = [0.0f32; 8];
    // SAFETY: `out` holds 8 floats.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out.iter().sum()
}

/// [`fma_chains_avx2`] with 512-bit vectors: 16 chains of 16-lane FMAs
/// (512 FLOPs a round), or `None` without AVX-512F.
pub fn fma_chains_avx512(iters: u64) -> Option<f32> {
    #[cfg(all(target_arch = "x86_64", feature = "std"))]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F was detected just above.
        return Some(unsafe { fma_chains_512(iters) });
    }
    let _ = iters;
    None
}

/// # Safety
/// Requires AVX-512F.
#[cfg(all(target_arch = "x86_64", feature = "std"))]
#[target_feature(enable = "avx512f")]
unsafe fn fma_chains_512(iters: u64) -> f32 {
    use core::arch::x86_64::*;
    let a = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(1.0); 16];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for v in acc {
        s = _mm512_add_ps(s, v);
    }
    _mm512_reduce_add_ps(s)
}

/// [`opt_enabled`]`(name)`, read once into `cell` (`UNKNOWN` until then):
/// for switches asked on every call of a small kernel, where scanning the
/// environment string each time would cost more than the work.
fn cached_opt(cell: &AtomicU8, name: &str) -> bool {
    match cell.load(Ordering::Relaxed) {
        UNKNOWN => {
            let on = opt_enabled(name);
            cell.store(if on { 1 } else { 2 }, Ordering::Relaxed);
            on
        }
        v => v == 1,
    }
}

/// [`opt_enabled`]`("erf_fused")`, cached: asked on every GELU call (one
/// per GEMM tile row).
pub fn erf_fused() -> bool {
    static FUSED: AtomicU8 = AtomicU8::new(UNKNOWN);
    cached_opt(&FUSED, "erf_fused")
}

/// [`opt_enabled`]`("gemm_shared_b")`, cached: asked on every threaded GEMM.
pub fn gemm_shared_b() -> bool {
    static SHARED: AtomicU8 = AtomicU8::new(UNKNOWN);
    cached_opt(&SHARED, "gemm_shared_b")
}

/// [`opt_enabled`]`("gemm_avx2_unroll")`, cached: asked on every GEMM that
/// runs the AVX2 tile (its unrolled depth loop, `crate::gemm::avx2`).
pub fn gemm_avx2_unroll() -> bool {
    static UNROLL: AtomicU8 = AtomicU8::new(UNKNOWN);
    cached_opt(&UNROLL, "gemm_avx2_unroll")
}

/// Whether the optimisation `name` is on: all are, unless the environment
/// variable `TRACKON_NO_OPT` lists it (comma-separated, or `all`; read
/// once; without `std` every optimisation is on). For before/after
/// measurements only: every setting gives the reference's results within
/// the parity tolerances. Names: `pool_peak` ([`crate::scratch`]'s
/// peak-bounded residency), `conv_bands`, `conv_taps`, `winograd` and
/// `pool_rows` ([`crate::conv`]'s banded im2col, tap-shifted, Winograd
/// F(2×2, 3×3) and row-wise max-pool paths), `msda_form_flat` (MSDA taps
/// formed 8 items at a time across head boundaries, [`crate::sample`]), `resize_rows` (bilinear resizing
/// row by row within each channel), `transpose_tiled`
/// ([`crate::layout::transpose`]'s tiles), `gn_par` (GroupNorm's groups
/// on all threads), `erf_fused` (GELU's one-rational `erf`, see
/// [`erf_fused`]), `gemm_shared_b` (row bands of a threaded GEMM share one
/// packed B, see [`gemm_shared_b`]), `edge_rows` (a GEMM edge tile
/// finished a row at a time, not element by element), `gemm_avx2_unroll`
/// (the AVX2 tile's unrolled depth loop, see [`gemm_avx2_unroll`]),
/// `pack_a_cols` (a column-major A packed a depth step at a time, not a row
/// at a time across columns), and the model's
/// (`trackon_model::layers::parallel`).
pub fn opt_enabled(name: &str) -> bool {
    #[cfg(feature = "std")]
    {
        static OFF: std::sync::OnceLock<std::string::String> = std::sync::OnceLock::new();
        let off = OFF.get_or_init(|| std::env::var("TRACKON_NO_OPT").unwrap_or_default());
        !(off == "all" || off.split(',').any(|s| s.trim() == name))
    }
    #[cfg(not(feature = "std"))]
    {
        let _ = name;
        true
    }
}
