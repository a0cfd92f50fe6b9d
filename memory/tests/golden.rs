//! The time-embedding extension against the reference's `set_memory_size`.

use trackon_memory::extend_time_embedding;

/// The bytes of golden file `rel`, or `None` (skip, see `trackon_testkit`).
fn golden(rel: &str) -> Option<Vec<u8>> {
    let p = trackon_testkit::golden(rel)?;
    Some(std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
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
    let Some(wb) = golden("tiny/weights.safetensors") else {
        return;
    };
    let Some(ib) = golden("tiny/internals.safetensors") else {
        return;
    };
    let w = safetensors::SafeTensors::deserialize(&wb).unwrap();
    let i = safetensors::SafeTensors::deserialize(&ib).unwrap();
    for module in ["query_decoder", "sm_query_updater"] {
        let (shape, te) = f32s(&w, &format!("{module}.time_embedding"));
        let (eshape, want) = f32s(&i, &format!("ext.{module}.time_embedding"));
        let (k, d, ki) = (shape[1] - 1, shape[2], eshape[1] - 1);
        let got = extend_time_embedding(&te, k, d, ki);
        // (1, Ki + 1, D): one row per extended slot plus the query row.
        assert_eq!(
            want.len(),
            (ki + 1) * d,
            "{module}: golden shape {eshape:?}"
        );
        assert_eq!(got.len(), want.len(), "{module}: extended length");
        let maxmag = want.iter().fold(0f32, |a, b| a.max(b.abs()));
        assert!(
            maxmag.is_finite() && maxmag > 0.0,
            "{module}: golden max {maxmag}"
        );
        // Single interpolation op: relative 1e-6 of the max magnitude. The
        // negated `>` also fails on NaN.
        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
            assert!(
                g.is_finite() && (g - e).abs() <= 1e-6 * maxmag,
                "{module}[{i}]: {g} vs {e}"
            );
        }
    }
}
