"""Trackers the evaluation can run, named by a short spec string so the CLI and worker processes share it.

Specs (``parse_tracker_spec``):

* ``mambatrack[:CHECKPOINT][,OPTION=VALUE...][,language=on|off][,name=LABEL]`` — ours; CHECKPOINT is the name
  of shipped weights (``tiny``: ``mambatrack_ros/weights/tiny.pt``) or a ``.pt`` path (a ``paper`` preset run is
  the user's own checkpoint: none is shipped); OPTION is any tracker option of ``tracking/options.py`` but the
  checkpoint (``device=cpu``, ``score_threshold=0.2``; ``enhance=`` is short for ``enhance_mode=``);
  ``language=off`` ignores the sequences' prompts (the no-description ablation: the tracker then uses the
  generic prompt, ``types.GENERIC_PROMPT``).
* ``nano[:DIR]`` — ``cv2.TrackerNano`` with the NanoTrack v2 ONNX files (``*backbone*.onnx``, ``*head*.onnx``)
  found in DIR (default: ``$NANOTRACK_DIR``).
* ``nano3[:DIR]`` — NanoTrack v3 (``nanotrack3.NanoTrack3``, onnxruntime) with the ONNX pair and
  ``config*.yaml`` found in DIR (default: ``$NANOTRACK3_DIR``); needs the onnxruntime and onnx packages.
* ``mil`` — ``cv2.TrackerMIL``; ``csrt``, ``kcf`` — need ``opencv-contrib-python``.
* ``results:DIR[,name=LABEL]`` — per-sequence result files ``DIR/<seq>.txt`` (comma or tab x,y,w,h) of any
  other tracker; nothing is run.

Specs are frozen dataclasses of plain strings, so they pickle into ``--jobs`` worker processes.
"""
from __future__ import annotations

import ctypes
import hashlib
import importlib.util
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from mambatrack_ros.evaluation.nanotrack3 import NanoTrack3, NanoTrackConfig, onnxruntime_version
from mambatrack_ros.tracking.options import OPTIONS, TrackerConfig
from mambatrack_ros.types import Box

log = logging.getLogger(__name__)
_OPENCV_KINDS = ("nano", "mil", "csrt", "kcf")
_NANO_DIR_ENV = {"nano": ("NANOTRACK_DIR", "v2"), "nano3": ("NANOTRACK3_DIR", "v3")}
_SPEC_OPTIONS = {"enhance": "enhance_mode", **{name: name for name in OPTIONS if name != "checkpoint"}}
"""Spec key -> tracker option; the checkpoint is the spec's target."""
_SAME_BOXES = ("device", "preset", "runtime")
"""Options that change where a tracker runs or what is checked, not its function: left out of names and of the
options in a fingerprint (device and runtime enter it as what they resolve to, `_runs_on`)."""
_OPENCV_SEED = 20250101


class SequenceTracker(Protocol):
    """What the runner drives: initialise on frame 0, then one box per later frame (RGB frames)."""

    def initialize(self, frame: np.ndarray, box: Box, prompt: str) -> None: ...

    def update(self, frame: np.ndarray) -> Box: ...


