//! Parity of the backbone (preprocess, SPM, ViT, interaction blocks, f1,
//! f_t) with the golden internals of the tiny case.
//!
//! Tolerances: every f32 stage is compared at 1e-4 relative to the golden
//! tensor's max magnitude (`REL`); each stage starts from the previous
//! stage's golden output so a failure names the stage.

mod common;

use common::{G, golden_dir, have_golden, load, tiny};
use std::collections::HashMap;
use std::sync::OnceLock;
use trackon_kernels::Par;
use trackon_kernels::scratch::Buf;
use trackon_model::Weights;
use trackon_model::backbone::{AdapterState, Backbone, BackboneDims};
use trackon_model::engine::ModelDims;

/// Relative tolerance (of the golden tensor's max magnitude) for f32 stages.
const REL: f32 = 1e-4;
/// Frames with per-frame internals.
const FRAMES: [usize; 3] = [0, 1, 9];

/// [`common::assert_close`], printing the max error as a fraction of the
/// tolerance first (visible with `--nocapture`).
fn assert_close(name: &str, got: &[f32], want: &[f32], rel: f32) {
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (g, w)| a.max((g - w).abs()));
    eprintln!(
        "{name}: max abs error {err:.3e}, max |want| {maxmag:.3e}, relative {:.3e} (tolerance {rel:e})",
        err / maxmag
    );
    common::assert_close(name, got, want, rel);
}

struct Fixture {
    backbone: Backbone,
    internals: HashMap<String, G>,
    inputs: HashMap<String, G>,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let text = std::fs::read_to_string(tiny("config.json")).expect("config");
        let dims = ModelDims::from_config_json(&text)
            .map(|d| d.backbone)
            .expect("tiny dims");
        let w = Weights::from_safetensors_file(&golden_dir().join("tiny/weights.safetensors"))
            .expect("weights");
        Fixture {
            backbone: Backbone::new(&w, &dims).expect("backbone"),
            internals: load("tiny/internals.safetensors"),
            inputs: load("tiny/inputs.safetensors"),
        }
    })
}

impl Fixture {
    fn g(&self, name: &str) -> &[f32] {
        &self
            .internals
            .get(name)
            .unwrap_or_else(|| panic!("golden {name}"))
            .data
    }

    /// Raw frame `t` as `(bytes, h, w)`.
    fn frame(&self, t: usize) -> (Vec<u8>, usize, usize) {
        let v = &self.inputs["video"];
        let (h, w) = (v.shape[1], v.shape[2]);
        let n = h * w * 3;
        (
            v.ints[t * n..(t + 1) * n]
                .iter()
                .map(|&b| b as u8)
                .collect(),
            h,
            w,
        )
    }
}

#[test]
fn dims_from_tiny_config() {
    let text = std::fs::read_to_string(tiny("config.json")).unwrap();
    let d = ModelDims::from_config_json(&text)
        .map(|d| d.backbone)
        .unwrap();
    assert_eq!(d.input_hw, (96, 128));
    assert_eq!(
        (d.embed_dim, d.depth, d.num_heads, d.conv_inplane, d.d),
        (96, 4, 6, 16, 64)
    );
    assert_eq!(d.interaction_indexes, vec![[0, 0], [1, 1], [2, 2], [3, 3]]);
    assert_eq!(
        (d.extra_extractors, d.cffn_hidden(), d.pos_grid),
        (2, 24, 37)
    );
    assert_eq!(d.vit_grid(), trackon_model::backbone::Grid { h: 6, w: 9 });
    assert_eq!(d.n_c(), 252);
    BackboneDims::official().validate().unwrap();
    let mut portrait = BackboneDims::official();
    portrait.input_hw = (512, 384);
    portrait.validate().unwrap();
    assert_eq!(
        portrait.vit_grid(),
        trackon_model::backbone::Grid { h: 36, w: 27 }
    );
    let mut bad = BackboneDims::official();
    bad.input_hw = (380, 512);
    assert!(bad.validate().is_err());
}

