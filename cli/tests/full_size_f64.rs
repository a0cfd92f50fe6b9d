//! Issue #18: exact at full size, not only on the tiny golden case.
//!
//! `../shared/reference/harness/official_case.py --out DIR --f64` makes a
//! full-size Track-On v1 case (the official configuration: 384×512 input,
//! ViT-S/14 adapter, D = 256, memory 12 → 48, threshold 0.8, 20×20 support
//! grid; seeded weights in the official `.pt` format; 5 frames of the
//! official sample video; 5 user queries starting at frames 0, 0, 1, 2, 3;
//! made here with 6 frames, `$TRACKON_FULL_CASE_FRAMES` to change it: the
//! issue's figures are of a 6-frame case)
//! with the reference's float32 outputs and its float64 run, the exact
//! solution both float32 implementations approximate. This test runs the
//! release `trackon track` binary on that case and fails when
//! - trackon's max or median point error against float64 exceeds PyTorch
//!   float32's (over every started query in every frame), or
//! - a visibility whose margin `|σ(logit) − threshold|` is clear
//!   ([`CLEAR_VIS_MARGIN`]) differs from float64's.
//!
//! `#[ignore]`d (≈ 200 MB of data, 2–3 minutes to make it, a release build);
//! `.ci/slow` runs it with
//! `cargo test --release -p trackon --test full_size_f64 -- --ignored --nocapture`.
//! The case is made once into `$TRACKON_FULL_CASE` (default
//! `<target>/full-size-f64-case-<frames>`) with the reference venv
//! (`$TRACKON_REF_PY`, default `~/.cache/trackon-ref-venv/bin/python`, built
//! by `../shared/reference/setup.sh`); without the venv or the reference
//! sources the test says so on stderr and passes without checking, unless
//! `TRACKON_REQUIRE_FULL_CASE=1`.

use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};
use std::process::Command;

/// A visibility margin this clear must give the float64 decision.
const CLEAR_VIS_MARGIN: f32 = 0.01;

/// Frames of the case made here.
fn case_frames() -> usize {
    std::env::var("TRACKON_FULL_CASE_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(6)
}

/// Where the case lives (made there when missing).
fn case_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("TRACKON_FULL_CASE") {
        return PathBuf::from(d);
    }
    // <target>/<profile>/deps/full_size_f64-… → <target>/full-size-f64-case-<T>
    let name = format!("full-size-f64-case-{}", case_frames());
    let exe = std::env::current_exe().expect("test executable path");
    exe.ancestors()
        .nth(3)
        .map(|t| t.join(&name))
        .unwrap_or_else(|| std::env::temp_dir().join(format!("trackon-{name}")))
}

