//! The pickle reader never panics and never allocates beyond its budget.
//!
//! Invariants checked on every input: decoding returns `Ok` or `Err` (no
//! panic, no abort); on success the reported end lies inside the input, the
//! tree renders to JSON, and decoding again gives the same tree. The
//! allocation bound is enforced by running under `-rss_limit_mb` /
//! `-malloc_limit_mb` (see README.md) with a budget floor of 16 MiB here.
#![no_main]

use libfuzzer_sys::fuzz_target;
use trackon_model::checkpoint::pickle::{Limits, load_prefix};

fuzz_target!(|data: &[u8]| {
    let limits = Limits {
        alloc_floor: 16 << 20,
        alloc_factor: 32,
        ..Limits::default()
    };
    if let Ok(d) = load_prefix(data, &limits) {
        assert!(d.end <= data.len());
        let _ = d.value.to_json();
        let _ = d.value.globals();
        let again = load_prefix(data, &limits).expect("decoding is deterministic");
        assert!(again.value == d.value || format!("{:?}", again.value) == format!("{:?}", d.value));
    }
});
