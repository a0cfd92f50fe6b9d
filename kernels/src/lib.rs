//! Numeric kernels for trackon: GEMM, attention, sampling, resizing,
//! convolutions, norms and activations, on plain `f32` slices.
//!
//! `no_std` + `alloc`. Feature `std` (default) enables runtime CPU detection
//! (AVX2+FMA paths chosen at run time); feature `rayon` enables threads.
//! Every kernel has a portable scalar path.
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
pub mod attention;
pub mod conv;
pub mod cpu;
pub mod gemm;
pub mod norm;
pub mod par;
pub mod resize;
pub mod sample;
pub mod select;
mod simd;

pub use par::Par;
