//! AVX-512F tiled online-softmax attention: the instance of the shared body
//! (`super::flash_body`, the algorithm described in [`super::flash`]) with
//! 16-lane vectors.
//!
//! K is packed in blocks of 32 keys laid out `(dh, 32)` (the last block 16
//! wide when 16 keys or fewer remain), V in column blocks of 32 (last 16);
//! queries go in balanced groups of up to [`QB`] = 12 (49 → 10 + 10 + 10 +
//! 10 + 9) through 12×32 register tiles (24 zmm accumulators, 2 vector loads
//! and 12 broadcasts per step) for both `S = q·Kᵀ` and `P·V`; the `exp2`
//! polynomial is the AVX2 path's on 16 lanes (exactly 0 at −∞).

use super::AttnShape;
use super::flash::{
    FlashScratch, KB, Lines, OutPtr, block_w_of, lines, pack_k, pack_v, prefetch_row,
};
#[cfg(test)]
use crate::cpu::has_avx512f as detected;
use core::arch::x86_64::{
    __m512 as V, _mm512_add_epi32 as add_epi32, _mm512_add_ps as add,
    _mm512_castps_si512 as cast_ps_si, _mm512_castsi512_ps as cast_si_ps, _mm512_fmadd_ps as fmadd,
    _mm512_loadu_ps as loadu, _mm512_max_ps as max, _mm512_mul_ps as mul,
    _mm512_reduce_add_ps as hsum, _mm512_reduce_max_ps as hmax, _mm512_set1_epi32 as set1_epi32,
    _mm512_set1_ps as set1, _mm512_setzero_ps as setzero, _mm512_slli_epi32 as slli_epi32,
    _mm512_storeu_ps as storeu, _mm512_sub_ps as sub,
};

/// `f32` lanes of [`V`].
const LANES: usize = 16;
/// Queries per register tile.
const QB: usize = 12;

/// `x` in every lane (one `vbroadcastss` from memory).
#[inline]
#[target_feature(enable = "avx512f")]
fn bcast(x: &f32) -> V {
    set1(*x)
}

super::flash_body::flash_kernel!("avx512f,avx2,fma", [12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2]);