@dataclass(frozen=True)
class TrackerSpec:
    kind: str  # "mambatrack", "nano", "nano3", "mil", "csrt", "kcf", "results"
    target: str = ""  # checkpoint, ONNX folder or results folder
    label: str = ""
    language: bool = True
    options: tuple[tuple[str, Any], ...] = ()
    """Tracker options given in the spec (checked values), in spec order; the others keep their defaults."""

    def option(self, name: str) -> Any:
        """The value of tracker option ``name``: given in the spec, else its default."""
        return dict(self.options).get(name, OPTIONS[name].default)

    @property
    def enhance(self) -> str:
        return str(self.option("enhance_mode"))

    @property
    def device(self) -> str:
        return self.option("device")

    def tracker_config(self) -> TrackerConfig:
        """Our tracker's configuration: the target's weights, the spec's options."""
        return TrackerConfig(checkpoint=self.checkpoint, **dict(self.options))

    @property
    def checkpoint(self) -> str:
        return self.target or OPTIONS["checkpoint"].default

    @property
    def name(self) -> str:
        """Folder and table name of this tracker's results."""
        if self.label:
            return self.label
        if self.kind == "mambatrack":
            tuned = "".join(f"-{key}_{value}" for key, value in self.tuned().items() if key != "enhance")
            return (f"MambaTrack-{Path(self.checkpoint).stem}"
                    + ("" if self.enhance == "auto" else f"-enh_{self.enhance}") + tuned
                    + ("" if self.language else "-nolang"))
        if self.kind == "results":
            return Path(self.target).name
        return {"nano": "NanoTrack", "nano3": "NanoTrack-v3", "mil": "MIL", "csrt": "CSRT", "kcf": "KCF"}[self.kind]

    @property
    def runs(self) -> bool:
        """False for result files of other trackers: those are only scored."""
        return self.kind != "results"

    def tuned(self) -> dict[str, str]:
        """What changes the boxes: the enhance mode, then every other option set away from its default."""
        tuned = {"enhance": self.enhance}
        for name, value in self.options:
            if name not in ("enhance_mode", *_SAME_BOXES) and value != OPTIONS[name].default:
                tuned[name] = str(value)
        return tuned


def parse_tracker_spec(text: str) -> TrackerSpec:
    """``kind[:target][,key=value...]``; a ValueError names the bad part and lists what is accepted."""
    head, *items = [p.strip() for p in text.split(",")]
    kind, _, target = head.partition(":")
    kind = kind.lower()
    if kind in ("ours", "mamba"):
        kind = "mambatrack"
    if kind not in ("mambatrack", "results", "nano3", *_OPENCV_KINDS):
        raise ValueError(f"tracker spec {text!r}: unknown tracker {kind!r}; expected mambatrack[:CKPT], "
                         "nano[:DIR], nano3[:DIR], mil, csrt, kcf or results:DIR")
    values = {"name": "", "language": "on"}
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if sep and key in _SPEC_OPTIONS:
            try:
                options[_SPEC_OPTIONS[key]] = OPTIONS[_SPEC_OPTIONS[key]].parse(value, key)
            except ValueError as err:
                raise ValueError(f"tracker spec {text!r}: {err}") from None
        elif sep and key in values:
            values[key] = value
        else:
            raise ValueError(f"tracker spec {text!r}: bad option {item!r}; expected name=, language= or a "
                             f"tracker option ({'=, '.join(_SPEC_OPTIONS)}=)")
    if values["language"] not in ("on", "off"):
        raise ValueError(f"tracker spec {text!r}: language must be on or off, got {values['language']!r}")
    if kind == "results" and not target:
        raise ValueError(f"tracker spec {text!r}: results needs a folder, e.g. results:runs/SiamAPN")
    if kind in _NANO_DIR_ENV and not target:
        target = os.environ.get(_NANO_DIR_ENV[kind][0], "")
    return TrackerSpec(kind, target, values["name"], values["language"] == "on", tuple(options.items()))


def nanotrack_files(folder: str | Path, kind: str = "nano") -> tuple[Path, Path]:
    """The (backbone, head) ONNX pair in ``folder``; ``kind`` (nano, nano3) only words the errors."""
    env, version = _NANO_DIR_ENV[kind]
    given, folder = str(folder), Path(folder)  # Path("") is ".": the check is on what was given
    if not given or not folder.is_dir():
        what = f"NanoTrack folder {given!r} not found" if given else f"no NanoTrack folder given and {env} unset"
        raise FileNotFoundError(f"{what}: pass {kind}:DIR or set {env} to a folder with the NanoTrack {version} "
                                "backbone and head ONNX files")
    backbone = sorted(folder.glob("*backbone*.onnx"))
    head = sorted(folder.glob("*head*.onnx"))
    if not backbone or not head:
        raise FileNotFoundError(f"{folder}: expected *backbone*.onnx and *head*.onnx (NanoTrack {version})")
    return backbone[0], head[0]


