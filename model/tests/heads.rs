//! Parity of the tracker heads (correlation, re-ranking, offset head,
//! visibility head, memory write) against the tiny golden internals.
//!
//! Every stage is fed the golden inputs of frames 0, 1 and 9 and compared
//! on the queries that have started by that frame (the engine never
//! computes the others).

mod common;

use common::{G, assert_close, golden_dir, have_golden, load, tiny};
use std::collections::HashMap;
use std::sync::OnceLock;
use trackon_kernels::Par;
use trackon_model::Weights;
use trackon_model::engine::ModelDims;
use trackon_model::tracker::HeadDims;
use trackon_model::tracker::correlation::{CorrTarget, Correlation};
use trackon_model::tracker::levels::Pyramid;
use trackon_model::tracker::memory_write::MemoryWriter;
use trackon_model::tracker::offset_head::OffsetHead;
use trackon_model::tracker::rerank::{Rerank, rerank_pyramid};
use trackon_model::tracker::visibility_head::VisibilityHead;

/// Frames with per-stage internals.
const FRAMES: [usize; 3] = [0, 1, 9];

/// Golden data shared by the tests of this file.
struct Golden {
    dims: HeadDims,
    weights: Weights,
    internals: HashMap<String, G>,
    /// Start frame of every query.
    starts: Vec<usize>,
}

fn golden() -> &'static Golden {
    static G: OnceLock<Golden> = OnceLock::new();
    G.get_or_init(|| {
        let cfg = std::fs::read_to_string(tiny("config.json")).expect("config.json");
        let dims = ModelDims::from_config_json(&cfg)
            .map(|d| d.heads)
            .expect("head dims");
        let weights =
            Weights::from_safetensors_file(&golden_dir().join("tiny/weights.safetensors"))
                .expect("weights");
        let internals = load("tiny/internals.safetensors");
        let outputs = load("tiny/outputs.safetensors");
        let qm = &outputs["all.queries_model"];
        let starts = qm.data.chunks_exact(3).map(|r| r[0] as usize).collect();
        Golden {
            dims,
            weights,
            internals,
            starts,
        }
    })
}

impl Golden {
    fn get(&self, name: &str) -> &G {
        self.internals
            .get(name)
            .unwrap_or_else(|| panic!("golden tensor {name} missing"))
    }

    /// Indices of the queries started by frame `t`.
    fn active(&self, t: usize) -> Vec<usize> {
        (0..self.starts.len())
            .filter(|&i| self.starts[i] <= t)
            .collect()
    }
}

/// Rows `idx` of a row-major tensor with rows of `w` values.
fn rows(data: &[f32], w: usize, idx: &[usize]) -> Vec<f32> {
    idx.iter()
        .flat_map(|&i| data[i * w..(i + 1) * w].iter().copied())
        .collect()
}

/// Prints the worst error (absolute and relative to max |want|), then
/// asserts it is within `rel`.
fn check(name: &str, got: &[f32], want: &[f32], rel: f32) {
    let maxmag = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    let err = got
        .iter()
        .zip(want)
        .fold(0.0f32, |a, (g, w)| a.max((g - w).abs()));
    eprintln!(
        "{name}: max abs err {err:.3e} (tol {:.3e}), rel {:.3e} (tol {rel:.3e} x max |want| {maxmag:.3e})",
        rel * maxmag,
        err / maxmag
    );
    assert_close(name, got, want, rel);
}

#[test]
fn head_dims_from_config() {
    let cfg = std::fs::read_to_string(tiny("config.json")).expect("config.json");
    let d = &ModelDims::from_config_json(&cfg)
        .map(|d| d.heads)
        .expect("head dims");
    assert_eq!(
        (d.dim, d.stride, d.input_hw, d.h_prime(), d.w_prime()),
        (64, 4, (96, 128), 24, 32)
    );
    assert_eq!((d.heads, d.levels, d.points, d.top_k), (8, 4, 4, 16));
    assert_eq!(d.patch_centre(33), [6.0, 6.0]);
    assert_eq!(d.ref_point([-3.0, 200.0]), [0.0, 1.0]);
    HeadDims::official()
        .validate()
        .expect("official dims are valid");
}

