"""``python -m trackon.batch``: outputs byte-identical to ``trackon track
--format jsonl``, in-process and on a local 2-worker Ray cluster; failing
inputs reported while the others go on; resume after a deleted output."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Dict, List

import pytest

from conftest import tiny, trackon_bin

LENGTHS = {"clip_a": 3, "clip_b": 5, "clip_c": 4, "clip_d": 6}


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Frame directories of different lengths cut from the tiny frames, a
    query file, the model flags, and the CLI's output for each directory."""
    root = tmp_path_factory.mktemp("batch")
    frames = sorted(tiny("frames").iterdir())
    dirs = []
    for name, n in LENGTHS.items():
        d = root / "inputs" / name
        d.mkdir(parents=True)
        for f in frames[:n]:
            shutil.copy(f, d / f.name)
        dirs.append(d)
    queries = root / "queries.csv"
    queries.write_text("t,x,y\n0,40.5,30\n0,100,60.25\n1,80,90\n2,150,10\n")
    flags = ["--checkpoint", str(tiny("checkpoint.pt")), "--config", str(tiny("config.json")),
             "--queries", str(queries), "--support-grid", "4"]
    expected: Dict[str, bytes] = {}
    for d in dirs:
        out = subprocess.run(
            [str(trackon_bin()), "track", *flags, "--frames", str(d), "--format", "jsonl", "--no-progress"],
            check=True, capture_output=True,
        )
        assert out.stdout.count(b"\n") == LENGTHS[d.name]
        expected[d.name] = out.stdout
    return {"root": root, "dirs": dirs, "flags": flags, "expected": expected}


def batch(args: List[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "trackon.batch", *args], capture_output=True, text=True, env=env, timeout=600)


def check_outputs(out_dir: Path, expected: Dict[str, bytes]) -> None:
    for name, want in expected.items():
        got = (out_dir / f"{name}.jsonl").read_bytes()
        assert got == want, f"{name}.jsonl differs from trackon track"
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")], "temporary files left"


def test_in_process_is_byte_identical_and_failures_are_isolated(work):
    out = work["root"] / "out-local"
    bad = work["root"] / "inputs" / "not_frames"
    bad.mkdir()
    (bad / "notes.txt").write_text("no frames here")
    short = work["root"] / "inputs" / "too_short"
    short.mkdir()
    shutil.copy(next(iter(sorted(tiny("frames").iterdir()))), short / "0.png")
    r = batch([*work["flags"], "--threads", "1", "--out", str(out), *map(str, work["dirs"]), str(bad), str(short)])
    assert r.returncode == 1, r.stderr
    check_outputs_subset = {k: v for k, v in work["expected"].items()}
    for name, want in check_outputs_subset.items():
        assert (out / f"{name}.jsonl").read_bytes() == want, name
    assert "not_frames: FAILED: frames directory" in r.stderr, r.stderr
    assert "too_short: FAILED: query 2 starts at frame 1" in r.stderr, r.stderr
    assert not (out / "not_frames.jsonl").exists() and not (out / "too_short.jsonl").exists()
    assert r.stderr.count("trackon.batch: [") == 6
    assert "4 done, 0 skipped, 2 failed" in r.stderr


def test_usage_errors(work, tmp_path):
    r = batch(["--out", str(tmp_path)])
    assert r.returncode == 2 and "INPUT" in r.stderr
    r = batch([*work["flags"], "--out", str(tmp_path), "--output", "x", str(work["dirs"][0])])
    assert r.returncode == 2 and "--output is set per input" in r.stderr
    r = batch([*work["flags"], "--format", "csv", "--out", str(tmp_path), str(work["dirs"][0])])
    assert r.returncode == 2 and "jsonl only" in r.stderr
    r = batch(["--help"])
    assert r.returncode == 0 and "--num-workers" in r.stdout and "--checkpoint" in r.stdout
    r = batch(["--checkpoint", str(tmp_path / "none.pt"), "--grid", "2", "--out", str(tmp_path), str(work["dirs"][0])])
    assert r.returncode == 1 and "none.pt" in r.stderr


def _need_ray() -> None:
    if importlib.util.find_spec("ray") is None:
        if os.environ.get("TRACKON_REQUIRE_RAY") == "1":
            pytest.fail('TRACKON_REQUIRE_RAY=1 and ray is not installed (pip install "./python[ray]")')
        pytest.skip('needs ray (pip install "./python[ray]")')


def test_ray_two_workers_byte_identical_then_resume(work):
    _need_ray()
    out = work["root"] / "out-ray"
    args = ["--ray", "--num-workers", "2", *work["flags"], "--out", str(out), *map(str, work["dirs"])]
    r = batch(args)
    assert r.returncode == 0, r.stderr
    check_outputs(out, work["expected"])
    assert r.stderr.count("trackon.batch: [") == 4, r.stderr
    # Resume: delete one output; a rerun redoes only that one.
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    (out / "clip_c.jsonl").unlink()
    r = batch(args)
    assert r.returncode == 0, r.stderr
    check_outputs(out, work["expected"])
    assert r.stderr.count("trackon.batch: [") == 1 and "[1/1] clip_c:" in r.stderr, r.stderr
    assert r.stderr.count("trackon.batch: skipped") == 3
    for p in out.iterdir():
        if p.name != "clip_c.jsonl":
            assert p.stat().st_mtime_ns == before[p.name], f"{p.name} was rewritten"
