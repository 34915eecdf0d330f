"""The single-object tracking loop around MambaTrack: crops, enhancer gating, network, lost/recover.

OSTrack's test-time procedure (``lib/test/tracker/ostrack.py``): the template is cropped once at
initialisation (2x the target side, resized to 128), every frame a search crop (4x, resized to 256) is
taken around the previous box, the score map is multiplied by a cosine window, the peak is decoded,
mapped back to frame pixels and clipped. On top of that, what a robot needs: an explicit lost state with a
wider search and, optionally, a budgeted search of the whole frame (``redetect.py``), a per-frame enhancer
decision, a cached language feature, validation and stage timings.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from typing import Any

import numpy as np
import torch

from mambatrack_ros.model.onnx_parts import use_onnxruntime
from mambatrack_ros.tracking.crops import clip_box, damp_size, map_box_back, resized, sample_target, validate_box
from mambatrack_ros.tracking.gating import crop_brightness, should_enhance
from mambatrack_ros.tracking.options import OPTIONS, SIZE_CALIBRATION_LIMIT, TrackerConfig
from mambatrack_ros.tracking.redetect import RedetectScan, limit_scale, lost_batch
from mambatrack_ros.tracking.response import decode_response, hann2d
from mambatrack_ros.tracking.state import LostMonitor, TrackState
from mambatrack_ros.types import GENERIC_PROMPT, Box, EnhanceMode

__all__ = ["TrackerConfig", "TrackResult", "TrackState", "Tracker", "resolve_device", "validate_frame"]

log = logging.getLogger(__name__)


def resolve_device(device: str) -> torch.device:
    """``auto`` picks CUDA when present; an explicit CUDA request without CUDA is an error, not a fallback."""
    OPTIONS["device"].check(device, "TrackerConfig.device")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available (torch {torch.__version__})")
    return torch.device(device)


def validate_frame(frame: Any, name: str = "frame") -> np.ndarray:
    """Check the frame contract (``(H, W, 3)`` uint8 RGB); a ValueError names what is wrong."""
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{name} must be a numpy array (H, W, 3) uint8 RGB, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise ValueError(f"{name} must have dtype uint8, got {frame.dtype}")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"{name} must have shape (H, W, 3), got {frame.shape}")
    if frame.shape[0] < 1 or frame.shape[1] < 1:
        raise ValueError(f"{name} must not be empty, got shape {frame.shape}")
    return frame


@dataclasses.dataclass(frozen=True)
class TrackResult:
    """One frame's outcome. ``box`` is in frame pixels; while lost it is the last confident box."""

    box: Box
    score: float
    state: TrackState
    enhanced: bool
    enhanced_crop: np.ndarray | None
    """The search crop the network saw (enhanced or plain), RGB uint8; only when asked for."""
    timings_ms: dict[str, float]
    """``crop``, ``enhance``, ``network``, ``post`` and ``total`` in milliseconds."""
    brightness: float = math.nan
    """Mean brightness of the search crop in [0, 1] that the enhancer decision used."""
    low_score_frames: int = 0
    """Consecutive misses so far (under ``score_threshold``, or the relative threshold of ``score_relative``)."""
    searched: tuple[Box, ...] = ()
    """Re-detection windows searched this frame, ``(x, y, side, side)`` in frame pixels."""
    coverage: float = 0.0
    """Share of the frame the re-detection windows have searched since the target was lost, in [0, 1]."""
    candidate: Box | None = None
    """A re-detected box awaiting confirmation on the next frame(s), if any."""
    size_scale: tuple[float, float] = (1.0, 1.0)
    """The width and height factors ``size_calibration`` found at this track's start and applies to ``box``."""


def _checked_config(config: object) -> TrackerConfig:
    """A mapping or None here would fail later with an AttributeError deep inside; name the mistake instead."""
    if not isinstance(config, TrackerConfig):
        raise TypeError(f"expected a TrackerConfig, got {type(config).__name__} (TrackerConfig.from_dict builds "
                        "one from a mapping)")
    return config


