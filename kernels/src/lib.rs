//! Numeric kernels for trackon: GEMM, attention, sampling, resizing,
//! convolutions, norms and activations, on plain `f32` slices.
//!
//! `no_std` + `alloc`. Feature `std` (default) enables runtime CPU detection
//! (AVX2+FMA paths chosen at run time); feature `rayon` enables threads.
//! Every kernel has a portable scalar path.
//!
//! Dispatch ([`cpu`]): the instruction set is probed once and cached
//! (`is_x86_feature_detected!` under `std`, `cfg!(target_feature)`
//! without); `TRACKON_FORCE_SCALAR=1` forces every kernel onto its scalar
//! path. AVX2+FMA paths: the GEMM 6×16 tile ([`gemm`], with an AVX-512F
//! 12×32 tile chosen on CPUs that have it), tiled online-softmax
//! [`attention`] (with an AVX-512F path likewise), [`sample::msda_sample`], the `axpy` of
//! [`sample::grid_sample_hwc`] and [`conv::avg_pool_hwc`], depthwise and
//! im2col [`conv::conv2d`] (3×3 stride-1 convolutions of 32 or more
//! channels by Winograd F(2×2, 3×3), 16 GEMMs between plain-Rust
//! transforms), [`norm::layer_norm`], [`activation::softmax_rows`],
//! [`activation::gelu`] (libm's `erff` algorithm, vectorised) and
//! [`activation::relu`]. Scalar twins are public (`*_scalar`) and tested
//! against the vector paths in `tests/simd_twins.rs`.
//!
//! Scratch: working buffers come from the recycled pool of [`scratch`], so
//! repeated calls with the same shapes do not allocate ([`alloc_count`]
//! counts, under `std`).
//!
//! Layout conventions: matrices and token lists are row-major; feature maps
//! are either channel-major `(C, H, W)` ("chw") or channel-last `(H, W, C)`
//! ("hwc", i.e. a token list of `H·W` rows of `C`); a flattened grid index is
//! `y * W + x`; points are `(x, y)`.
#![no_std]
#![warn(missing_docs)]

extern crate alloc;
#[cfg(feature = "std")]
extern crate std;

pub mod activation;
#[cfg(feature = "std")]
pub mod alloc_count;
pub mod attention;
pub mod conv;
pub mod cpu;
#[cfg(feature = "std")]
pub mod file_map;
pub mod gemm;
pub mod layout;
pub mod norm;
pub mod par;
pub mod resize;
pub mod sample;
pub mod scratch;
pub mod select;
mod simd;
mod winograd;

pub use par::Par;
