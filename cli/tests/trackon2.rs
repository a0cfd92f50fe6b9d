//! `trackon track` with a Track-On2 checkpoint on the golden case: method
//! recognised and said on stderr, the points of the official Predictor, and
//! the refusal without the DINOv3 weights.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_trackon"))
}

fn tensor(dir: &std::path::Path, file: &str, name: &str) -> (Vec<usize>, Vec<u8>) {
    let bytes = std::fs::read(dir.join(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap();
    (t.shape().to_vec(), t.data().to_vec())
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn track_golden_case_matches_the_official_predictor() {
    let Some(dir) = trackon_testkit::golden("trackon2") else {
        return;
    };
    let (qs, qb) = tensor(&dir, "inputs.safetensors", "queries");
    let q = f32s(&qb);
    let scratch: PathBuf =
        std::env::temp_dir().join(format!("trackon2-cli-{}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    let qfile = scratch.join("q.csv");
    let mut s = String::from("t,x,y\n");
    for r in q.chunks_exact(3) {
        s.push_str(&format!("{},{},{}\n", r[0], r[1], r[2]));
    }
    std::fs::write(&qfile, s).unwrap();
    let out = bin()
        .arg("track")
        .arg("--checkpoint")
        .arg(dir.join("checkpoint.pt"))
        .arg("--backbone-weights")
        .arg(dir.join("dinov3"))
        .arg("--config")
        .arg(dir.join("config.json"))
        .arg("--frames")
        .arg(dir.join("frames"))
        .arg("--queries")
        .arg(&qfile)
        .args(["--threads", "1", "--no-progress"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("method trackon2"), "{stderr}");
    let (_, pb) = tensor(&dir, "outputs.safetensors", "points");
    let pts = f32s(&pb);
    let nq = qs[0];
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with("{\"frame\""))
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 10);
    let mut compared = 0;
    for (t, l) in lines.iter().enumerate() {
        let p = l["points"].as_array().unwrap();
        assert_eq!(p.len(), nq);
        for (i, v) in p.iter().enumerate() {
            if (q[3 * i] as usize) > t {
                assert!(v.is_null());
                continue;
            }
            let a = v.as_array().unwrap();
            let (x, y) = (a[0].as_f64().unwrap() as f32, a[1].as_f64().unwrap() as f32);
            let k = (t * nq + i) * 2;
            // as the model test (printed at full f32 precision)
            assert!(
                (x - pts[k]).abs() <= 1e-3 && (y - pts[k + 1]).abs() <= 1e-3,
                "frame {t} query {i}"
            );
            compared += 1;
        }
    }
    assert!(compared > 40);
    // without the DINOv3 weights: refused, naming the folder to obtain
    let out = bin()
        .arg("track")
        .arg("--checkpoint")
        .arg(dir.join("checkpoint.pt"))
        .arg("--frames")
        .arg(dir.join("frames"))
        .args(["--query", "0,10,10"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("facebook/dinov3-vits16plus-pretrain-lvd1689m"),
        "{stderr}"
    );
    assert!(out.stdout.is_empty());
    let _ = std::fs::remove_dir_all(&scratch);
}
