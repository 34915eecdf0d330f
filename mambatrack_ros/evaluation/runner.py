"""Run trackers over sequences (OPE), one result file per sequence, in parallel and resumable.

Files follow the MMOT / got10k layout so other toolkits read them and theirs are read here:
``<results>/<tracker>/<seq>.txt`` (comma-separated x,y,w,h, ``%.3f``, one row per frame) and
``<results>/<tracker>/times/<seq>_time.txt`` (seconds per frame). Each file is written to a temporary name
and renamed, so a file that exists is complete: an interrupted run resumes by skipping those.
``<results>/<tracker>/run.json`` records the tracker's identity (checkpoint hash, options): resuming with
different weights under the same name is refused rather than mixing results. ``sources/<seq>.txt`` records
what each result was tracked on (`source_fingerprint`): another sequence of the same name is refused too.

The darkened-day protocol renders frame ``i`` of sequence ``s`` with ``SequenceDarkener(sequence_seed(seed,
s))(frame, i)``: one night look per sequence and fresh noise per frame, identical on every run and process.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import sys
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Callable, TextIO

import numpy as np

from mambatrack_ros.datasets.darken import DarkenConfig, SequenceDarkener
from mambatrack_ros.datasets.sequences import Sequence, read_boxes
from mambatrack_ros.evaluation.trackers import SequenceTracker, TrackerSpec, build_tracker, fingerprint
from mambatrack_ros.runtime_threads import DEFAULT_THREADS
from mambatrack_ros.types import Box

log = logging.getLogger(__name__)


def sequence_seed(base_seed: int, name: str) -> int:
    """Stable per-sequence seed (no Python ``hash``: that changes between processes)."""
    return (int(base_seed) * 1_000_003 + zlib.crc32(name.encode())) % 2**32


@dataclass(frozen=True)
class RunOptions:
    darken_seed: int | None = None
    """Darkened-day protocol when set; plain frames otherwise."""
    max_frames: int | None = None
    """Only the first N frames of each sequence (quick checks); scoring uses the same prefix."""
    start_jitter: int | None = None
    """When set, the seed of a move of up to a pixel of each sequence's first box (``jittered_start``)."""
    darken_config: DarkenConfig = DarkenConfig()


def jittered_start(box: Box, seed: int) -> Box:
    """``box`` with x, y, w and h each moved by up to one pixel, drawn from ``seed``.

    Why: a deterministic tracker's result on a sequence hangs chaotically on rounding (the same weights with the
    stem in torch instead of onnxruntime, 1e-6 apart, move a set's AUC by up to 0.13), so one run is one roll of
    that luck. A start within an annotation's own pixel of error gives another roll; several, pooled, estimate
    the AUC a user can expect. A whole pixel, not less, so the OpenCV trackers, which round the box, move too.
    The scored first frame stays the ground truth's.
    """
    dx, dy, dw, dh = np.random.default_rng(seed).uniform(-1.0, 1.0, 4)
    x, y, w, h = box
    return (x + dx, y + dy, max(1.0, w + dw), max(1.0, h + dh))


def result_path(results_dir: Path, tracker: str, seq: str) -> Path:
    return Path(results_dir) / tracker / f"{seq}.txt"


def expected_rows(seq: Sequence, options: RunOptions) -> int:
    return len(seq) if options.max_frames is None else min(len(seq), options.max_frames)


def _atomic_savetxt(path: Path, data: np.ndarray, fmt: str, delimiter: str = ",") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    np.savetxt(tmp, data, fmt=fmt, delimiter=delimiter)
    os.replace(tmp, path)


