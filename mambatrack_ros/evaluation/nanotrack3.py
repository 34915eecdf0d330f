"""NanoTrack v3 as an evaluation peer: its ONNX pair run by onnxruntime, with upstream's tracking loop.

OpenCV 5.1's ``cv2.TrackerNano`` only fits v2 (it rejects v3's 15x15 head), so the loop of
HonglinChu/SiamTrackers ``NanoTrack/nanotrack/tracker/nano_tracker.py`` is written out here: SiamFC-style
crops (exemplar 127, instance 255, context 0.5) padded with the frame's mean colour, the BAN head's
distances decoded around a grid of points, scale/ratio penalty, cosine window and size smoothing, all with
the numbers of the folder's ``configv3.yaml``. The network sees raw BGR 0-255 crops, as upstream feeds it.
onnxruntime and onnx are imported only when a tracker is built: only this peer needs them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mambatrack_ros.types import Box

MISSING_PACKAGES = "NanoTrack v3 (nano3) needs the onnxruntime and onnx pip packages: pip install onnxruntime onnx"


@dataclass(frozen=True)
class NanoTrackConfig:
    """The ``TRACK`` and ``POINT`` settings of a NanoTrack config file (defaults: configv3.yaml)."""

    exemplar_size: int = 127
    instance_size: int = 255
    context_amount: float = 0.5
    stride: int = 16
    output_size: int = 15
    window_influence: float = 0.455
    penalty_k: float = 0.138
    lr: float = 0.348

    @classmethod
    def from_yaml(cls, path: str | Path) -> "NanoTrackConfig":
        """The values the file sets, the others left at configv3's; a ValueError names a bad file or key."""
        import yaml

        try:
            data = yaml.safe_load(Path(path).read_text())
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML ({exc})") from exc
        track = data.get("TRACK") if isinstance(data, dict) else None
        if not isinstance(track, dict):
            raise ValueError(f"{path}: no TRACK section (expected a NanoTrack config such as configv3.yaml)")
        keys = {"exemplar_size": "EXEMPLAR_SIZE", "instance_size": "INSTANCE_SIZE",
                "context_amount": "CONTEXT_AMOUNT", "output_size": "OUTPUT_SIZE",
                "window_influence": "WINDOW_INFLUENCE", "penalty_k": "PENALTY_K", "lr": "LR"}
        raw = {field: track[key] for field, key in keys.items() if key in track}
        stride = (data.get("POINT") or {}).get("STRIDE")
        if stride is not None:
            raw["stride"] = stride
        values = {}
        for field, value in raw.items():
            kind = type(getattr(cls, field))
            try:
                values[field] = kind(value)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{path}: {field} must be {kind.__name__}, got {value!r}") from exc
        return cls(**values)


def onnxruntime_version() -> str:
    """The onnxruntime version; a RuntimeError naming the pip packages when onnxruntime or onnx is missing."""
    try:
        import onnx  # noqa: F401  (edits the backbone's input shape, see _sessions)
        import onnxruntime
    except ImportError as exc:
        raise RuntimeError(f"{MISSING_PACKAGES} ({exc})") from exc
    return onnxruntime.__version__


def _sessions(backbone: Path, head: Path, threads: int | None):
    """Backbone and head sessions; the backbone's fixed 255x255 input is made dynamic so 127 fits too
    (onnxruntime has no option to relax a fixed input dim, hence the edit of the loaded ModelProto).
    """
    onnxruntime_version()
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(backbone))
    for value, names in ((model.graph.input[0], ("height", "width")), (model.graph.output[0], ("fh", "fw"))):
        dims = value.type.tensor_type.shape.dim
        dims[2].dim_param, dims[3].dim_param = names  # assigning dim_param clears the fixed dim_value
    del model.graph.value_info[:]  # a simplified export stores 255-sized inner shapes; onnxruntime infers them
    options = ort.SessionOptions()
    if threads:
        options.intra_op_num_threads = threads
    providers = ["CPUExecutionProvider"]
    return (ort.InferenceSession(model.SerializeToString(), options, providers=providers),
            ort.InferenceSession(str(head), options, providers=providers))


def subwindow(frame: np.ndarray, center: np.ndarray, out_size: int, crop_size: float,
              fill: np.ndarray) -> np.ndarray:
    """Upstream's ``get_subwindow``: the ``crop_size`` square at ``center`` (same rounding), padded with
    ``fill`` (cast to uint8 as upstream's padded copy does) and resized to ``out_size``.
    """
    c = (crop_size + 1) / 2
    x0 = int(math.floor(center[0] - c + 0.5))
    y0 = int(math.floor(center[1] - c + 0.5))
    size = int(crop_size)  # upstream indexes with int(); crop_size is already rounded by the caller
    height, width = frame.shape[:2]
    left, top = max(0, -x0), max(0, -y0)
    right, bottom = max(0, x0 + size - width), max(0, y0 + size - height)
    patch = frame[y0 + top:y0 + size - bottom, x0 + left:x0 + size - right]
    if left or top or right or bottom:  # only the patch is padded, not a copy of the whole frame
        patch = cv2.copyMakeBorder(patch, top, bottom, left, right, cv2.BORDER_CONSTANT,
                                   value=[float(v) for v in fill.astype(np.uint8)])
    if size != out_size:
        patch = cv2.resize(patch, (out_size, out_size))
    return patch


