"""The other methods through the same Python API: the zero-shot ViT tracker
and Track-On2, loaded with ``trackon.load(..., method=...)`` and the options
the CLI's flags take, tracked with ``trackon.track`` and compared with the
reference's points on their golden cases."""

from __future__ import annotations

import numpy as np
import pytest

import trackon
from conftest import golden, read_safetensors

# Points agree to float rounding where the decisions are the reference's
# (the Rust tests of both cases compare at 1e-3 px).
POINT_TOL = 1e-3


def _check_started(points, ref, queries):
    """`points` (T, N, 2): NaN before each query's start, `ref` from it on."""
    starts = queries[:, 0].astype(int)
    compared = 0
    for t in range(points.shape[0]):
        for q in range(points.shape[1]):
            if t < starts[q]:
                assert np.isnan(points[t, q]).all(), f"frame {t} query {q} before start"
                continue
            d = np.abs(points[t, q] - ref[t, q])
            assert np.isfinite(points[t, q]).all() and (d < POINT_TOL).all(), (
                f"frame {t} query {q}: {points[t, q]} vs {ref[t, q]}"
            )
            compared += 1
    return compared


def test_zeroshot_through_load_and_track():
    case = "zeroshot/dino_s_16"
    ref = read_safetensors(golden(f"{case}/reference.safetensors"))
    model = trackon.load(
        str(golden(f"{case}/weights.safetensors")),
        method="zeroshot",
        backbone="auto",
        feature_size=16,
    )
    assert model.method == "zeroshot"
    video, queries = ref["inputs.video"], ref["inputs.queries"].astype(np.float32)
    points, visible = trackon.track(model, video, queries)
    assert points.shape == ref["points"].shape
    assert _check_started(points, ref["points"], queries) > 0
    # The method predicts no visibility: every started point is visible.
    starts = queries[:, 0].astype(int)
    for t in range(points.shape[0]):
        assert (visible[t] == (t >= starts)).all(), f"frame {t}"


def test_zeroshot_options_are_checked_as_the_cli_checks_them():
    weights = str(golden("zeroshot/dino_s_16/weights.safetensors"))
    with pytest.raises(trackon.InputError, match="feature"):
        trackon.load(weights, method="trackon", feature_size=16)
    with pytest.raises(trackon.InputError):
        trackon.load(weights, method="zeroshot", backbone="no_such_family")


def test_trackon2_through_load_and_track():
    ref = read_safetensors(golden("trackon2/outputs.safetensors"))
    inputs = read_safetensors(golden("trackon2/inputs.safetensors"))
    # The case's config.json carries what the checkpoint cannot (memory
    # extended 4 -> 6, the ViT upsampling factor), as for the CLI.
    model = trackon.load(
        str(golden("trackon2/checkpoint.pt")),
        config=str(golden("trackon2/config.json")),
        backbone_weights=str(golden("trackon2/dinov3")),
    )
    assert model.method == "trackon2"
    queries = inputs["queries"].astype(np.float32)
    points, _ = trackon.track(model, inputs["video"], queries)
    assert _check_started(points, ref["points"], queries) >= 30
