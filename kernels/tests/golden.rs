//! Parity of every kernel case in `golden/tiny/kernels.safetensors` (PyTorch
//! reference outputs). Single ops are checked at 1e-5 of the golden tensor's
//! max magnitude; the module-level cases (MHA, MSDA, correlation), which chain
//! several reductions, at 1e-5 as well unless noted.

mod common;

use common::{G, assert_close, chw_to_hwc, have_golden, hwc_to_chw, load};
use std::collections::HashMap;
use std::sync::OnceLock;
use trackon_kernels::Par;
use trackon_kernels::activation::{gelu, softmax_rows};
use trackon_kernels::attention::{AttnShape, attention};
use trackon_kernels::conv::{
    Conv2d, avg_pool_chw, avg_pool_hwc, conv_transpose2x2_s2, conv2d, max_pool3x3_s2_p1,
};
use trackon_kernels::gemm::{Act, linear};
use trackon_kernels::norm::{
    BatchNorm, batch_norm_chw, l2_normalize_rows, layer_norm, layer_norm_to,
};
use trackon_kernels::resize::{interp_linear_1d_ac, resize_bicubic, resize_bilinear};
use trackon_kernels::sample::{Level, Padding, grid_sample_hwc, msda_sample};
use trackon_kernels::select::{argmax, topk_desc};

/// Tolerance for single ops, relative to the golden tensor's max magnitude.
const REL: f32 = 1e-5;

fn golden() -> &'static HashMap<String, G> {
    static G: OnceLock<HashMap<String, G>> = OnceLock::new();
    G.get_or_init(|| load("tiny/kernels.safetensors"))
}

fn t(case: &str, name: &str) -> &'static G {
    let key = format!("kern.{case}.{name}");
    golden()
        .get(&key)
        .unwrap_or_else(|| panic!("missing golden tensor {key}"))
}

fn grid_sample_case(case: &str, padding: Padding) {
    let (input, grid, want) = (t(case, "input"), t(case, "grid"), t(case, "output"));
    let [n, c, h, w] = input.shape[..] else {
        panic!()
    };
    let (ho, wo) = (grid.shape[1], grid.shape[2]);
    let mut got = Vec::new();
    for b in 0..n {
        // (h, w, c) map of batch b
        let map = chw_to_hwc(&input.data[b * c * h * w..][..c * h * w], c, h, w);
        let g = &grid.data[b * ho * wo * 2..][..ho * wo * 2];
        let mut o = vec![f32::NAN; ho * wo * c]; // (ho·wo, c)
        grid_sample_hwc(&map, h, w, c, g, padding, &mut o);
        got.extend(hwc_to_chw(&o, ho * wo, c));
    }
    assert_close(case, &got, &want.data, REL);
}

#[test]
fn grid_sample_bilinear_zeros() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    grid_sample_case("grid_sample_bilinear_zeros", Padding::Zeros);
}

#[test]
fn grid_sample_bilinear_border() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    grid_sample_case("grid_sample_bilinear_border", Padding::Border);
}

fn bilinear_case(case: &str) {
    let (input, want) = (t(case, "input"), t(case, "output"));
    let [_, c, h, w] = input.shape[..] else {
        panic!()
    };
    let (ho, wo) = (want.shape[2], want.shape[3]);
    let mut got = vec![f32::NAN; c * ho * wo];
    resize_bilinear(&input.data, c, h, w, ho, wo, false, &mut got);
    assert_close(case, &got, &want.data, REL);
}

#[test]
fn interp_bilinear() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    for case in [
        "interp_bilinear_up",
        "interp_bilinear_down",
        "interp_bilinear_video",
        "interp_bilinear_vit14",
    ] {
        bilinear_case(case);
    }
}

#[test]
fn interp_bicubic() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    for case in ["interp_bicubic_posembed", "interp_bicubic_up"] {
        let (input, want) = (t(case, "input"), t(case, "output"));
        let [_, c, h, w] = input.shape[..] else {
            panic!()
        };
        let (ho, wo) = (want.shape[2], want.shape[3]);
        let mut got = vec![f32::NAN; c * ho * wo];
        resize_bicubic(&input.data, c, h, w, ho, wo, &mut got);
        assert_close(case, &got, &want.data, REL);
    }
}