/// Makes the case in `dir` unless it is there; `Err(reason)` when it
/// cannot be made here.
fn make_case(dir: &Path) -> Result<(), String> {
    if dir.join("reference.safetensors").is_file() && dir.join("checkpoint.pt").is_file() {
        return Ok(());
    }
    let py = std::env::var_os("TRACKON_REF_PY")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/trackon-ref-venv/bin/python")
        });
    let reference = trackon_testkit::repo_root().join("../shared/reference");
    let harness = reference.join("harness");
    if !py.is_file() {
        return Err(format!(
            "no reference venv at {} (../shared/reference/setup.sh builds it)",
            py.display()
        ));
    }
    if !harness.join("official_case.py").is_file() {
        return Err(format!("no reference harness at {}", harness.display()));
    }
    eprintln!(
        "full_size_f64: making the case in {} with {} (2–3 minutes)",
        dir.display(),
        py.display()
    );
    let out = Command::new(&py)
        .current_dir(&harness)
        .env("TRACKON_REF", reference.join("trackon_ref"))
        .arg("official_case.py")
        .arg("--out")
        .arg(dir)
        .arg("--frames")
        .arg(case_frames().to_string())
        .arg("--f64")
        .output()
        .map_err(|e| format!("cannot run {}: {e}", py.display()))?;
    if !out.status.success() {
        panic!(
            "official_case.py failed:\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(())
}

/// An f32 (or bool, as 0/1) tensor of the reference file and its shape.
fn tensor(st: &SafeTensors<'_>, name: &str) -> (Vec<f32>, Vec<usize>) {
    let t = st
        .tensor(name)
        .unwrap_or_else(|e| panic!("reference.safetensors: {name}: {e}"));
    let v = match t.dtype() {
        Dtype::F32 => t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::BOOL | Dtype::U8 => t.data().iter().map(|&b| f32::from(b)).collect(),
        d => panic!("reference.safetensors: {name}: unexpected dtype {d:?}"),
    };
    (v, t.shape().to_vec())
}

/// Median of a non-empty list (NaN-free: checked by the caller).
fn median(v: &mut [f32]) -> f32 {
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite errors"));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[test]
#[ignore = "full-size case: ≈ 200 MB made with the reference venv; run by .ci/slow"]
fn full_size_closer_to_float64_than_pytorch_float32() {
    let dir = case_dir();
    if let Err(why) = make_case(&dir) {
        if std::env::var_os("TRACKON_REQUIRE_FULL_CASE").is_some_and(|v| v == "1") {
            panic!("full_size_f64: {why}");
        }
        eprintln!("full_size_f64: SKIPPED, nothing checked: {why}");
        return;
    }
    let bytes = std::fs::read(dir.join("reference.safetensors")).expect("reference.safetensors");
    let st = SafeTensors::deserialize(&bytes).expect("reference.safetensors parses");
    let (p32, shape) = tensor(&st, "points");
    let (p64, shape64) = tensor(&st, "points_f64");
    let (vis64, _) = tensor(&st, "visibility_f64");
    let (mvis, mshape) = tensor(&st, "margin_vis");
    let (queries, _) = tensor(&st, "queries");
    assert_eq!(shape, shape64, "points vs points_f64 shapes");
    let (t_n, n) = (shape[0], shape[1]);
    assert_eq!(shape[2], 2);
    assert_eq!(mshape, vec![t_n, n], "margin_vis shape");
    assert_eq!(queries.len(), n * 3, "queries (N, 3)");

    let out = dir.join("trackon.json");
    let status = Command::new(env!("CARGO_BIN_EXE_trackon"))
        .args(["track", "--checkpoint"])
        .arg(dir.join("checkpoint.pt"))
        .arg("--frames")
        .arg(dir.join("frames"))
        .arg("--queries")
        .arg(dir.join("queries.csv"))
        .args(["--memory-size", "48", "--visibility-threshold", "0.8"])
        .args(["--support-grid", "20", "--format", "json", "--no-progress"])
        .arg("--output")
        .arg(&out)
        .status()
        .expect("run trackon track");
    assert!(status.success(), "trackon track failed: {status}");
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&out).expect("trackon output")).expect("JSON");
    let points = doc["points"]
        .as_array()
        .expect("points: [frame][query][x, y]");
    let visible = doc["visibility"]
        .as_array()
        .expect("visibility: [frame][query]");
    assert_eq!(points.len(), t_n, "frames in trackon's output");

    let (mut ours, mut torch) = (Vec::new(), Vec::new());
    let mut vis_checked = 0;
    for t in 0..t_n {
        let row = points[t].as_array().expect("points row");
        let vrow = visible[t].as_array().expect("visibility row");
        assert_eq!(row.len(), n, "queries in frame {t}");
        for i in 0..n {
            if (t as f32) < queries[i * 3] {
                continue; // not started yet
            }
            let xy = row[i].as_array().expect("[x, y]");
            let (x, y) = (
                xy[0].as_f64().expect("x") as f32,
                xy[1].as_f64().expect("y") as f32,
            );
            let k = (t * n + i) * 2;
            let (ex, ey) = (p64[k], p64[k + 1]);
            let e_ours = ((x - ex).powi(2) + (y - ey).powi(2)).sqrt();
            let e_torch = ((p32[k] - ex).powi(2) + (p32[k + 1] - ey).powi(2)).sqrt();
            assert!(
                e_ours.is_finite() && e_torch.is_finite(),
                "non-finite point error at frame {t}, query {i}: ours {e_ours}, PyTorch {e_torch}"
            );
            ours.push(e_ours);
            torch.push(e_torch);
            if mvis[t * n + i] > CLEAR_VIS_MARGIN {
                let v = vrow[i].as_bool().expect("visibility bool");
                assert_eq!(
                    v,
                    vis64[t * n + i] != 0.0,
                    "visibility at frame {t}, query {i} (margin {}) differs from float64",
                    mvis[t * n + i]
                );
                vis_checked += 1;
            }
        }
    }
    assert!(!ours.is_empty(), "no started query in the case");
    let max = |v: &[f32]| v.iter().copied().fold(0.0f32, f32::max);
    let (max_o, max_t) = (max(&ours), max(&torch));
    let (med_o, med_t) = (median(&mut ours), median(&mut torch));
    eprintln!(
        "full_size_f64: {} points, {vis_checked} clear visibilities; error vs float64 (px): \
         trackon median {med_o:.5} max {max_o:.5}, PyTorch float32 median {med_t:.5} max {max_t:.5}",
        ours.len()
    );
    assert!(
        max_o <= max_t && med_o <= med_t,
        "trackon is further from float64 than PyTorch float32: median {med_o} vs {med_t}, max {max_o} vs {max_t}"
    );
}
