"""The Python API on the tiny golden case: parity with the reference
through ``step`` and ``track`` (the Rust engine test's tolerances), ``track``
equal to repeated ``step``, NaN before a query starts, strided views, the
frame readers, and refused bad input."""

from __future__ import annotations

import numpy as np
import pytest

import trackon
from conftest import golden, read_safetensors, tiny

# Stability of a (frame, query) decision (model/tests/engine.rs): every
# top-1/top-2 margin and visibility margin up to that frame exceeds these.
STABLE_C2 = 1e-6
STABLE_VIS = 1e-5
# Final user points within 0.01 raw px of the reference (engine.rs).
POINT_TOL = 0.01


def _reference():
    out = read_safetensors(golden("tiny/outputs.safetensors"))
    margins = read_safetensors(golden("tiny/internals.safetensors"))
    return out, margins


def _check_against_reference(points: np.ndarray, visible: np.ndarray, queries: np.ndarray) -> None:
    """Points (T, N, 2) and visibility (T, N) against the reference where
    its margins are stable; NaN / not visible before each start."""
    out, g = _reference()
    ref_p, ref_v = out["points"], out["visibility"]
    c2m, vism = g["margins.c2_top1_top2"], g["margins.vis_abs"]
    t_len, n = ref_v.shape
    assert points.shape == (t_len, n, 2) and points.dtype == np.float32
    assert visible.shape == (t_len, n) and visible.dtype == np.bool_
    starts = queries[:, 0].astype(int)
    compared = 0
    for t in range(t_len):
        for q in range(n):
            if t < starts[q]:
                assert np.isnan(points[t, q]).all(), f"frame {t} query {q} before start"
                assert not visible[t, q]
                continue
            assert np.isfinite(points[t, q]).all(), f"frame {t} query {q} started but not finite"
            stable = all(c2m[s, q] > STABLE_C2 and vism[s, q] > STABLE_VIS for s in range(starts[q], t + 1))
            if not stable:
                continue
            dx, dy = np.abs(points[t, q] - ref_p[t, q])
            assert dx < POINT_TOL and dy < POINT_TOL, f"frame {t} query {q}: {points[t, q]} vs {ref_p[t, q]}"
            assert visible[t, q] == ref_v[t, q], f"frame {t} query {q} visibility"
            compared += 1
    assert compared >= 45, f"only {compared} stable (frame, query) pairs compared"


def _step_all(model, video, queries, **kw):
    tracker = model.tracker(**kw)
    ids = tracker.add_queries(queries)
    assert ids == list(range(len(queries)))
    pts, vis = [], []
    for t, frame in enumerate(video):
        r = tracker.step(frame)
        assert r.frame == t
        pts.append(r.points)
        vis.append(r.visible)
    return np.stack(pts), np.stack(vis)


@pytest.fixture(scope="module")
def stepped(tiny_model, tiny_inputs):
    return _step_all(tiny_model, tiny_inputs["video"], tiny_inputs["queries"])


def test_step_matches_reference(stepped, tiny_inputs):
    _check_against_reference(*stepped, tiny_inputs["queries"])


def test_track_matches_reference_and_repeated_step(tiny_model, tiny_inputs, stepped):
    points, visible = trackon.track(tiny_model, tiny_inputs["video"], tiny_inputs["queries"])
    _check_against_reference(points, visible, tiny_inputs["queries"])
    np.testing.assert_array_equal(points, stepped[0])  # NaN where NaN
    np.testing.assert_array_equal(visible, stepped[1])


def test_nan_before_start_and_add_query(tiny_model, tiny_inputs):
    video = tiny_inputs["video"][:3]
    tracker = tiny_model.tracker(support_grid=0)
    assert tracker.add_query(0, 10.0, 20.0) == 0
    assert tracker.add_query(2, 30.0, 40.0) == 1
    r0 = tracker.step(video[0])
    assert r0.points.shape == (2, 2) and r0.visible.shape == (2,)
    assert np.isfinite(r0.points[0]).all()
    assert np.isnan(r0.points[1]).all() and not r0.visible[1]
    tracker.step(video[1])
    r2 = tracker.step(video[2])
    assert np.isfinite(r2.points).all()
    assert tracker.next_frame == 3 and tracker.num_queries == 2


def test_strided_views_give_the_contiguous_results(tiny_model, tiny_inputs):
    """No torch: a non-contiguous numpy view (every other column of a wider
    array, frames in reverse storage order) is read through its strides."""
    video = tiny_inputs["video"][:4]
    queries = tiny_inputs["queries"][:3]
    t, h, w, _ = video.shape
    wide = np.zeros((t, h, 2 * w, 3), np.uint8)
    wide[:, :, ::2] = video
    view = wide[:, :, ::2]
    assert not view.flags.c_contiguous
    np.testing.assert_array_equal(view, video)
    reversed_store = np.ascontiguousarray(video[::-1])[::-1]
    assert not reversed_store.flags.c_contiguous
    want = trackon.track(tiny_model, video, queries, support_grid=0)
    for v in (view, reversed_store):
        got = trackon.track(tiny_model, v, queries, support_grid=0)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
    stepped = _step_all(tiny_model, view, queries, support_grid=0)
    np.testing.assert_array_equal(stepped[0], want[0])


