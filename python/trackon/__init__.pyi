"""Type stubs of trackon (the compiled classes live in trackon._native)."""

from os import PathLike
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

from ._errors import FileError as FileError
from ._errors import InputError as InputError
from ._errors import TrackonError as TrackonError

_Path = Union[str, PathLike[str]]

__version__: str

class StepResult:
    """The points of one frame."""

    frame: int
    """Index of the frame."""
    points: npt.NDArray[np.float32]
    """(N, 2) [x, y] raw pixels per query; NaN before a query starts."""
    visible: npt.NDArray[np.bool_]
    """(N,) predicted visible; False before a query starts."""

class Tracker:
    """An online tracker: add queries, feed frames one at a time."""

    next_frame: int
    """Index of the next frame `step` will process."""
    num_queries: int
    """Number of queries added."""
    def add_queries(self, queries: npt.NDArray[np.floating[Any]]) -> List[int]:
        """Adds (N, 3) float32 [t, x, y] rows (raw pixels); returns their indices."""
    def add_query(self, t: float, x: float, y: float) -> int:
        """Adds one query starting at frame t at raw pixel (x, y); returns its index."""
    def step(self, frame: npt.NDArray[np.uint8]) -> StepResult:
        """Processes one (H, W, 3) uint8 RGB frame (any strides)."""

class Model:
    """A loaded model; its trackers share the weights."""

    method: str
    """The method's name: "trackon" (Track-On v1), "zeroshot" or "trackon2"."""
    path: str
    """The checkpoint it was loaded from."""
    visibility_threshold: Optional[float]
    """Default visibility threshold of its trackers."""
    support_grid: Optional[int]
    """Default support-grid side of its trackers."""
    memory_size: Optional[int]
    """Memory slots K it runs with."""
    bytes_per_query: int
    """Upper-bound estimate of one started query's working memory, bytes."""
    def tracker(
        self,
        visibility_threshold: Optional[float] = None,
        support_grid: Optional[int] = None,
        threads: Optional[int] = None,
    ) -> Tracker:
        """A fresh streaming tracker with no query."""

def load(
    path: _Path,
    config: Optional[_Path] = None,
    memory_size: Optional[int] = None,
    precision: str = "f32",
    method: str = "auto",
    **options: Any,
) -> Model:
    """Loads a checkpoint (.pt, .pth or .safetensors), as the CLI does."""

def track(
    model: Model,
    video: npt.NDArray[np.uint8],
    queries: npt.NDArray[np.floating[Any]],
    visibility_threshold: Optional[float] = None,
    support_grid: Optional[int] = None,
    threads: Optional[int] = None,
) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
    """Tracks (N, 3) queries through a (T, H, W, 3) uint8 video: (T, N, 2) points, (T, N) visibility."""

def read_frames(dir: _Path) -> npt.NDArray[np.uint8]:
    """A directory of PNG/JPEG/PPM frames in natural order as (T, H, W, 3) uint8."""

def read_ppm(path: _Path) -> npt.NDArray[np.uint8]:
    """A file of concatenated binary PPM (P6) images as (T, H, W, 3) uint8."""

def read_raw(path: _Path, width: int, height: int) -> npt.NDArray[np.uint8]:
    """A file of raw rgb24 frames of width x height as (T, H, W, 3) uint8."""

def eval(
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
    """TAP-Vid metrics of a checkpoint on a benchmark pickle, as `trackon eval --json` writes them."""
