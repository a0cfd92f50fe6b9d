//! Track-On v1 online point tracker (and the zero-shot foundation-model
//! tracker): weights, configuration and the model graphs.
#![forbid(unsafe_code)]

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod engine;
pub mod eval;
pub mod layers;
pub mod tracker;
pub mod trackon2;
pub mod weights;
pub mod zeroshot;

pub use weights::{Tensor, WeightError, Weights};
