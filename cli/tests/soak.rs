//! Issue #7 soak: a long stream of raw rgb24 frames piped through
//! `trackon track` on the tiny model (`testdata/tiny`) keeps resident memory flat and
//! writes exactly one complete, finite line per frame.
//!
//! Memory is read from `/proc/<pid>/status` while the binary runs: the peak
//! resident set (`VmHWM`) when the baseline frame's line arrives, and again
//! when the last frame's line arrives (stdin is closed only after that). A leak or a
//! buffer that grows with the stream raises the peak; a flat engine keeps it
//! within 2 %.
//!
//! `soak_600_frames_memory_flat` runs in `cargo test` (600 frames, baseline
//! at frame 100); `soak_5000_frames_memory_flat` is the full check
//! (5,000 frames, baseline at frame 500), `#[ignore]`d and run by `.ci/slow`
//! with `cargo test --workspace --test soak -- --ignored`.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Command, Stdio};

const W: usize = 160;
const H: usize = 120;

/// A file of the tiny case in the repository (`testdata/tiny`).
fn tiny(name: &str) -> PathBuf {
    trackon_testkit::testdata(&format!("tiny/{name}"))
}

/// Frame `t` of a synthetic video: a smooth texture drifting by a pixel
/// every few frames, plus a bright square moving on a circle.
fn frame(t: usize, out: &mut [u8]) {
    let (cx, cy) = (
        80.0 + 40.0 * (t as f32 * 0.05).cos(),
        60.0 + 30.0 * (t as f32 * 0.05).sin(),
    );
    let shift = t / 3;
    for y in 0..H {
        for x in 0..W {
            let i = (y * W + x) * 3;
            let u = (x + shift) as f32;
            let base = 100.0 + 60.0 * (u * 0.11).sin() * (y as f32 * 0.07).cos();
            let inside = (x as f32 - cx).abs() < 8.0 && (y as f32 - cy).abs() < 8.0;
            let v = if inside { 250.0 } else { base };
            out[i] = v as u8;
            out[i + 1] = (v * 0.8) as u8;
            out[i + 2] = (255.0 - v) as u8;
        }
    }
}

/// `VmHWM` and `VmRSS` of `pid`, in KiB.
fn memory_kib(pid: u32) -> (u64, u64) {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc/<pid>/status");
    let field = |name: &str| -> u64 {
        s.lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{name} missing in /proc/{pid}/status"))
    };
    (field("VmHWM:"), field("VmRSS:"))
}

/// Streams `frames` frames and returns (peak RSS at `baseline`, peak RSS at
/// the last frame), both KiB, after checking every output line.
fn soak(frames: usize, baseline: usize) -> (u64, u64) {
    assert!(baseline < frames);
    let mut child = Command::new(env!("CARGO_BIN_EXE_trackon"))
        .args(["track", "--checkpoint"])
        .arg(tiny("checkpoint.pt"))
        .arg("--config")
        .arg(tiny("config.json"))
        .args(["--stdin", "--size", &format!("{W}x{H}")])
        .args(["--support-grid", "0", "--threads", "1", "--no-progress"])
        .args([
            "--query",
            "0,80,60",
            "--query",
            "0,20.5,100",
            "--query",
            "7,150,10",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let mut stdin = child.stdin.take().unwrap();
    // stdin stays open after the last frame until its line has been read and
    // the memory measured: the process is then still alive, blocked on the
    // next read (an exited process has no VmHWM).
    let (measured, wait_measured) = std::sync::mpsc::channel::<()>();
    let writer = std::thread::spawn(move || {
        let mut buf = vec![0u8; W * H * 3];
        for t in 0..frames {
            frame(t, &mut buf);
            if stdin.write_all(&buf).is_err() {
                return t;
            }
        }
        let _ = stdin.flush();
        let _ = wait_measured.recv();
        drop(stdin);
        frames
    });
    let reader = BufReader::new(child.stdout.take().unwrap());
    let (mut at_baseline, mut at_end) = (None, None);
    let mut lines = 0usize;
    for line in reader.lines() {
        let line = line.unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&line).unwrap_or_else(|e| panic!("line {lines}: {e}: {line}"));
        assert_eq!(v["frame"], lines, "frames in order, none skipped");
        let pts = v["points"].as_array().unwrap();
        assert_eq!(pts.len(), 3);
        assert!(v.get("nonfinite").is_none(), "frame {lines}: {line}");
        for (q, p) in pts.iter().enumerate() {
            if q == 2 && lines < 7 {
                assert!(p.is_null());
            } else {
                assert!(
                    p[0].as_f64().is_some_and(f64::is_finite)
                        && p[1].as_f64().is_some_and(f64::is_finite),
                    "{line}"
                );
            }
        }
        if lines == baseline {
            at_baseline = Some(memory_kib(pid));
        }
        if lines + 1 == frames {
            at_end = Some(memory_kib(pid));
            let _ = measured.send(());
        }
        lines += 1;
    }
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}: {err}", out.status);
    assert_eq!(writer.join().unwrap(), frames, "every frame was consumed");
    assert_eq!(lines, frames, "one output line per frame");
    assert!(err.contains(&format!("{frames} frames")), "{err}");
    let (b, e) = (at_baseline.unwrap(), at_end.unwrap());
    eprintln!(
        "soak: {frames} frames; VmHWM {} KiB at frame {baseline}, {} KiB at the end; VmRSS {} → {} KiB",
        b.0, e.0, b.1, e.1
    );
    (b.0, e.0)
}

fn assert_flat(base: u64, end: u64, what: &str) {
    let growth = (end as f64 - base as f64) / base as f64;
    assert!(
        growth < 0.02,
        "{what}: peak RSS grew {:.2} % ({base} → {end} KiB)",
        growth * 100.0
    );
}

#[test]
fn soak_600_frames_memory_flat() {
    let (b, e) = soak(600, 100);
    assert_flat(b, e, "600 frames");
}

#[test]
#[ignore = "5,000 frames (about 10 minutes): run by .ci/slow"]
fn soak_5000_frames_memory_flat() {
    let (b, e) = soak(5000, 500);
    assert_flat(b, e, "5000 frames");
}