class NanoTrack3:
    """One target per ``initialize``; frames are RGB uint8 (H, W, 3), boxes ``(x, y, w, h)`` in pixels."""

    def __init__(self, backbone: str | Path, head: str | Path, config: NanoTrackConfig = NanoTrackConfig(),
                 threads: int | None = None) -> None:
        self.config = config
        self._backbone, self._head = _sessions(Path(backbone), Path(head), threads)
        n, stride = config.output_size, config.stride
        hanning = np.hanning(n)
        self._window = np.outer(hanning, hanning).ravel()
        offsets = (np.arange(n) - n // 2) * stride
        grid_x, grid_y = np.meshgrid(offsets, offsets)
        self._points = np.stack([grid_x.ravel(), grid_y.ravel()]).astype(np.float32)  # (2, n*n), row-major
        self._template: np.ndarray | None = None
        self._center = np.zeros(2)
        self._size = np.zeros(2)
        self._fill = np.zeros(3)
        self.score = 0.0

    def features(self, crop_rgb: np.ndarray) -> np.ndarray:
        """Backbone features ``[1, C, H/16, W/16]`` of an RGB uint8 crop (fed as BGR 0-255, like upstream)."""
        blob = np.ascontiguousarray(crop_rgb[:, :, ::-1].transpose(2, 0, 1)[None], dtype=np.float32)
        return self._backbone.run(None, {self._backbone.get_inputs()[0].name: blob})[0]

    def _context_size(self) -> float:
        extra = self.config.context_amount * float(self._size.sum())
        return math.sqrt((self._size[0] + extra) * (self._size[1] + extra))

    def initialize(self, frame: np.ndarray, box: Box, prompt: str = "") -> None:
        """Crops the exemplar around ``box``; ``prompt`` is ignored (NanoTrack has no language input)."""
        x, y, w, h = (float(v) for v in box)
        if not (w > 0 and h > 0):
            raise ValueError(f"NanoTrack v3: the initial box needs a positive size, got {box}")
        self._center = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
        self._size = np.array([w, h])
        self._fill = frame.mean(axis=(0, 1))
        crop = subwindow(frame, self._center, self.config.exemplar_size, round(self._context_size()), self._fill)
        self._template = self.features(crop)
        self.score = 1.0

    def update(self, frame: np.ndarray) -> Box:
        """Tracks one frame; returns the new box (upstream's centre/size update, clipped to the frame)."""
        if self._template is None:
            raise RuntimeError("update() before initialize()")
        cfg = self.config
        s_z = self._context_size()
        scale_z = cfg.exemplar_size / s_z
        s_x = s_z * cfg.instance_size / cfg.exemplar_size
        search = self.features(subwindow(frame, self._center, cfg.instance_size, round(s_x), self._fill))
        inputs = self._head.get_inputs()
        logits, dist = self._head.run(None, {inputs[0].name: self._template, inputs[1].name: search})
        logits, dist = logits.reshape(2, -1), dist.reshape(4, -1).astype(np.float64)
        score = 1.0 / (1.0 + np.exp(logits[0] - logits[1]))  # softmax over (background, target)
        x1, y1 = self._points[0] - dist[0], self._points[1] - dist[1]
        x2, y2 = self._points[0] + dist[2], self._points[1] + dist[3]
        cx, cy, w, h = (x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1

        def change(r: np.ndarray) -> np.ndarray:
            return np.maximum(r, 1.0 / r)

        def padded(w_: np.ndarray | float, h_: np.ndarray | float) -> np.ndarray | float:
            pad = (w_ + h_) * 0.5
            return np.sqrt((w_ + pad) * (h_ + pad))

        target = self._size * scale_z
        scale_change = change(padded(w, h) / padded(target[0], target[1]))
        ratio_change = change((self._size[0] / self._size[1]) / (w / h))
        penalty = np.exp(-(ratio_change * scale_change - 1) * cfg.penalty_k)
        pscore = penalty * score * (1 - cfg.window_influence) + self._window * cfg.window_influence
        best = int(np.argmax(pscore))
        lr = penalty[best] * score[best] * cfg.lr
        frame_h, frame_w = frame.shape[:2]
        new_cx = min(max(self._center[0] + cx[best] / scale_z, 0.0), frame_w)
        new_cy = min(max(self._center[1] + cy[best] / scale_z, 0.0), frame_h)
        new_w = max(10.0, min(self._size[0] * (1 - lr) + w[best] / scale_z * lr, frame_w))
        new_h = max(10.0, min(self._size[1] * (1 - lr) + h[best] / scale_z * lr, frame_h))
        self._center, self._size = np.array([new_cx, new_cy]), np.array([new_w, new_h])
        self.score = float(score[best])
        return (float(new_cx - new_w / 2), float(new_cy - new_h / 2), float(new_w), float(new_h))