#[test]
fn pyramid_layout() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let g = golden();
    let h = &g.get("f0.h_t").data;
    let p = Pyramid::of_map(h, &g.dims, Par::Seq);
    let geo: Vec<_> = p.levels.iter().map(|l| (l.h, l.w, l.start)).collect();
    assert_eq!(
        geo,
        vec![(24, 32, 0), (12, 16, 768), (6, 8, 960), (3, 4, 1008)]
    );
    assert_eq!(p.len(), 1020);
    // level 3 cell (0, 0) = mean of the top-left 8x8 block
    let d = g.dims.dim;
    for c in 0..d {
        let mut s = 0.0f64;
        for y in 0..8 {
            for x in 0..8 {
                s += h[(y * 32 + x) * d + c] as f64;
            }
        }
        assert!((p.level(3)[c] as f64 - s / 64.0).abs() < 1e-5);
    }
}

#[test]
fn correlation_kernel_case() {
    if !have_golden("tiny/kernels.safetensors") {
        return;
    }
    let k = load("tiny/kernels.safetensors");
    let q = &k["kern.correlation4.q"];
    let f = &k["kern.correlation4.f"];
    let w = &k["kern.correlation4.corr_weight"];
    let mut ws = Weights::new();
    ws.insert(
        "corr.weight",
        trackon_model::Tensor::new(w.shape.clone(), w.data.clone()),
    );
    let corr = Correlation::new(&ws, "corr", 4).expect("corr weight");
    let (n, c) = (q.shape[1], q.shape[2]);
    let target = CorrTarget::new(&f.data, 8, 16, c, 4, Par::Seq);
    let out = corr.forward(&q.data, n, &target, Par::Seq);
    check(
        "kern.correlation4",
        &out,
        &k["kern.correlation4.output"].data,
        1e-5,
    );
}

#[test]
fn correlation_c1_c2() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let g = golden();
    let (d, p) = (g.dims.dim, g.dims.p());
    let corr = Correlation::new(&g.weights, "corr_layer", g.dims.levels).expect("corr_layer");
    for t in FRAMES {
        let act = g.active(t);
        let target = CorrTarget::of_map(&g.get(&format!("f{t}.h_t")).data, &g.dims, Par::Seq);
        for (qname, cname) in [("q_proj1", "c1"), ("q_t_corr", "c2")] {
            let q = rows(&g.get(&format!("f{t}.{qname}")).data, d, &act);
            let got = corr.forward(&q, act.len(), &target, Par::Seq);
            let want = rows(&g.get(&format!("f{t}.{cname}")).data, p, &act);
            check(&format!("f{t}.{cname}"), &got, &want, 1e-4);
        }
    }
}

#[test]
fn rerank() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let g = golden();
    let (d, p, k) = (g.dims.dim, g.dims.p(), g.dims.top_k);
    let module = Rerank::new(&g.weights, "rerank_module", &g.dims).expect("rerank weights");
    let m1617 = &g.get("margins.c1_top16_top17");
    let madj = &g.get("margins.c1_topk_min_adjacent_gap");
    let nq = g.starts.len();
    for t in FRAMES {
        let act = g.active(t);
        let n = act.len();
        let q = rows(&g.get(&format!("f{t}.q_proj1")).data, d, &act);
        let c1 = rows(&g.get(&format!("f{t}.c1")).data, p, &act);
        let h = rerank_pyramid(&g.get(&format!("f{t}.h_t")).data, &g.dims, Par::Seq);
        let out = module.forward(&q, n, &c1, &h, Par::Seq);

        let gidx = &g.get(&format!("f{t}.rerank.topk_idx")).ints;
        let gcoords = &g.get(&format!("f{t}.rerank.topk_coords")).data;
        let gunc = &g.get(&format!("f{t}.rerank.topk_unc")).data;
        // queries whose top-k set matches the reference, and (got, want) of
        // their per-patch uncertainties matched by patch index
        let mut same_set = Vec::new();
        let (mut unc_got, mut unc_want) = (Vec::new(), Vec::new());
        let (mut set_diff, mut order_diff) = (0, 0);
        for (a, &qi) in act.iter().enumerate() {
            let ours = &out.topk_idx[a * k..(a + 1) * k];
            let theirs: Vec<usize> = gidx[qi * k..(qi + 1) * k]
                .iter()
                .map(|&x| x as usize)
                .collect();
            let (mut so, mut st) = (ours.to_vec(), theirs.clone());
            so.sort_unstable();
            st.sort_unstable();
            let stable_set = m1617.data[t * nq + qi] > 1e-4;
            let stable_order = madj.data[t * nq + qi] > 1e-4;
            if so != st {
                set_diff += 1;
                assert!(
                    !stable_set,
                    "f{t} query {qi}: top-k set differs with margin {}",
                    m1617.data[t * nq + qi]
                );
                continue;
            }
            if ours != theirs.as_slice() {
                order_diff += 1;
                assert!(
                    !stable_order,
                    "f{t} query {qi}: top-k order differs with gap {}",
                    madj.data[t * nq + qi]
                );
            }
            same_set.push(a);
            for (j, &pi) in ours.iter().enumerate() {
                let gj = theirs.iter().position(|&x| x == pi).unwrap();
                unc_got.push(out.topk_unc[a * k + j]);
                unc_want.push(gunc[qi * k + gj]);
                assert_eq!(
                    &out.topk_coords[(a * k + j) * 2..][..2],
                    &gcoords[(qi * k + gj) * 2..][..2]
                );
            }
        }
        eprintln!("f{t}: {n} active, {set_diff} top-k set / {order_diff} order differences");
        check(&format!("f{t}.rerank.topk_unc"), &unc_got, &unc_want, 1e-4);
        let want_q: Vec<usize> = same_set.iter().map(|&a| act[a]).collect();
        let got_q = rows(&out.q, d, &same_set);
        check(
            &format!("f{t}.rerank.q_t"),
            &got_q,
            &rows(&g.get(&format!("f{t}.rerank.q_t")).data, d, &want_q),
            1e-4,
        );
    }
}

