"""``trackon.eval`` is ``trackon eval``: same document for the same flags."""

from __future__ import annotations

import json
import subprocess

import pytest

import trackon
from conftest import golden, tiny, trackon_bin


def test_eval_returns_the_clis_document(tmp_path):
    dataset = golden("metrics/tapvid_davis_tiny.pkl")
    flags = dict(config=tiny("config.json"), max_videos=1, support_grid=0)
    doc = trackon.eval(tiny("weights.safetensors"), dataset, json=tmp_path / "py.json", **flags)
    assert doc["num_videos"] == 1 and len(doc["videos"]) == 1
    assert 0.0 <= doc["average"]["average_jaccard"] <= 1.0
    assert json.loads((tmp_path / "py.json").read_text()) == doc
    cli = tmp_path / "cli.json"
    subprocess.run(
        [str(trackon_bin()), "eval", "--checkpoint", str(tiny("weights.safetensors")),
         "--dataset", str(dataset), "--config", str(tiny("config.json")),
         "--max-videos", "1", "--support-grid", "0", "--no-progress", "--json", str(cli)],
        check=True, capture_output=True,
    )
    assert json.loads(cli.read_text()) == doc


def test_eval_errors(tmp_path):
    with pytest.raises(trackon.FileError):
        trackon.eval(tiny("weights.safetensors"), tmp_path / "none.pkl")
    with pytest.raises(trackon.InputError, match="--max-videos needs N ≥ 1"):
        trackon.eval(tiny("weights.safetensors"), golden("metrics/tapvid_davis_tiny.pkl"), max_videos=0)
    with pytest.raises(trackon.InputError, match="query-mode|query_mode|invalid value"):
        trackon.eval(tiny("weights.safetensors"), golden("metrics/tapvid_davis_tiny.pkl"), query_mode="sideways")