#[test]
fn interp_linear1d_align_corners() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    for case in [
        "interp_linear1d_ac_4_to_6",
        "interp_linear1d_ac_5_to_9",
        "interp_linear1d_ac_12_to_48",
        "interp_linear1d_ac_12_to_7",
    ] {
        let (input, want) = (t(case, "input"), t(case, "output"));
        let (c, n, m) = (input.shape[1], input.shape[2], want.shape[2]);
        let mut got = vec![f32::NAN; c * m];
        interp_linear_1d_ac(&input.data, c, n, m, &mut got);
        assert_close(case, &got, &want.data, REL);
    }
}

#[test]
fn avg_pool2d() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    for (case, k) in [
        ("avg_pool2d_k2", 2),
        ("avg_pool2d_k4", 4),
        ("avg_pool2d_k8", 8),
        ("avg_pool2d_k4_ragged", 4),
    ] {
        let (input, want) = (t(case, "input"), t(case, "output"));
        let [_, c, h, w] = input.shape[..] else {
            panic!()
        };
        let (ho, wo) = (h / k, w / k);
        let mut got = vec![f32::NAN; c * ho * wo];
        avg_pool_chw(&input.data, c, h, w, k, &mut got);
        assert_close(case, &got, &want.data, REL);
        // channel-last twin
        let hwc = chw_to_hwc(&input.data, c, h, w);
        let mut o = vec![f32::NAN; ho * wo * c];
        avg_pool_hwc(&hwc, h, w, c, k, &mut o);
        assert_close(
            &format!("{case} (hwc)"),
            &hwc_to_chw(&o, ho * wo, c),
            &want.data,
            REL,
        );
    }
}

#[test]
fn max_pool2d_3x3_s2_p1() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "max_pool2d_3x3_s2_p1";
    let (input, want) = (t(case, "input"), t(case, "output"));
    let [_, c, h, w] = input.shape[..] else {
        panic!()
    };
    let mut got = vec![f32::NAN; want.data.len()];
    max_pool3x3_s2_p1(&input.data, c, h, w, &mut got, trackon_kernels::Par::Seq);
    assert_close(case, &got, &want.data, 0.0);
}

fn conv_case(case: &str, stride: usize, pad: usize, groups: usize, bias: bool) {
    let (input, weight, want) = (t(case, "input"), t(case, "weight"), t(case, "output"));
    let [_, cin, h, w] = input.shape[..] else {
        panic!()
    };
    let [cout, _, kh, kw] = weight.shape[..] else {
        panic!()
    };
    let cv = Conv2d {
        cin,
        cout,
        kh,
        kw,
        stride,
        pad,
        groups,
    };
    let (ho, wo) = cv.out_size(h, w);
    assert_eq!([ho, wo], [want.shape[2], want.shape[3]], "{case}: out size");
    let b = bias.then(|| t(case, "bias").data.as_slice());
    for par in [Par::Seq, Par::Rayon(2)] {
        let mut got = vec![f32::NAN; cout * ho * wo];
        conv2d(&input.data, h, w, &cv, &weight.data, b, &mut got, par);
        assert_close(case, &got, &want.data, REL);
    }
}

#[test]
fn conv2d_cases() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    conv_case("conv3x3_s2_p1_nobias", 2, 1, 1, false);
    conv_case("conv3x3_s1_p1_nobias", 1, 1, 1, false);
    conv_case("conv1x1_bias", 1, 0, 1, true);
    conv_case("conv14x14_s14_patch", 14, 0, 1, true);
    conv_case("dwconv3x3_g", 1, 1, 6, true);
}

#[test]
fn convtranspose2x2_s2() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "convtranspose2x2_s2";
    let (input, weight, bias, want) = (
        t(case, "input"),
        t(case, "weight"),
        t(case, "bias"),
        t(case, "output"),
    );
    let [_, cin, h, w] = input.shape[..] else {
        panic!()
    };
    let cout = weight.shape[1];
    let mut got = vec![f32::NAN; cout * 4 * h * w];
    conv_transpose2x2_s2(
        &input.data,
        cin,
        h,
        w,
        &weight.data,
        cout,
        Some(&bias.data),
        &mut got,
    );
    assert_close(case, &got, &want.data, REL);
}