def source_fingerprint(seq: Sequence) -> str:
    """What a result was tracked on: the ground truth and the frames' count, names and sizes (a stat, not a read).

    Two datasets of one folder name, or a sequence rendered again in place, share a result path; without this
    their old boxes would be scored against the new ground truth.
    """
    digest = hashlib.sha256(np.ascontiguousarray(seq.gt, np.float64).tobytes())
    for frame in (seq.frames[0], seq.frames[len(seq) // 2], seq.frames[-1]):
        digest.update(f"{frame.name}:{frame.stat().st_size};".encode())
    return f"{len(seq)}:{digest.hexdigest()}"


def _source_path(results_dir: Path, tracker: str, seq: str) -> Path:
    return Path(results_dir) / tracker / "sources" / f"{seq}.txt"


def is_done(results_dir: Path, tracker: str, seq: Sequence, options: RunOptions) -> bool:
    """Whether ``seq`` has a complete result; ValueError when it is one of another sequence of the same name."""
    path = result_path(results_dir, tracker, seq.name)
    if not path.is_file():
        return False
    source = _source_path(results_dir, tracker, seq.name)
    if source.is_file() and source.read_text().strip() != source_fingerprint(seq):  # none: an older run's result
        raise ValueError(f"{path} was tracked on another {seq.name} (other frames or ground truth: another dataset "
                         "of the same folder name, or one made again); remove it or give another --out")
    try:
        return len(read_boxes(path)) == expected_rows(seq, options)
    except ValueError:
        log.warning("%s is malformed; it will be run again", path)
        return False


def claim_results(results_dir: Path, spec: TrackerSpec) -> None:
    """Record which tracker (weights included) owns ``<results>/<name>``; refuse to resume another's."""
    path = Path(results_dir) / spec.name / "run.json"
    mine = fingerprint(spec)
    if path.is_file():
        theirs = json.loads(path.read_text())
        if theirs != mine:
            changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise ValueError(f"{path.parent} holds results of a different {spec.name} (differs in "
                             f"{', '.join(changed)}); give this run another name (,name=LABEL) or remove "
                             "that folder")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(mine, indent=1) + "\n")


def track_sequence(tracker: SequenceTracker, seq: Sequence, options: RunOptions,
                   on_frame: Callable[[], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One OPE pass: initialise on frame 0 with the ground truth, then one box per frame."""
    n = expected_rows(seq, options)
    darkener = (SequenceDarkener(sequence_seed(options.darken_seed, seq.name), options.darken_config)
                if options.darken_seed is not None else None)
    boxes = np.zeros((n, 4))
    times = np.zeros(n)
    for i in range(n):
        frame = seq.read_frame(i)
        if darkener is not None:
            frame = darkener(frame, i)
        start = time.perf_counter()
        if i == 0:
            start_box = seq.init_box if options.start_jitter is None else jittered_start(
                seq.init_box, sequence_seed(options.start_jitter, seq.name))
            tracker.initialize(frame, start_box, seq.language)
            boxes[0] = seq.gt[0]
        else:
            boxes[i] = tracker.update(frame)
        times[i] = time.perf_counter() - start
        if on_frame is not None:
            on_frame()
    return boxes, times


def write_result(results_dir: Path, tracker: str, seq: Sequence, boxes: np.ndarray, times: np.ndarray) -> Path:
    path = result_path(results_dir, tracker, seq.name)
    source = _source_path(results_dir, tracker, seq.name)
    source.parent.mkdir(parents=True, exist_ok=True)
    source.write_text(source_fingerprint(seq) + "\n")
    _atomic_savetxt(path.parent / "times" / f"{seq.name}_time.txt", times.reshape(-1, 1), "%.8f")
    _atomic_savetxt(path, boxes, "%.3f")  # last, so "result exists" implies "times and source exist"
    return path


# --- worker processes ----------------------------------------------------------------------------------
_worker_trackers: dict[TrackerSpec, SequenceTracker] = {}
_worker_queue = None
_worker_threads = 1


def _init_worker(progress_queue, threads: int) -> None:
    """Share the cores between workers instead of every worker spinning up a thread per core."""
    global _worker_queue, _worker_threads
    _worker_queue, _worker_threads = progress_queue, threads
    import cv2

    cv2.setNumThreads(threads)


def _tracker_for(spec: TrackerSpec) -> SequenceTracker:
    """One tracker per process and spec: loading a network is far costlier than re-initialising it."""
    if spec not in _worker_trackers:
        if spec.kind == "mambatrack":  # torch is imported only by workers that need it (seconds each)
            import torch

            torch.set_num_threads(_worker_threads)
        _worker_trackers[spec] = build_tracker(spec, threads=_worker_threads)
    return _worker_trackers[spec]


def _run_job(spec: TrackerSpec, seq: Sequence, options: RunOptions, results_dir: Path) -> tuple[str, int, float]:
    def tick() -> None:
        if _worker_queue is not None:
            _worker_queue.put(1)

    start = time.perf_counter()
    try:
        boxes, times = track_sequence(_tracker_for(spec), seq, options, tick)
    except Exception as exc:
        raise RuntimeError(f"{spec.name} failed on sequence {seq.name!r}: {exc}") from exc
    write_result(results_dir, spec.name, seq, boxes, times)
    return seq.name, len(boxes), time.perf_counter() - start


_LOG_EVERY_S = 30.0


class Progress:
    """A one-line progress bar on stderr; when stderr is not a terminal, a line per sequence and every 30 s."""

    def __init__(self, label: str, total_frames: int, total_seqs: int, stream: TextIO | None = sys.stderr) -> None:
        self.label, self.total, self.total_seqs, self.stream = label, max(total_frames, 1), total_seqs, stream
        self.frames = self.seqs = 0
        self.start = self.last_line = time.perf_counter()
        self.tty = stream is not None and stream.isatty()

    def _line(self, last: str = "") -> str:
        elapsed = time.perf_counter() - self.start
        fps = self.frames / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.frames) / fps if fps > 0 else float("nan")
        filled = int(30 * self.frames / self.total)
        eta_text = f"{eta:5.0f}s" if np.isfinite(eta) else "    ?"
        return (f"[{self.label}] |{'#' * filled}{'.' * (30 - filled)}| {self.seqs}/{self.total_seqs} seq "
                f"{self.frames}/{self.total} fr {fps:6.1f} fps ETA {eta_text} {last}")

    def frame(self, n: int = 1) -> None:
        self.frames += n
        if self.tty:
            self.stream.write("\r" + self._line())
            self.stream.flush()
        elif self.stream is not None and time.perf_counter() - self.last_line > _LOG_EVERY_S:
            self.stream.write(self._line() + "\n")  # logs and CI: a line now and then, not per frame
            self.stream.flush()
            self.last_line = time.perf_counter()

    def sequence(self, name: str) -> None:
        self.seqs += 1
        if self.stream is None:
            return
        self.stream.write(("\r" if self.tty else "") + self._line(name) + ("" if self.tty else "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def run_tracker(spec: TrackerSpec, sequences: list[Sequence], results_dir: Path, options: RunOptions = RunOptions(),
                jobs: int = 1, progress: bool = True, threads: int = 0) -> list[str]:
    """Track every sequence that has no complete result yet; returns the names that were run.

    ``threads`` is per worker process when ``jobs`` > 1 (0: `runtime_threads.DEFAULT_THREADS`, as every command's
    default); with one job the caller's thread settings apply (`runtime_threads.apply_threads`).
    """
    if not spec.runs:
        return []
    claim_results(results_dir, spec)
    todo = [s for s in sequences if not is_done(results_dir, spec.name, s, options)]
    skipped = len(sequences) - len(todo)
    if skipped:
        log.info("%s: %d of %d sequences already have results; resuming", spec.name, skipped, len(sequences))
    if not todo:
        return []
    bar = Progress(spec.name, sum(expected_rows(s, options) for s in todo), len(todo),
                   sys.stderr if progress else None)
    jobs = max(1, min(int(jobs), len(todo)))
    if jobs == 1:
        tracker = build_tracker(spec)
        for seq in todo:
            try:
                boxes, times = track_sequence(tracker, seq, options, bar.frame)
            except Exception as exc:
                raise RuntimeError(f"{spec.name} failed on sequence {seq.name!r}: {exc}") from exc
            write_result(results_dir, spec.name, seq, boxes, times)
            bar.sequence(seq.name)
    else:
        _run_pool(spec, todo, results_dir, options, jobs, bar, threads)
    bar.close()
    return [s.name for s in todo]


def _run_pool(spec: TrackerSpec, todo: list[Sequence], results_dir: Path, options: RunOptions, jobs: int,
              bar: Progress, threads: int) -> None:
    ctx = get_context("spawn")  # no fork after torch / OpenCV threads have started
    manager = ctx.Manager()
    ticks = manager.Queue()
    threads = threads or DEFAULT_THREADS
    try:
        with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init_worker,
                                 initargs=(ticks, threads)) as pool:
            pending: set[Future] = {pool.submit(_run_job, spec, s, options, Path(results_dir)) for s in todo}
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                bar.frame(_drain(ticks))
                for fut in done:
                    name, _, _ = fut.result()
                    bar.sequence(name)
    finally:
        manager.shutdown()


def _drain(q) -> int:
    n = 0
    while True:
        try:
            n += q.get_nowait()
        except queue.Empty:
            return n
