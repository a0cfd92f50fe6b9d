//! Track-On v1 online point tracker: weights, configuration and the model graph.

pub mod backbone;
pub mod checkpoint;
pub mod config;
pub mod engine;
pub mod eval;
pub mod layers;
pub mod tracker;
pub mod trackon2;
pub mod weights;

pub use weights::{Tensor, WeightError, Weights};
