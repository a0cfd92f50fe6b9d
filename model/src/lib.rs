//! Track-On v1 online point tracker: weights, configuration and the model graph.

pub mod weights;

pub use weights::{Tensor, WeightError, Weights};
