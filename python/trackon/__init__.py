"""trackon: online point tracking (Track-On v1, Track-On2 / Track-On-R and the
zero-shot foundation-model tracker) on the CPU, numpy in and out.

>>> import numpy as np, trackon
>>> model = trackon.load("ckpt.pt")
>>> tracker = model.tracker()
>>> tracker.add_queries(np.array([[0, 120.0, 64.0]], np.float32))
>>> r = tracker.step(frame)              # (H, W, 3) uint8
>>> r.points, r.visible                  # (N, 2) float32, (N,) bool

The engine, frame loader, writer and evaluation are the Rust ones behind the
``trackon`` command line; nothing is re-implemented in Python.
"""

from __future__ import annotations

import json as _json
from os import PathLike
from typing import Any, Dict, Optional, Union

from ._errors import FileError, InputError, TrackonError
from ._native import (
    Model,
    StepResult,
    Tracker,
    __version__,
    load,
    read_frames,
    read_ppm,
    read_raw,
    track,
)
from . import _native

__all__ = [
    "FileError",
    "InputError",
    "Model",
    "StepResult",
    "Tracker",
    "TrackonError",
    "__version__",
    "eval",
    "load",
    "read_frames",
    "read_ppm",
    "read_raw",
    "track",
]

_Path = Union[str, "PathLike[str]"]


def eval(  # noqa: A001 - the CLI's verb
    checkpoint: _Path,
    dataset: _Path,
    *,
    config: Optional[_Path] = None,
    kind: Optional[str] = None,
    query_mode: str = "first",
    memory_size: Optional[int] = None,
    visibility_threshold: Optional[float] = None,
    support_grid: Optional[int] = None,
    max_videos: Optional[int] = None,
    json: Optional[_Path] = None,
    with_predictions: bool = False,
    resize_filter: str = "lanczos",
    threads: Optional[int] = None,
    verbose: bool = False,
) -> Dict[str, Any]:
    """TAP-Vid metrics of a checkpoint on a benchmark pickle, as ``trackon eval``.

    Every argument is the flag of the same name (``kind``: davis, kinetics,
    rgb_stacking or robotap, default guessed from the dataset's name;
    ``query_mode``: ``first`` or ``strided``). Returns the document
    ``trackon eval --json`` writes: ``dataset``, ``kind``, ``query_mode``,
    ``settings``, ``num_videos``, ``videos`` (per-video metrics) and
    ``average`` (metrics as fractions, e.g. ``average["average_jaccard"]``).
    ``json`` also writes it to that file; ``with_predictions`` (needs
    ``json``) adds the queries and predictions. ``verbose`` prints the CLI's
    per-video lines and table to stdout. The GIL is released while it runs.
    """
    argv = ["--checkpoint", str(checkpoint), "--dataset", str(dataset), "--no-progress"]
    flags = {
        "--config": config,
        "--kind": kind,
        "--query-mode": query_mode,
        "--memory-size": memory_size,
        "--visibility-threshold": visibility_threshold,
        "--support-grid": support_grid,
        "--max-videos": max_videos,
        "--json": json,
        "--resize-filter": resize_filter,
        "--threads": threads,
    }
    for flag, value in flags.items():
        if value is not None:
            argv += [flag, str(value)]
    if with_predictions:
        argv.append("--with-predictions")
    return _json.loads(_native.eval_argv(argv, verbose=verbose))