#[test]
fn batchnorm2d_eval() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "batchnorm2d_eval";
    let input = t(case, "input");
    let c = input.shape[1];
    let bn = BatchNorm {
        weight: &t(case, "weight").data,
        bias: &t(case, "bias").data,
        mean: &t(case, "running_mean").data,
        var: &t(case, "running_var").data,
        eps: 1e-5,
    };
    let mut got = input.data.clone();
    batch_norm_chw(&mut got, c, &bn);
    assert_close(case, &got, &t(case, "output").data, REL);
}

#[test]
fn layernorm() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    for (case, eps) in [("layernorm_eps1e-5", 1e-5), ("layernorm_eps1e-6", 1e-6)] {
        let input = t(case, "input");
        let d = input.shape[1];
        let (g, b, want) = (
            &t(case, "weight").data,
            &t(case, "bias").data,
            &t(case, "output").data,
        );
        let mut got = input.data.clone();
        layer_norm(&mut got, d, g, b, eps);
        assert_close(case, &got, want, REL);
        let mut got2 = vec![f32::NAN; got.len()];
        layer_norm_to(&input.data, &mut got2, d, g, b, eps);
        assert_close(case, &got2, want, REL);
    }
}

#[test]
fn gelu_erf() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "gelu_erf";
    let mut got = t(case, "input").data.clone();
    gelu(&mut got);
    assert_close(case, &got, &t(case, "output").data, REL);
}

/// `nn.MultiheadAttention` forward from its packed weights on our kernels:
/// `q (b·nq, d)`, `kv` inputs `(b·nk, d)`, `mask (b, nk)`; returns `(b·nq, d)`.
#[allow(clippy::too_many_arguments)]
fn mha(
    case: &str,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[bool]>,
    b: usize,
    nq: usize,
    nk: usize,
    heads: usize,
    par: Par,
) -> Vec<f32> {
    let w = &t(case, "in_proj_weight").data; // (3d, d)
    let bias = &t(case, "in_proj_bias").data; // (3d)
    let d = w.len() / 3 / (bias.len() / 3);
    assert_eq!(d * 3, bias.len());
    let proj = |x: &[f32], n: usize, part: usize| {
        let mut y = vec![f32::NAN; n * d];
        linear(
            x,
            n,
            d,
            &w[part * d * d..][..d * d],
            d,
            Some(&bias[part * d..][..d]),
            Act::None,
            &mut y,
            par,
        );
        y
    };
    let (qp, kp, vp) = (proj(q, b * nq, 0), proj(k, b * nk, 1), proj(v, b * nk, 2));
    let dh = d / heads;
    let shape = AttnShape {
        batch: b,
        nq,
        nk,
        heads,
        dh,
        ldq: d,
        ldk: d,
        ldv: d,
        ldo: d,
        scale: 1.0 / (dh as f32).sqrt(),
    };
    let mut att = vec![f32::NAN; b * nq * d];
    attention(&qp, &kp, &vp, mask, &shape, &mut att, par);
    let mut out = vec![f32::NAN; b * nq * d];
    let (ow, ob) = (
        &t(case, "out_proj_weight").data,
        &t(case, "out_proj_bias").data,
    );
    linear(&att, b * nq, d, ow, d, Some(ob), Act::None, &mut out, par);
    out
}

fn mask_of(g: &G) -> Vec<bool> {
    g.ints.iter().map(|&x| x != 0).collect()
}

#[test]
fn mha_cross() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "mha_cross";
    let (q, k, v) = (t(case, "q"), t(case, "k"), t(case, "v"));
    let mask = mask_of(t(case, "key_padding_mask"));
    let [b, nq, _] = q.shape[..] else { panic!() };
    let nk = k.shape[1];
    for par in [Par::Seq, Par::Rayon(2)] {
        let got = mha(
            case,
            &q.data,
            &k.data,
            &v.data,
            Some(&mask),
            b,
            nq,
            nk,
            4,
            par,
        );
        assert_close(case, &got, &t(case, "output").data, REL);
    }
}

