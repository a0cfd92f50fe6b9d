//! safetensors loading never panics or over-allocates, and what loads
//! round-trips through the writer bit for bit.
//!
//! Invariants: `Err` or `Ok` only; on `Ok` every tensor holds exactly
//! `shape.product()` values; writing the weights as f32 safetensors and
//! reading them back gives the same names, shapes and (for float / bool
//! sources) the same bits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use trackon_model::Weights;
use trackon_model::checkpoint::safetensors::{StoreDtype, write_bytes};

fuzz_target!(|data: &[u8]| {
    let Ok(w) = Weights::from_safetensors_bytes(data) else {
        return;
    };
    for (_, t) in w.iter() {
        assert_eq!(t.shape.iter().product::<usize>(), t.data.len());
    }
    let bytes = write_bytes(&w, StoreDtype::F32, None).expect("loaded weights can be written");
    let back = Weights::from_safetensors_bytes(&bytes).expect("written weights load");
    assert_eq!(back.len(), w.len());
    for (name, t) in w.iter() {
        let b = back.tensor(name).expect("same names");
        assert_eq!(b.shape, t.shape);
        let src = w.source_dtype(name);
        if src.is_float() || src == trackon_model::checkpoint::DType::Bool {
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&b.data), bits(&t.data), "{name}");
        }
    }
});