def test_frame_readers_are_the_clis(tiny_inputs, tmp_path):
    video = tiny_inputs["video"]
    frames = trackon.read_frames(tiny("frames"))
    assert frames.dtype == np.uint8 and frames.shape == video.shape
    np.testing.assert_array_equal(frames, video)
    _, h, w, _ = video.shape
    ppm = tmp_path / "v.ppm"
    ppm.write_bytes(b"".join(b"P6\n%d %d\n255\n" % (w, h) + f.tobytes() for f in video))
    np.testing.assert_array_equal(trackon.read_ppm(ppm), video)
    raw = tmp_path / "v.rgb"
    raw.write_bytes(video.tobytes())
    np.testing.assert_array_equal(trackon.read_raw(raw, w, h), video)
    raw.write_bytes(video.tobytes()[:-5])
    with pytest.raises(trackon.InputError, match="truncated"):
        trackon.read_raw(raw, w, h)


def _refused(match, fn, *args, **kw):
    with pytest.raises(trackon.InputError, match=match) as e:
        fn(*args, **kw)
    assert isinstance(e.value, ValueError) and isinstance(e.value, trackon.TrackonError)
    return e.value


def test_bad_arrays_are_refused_with_a_message(tiny_model, tiny_inputs):
    video = tiny_inputs["video"]
    tracker = tiny_model.tracker(support_grid=0)
    # Queries: dtype, shape, non-finite, fractional or negative start.
    _refused("float32 numpy array of shape \\(N, 3\\)", tracker.add_queries, np.zeros((2, 3), np.int64))
    _refused("shape \\(N, 3\\)", tracker.add_queries, np.zeros((2, 2), np.float32))
    _refused("shape \\(N, 3\\)", tracker.add_queries, np.zeros(3, np.float32))
    _refused("shape \\(N, 3\\)", tracker.add_queries, [[0, 1, 2]])
    _refused("query 1: coordinates must be finite", tracker.add_queries, np.array([[0, 1, 2], [0, np.nan, 2]], np.float32))
    _refused("finite", tracker.add_query, 0, np.inf, 2.0)
    _refused("whole number", tracker.add_query, 0.5, 1.0, 2.0)
    _refused("non-negative", tracker.add_query, -1, 1.0, 2.0)
    assert tracker.num_queries == 0, "a refused batch adds nothing"
    tracker.add_query(0, 10.0, 10.0)
    # Frames: dtype, ndim, channels, empty.
    _refused("uint8 numpy array of shape \\(H, W, 3\\), got float32", tracker.step, video[0].astype(np.float32))
    _refused("got uint8 array of shape \\(120, 160\\)", tracker.step, video[0, :, :, 0])
    _refused("\\(H, W, 3\\)", tracker.step, np.zeros((8, 8, 4), np.uint8))
    _refused("empty", tracker.step, np.zeros((0, 8, 3), np.uint8))
    _refused("\\(H, W, 3\\)", tracker.step, "not an array")
    assert tracker.next_frame == 0, "a refused frame is not consumed"
    tracker.step(video[0])
    # Size change mid-stream.
    _refused("frame 1 is 80x120, but the first frame is 160x120", tracker.step, video[1, :, :80])
    # A query in the past.
    _refused("cannot start in the past", tracker.add_query, 0, 1.0, 1.0)
    assert tracker.step(video[1]).frame == 1, "the tracker goes on after a refusal"
    # track(): the video's shape and queries beyond its end.
    _refused("\\(T, H, W, 3\\)", trackon.track, tiny_model, video[0], tiny_inputs["queries"])
    _refused("query 4 starts at frame 3, but the video holds only 3 frames", trackon.track, tiny_model, video[:3], tiny_inputs["queries"])
    _refused("visibility_threshold", tiny_model.tracker, visibility_threshold=1.5)


def test_file_errors_and_bad_options(tmp_path):
    with pytest.raises(trackon.FileError) as e:
        trackon.load(tmp_path / "missing.pt")
    assert isinstance(e.value, OSError) and "missing.pt" in str(e.value)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    _refused("garbage.pt", trackon.load, garbage)
    with pytest.raises(trackon.FileError, match="frames directory"):
        trackon.read_frames(tmp_path / "no-such-dir")
    _refused("unknown method `nope`", trackon.load, tiny("checkpoint.pt"), method="nope")
    _refused("unknown precision", trackon.load, tiny("checkpoint.pt"), precision="f8")
    _refused("unknown load option `colour`", trackon.load, tiny("checkpoint.pt"), colour=1)
    _refused("memory_size", trackon.load, tiny("checkpoint.pt"), memory_size=0)


def test_model_properties(tiny_model):
    assert tiny_model.method == "trackon"
    assert tiny_model.memory_size == 6
    assert tiny_model.support_grid == 20
    assert 0.0 < tiny_model.visibility_threshold < 1.0
    assert tiny_model.bytes_per_query > 0
    assert "trackon.Model" in repr(tiny_model)