class Tracker:
    """MambaTrack single-object tracker. Thread-safe: every public method holds one lock.

    ``model`` injects an already built network (training-time validation, tests); otherwise the
    checkpoint is loaded. The tracker moves the model to its device and puts it in eval mode.
    """

    def __init__(self, config: TrackerConfig | None = None, model: torch.nn.Module | None = None) -> None:
        self._lock = threading.RLock()
        self._config = _checked_config(config if config is not None else TrackerConfig())
        self._device = resolve_device(self._config.device)
        self._model = self._prepare_model(self._config, model)
        self._monitor = LostMonitor(self._config.score_threshold, self._config.lost_frames,
                                    self._config.redetect_windows > 0, self._config.score_relative)
        self._scan: RedetectScan | None = None
        self._windows: dict[int, torch.Tensor] = {}
        self._prompt = ""
        self._text_feat: torch.Tensor | None = None  # the prompt's feature; None until the first search needs it
        self._template_crop: np.ndarray | None = None
        self._templates: dict[bool, torch.Tensor] = {}  # its stem features, keyed by "enhanced"
        self._own_model = model is None  # loaded here, so its parts may run in onnxruntime
        self._box: Box | None = None
        self._confident_box: Box | None = None
        self._confident_reported: Box | None = None  # as reported: the user's first box, or a calibrated prediction
        self._start_box: Box | None = None
        self._size_scale = (1.0, 1.0)  # the first frame's width and height correction (size_calibration)
        self._warned_non_finite = False
        self._frame_size: tuple[int, int] | None = None

    # --- public API -------------------------------------------------------------------------------------

    @property
    def config(self) -> TrackerConfig:
        return self._config

    @property
    def device(self) -> str:
        return str(self._device)

    @property
    def model(self) -> torch.nn.Module:
        return self._model

    @property
    def state(self) -> TrackState:
        return self._monitor.state

    @property
    def prompt(self) -> str:
        return self._prompt

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) of the frames this track takes, its first frame's (its boxes are in those pixels);
        None while idle.
        """
        return self._frame_size

    def initialize(self, frame: np.ndarray, box: Box, prompt: str | None = None) -> TrackResult:
        """Start (or restart) on ``box`` in ``frame``. ``prompt=None`` keeps the current prompt, ``""`` clears it.

        Returns the result for this frame: the given box clipped to the frame and to ``min_box_size``, score 1.
        Later frames must have this frame's size.
        """
        with self._lock, torch.inference_mode():
            start = time.perf_counter()
            frame = validate_frame(frame)
            box = _check_in_frame(validate_box(box), frame.shape[0], frame.shape[1])
            if prompt is not None:
                self._set_prompt(prompt)
            cfg = self._config
            crop, _, pad_mask = sample_target(frame, box, cfg.template_factor, self._model.config.template_size)
            brightness = crop_brightness(crop, pad_mask)
            enhanced = should_enhance(cfg.enhance_mode, brightness, cfg.enhance_threshold)
            cropped = time.perf_counter()
            self._template_crop, self._templates = crop, {}
            for domain in (False, True) if cfg.enhance_mode is not EnhanceMode.NEVER else (False,):
                self._template(domain)  # both here, once, so a dark frame later costs no more
            self._sync()
            self._size_scale = self._calibration(frame, box) if cfg.size_calibration > 0 else (1.0, 1.0)
            done = time.perf_counter()
            self._box = self._confident_box = self._start_box = self._confident_reported = box
            self._frame_size = (frame.shape[1], frame.shape[0])
            self._scan = None
            self._warned_non_finite = False
            self._monitor.start()
            timings = {"crop": (cropped - start) * 1e3, "enhance": (done - cropped) * 1e3, "network": 0.0,
                       "post": 0.0, "total": (done - start) * 1e3}
            return TrackResult(box=clip_box(box, frame.shape[0], frame.shape[1], cfg.min_box_size), score=1.0,
                               state=self._monitor.state, enhanced=enhanced, enhanced_crop=None,
                               timings_ms=timings, brightness=brightness, size_scale=self._size_scale)

    def set_prompt(self, prompt: str) -> None:
        """Change the language prompt: encoded once here, reused every frame; the template is kept."""
        with self._lock, torch.inference_mode():
            self._set_prompt(prompt)

    def update(self, frame: np.ndarray, want_enhanced: bool = False) -> TrackResult:
        """Track one frame. ``want_enhanced`` also returns the search crop the network saw (RGB uint8)."""
        with self._lock, torch.inference_mode():
            if self._monitor.state is TrackState.IDLE or self._box is None or self._confident_box is None:
                raise RuntimeError("Tracker.update called before initialize (state is idle)")
            t0 = time.perf_counter()
            frame = validate_frame(frame)
            if (frame.shape[1], frame.shape[0]) != self._frame_size:  # the boxes are in the first frame's pixels
                raise ValueError("frame is {}x{}, but the track started on {}x{}: initialize again".format(
                    frame.shape[1], frame.shape[0], *self._frame_size))
            cfg = self._config
            scan = self._scan_for(frame) if self._monitor.state is TrackState.REDETECTING else None
            candidate = None if scan is None else scan.candidate
            if self._monitor.state.is_lost and candidate is None:  # wider, no motion prior, and the windows
                sources = [self._confident_box] if scan is None else scan.frame_sources()
                factor, window = cfg.lost_search_factor, None
            else:  # tracking, or confirming a re-detected candidate as if tracking it
                sources, factor, window = [candidate or self._box], cfg.search_factor, self._window(
                    self._model.config.feat_size)
            found = self._search(frame, sources, factor, window)
            predicted, score = max(found.results, key=lambda result: result[1])
            enhanced = found.enhanced[0]
            observed = score  # while re-detecting, only a confirmed candidate counts as found
            threshold = max(cfg.redetect_threshold, cfg.score_threshold)
            if candidate is not None:
                observed = score if scan.confirm(predicted, score, threshold, cfg.redetect_confirm_frames) else 0.0
            elif scan is not None:
                scan.propose(predicted, score, threshold)
                observed = 0.0
            state = self._monitor.observe(observed)
            reported = self._reported(predicted, *frame.shape[:2])
            if self._monitor.low_score_frames == 0:  # the monitor counted this frame found
                self._confident_box, self._confident_reported = predicted, reported
            searched = () if scan is None or candidate is not None else scan.search(sources)
            if state is TrackState.TRACKING:
                self._scan = None
            self._box = predicted if state is TrackState.TRACKING else self._confident_box
            enhanced_crop = None
            if want_enhanced:
                enhanced_crop = _to_uint8_image(found.search[:1]) if enhanced else found.crops[0]
            timings = {**found.timings, "total": (time.perf_counter() - t0) * 1e3}
            timings["post"] = timings["total"] - sum(found.timings[k] for k in ("crop", "enhance", "network"))
            return TrackResult(box=reported if state is TrackState.TRACKING else self._confident_reported,
                               score=score, state=state,
                               enhanced=enhanced, enhanced_crop=enhanced_crop, timings_ms=timings,
                               brightness=found.brightness[0], low_score_frames=self._monitor.low_score_frames,
                               searched=searched,
                               coverage=0.0 if self._scan is None else self._scan.coverage,
                               candidate=None if self._scan is None else self._scan.candidate,
                               size_scale=self._size_scale)

    def warm_up(self) -> None:
        """Run the network at each batch size a track uses, enhancer off and on, then go back to ``idle``.

        Why: the first call does one-off set-up (the compiled scan kernel is loaded), and the allocator keeps
        the buffers of the largest batch, the lost search with its re-detection windows (runtime_memory). Paid
        here, a node pays for both while loading, not with a latency spike and an RSS step at its first loss
        (+43 MiB, 11 %, before; docs/measurements.md). The prompt is kept. Raises RuntimeError while tracking.
        """
        with self._lock:  # throughout: a track another thread started in between would be reset below
            if self.state is not TrackState.IDLE:
                raise RuntimeError(f"Tracker.warm_up needs the idle state, not {self.state.value}")
            size = self._model.config.search_size
            dark = np.zeros((size, size, 3), np.uint8)
            bright = np.random.default_rng(0).integers(0, 256, (size, size, 3), np.uint8)
            box = (size / 2 - 16, size / 2 - 16, 32.0, 32.0)
            self.initialize(bright, box)
            try:
                with torch.inference_mode():
                    cfg = self._config
                    lost = [box] * lost_batch(cfg.redetect_windows, cfg.redetect_crops)
                    # the enhancer off, then on (as initialize's templates: no dark pass when it never runs)
                    for frame in (bright, dark) if cfg.enhance_mode is not EnhanceMode.NEVER else (bright,):
                        self._search(frame, [box], cfg.search_factor, self._window(self._model.config.feat_size))
                        self._search(frame, lost, cfg.lost_search_factor, None)
            finally:
                self.reset()

    def reset(self) -> None:
        """Back to ``idle``: template and boxes dropped; the prompt is kept for the next start."""
        with self._lock:
            self._monitor.stop()
            self._scan = None
            self._template_crop = None
            self._templates = {}
            self._box = self._confident_box = self._start_box = None
            self._frame_size = None

    def reconfigure(self, config: TrackerConfig) -> None:
        """Apply a new configuration without losing the track where possible.

        Thresholds, modes and factors apply from the next frame (``template_factor`` from the next start).
        A new checkpoint, preset, device or runtime loads or moves the network, then rebuilds the template
        features and the language feature for it. A checkpoint that fails to load changes nothing.
        """
        config = _checked_config(config)
        with self._lock:  # loading and moving stay outside inference mode: a model injected for training
            old = self._config  # must keep ordinary (trainable) parameters
            device = resolve_device(config.device)
            swapped = self._own_model and (config.runtime != old.runtime or device != self._device)
            if swapped or (config.checkpoint, config.preset) != (old.checkpoint, old.preset):
                model = self._load(config, device)
            elif device != self._device:
                model = self._model.to(device)
            else:
                model = self._model
            changed = model is not self._model or device != self._device
            self._config, self._device, self._model = config, device, model
            self._monitor.score_threshold = config.score_threshold
            self._monitor.lost_frames = config.lost_frames
            self._monitor.score_relative = config.score_relative
            self._monitor.set_redetect(config.redetect_windows > 0)
            self._scan = None  # its layout and budget came from the old options; the next lost frame starts one
            if not changed:
                return
            with torch.inference_mode():
                self._windows = {}
                self._text_feat = self._encode(self._prompt)
                self._templates = {}  # the features follow on demand, from the kept crop

    # --- internals ----------------------------------------------------------------------------------------

    def _prepare_model(self, config: TrackerConfig, model: torch.nn.Module | None) -> torch.nn.Module:
        if model is None:
            return self._load(config, self._device)
        return model.to(self._device).eval()

    @staticmethod
    def _load(config: TrackerConfig, device: torch.device) -> torch.nn.Module:
        from mambatrack_ros.model.checkpoint import load_checkpoint

        model = load_checkpoint(config.checkpoint, device=str(device), expect_preset=config.preset or None)
        model = model.to(device).eval()
        use_onnxruntime(model, config.runtime)
        return model

    def _set_prompt(self, prompt: str) -> None:
        if not isinstance(prompt, str):
            raise ValueError(f"prompt must be a string, got {type(prompt).__name__}")
        prompt = prompt.strip()
        if not prompt.isprintable():  # a tab, newline or escape is a caller's bug, not words the tokenizer knows
            raise ValueError(f"prompt contains control characters: {prompt!r}")
        if prompt == self._prompt:
            return
        self._text_feat = self._encode(prompt)
        self._prompt = prompt

    def _encode(self, prompt: str) -> torch.Tensor:
        """The language feature H_t for ``prompt``; an empty prompt encodes GENERIC_PROMPT, which training gives a
        target with no description: the network's language-free path is never trained, and a checkpoint may
        track badly on it.
        """
        return self._model.encode_prompt(prompt or GENERIC_PROMPT, self._device)

    def _template(self, enhanced: bool) -> torch.Tensor:
        """The template's stem features in the same domain as the search crop: enhanced search, enhanced
        template. Computed once per track and domain.
        """
        if enhanced not in self._templates:
            image = self._to_tensor(self._template_crop)
            self._templates[enhanced] = self._model.template_features(
                self._model.enhance(image) if enhanced else image)
        return self._templates[enhanced]

    def _to_tensor(self, crop: np.ndarray) -> torch.Tensor:
        """RGB uint8 HWC -> ``[1, 3, H, W]`` float in [0, 1] on the device (uint8 crosses the bus, not float)."""
        tensor = torch.from_numpy(np.ascontiguousarray(crop)).to(self._device, non_blocking=True)
        return tensor.permute(2, 0, 1).unsqueeze(0).float().div_(255.0)

    def _warn_non_finite(self, score: float, crop_box: Box) -> None:
        """A broken checkpoint must not turn into NaN boxes downstream: the frame counts as a miss."""
        if not self._warned_non_finite:
            log.warning("network returned a non-finite result (score=%s, box=%s); counting such frames as "
                        "misses at the previous position (warned once per track)", score, crop_box)
            self._warned_non_finite = True

    def _search(self, frame: np.ndarray, sources: list[Box], factor: float,
                window: torch.Tensor | None) -> _Searched:
        """Crop ``factor`` x each source box, enhance the dark crops, one batched network pass, one box each."""
        t0 = time.perf_counter()
        cfg, size = self._config, self._model.config.search_size
        height, width = frame.shape[:2]
        crops, resize_factors, brightness, raw = [], [], [], []
        for source in sources:
            crop, resize_factor, pad_mask = sample_target(frame, source, factor, size)
            crops.append(crop)
            resize_factors.append(resize_factor)
            brightness.append(crop_brightness(crop, pad_mask))
        enhanced = [should_enhance(cfg.enhance_mode, b, cfg.enhance_threshold) for b in brightness]
        search = torch.cat([self._to_tensor(crop) for crop in crops])
        t1 = time.perf_counter()
        dark = [i for i, flag in enumerate(enhanced) if flag]
        if dark:
            search[dark] = self._model.enhance(search[dark])
        template = torch.cat([self._template(flag) for flag in enhanced])
        self._sync()
        t2 = time.perf_counter()
        if self._text_feat is None:  # no prompt was ever set: the generic one, once
            self._text_feat = self._encode(self._prompt)
        text = self._text_feat.expand(len(sources), -1)
        out = self._model.track(template, search, text)
        self._sync()
        t3 = time.perf_counter()
        results = []
        for i, (source, resize_factor) in enumerate(zip(sources, resize_factors)):
            maps = [out[k][i:i + 1] for k in ("score_map", "size_map", "offset_map")]
            (cx, cy, w, h), score = decode_response(*maps, window)
            crop_box = ((cx - 0.5 * w) * size, (cy - 0.5 * h) * size, w * size, h * size)
            raw.append(map_box_back(crop_box, source, resize_factor, size))
            if all(math.isfinite(v) for v in (score, *crop_box)):
                predicted = damp_size(raw[-1], source, cfg.size_rate)
            else:
                self._warn_non_finite(score, crop_box)
                score, predicted = 0.0, source
            results.append((clip_box(predicted, height, width, cfg.min_box_size), score))
        timings = {"crop": (t1 - t0) * 1e3, "enhance": (t2 - t1) * 1e3, "network": (t3 - t2) * 1e3}
        return _Searched(results, enhanced, brightness, crops, search, timings, raw)

    def _reported(self, box: Box, height: int, width: int) -> Box:
        """``box`` in the first box's size convention (``size_calibration``): scaled about its centre, clipped.
        Only the reported box: the crops are cut around the network's own boxes, since a box made tighter would
        also make the next search crop smaller and lose fast targets (model card, Training step 19).
        """
        if self._size_scale == (1.0, 1.0):
            return box
        scaled = resized(box, box[2] * self._size_scale[0], box[3] * self._size_scale[1])
        return clip_box(scaled, height, width, self._config.min_box_size)

    def _calibration(self, frame: np.ndarray, box: Box) -> tuple[float, float]:
        """``size_calibration``'s width and height factors: the given box over the one the network predicts
        searching the first frame around it as a tracked frame, each within SIZE_CALIBRATION_LIMIT either way and
        raised to the option's power; none when the predicted centre misses the given box (the network found
        something else there, so its size says nothing of its bias).
        """
        found = self._search(frame, [box], self._config.search_factor, self._window(self._model.config.feat_size))
        px, py, pw, ph = found.raw[0]
        x, y, w, h = box
        if not (pw > 0 and ph > 0 and x <= px + pw / 2 <= x + w and y <= py + ph / 2 <= y + h):
            log.info("size calibration skipped: the first frame's predicted box %s misses the given %s",
                     found.raw[0], box)
            return 1.0, 1.0
        power, limit = self._config.size_calibration, SIZE_CALIBRATION_LIMIT
        return (min(max(w / pw, 1 / limit), limit) ** power, min(max(h / ph, 1 / limit), limit) ** power)

    def _scan_for(self, frame: np.ndarray) -> RedetectScan:
        """The scan of this loss, laid out on its first frame from the frame and the last confident box (its
        size kept near the start's).
        """
        if self._scan is None:
            origin = limit_scale(self._confident_box, self._start_box)
            self._scan = RedetectScan(frame.shape[0], frame.shape[1], origin, self._config.lost_search_factor,
                                      self._config.redetect_windows, self._config.redetect_interval,
                                      self._config.redetect_crops)
        return self._scan

    def _window(self, size: int) -> torch.Tensor:
        if size not in self._windows:
            self._windows[size] = hann2d(size, self._device)
        return self._windows[size]

    def _sync(self) -> None:
        """Make stage timings honest on CUDA, where kernels run asynchronously."""
        if self._device.type == "cuda":
            torch.cuda.synchronize(self._device)


@dataclasses.dataclass(frozen=True)
class _Searched:
    """What one batched search returns: per crop the (box, score), enhancer decision, brightness and crop."""

    results: list[tuple[Box, float]]
    enhanced: list[bool]
    brightness: list[float]
    crops: list[np.ndarray]
    search: torch.Tensor
    timings: dict[str, float]
    raw: list[Box]
    """Each crop's predicted box in frame pixels before damping and clipping."""


def _check_in_frame(box: Box, height: int, width: int) -> Box:
    x, y, w, h = box
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        raise ValueError(f"box {box} lies outside the {width}x{height} frame")
    return box


def _to_uint8_image(tensor: torch.Tensor) -> np.ndarray:
    """``[1, 3, H, W]`` in [0, 1] -> ``(H, W, 3)`` RGB uint8."""
    image = tensor[0].clamp(0.0, 1.0).mul(255.0).round_().to(torch.uint8)
    return np.ascontiguousarray(image.permute(1, 2, 0).cpu().numpy())
