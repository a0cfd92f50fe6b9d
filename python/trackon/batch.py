"""Track the same queries through many frame directories.

``python -m trackon.batch [--ray [--address ADDR] [--num-workers N]]
[trackon track flags] --out DIR INPUT...`` writes ``DIR/<input name>.jsonl``
per input, byte-identical to ``trackon track --format jsonl`` on it (the same
Rust loop and writer). Without ``--ray`` the inputs run in this process, one
after another; with ``--ray`` Ray actors each load the model once and take
inputs from a queue (``--address auto`` joins a running cluster; no address
starts a local one). Each output is written under a temporary name and
renamed when complete, so a rerun skips the inputs already done; a failing
input is reported with its error and the others go on; the exit status is
1 when any input failed. One progress line per finished input on stderr.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from . import _native

__all__ = ["main", "output_path", "run_one"]


def output_path(out_dir: Path, input_dir: Path) -> Path:
    """Where the output of ``input_dir`` goes: ``out_dir/<input name>.jsonl``."""
    return out_dir / f"{Path(os.path.abspath(input_dir)).name}.jsonl"


def _partial_path(final: Path) -> Path:
    """The temporary name an output is written under until it is complete."""
    return final.with_name(f".{final.name}.partial")


def run_one(worker: Any, input_dir: str, out_dir: str) -> Dict[str, Any]:
    """Tracks one input with ``worker`` (a ``_native.BatchWorker``) into its
    temporary file, renamed to the final name once complete. Never raises:
    returns ``{"input", "ok", "frames", "queries", "seconds"}`` or
    ``{"input", "ok": False, "error"}`` (what was written stays in the
    temporary file)."""
    final = output_path(Path(out_dir), Path(input_dir))
    partial = _partial_path(final)
    try:
        summary = worker.run(input_dir, str(partial))
        os.replace(partial, final)
    except Exception as e:  # noqa: BLE001 - reported, the others go on
        return {"input": input_dir, "ok": False, "error": str(e)}
    return {"input": input_dir, "ok": True, **summary}


class _Progress:
    """The progress line per finished input and the totals."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.done = 0
        self.failed = 0
        self.start = time.monotonic()

    def report(self, r: Dict[str, Any]) -> None:
        """Prints one line for a finished input."""
        self.done += 1
        name = Path(os.path.abspath(r["input"])).name
        at = f"[{self.done}/{self.total}] {name}"
        if r["ok"]:
            fps = r["frames"] / max(r["seconds"], 1e-9)
            line = f"{at}: {r['frames']} frames, {r['queries']} queries, {r['seconds']:.2f} s ({fps:.2f} frames/s)"
        else:
            self.failed += 1
            line = f"{at}: FAILED: {r['error']}"
        print(f"trackon.batch: {line}", file=sys.stderr, flush=True)


def _plan(out_dir: Path, inputs: Sequence[str]) -> Tuple[List[str], List[str]]:
    """Splits the inputs into those to run and those already complete;
    refuses two inputs of the same name (they would share an output)."""
    seen: Dict[str, str] = {}
    todo: List[str] = []
    complete: List[str] = []
    for i in inputs:
        name = output_path(out_dir, Path(i)).name
        if name in seen:
            raise SystemExit(
                f"trackon.batch: error: inputs {seen[name]} and {i} would both write {out_dir / name}"
            )
        seen[name] = i
        (complete if output_path(out_dir, Path(i)).exists() else todo).append(i)
    return todo, complete


def _run_local(argv: List[str], todo: List[str], out_dir: Path, progress: _Progress) -> bool:
    """Runs the inputs in this process; False when the model did not load."""
    try:
        worker = _native.BatchWorker(argv)
    except Exception as e:  # noqa: BLE001
        print(f"trackon.batch: error: {e}", file=sys.stderr)
        return False
    for i in todo:
        progress.report(run_one(worker, i, str(out_dir)))
    return True


