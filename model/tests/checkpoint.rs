//! Checkpoint loading against the golden files, and hostile inputs.

use std::path::PathBuf;

use trackon_model::Weights;
use trackon_model::checkpoint::{self, DType, Value};

fn golden(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/golden")).join(rel)
}

#[test]
fn tiny_pt_and_safetensors_are_bit_identical() {
    let st = Weights::from_safetensors_file(&golden("tiny/weights.safetensors")).unwrap();
    let ck = checkpoint::load_pt_file(&golden("tiny/checkpoint.pt")).unwrap();
    let pt = &ck.weights;
    assert_eq!(st.len(), 641);
    assert_eq!(pt.len(), st.len());
    for ((na, a), (nb, b)) in st.iter().zip(pt.iter()) {
        assert_eq!(na, nb);
        assert_eq!(a.shape, b.shape, "{na}");
        let bits = |t: &trackon_model::Tensor| t.data.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(a), bits(b), "{na}");
        assert_eq!(st.source_dtype(na), pt.source_dtype(nb), "{na}");
    }
    assert_eq!(
        pt.source_dtype("backbone.vit_encoder.spm.stem.1.num_batches_tracked"),
        DType::I64
    );
    assert_eq!(ck.epoch, Some(150));
    assert_eq!(ck.state_dict_key.as_deref(), Some("model"));
    let args = ck.args.as_ref().unwrap();
    assert_eq!(args["transformer_embedding_dim"], 64);
    assert_eq!(args["input_size"], serde_json::json!([96, 128]));
    assert!(ck.skipped.is_empty(), "{:?}", ck.skipped);
    assert_eq!(
        ck.globals,
        [
            "collections.OrderedDict",
            "torch._utils._rebuild_tensor_v2",
            "torch.FloatStorage",
            "torch.LongStorage",
            "argparse.Namespace"
        ]
    );
    // from_file dispatches on content.
    let any = Weights::from_file(&golden("tiny/checkpoint.pt")).unwrap();
    assert_eq!(any.len(), 641);
}

#[test]
fn tapvid_pickle_matches_contents() {
    let v = checkpoint::load_pickle_file(&golden("metrics/tapvid_davis_tiny.pkl")).unwrap();
    let bytes = std::fs::read(golden("metrics/tapvid_davis_tiny_contents.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let Value::Dict(videos) = &v else { panic!("{}", v.kind()) };
    let mut n = 0;
    for (name, video) in videos {
        let name = name.as_str().unwrap();
        for field in ["video", "points", "occluded"] {
            let a = video.get(field).and_then(Value::as_array).unwrap();
            let want = st.tensor(&format!("{name}.{field}")).unwrap();
            assert_eq!(a.shape, want.shape(), "{name}.{field}");
            assert_eq!(a.data, want.data(), "{name}.{field}");
            let dt = match field {
                "video" => DType::U8,
                "points" => DType::F32,
                _ => DType::Bool,
            };
            assert_eq!(a.dtype, dt);
            n += 1;
        }
    }
    assert_eq!(n, st.len());
    assert!(n >= 6);
}
