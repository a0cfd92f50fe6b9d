//! The `trackon` command line: frame sources, query parsing, track writers,
//! overlays. The binary in `main.rs` wires them to the engine.
#![forbid(unsafe_code)]

pub mod args;
pub mod bench;
pub mod eval;
pub mod frames;
pub mod jpeg;
pub mod output;
pub mod overlay;
pub mod queries;
pub mod run;
pub mod session;