class _RayWorker:
    """A Ray actor: loads the model once, then tracks one input per call."""

    def __init__(self, argv: List[str]) -> None:
        self.error: Optional[str] = None
        try:
            self.worker = _native.BatchWorker(argv)
        except Exception as e:  # noqa: BLE001 - reported by ready()
            self.error = str(e)

    def ready(self) -> Optional[str]:
        """None once the model is loaded, else why it did not load."""
        return self.error

    def run(self, input_dir: str, out_dir: str) -> Dict[str, Any]:
        """Tracks one input (see ``run_one``)."""
        return run_one(self.worker, input_dir, out_dir)


def _run_ray(
    argv: List[str],
    cfg: Dict[str, Any],
    todo: List[str],
    out_dir: Path,
    progress: _Progress,
) -> bool:
    """Runs the inputs on Ray actors fed from a queue; False when the actors
    could not start."""
    try:
        import ray
    except ImportError:
        print(
            'trackon.batch: error: --ray needs Ray: pip install "./python[ray]"',
            file=sys.stderr,
        )
        return False
    threads = cfg["threads"] or 1
    worker_argv = list(argv) if cfg["threads"] else list(argv) + ["--threads", "1"]
    if cfg["address"]:
        ray.init(address=cfg["address"], logging_level="ERROR")
    else:
        cpus = os.cpu_count() or 1
        if cfg["num_workers"]:
            cpus = max(cpus, cfg["num_workers"] * threads)
        ray.init(num_cpus=cpus, include_dashboard=False, logging_level="ERROR")
    try:
        n = cfg["num_workers"] or max(1, int(ray.cluster_resources().get("CPU", 1) // threads))
        n = max(1, min(n, len(todo)))
        actor = ray.remote(num_cpus=threads)(_RayWorker)
        actors = [actor.remote(worker_argv) for _ in range(n)]
        errors = [e for e in ray.get([a.ready.remote() for a in actors]) if e]
        if errors:
            print(f"trackon.batch: error: {errors[0]}", file=sys.stderr)
            return False
        queue = list(reversed(todo))
        running: Dict[Any, Any] = {}
        for a in actors:
            if queue:
                running[a.run.remote(queue.pop(), str(out_dir))] = a
        while running:
            finished, _ = ray.wait(list(running), num_returns=1)
            for ref in finished:
                a = running.pop(ref)
                progress.report(ray.get(ref))
                if queue:
                    running[a.run.remote(queue.pop(), str(out_dir))] = a
        return True
    finally:
        ray.shutdown()


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Runs the batch command line ``argv`` (default ``sys.argv[1:]``);
    returns the exit status (0 all done, 1 an input or the model failed,
    2 usage)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = _native.parse_batch_args(argv)
    if "exit" in cfg:
        print(cfg["message"], end="", file=sys.stdout if cfg["exit"] == 0 else sys.stderr)
        return int(cfg["exit"])
    out_dir = Path(cfg["out"])
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"trackon.batch: error: output directory {out_dir}: {e}", file=sys.stderr)
        return 1
    todo, complete = _plan(out_dir, [str(i) for i in cfg["inputs"]])
    for i in complete:
        print(f"trackon.batch: skipped {i}: {output_path(out_dir, Path(i))} is complete", file=sys.stderr)
    progress = _Progress(len(todo))
    if todo:
        run = _run_ray if cfg["ray"] else None
        ok = (
            run(argv, cfg, todo, out_dir, progress)
            if run
            else _run_local(argv, todo, out_dir, progress)
        )
        if not ok:
            return 1
    secs = time.monotonic() - progress.start
    print(
        f"trackon.batch: {progress.done - progress.failed} done, {len(complete)} skipped, "
        f"{progress.failed} failed, {secs:.1f} s",
        file=sys.stderr,
    )
    return 1 if progress.failed else 0


if __name__ == "__main__":
    sys.exit(main())
