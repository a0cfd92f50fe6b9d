//! `.pt` loading (zip container + pickle + storages, and the legacy format)
//! never panics or over-allocates.
//!
//! Invariants: `Err` or `Ok` only; on `Ok` every tensor holds exactly
//! `shape.product()` values, and validation against the default
//! configuration plus the parameter summary run without panicking.
#![no_main]

use libfuzzer_sys::fuzz_target;
use trackon_model::checkpoint::load_pt_bytes;
use trackon_model::config::{self, ModelConfig};

fuzz_target!(|data: &[u8]| {
    let Ok(ck) = load_pt_bytes(data) else {
        return;
    };
    for (_, t) in ck.weights.iter() {
        assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
    }
    let _ = config::validate(&ModelConfig::default(), &ck.weights);
    let _ = config::summarize(&ck.weights).to_string();
    if let Some(args) = &ck.args {
        let mut c = ModelConfig::default();
        let _ = c.apply_args(args);
        let _ = c.check();
    }
});
