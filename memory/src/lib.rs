//! Fixed-capacity per-query memories for online tracking, and the
//! inference-time extension of temporal embeddings.
//!
//! `no_std` + `alloc`. A [`QueryRing`] holds, for every query, the last
//! `capacity` frames' feature vectors (`dim` floats each) with two flags
//! (`past_mask`: the slot is before the query started or never written;
//! `past_occ`: the slot was predicted occluded). Pushing a frame is O(1) per
//! query (one row write, no shifting); [`QueryRing::view`] gives the last `K`
//! slots in chronological order without moving data. Memory use is fixed at
//! creation (per query) and never grows with the stream length.
#![no_std]
#![warn(missing_docs)]
#![forbid(unsafe_code)]

extern crate alloc;

mod ring;
mod time_embedding;

pub use ring::{QueryRing, RingView};
pub use time_embedding::extend_time_embedding;