#[test]
fn offset_head() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let g = golden();
    let d = g.dims.dim;
    let head = OffsetHead::new(&g.weights, "offset_head", &g.dims).expect("offset head weights");
    let nq = g.starts.len();
    for t in FRAMES {
        let act = g.active(t);
        let n = act.len();
        let qc = rows(&g.get(&format!("f{t}.q_t_corr")).data, d, &act);
        let pp = rows(&g.get(&format!("f{t}.p_head_patch")).data, 2, &act);
        let h = Pyramid::of_map(&g.get(&format!("f{t}.h_t")).data, &g.dims, Par::Seq);
        let out = head.forward(&qc, n, &h, &pp, Par::Seq);
        let go = &g.get(&format!("f{t}.offsets")).data;
        let want: Vec<f32> = (0..g.dims.offset_layers)
            .flat_map(|l| rows(&go[l * nq * 2..(l + 1) * nq * 2], 2, &act))
            .collect();
        check(&format!("f{t}.offsets"), &out.offsets, &want, 1e-4);
        let want_p = rows(&g.get(&format!("f{t}.p_head")).data, 2, &act);
        // points: 1e-3 px absolute, as a fraction of the largest coordinate
        let maxp = want_p.iter().fold(0.0f32, |a, b| a.max(b.abs()));
        check(&format!("f{t}.p_head"), &out.p, &want_p, 1e-3 / maxp);
    }
}

#[test]
fn visibility_head() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let g = golden();
    let d = g.dims.dim;
    let head = VisibilityHead::new(&g.weights, "visibility_head", &g.dims)
        .expect("visibility head weights");
    for t in FRAMES {
        let act = g.active(t);
        let q = rows(&g.get(&format!("f{t}.rerank.q_t")).data, d, &act);
        let p = rows(&g.get(&format!("f{t}.p_head")).data, 2, &act);
        let h = Pyramid::of_map(&g.get(&format!("f{t}.h_t")).data, &g.dims, Par::Seq);
        let out = head.forward(&q, act.len(), &h, &p, Par::Seq);
        check(
            &format!("f{t}.vis_logit"),
            &out.vis,
            &rows(&g.get(&format!("f{t}.vis_logit")).data, 1, &act),
            1e-4,
        );
        check(
            &format!("f{t}.unc_logit"),
            &out.unc,
            &rows(&g.get(&format!("f{t}.unc_logit")).data, 1, &act),
            1e-4,
        );
    }
}

#[test]
fn memory_write() {
    if !have_golden("tiny/internals.safetensors") {
        return;
    }
    let g = golden();
    let d = g.dims.dim;
    let writer =
        MemoryWriter::new(&g.weights, "sm_query_updater", &g.dims).expect("memory writer weights");
    for t in FRAMES {
        let act = g.active(t);
        let q = rows(&g.get(&format!("f{t}.rerank.q_t")).data, d, &act);
        let qi = rows(&g.get("q_init").data, d, &act);
        let p = rows(&g.get(&format!("f{t}.p_head")).data, 2, &act);
        let f = Pyramid::of_map(&g.get(&format!("f{t}.f_t")).data, &g.dims, Par::Seq);
        let got = writer.forward(&q, &qi, act.len(), &f, &p, Par::Seq);
        check(
            &format!("f{t}.q_aug"),
            &got,
            &rows(&g.get(&format!("f{t}.q_aug")).data, d, &act),
            1e-4,
        );
    }
}
