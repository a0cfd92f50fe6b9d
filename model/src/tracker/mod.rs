//! The per-frame tracker stages after the backbone: multi-level features,
//! correlation, re-ranking, offset and visibility heads, memory write.

pub mod correlation;
pub mod feature_decoder;
pub mod levels;
pub mod memory_write;
pub mod offset_head;
pub mod query_decoder;
pub mod query_init;
pub mod rerank;
pub mod spatial_read;
pub mod visibility_head;

pub use levels::HeadDims;