#[test]
fn mha_self_fastpath() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    // Same weights as mha_cross; one packed (n, 3d) projection read through
    // column offsets, as the model's self-attention does.
    let case = "mha_self_fastpath";
    let x = t(case, "x");
    let mask = mask_of(t(case, "key_padding_mask"));
    let [b, n, d] = x.shape[..] else { panic!() };
    let w = "mha_cross";
    let (wi, bi) = (&t(w, "in_proj_weight").data, &t(w, "in_proj_bias").data);
    let mut qkv = vec![f32::NAN; b * n * 3 * d]; // (b·n, 3d)
    linear(
        &x.data,
        b * n,
        d,
        wi,
        3 * d,
        Some(bi),
        Act::None,
        &mut qkv,
        Par::Seq,
    );
    let heads = 4;
    let dh = d / heads;
    let shape = AttnShape {
        batch: b,
        nq: n,
        nk: n,
        heads,
        dh,
        ldq: 3 * d,
        ldk: 3 * d,
        ldv: 3 * d,
        ldo: d,
        scale: 1.0 / (dh as f32).sqrt(),
    };
    let mut att = vec![f32::NAN; b * n * d];
    attention(
        &qkv,
        &qkv[d..],
        &qkv[2 * d..],
        Some(&mask),
        &shape,
        &mut att,
        Par::Seq,
    );
    let mut out = vec![f32::NAN; b * n * d];
    linear(
        &att,
        b * n,
        d,
        &t(w, "out_proj_weight").data,
        d,
        Some(&t(w, "out_proj_bias").data),
        Act::None,
        &mut out,
        Par::Seq,
    );
    assert_close(case, &out, &t(case, "output").data, REL);
    // and the composite path gives the same within tolerance
    let composite = mha(
        w,
        &x.data,
        &x.data,
        &x.data,
        Some(&mask),
        b,
        n,
        n,
        heads,
        Par::Seq,
    );
    assert_close(case, &composite, &t(case, "output").data, REL);
}

/// mmcv `MultiScaleDeformableAttention` (batch 1) on our kernels; the output
/// includes the `+ query` residual.
fn msda_case(case: &str, heads: usize, points: usize, kpm: bool) {
    let query = t(case, "query");
    let value = t(case, "value");
    let refp = t(case, "reference_points");
    let shapes = &t(case, "spatial_shapes").ints;
    let starts = &t(case, "level_start_index").ints;
    let (nq, d) = (query.shape[1], query.shape[2]);
    let nv = value.shape[1];
    let nl = starts.len();
    let ref_levels = refp.shape[2]; // 1 (broadcast) or nl
    let levels: Vec<Level> = (0..nl)
        .map(|l| Level {
            h: shapes[2 * l] as usize,
            w: shapes[2 * l + 1] as usize,
            start: starts[l] as usize,
        })
        .collect();
    let lin = |x: &[f32], m: usize, wname: &str, n: usize| {
        let mut y = vec![f32::NAN; m * n];
        let w = &t(case, &format!("{wname}_weight")).data;
        let b = &t(case, &format!("{wname}_bias")).data;
        linear(x, m, d, w, n, Some(b), Act::None, &mut y, Par::Seq);
        y
    };
    // (nv, d) projected values, masked rows zeroed
    let mut v = lin(&value.data, nv, "value_proj", d);
    if kpm {
        let m = mask_of(t(case, "key_padding_mask"));
        for (row, &mm) in v.chunks_exact_mut(d).zip(&m) {
            if mm {
                row.fill(0.0);
            }
        }
    }
    let hlp = heads * nl * points;
    // (nq, heads, L, P, 2) offsets and (nq, heads, L·P) logits
    let off = lin(&query.data, nq, "sampling_offsets", hlp * 2);
    let mut attn = lin(&query.data, nq, "attention_weights", hlp);
    softmax_rows(&mut attn, nl * points);
    let mut loc = vec![0.0f32; nq * hlp * 2];
    for q in 0..nq {
        for h in 0..heads {
            for (l, lv) in levels.iter().enumerate() {
                let rl = if ref_levels == 1 { 0 } else { l };
                let r = &refp.data[(q * ref_levels + rl) * 2..][..2];
                for p in 0..points {
                    let i = ((q * heads + h) * nl + l) * points + p;
                    loc[2 * i] = r[0] + off[2 * i] / lv.w as f32;
                    loc[2 * i + 1] = r[1] + off[2 * i + 1] / lv.h as f32;
                }
            }
        }
    }
    let mut s = vec![f32::NAN; nq * d];
    msda_sample(
        &v,
        &levels,
        heads,
        d / heads,
        points,
        nq,
        &loc,
        &attn,
        &mut s,
    );
    let mut out = lin(&s, nq, "output_proj", d);
    for (o, qv) in out.iter_mut().zip(&query.data) {
        *o += qv;
    }
    assert_close(case, &out, &t(case, "output").data, REL);
}