def nanotrack3_files(folder: str | Path) -> tuple[Path, Path, Path]:
    """(backbone, head, config) of NanoTrack v3: the ONNX pair and the ``config*.yaml`` its loop reads."""
    backbone, head = nanotrack_files(folder, "nano3")
    configs = sorted(Path(folder).glob("config*.yaml"))
    if not configs:
        raise FileNotFoundError(f"{folder}: expected config*.yaml (NanoTrack v3's configv3.yaml: crop sizes, "
                                "penalty_k, window influence, lr)")
    return backbone, head, configs[0]


_MIL_MIN_SIDE = 5
"""OpenCV's MIL never returns from ``init`` on a box of 4x4 pixels or smaller (OpenCV 4.x, seen here): a night
target of a few pixels would hang the whole evaluation, so its start box grows to this side about its centre."""


def _int_rect(box: Box, min_side: int = 1) -> tuple[int, int, int, int]:
    x, y, w, h = box
    grow_w, grow_h = max(0.0, min_side - w), max(0.0, min_side - h)
    x, y, w, h = x - grow_w / 2, y - grow_h / 2, w + grow_w, h + grow_h
    return (int(round(x)), int(round(y)), max(min_side, int(round(w))), max(min_side, int(round(h))))


class OpenCVTracker:
    """An OpenCV tracker behind the runner's interface; keeps the last box when the tracker reports failure."""

    def __init__(self, spec: TrackerSpec) -> None:
        self._factory = _opencv_factory(spec)
        self._min_side = _MIL_MIN_SIDE if spec.kind == "mil" else 1
        self._tracker = None
        self._box: Box = (0.0, 0.0, 0.0, 0.0)

    def initialize(self, frame: np.ndarray, box: Box, prompt: str = "") -> None:
        _seed_c_rand()
        self._tracker = self._factory()
        cv2.setRNGSeed(_OPENCV_SEED)
        self._tracker.init(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), _int_rect(box, self._min_side))
        self._box = tuple(float(v) for v in box)  # type: ignore[assignment]

    def update(self, frame: np.ndarray) -> Box:
        if self._tracker is None:
            raise RuntimeError("update() before initialize()")
        ok, rect = self._tracker.update(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        if ok:
            self._box = tuple(float(v) for v in rect)  # type: ignore[assignment]
        return self._box


def _seed_c_rand() -> None:
    """Reseed C ``rand()`` before each sequence: OpenCV's MIL draws its features and samples from it (and
    from ``cv::theRNG``, reseeded after create), so without this a sequence's result would depend on what
    the same process ran before, and ``--jobs`` or a resumed run would change the numbers.
    """
    try:
        ctypes.CDLL(None).srand(_OPENCV_SEED)
    except (OSError, AttributeError, TypeError):  # no C runtime symbols in this process (Windows)
        log.debug("cannot seed C rand(); MIL results may vary with run order")


def _opencv_factory(spec: TrackerSpec):
    if spec.kind == "nano":
        backbone, head = nanotrack_files(spec.target)

        def make_nano():
            params = cv2.TrackerNano_Params()
            params.backbone, params.neckhead = str(backbone), str(head)
            return cv2.TrackerNano.create(params)
        return make_nano
    if spec.kind == "mil":
        return cv2.TrackerMIL.create
    name = {"csrt": "TrackerCSRT", "kcf": "TrackerKCF"}[spec.kind]
    for owner in (cv2, getattr(cv2, "legacy", None)):
        cls = getattr(owner, name, None) if owner is not None else None
        if cls is not None:
            return cls.create
    raise RuntimeError(f"{spec.kind.upper()} needs opencv-contrib-python (cv2.{name} is missing in OpenCV "
                       f"{cv2.__version__})")


class MambaTrackRunner:
    """Our tracker; the network is loaded once per process and reused across sequences."""

    def __init__(self, spec: TrackerSpec) -> None:
        from mambatrack_ros.tracking.tracker import Tracker  # torch only where it is needed

        self._tracker = Tracker(spec.tracker_config())
        self._language = spec.language

    def initialize(self, frame: np.ndarray, box: Box, prompt: str = "") -> None:
        self._tracker.reset()
        self._tracker.initialize(frame, box, prompt=prompt if self._language else "")

    def update(self, frame: np.ndarray) -> Box:
        return tuple(float(v) for v in self._tracker.update(frame).box)  # type: ignore[return-value]


def build_tracker(spec: TrackerSpec, threads: int | None = None) -> SequenceTracker:
    """``threads`` caps onnxruntime's threads (nano3) in worker processes; None lets it use every core."""
    if spec.kind == "mambatrack":
        return MambaTrackRunner(spec)
    if spec.kind == "nano3":
        backbone, head, config = nanotrack3_files(spec.target)
        return NanoTrack3(backbone, head, NanoTrackConfig.from_yaml(config), threads)
    if spec.kind in _OPENCV_KINDS:
        return OpenCVTracker(spec)
    raise ValueError(f"tracker {spec.name!r} ({spec.kind}) has result files only; it cannot be run")


def _runs_on(spec: TrackerSpec) -> str:
    """Device and runtime a mambatrack spec resolves to. They do not change the function, but they change its
    rounding, and on the edge of a loss one rounding keeps the target where another drops it (model card): a
    result of one is not a result of the other.
    """
    from mambatrack_ros.tracking.tracker import resolve_device

    device = resolve_device(str(spec.option("device"))).type
    runtime = str(spec.option("runtime"))
    if device != "cpu" or runtime == "torch":
        return f"{device}/torch"
    return f"cpu/{'onnxruntime' if importlib.util.find_spec('onnxruntime') else 'torch'}"


def fingerprint(spec: TrackerSpec) -> dict[str, str]:
    """What makes two runs of a tracker comparable: kind, options, and the exact weights or library.

    Stored next to the results, so resuming with other weights under the same name is refused instead of
    silently mixing old and new results.
    """
    out = {"kind": spec.kind, **spec.tuned(), "language": str(spec.language)}
    if spec.kind == "mambatrack":
        from mambatrack_ros.model.checkpoint import resolve_checkpoint

        path = resolve_checkpoint(spec.checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {str(path)!r} not found (tracker {spec.name})")
        out["checkpoint_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
        # re-detection's settings in force, defaults too: runs made before it existed, or with other defaults,
        # must not be taken for runs with it. An interval of 1 and no crop budget are what runs did before those
        # options existed, and with no windows neither acts, so then they leave the key as it was.
        windows = spec.option("redetect_windows")
        parts = [str(spec.option(f"redetect_{name}")) for name in ("windows", "threshold", "confirm_frames")]
        if windows and spec.option("redetect_interval") != 1:
            parts.append(str(spec.option("redetect_interval")))
        if windows and spec.option("redetect_crops"):
            parts.append(f"crops={spec.option('redetect_crops')}")
        out["redetect"] = ":".join(parts)
        runs_on = _runs_on(spec)
        if runs_on != "cpu/onnxruntime":  # what every run before this key was (and still is, by default)
            out["runs_on"] = runs_on
    elif spec.kind == "nano":
        out["onnx_sha256"] = hashlib.sha256(b"".join(p.read_bytes() for p in nanotrack_files(spec.target))
                                            ).hexdigest()
        out["opencv"] = cv2.__version__
    elif spec.kind == "nano3":
        out["onnx_sha256"] = hashlib.sha256(b"".join(p.read_bytes() for p in nanotrack3_files(spec.target))
                                            ).hexdigest()
        out["onnxruntime"] = onnxruntime_version()
    else:
        out["opencv"] = cv2.__version__
    return out


def check_available(spec: TrackerSpec) -> None:
    """Fail fast in the parent process (a missing or unreadable checkpoint, missing ONNX files or packages, missing
    contrib, missing results folder), before any tracker of the command has run.
    """
    if spec.kind == "mambatrack":
        from mambatrack_ros.model.checkpoint import read_checkpoint

        read_checkpoint(spec.checkpoint)
    elif spec.kind in _OPENCV_KINDS:
        _opencv_factory(spec)
    elif spec.kind == "nano3":
        NanoTrackConfig.from_yaml(nanotrack3_files(spec.target)[2])
        onnxruntime_version()
    elif spec.kind == "results" and not Path(spec.target).is_dir():
        raise FileNotFoundError(f"results folder {spec.target!r} not found (expected <seq>.txt files)")
