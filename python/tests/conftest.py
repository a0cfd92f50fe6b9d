"""Shared fixtures: where the tiny model, the golden tensors and the CLI
binary are, found as the Rust tests find them.

Reference data: ``$TRACKON_GOLDEN`` when set, else ``../shared/golden``
beside the repository root; the tiny checkpoint and frames are taken from
``testdata/tiny/`` in the repository when present. Absent data skips the
test with the reason printed, or fails it under ``TRACKON_REQUIRE_GOLDEN=1``
(the rule of the Rust ``trackon_testkit::golden``).
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
import pytest

REPO = Path(os.path.abspath(__file__)).parents[2]  # not resolve(): ../shared is relative to the worktree as given


def golden_root() -> Path:
    """``$TRACKON_GOLDEN``, else ``<repo>/../shared/golden``."""
    env = os.environ.get("TRACKON_GOLDEN")
    return Path(env) if env else REPO / ".." / "shared" / "golden"


def _missing(what: str, where: Path) -> None:
    why = (
        f"needs {what}, not found at {where} "
        "(set TRACKON_GOLDEN or place ../shared/golden beside the repository)"
    )
    if os.environ.get("TRACKON_REQUIRE_GOLDEN") == "1":
        pytest.fail(f"TRACKON_REQUIRE_GOLDEN=1 and the test {why}")
    print(f"trackon tests: skipped: {why}", file=sys.stderr)
    pytest.skip(why)


def golden(rel: str) -> Path:
    """The golden file ``rel`` (skip or fail when absent)."""
    p = golden_root() / rel
    if not p.exists():
        _missing(f"golden {rel}", p)
    return p


def tiny(name: str) -> Path:
    """A file of the tiny case: ``testdata/tiny/NAME`` in the repository
    when present, else the golden ``tiny/NAME``."""
    local = REPO / "testdata" / "tiny" / name
    return local if local.exists() else golden(f"tiny/{name}")


def read_safetensors(path: Path) -> Dict[str, np.ndarray]:
    """Every tensor of a safetensors file (test helper: numpy only)."""
    dtypes = {"F32": np.float32, "F64": np.float64, "I64": np.int64, "U8": np.uint8, "BOOL": np.bool_}
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    out = {}
    for key, meta in header.items():
        if key == "__metadata__":
            continue
        start, end = meta["data_offsets"]
        buf = raw[8 + n + start : 8 + n + end]
        out[key] = np.frombuffer(buf, dtype=dtypes[meta["dtype"]]).reshape(meta["shape"])
    return out


@pytest.fixture(scope="session")
def tiny_inputs() -> Dict[str, np.ndarray]:
    """The tiny case's ``video`` (T, H, W, 3) uint8 and ``queries`` (N, 3)."""
    return read_safetensors(tiny("inputs.safetensors"))


@pytest.fixture(scope="session")
def tiny_model():
    """The tiny model, loaded once (checkpoint.pt + config.json, as the CLI tests)."""
    import trackon

    return trackon.load(tiny("checkpoint.pt"), config=tiny("config.json"))


def trackon_bin() -> Path:
    """The ``trackon`` binary: ``$TRACKON_BIN``, else one cargo built
    (``$CARGO_TARGET_DIR`` or ``target/``, debug then release), else on PATH."""
    env = os.environ.get("TRACKON_BIN")
    candidates: List[Optional[Path]] = [Path(env)] if env else []
    targets = [Path(os.environ["CARGO_TARGET_DIR"])] if os.environ.get("CARGO_TARGET_DIR") else []
    targets.append(REPO / "target")
    for t in targets:
        candidates += [t / "debug" / "trackon", t / "release" / "trackon"]
    found = shutil.which("trackon")
    candidates.append(Path(found) if found else None)
    for c in candidates:
        if c is not None and c.is_file() and os.access(c, os.X_OK):
            return c
    why = "needs the trackon binary (cargo build -p trackon, or set TRACKON_BIN)"
    if os.environ.get("TRACKON_REQUIRE_GOLDEN") == "1":
        pytest.fail(why)
    pytest.skip(why)
