//! Reusable layers built from [`crate::Weights`]: each is a small struct
//! with `new(weights, prefix, dims)` (shape-checked lookups) and `forward`.

pub mod deform_block;
pub mod flops;
pub mod linear;
pub mod memory_attention;
pub mod mha;
pub mod msda;
pub mod norm;
pub mod parallel;
pub mod value_ring;

pub use linear::{Precision, with_weight_precision};