#[test]
fn msda_1level() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    msda_case("msda_1level", 6, 4, false);
}

#[test]
fn msda_1level_kpm() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    msda_case("msda_1level_kpm", 6, 4, true);
}

#[test]
fn msda_4level() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    msda_case("msda_4level", 8, 4, false);
}

#[test]
fn msda_3level_refbcast() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    msda_case("msda_3level_refbcast", 6, 4, false);
}

#[test]
fn correlation4() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "correlation4";
    let (q, f, cw) = (t(case, "q"), t(case, "f"), &t(case, "corr_weight").data);
    let (n, c) = (q.shape[1], q.shape[2]);
    let (h, w) = (8usize, 16usize);
    assert_eq!(f.shape[1], h * w);
    let mut qn = q.data.clone(); // (N, C)
    l2_normalize_rows(&mut qn, c, 1e-12);
    let mut got = vec![0.0f32; n * h * w]; // (N, P)
    for (l, k) in [1usize, 2, 4, 8].into_iter().enumerate() {
        let (hl, wl) = (h / k, w / k);
        let mut fl = vec![f32::NAN; hl * wl * c]; // (P_l, C)
        if k == 1 {
            fl.copy_from_slice(&f.data);
        } else {
            avg_pool_hwc(&f.data, h, w, c, k, &mut fl);
        }
        l2_normalize_rows(&mut fl, c, 1e-12);
        let mut dots = vec![f32::NAN; n * hl * wl]; // (N, hl, wl)
        linear(
            &qn,
            n,
            c,
            &fl,
            hl * wl,
            None,
            Act::None,
            &mut dots,
            Par::Seq,
        );
        let mut up = vec![f32::NAN; n * h * w]; // (N, H, W)
        resize_bilinear(&dots, n, hl, wl, h, w, false, &mut up);
        for (g, u) in got.iter_mut().zip(&up) {
            *g += cw[l] * u;
        }
    }
    assert_close(case, &got, &t(case, "output").data, REL);
}

#[test]
fn topk16() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let case = "topk16";
    let (input, vals, idx) = (t(case, "input"), t(case, "values"), t(case, "indices"));
    let [rows, n] = input.shape[..] else { panic!() };
    let k = vals.shape[1];
    for r in 0..rows {
        let row = &input.data[r * n..][..n];
        let mut got = vec![0usize; k];
        topk_desc(row, &mut got);
        let want: Vec<usize> = idx.ints[r * k..][..k].iter().map(|&i| i as usize).collect();
        assert_eq!(got, want, "topk16 row {r}: indices");
        let gv: Vec<f32> = got.iter().map(|&i| row[i]).collect();
        assert_eq!(gv, vals.data[r * k..][..k], "topk16 row {r}: values");
    }
}

#[test]
fn topk_ties() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    // torch.topk's order among equal values is implementation-defined (here
    // [1, 4, 3, 7]); ours is documented as lower index first. Values must match
    // exactly and the index sets must agree; argmax is the first maximum.
    let case = "topk_ties";
    let (input, vals, idx) = (t(case, "input"), t(case, "values"), t(case, "indices"));
    let row = &input.data;
    let mut got = vec![0usize; vals.data.len()];
    topk_desc(row, &mut got);
    let gv: Vec<f32> = got.iter().map(|&i| row[i]).collect();
    assert_eq!(gv, vals.data, "topk_ties values");
    let mut gs = got.clone();
    gs.sort_unstable();
    let mut ws: Vec<usize> = idx.ints.iter().map(|&i| i as usize).collect();
    ws.sort_unstable();
    assert_eq!(gs, ws, "topk_ties index set");
    assert_eq!(got, vec![1, 3, 4, 7], "topk_ties: ties lower index first");
    assert_eq!(
        argmax(row),
        t(case, "argmax").ints[0] as usize,
        "argmax = first maximum"
    );
}
