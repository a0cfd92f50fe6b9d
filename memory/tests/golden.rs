//! The time-embedding extension against the reference's `set_memory_size`.

use std::path::PathBuf;
use trackon_memory::extend_time_embedding;

fn golden(rel: &str) -> Vec<u8> {
    let p = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/golden")).join(rel);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn f32s(st: &safetensors::SafeTensors<'_>, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    let v = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (t.shape().to_vec(), v)
}

#[test]
fn extension_matches_reference_set_memory_size() {
    let wb = golden("tiny/weights.safetensors");
    let ib = golden("tiny/internals.safetensors");
    let w = safetensors::SafeTensors::deserialize(&wb).unwrap();
    let i = safetensors::SafeTensors::deserialize(&ib).unwrap();
    for module in ["query_decoder", "sm_query_updater"] {
        let (shape, te) = f32s(&w, &format!("{module}.time_embedding"));
        let (eshape, want) = f32s(&i, &format!("ext.{module}.time_embedding"));
        let (k, d, ki) = (shape[1] - 1, shape[2], eshape[1] - 1);
        let got = extend_time_embedding(&te, k, d, ki);
        let maxmag = want.iter().fold(0f32, |a, b| a.max(b.abs()));
        // Single interpolation op: relative 1e-6 of the max magnitude.
        for (g, e) in got.iter().zip(&want) {
            assert!((g - e).abs() <= 1e-6 * maxmag, "{module}: {g} vs {e}");
        }
    }
}