#[test]
fn preprocess_matches_frame_norm() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    for t in FRAMES {
        let (raw, h, w) = f.frame(t);
        let got = f.backbone.preprocess(&raw, h, w);
        assert_close(
            &format!("f{t}.frame_norm"),
            &got,
            f.g(&format!("f{t}.frame_norm")),
            REL,
        );
    }
}

#[test]
fn spm_and_adapter_tokens() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    let spm = f.backbone.spm(f.g("f0.frame_norm"), Par::Seq);
    assert_close("f0.spm.c2", &spm.c2, f.g("f0.spm.c2"), REL);
    assert_close("f0.spm.c3", &spm.c3, f.g("f0.spm.c3"), REL);
    assert_close("f0.spm.c4", &spm.c4, f.g("f0.spm.c4"), REL);
    assert_close(
        "f0.adapter.c_in",
        &f.backbone.adapter_tokens(&spm),
        f.g("f0.adapter.c_in"),
        REL,
    );
}

#[test]
fn vit_patch_embed_and_tokens() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    let frame = f.g("f0.frame_norm");
    assert_close(
        "f0.vit.patch_embed",
        &f.backbone.patch_embed(frame, Par::Seq),
        f.g("f0.vit.patch_embed"),
        REL,
    );
    assert_close(
        "f0.vit.tokens",
        &f.backbone.vit_tokens(frame, Par::Seq),
        f.g("f0.vit.tokens"),
        REL,
    );
    assert_close(
        "f0.vit.cls_in",
        f.backbone.cls_in(),
        f.g("f0.vit.cls_in"),
        REL,
    );
}

/// Interaction block `i` from the golden inputs of that block.
fn check_interaction(i: usize) {
    let f = fixture();
    let (x, c, cls) = if i == 0 {
        (
            "f0.vit.tokens".to_string(),
            "f0.adapter.c_in".to_string(),
            "f0.vit.cls_in".to_string(),
        )
    } else {
        let p = format!("f0.interaction{}", i - 1);
        (format!("{p}.x"), format!("{p}.c"), format!("{p}.cls"))
    };
    let mut s = AdapterState {
        x: Buf::from_slice(f.g(&x)),
        c: Buf::from_slice(f.g(&c)),
        cls: Buf::from_slice(f.g(&cls)),
    };
    f.backbone.interaction(i, &mut s, Par::Seq);
    let p = format!("f0.interaction{i}");
    assert_close(&format!("{p}.x"), &s.x, f.g(&format!("{p}.x")), REL);
    assert_close(&format!("{p}.cls"), &s.cls, f.g(&format!("{p}.cls")), REL);
    assert_close(&format!("{p}.c"), &s.c, f.g(&format!("{p}.c")), REL);
}

#[test]
fn interaction0() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    check_interaction(0);
}

#[test]
fn interaction1() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    check_interaction(1);
}

#[test]
fn interaction2() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    check_interaction(2);
}

#[test]
fn interaction3() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    check_interaction(3);
}

/// The last block with its extractors on the c2 level alone (what
/// [`Backbone::adapter`] runs, as f1 reads only c2): the c2 tokens, the
/// ViT tokens and the class token get the full block's bits on 1 and 2
/// threads, and the c3 and c4 tokens keep their input.
#[test]
fn last_block_on_c2_alone_keeps_the_full_blocks_bits() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    let b = &f.backbone;
    let input = || AdapterState {
        x: Buf::from_slice(f.g("f0.interaction2.x")),
        c: Buf::from_slice(f.g("f0.interaction2.c")),
        cls: Buf::from_slice(f.g("f0.interaction2.cls")),
    };
    let n2 = b.geometry.c_grids[0].len() * b.dims.embed_dim;
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for par in [Par::Seq, Par::Rayon(2)] {
        let mut full = input();
        b.interactions[3].forward(&mut full, &b.geometry, par);
        let mut c2 = input();
        b.interactions[3].forward_levels(&mut c2, &b.geometry, 1, par);
        assert_eq!(bits(&c2.c[..n2]), bits(&full.c[..n2]), "c2 tokens, {par:?}");
        assert_eq!(bits(&c2.x), bits(&full.x), "ViT tokens, {par:?}");
        assert_eq!(bits(&c2.cls), bits(&full.cls), "class token, {par:?}");
        assert_eq!(&c2.c[n2..], &input().c[n2..], "c3 and c4 tokens, {par:?}");
        assert_ne!(
            &full.c[n2..],
            &input().c[n2..],
            "the full block updates c3, c4"
        );
    }
}

#[test]
fn f1_from_final_tokens() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    // c1 comes from the SPM (not dumped); c from the golden last block.
    let spm = f.backbone.spm(f.g("f0.frame_norm"), Par::Seq);
    let f1 = f
        .backbone
        .f1(f.g("f0.interaction3.c"), &spm.c1, Par::Rayon(2));
    assert_close("f0.adapter.f1", &f1, f.g("f0.adapter.f1"), REL);
}

#[test]
fn adapter_from_frame_norm() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    for t in FRAMES {
        let f1 = f
            .backbone
            .adapter(f.g(&format!("f{t}.frame_norm")), Par::Seq);
        assert_close(
            &format!("f{t}.adapter.f1"),
            &f1,
            f.g(&format!("f{t}.adapter.f1")),
            REL,
        );
    }
}

#[test]
fn projection_from_f1() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    for t in FRAMES {
        let ft = f
            .backbone
            .project(f.g(&format!("f{t}.adapter.f1")), Par::Seq);
        assert_close(&format!("f{t}.f_t"), &ft, f.g(&format!("f{t}.f_t")), REL);
    }
}

#[test]
fn encode_raw_frames_end_to_end() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let f = fixture();
    for t in FRAMES {
        let (raw, h, w) = f.frame(t);
        let ft = f.backbone.encode(&raw, h, w, Par::Seq);
        assert_close(
            &format!("f{t}.f_t (end to end)"),
            &ft,
            f.g(&format!("f{t}.f_t")),
            REL,
        );
    }
}

/// The tiny weights with `frame_pos_embedding` reshaped for a portrait
/// input, and without `skip`.
fn tiny_weights_for(dims: &BackboneDims, skip: Option<&str>) -> Weights {
    // The repository's copy of the tiny checkpoint (same tensors as golden
    // `weights.safetensors`, `tests/checkpoint.rs` checks).
    let w = Weights::from_file(&tiny("checkpoint.pt")).unwrap();
    let mut out = Weights::new();
    for (name, t) in w.iter() {
        if Some(name) == skip {
            continue;
        }
        let mut t = t.clone();
        if name == "backbone.frame_pos_embedding" {
            let g = dims.f_grid();
            t.shape = vec![1, dims.d, g.h, g.w];
        }
        out.insert(name, t);
    }
    out
}

#[test]
fn portrait_input_runs() {
    // 128x96 (portrait): ViT grid 9x6 after resizing to 126x84, c grids
    // 16x12 / 8x6 / 4x3; nothing in the backbone assumes landscape.
    let text = std::fs::read_to_string(tiny("config.json")).unwrap();
    let mut dims = ModelDims::from_config_json(&text)
        .map(|d| d.backbone)
        .unwrap();
    dims.input_hw = (128, 96);
    let b = Backbone::new(&tiny_weights_for(&dims, None), &dims).unwrap();
    let raw: Vec<u8> = (0..150 * 100 * 3).map(|i| (i * 7 % 251) as u8).collect();
    let ft = b.encode(&raw, 150, 100, Par::Seq);
    assert_eq!(ft.len(), 32 * 24 * dims.d);
    assert!(ft.iter().all(|v| v.is_finite()));
}

#[test]
fn missing_tensor_is_an_error() {
    let text = std::fs::read_to_string(tiny("config.json")).unwrap();
    let dims = ModelDims::from_config_json(&text)
        .map(|d| d.backbone)
        .unwrap();
    let name = "backbone.vit_encoder.interactions.3.extra_extractors.1.ffn.dwconv.dwconv.bias";
    let err = Backbone::new(&tiny_weights_for(&dims, Some(name)), &dims).unwrap_err();
    assert_eq!(err, trackon_model::WeightError::Missing(name.to_string()));
}
