"""Generated night flights rendered once to disk and memory-mapped, so training pays a crop, not a render.

Rendering a 640x360 frame costs ~30 ms; reading one from a memory-mapped `.npy` costs well under 1 ms. A
folder holds `<seed>.npy` (frames, [N, H, W, 3] uint8 RGB) and `<seed>.json` (boxes, visibility, prompt).
"""
from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mambatrack_ros.synthetic.night_flight import NightFlightConfig, generate_sequence
from mambatrack_ros.training.sources import Clip

log = logging.getLogger(__name__)

MIN_VISIBILITY = 0.5  # frames where the canopy hides more of the target are never a template or search


def _settings(config: NightFlightConfig) -> dict[str, Any]:
    """What a flight depends on besides its seed, as JSON gives it back (tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _check_rendered(meta_path: Path, settings: dict[str, Any]) -> None:
    """A cached flight of other settings must not stand in for the one asked for. Flights cached before the
    settings were recorded are checked on what they show: their frame count.
    """
    meta = json.loads(meta_path.read_text())
    recorded = meta.get("settings", {"num_frames": len(meta["boxes"])})
    differ = [f"{k} {v!r} (asked {settings.get(k)!r})" for k, v in recorded.items() if v != settings.get(k)]
    if differ:
        raise ValueError(f"{meta_path}: was rendered with {', '.join(differ)}; render into another folder, or "
                         "delete the cache first")


def render_cache(folder: str | Path, seeds: list[int], config: NightFlightConfig | None = None) -> Path:
    """Render the flights of `seeds` that the folder does not hold yet; those it holds must have `config`'s
    settings (checked before anything is rendered).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    settings = _settings(config or NightFlightConfig())
    for seed in seeds:
        if (folder / f"{seed}.json").is_file():
            _check_rendered(folder / f"{seed}.json", settings)
    for seed in seeds:
        meta = folder / f"{seed}.json"
        if meta.is_file():
            continue
        seq = generate_sequence(config, seed)
        np.save(folder / f"{seed}.npy", seq.frames)
        meta.write_text(json.dumps({"name": seq.name, "boxes": seq.boxes.tolist(),
                                    "visibility": seq.visibility.tolist(), "prompt": seq.prompt,
                                    "attributes": list(seq.attributes), "seed": seed, "settings": settings}))
        log.info("rendered %s (%d frames)", seq.name, len(seq))
    return folder


def load_cache(folder: str | Path, hide_occluded: bool = True) -> list[Clip]:
    """The cached flights as clips. For training (`hide_occluded`), boxes of mostly hidden frames are
    zeroed so they are never sampled; for scoring, the true boxes stay (as in the demo bag's ground truth).
    """
    folder = Path(folder)
    clips = []
    for meta_path in sorted(folder.glob("*.json"), key=lambda p: int(p.stem)):
        meta = json.loads(meta_path.read_text())
        frames = np.load(folder / f"{meta_path.stem}.npy", mmap_mode="r")
        boxes = np.asarray(meta["boxes"], dtype=np.float64)
        if hide_occluded:
            boxes[np.asarray(meta["visibility"]) < MIN_VISIBILITY] = 0.0
        clips.append(Clip(meta["name"], frames, boxes, meta["prompt"], daylight=False))
    if not clips:
        raise FileNotFoundError(f"{folder}: no cached synthetic flights (<seed>.json + <seed>.npy)")
    return clips


def export_sequences(folder: str | Path, out: str | Path) -> list[Path]:
    """Cached flights as OTB-layout sequence folders (`img/%04d.png`, `groundtruth_rect.txt` with the true
    boxes, `language.txt`), so `mambatrack-eval` scores them like any benchmark. PNG keeps the noise exact.
    """
    out = Path(out)
    written = []
    for clip in load_cache(folder, hide_occluded=False):
        seq = out / clip.name
        (seq / "img").mkdir(parents=True, exist_ok=True)
        for i in range(len(clip.frames)):
            cv2.imwrite(str(seq / "img" / f"{i + 1:04d}.png"), cv2.cvtColor(clip.frame(i), cv2.COLOR_RGB2BGR))
        np.savetxt(seq / "groundtruth_rect.txt", clip.boxes, fmt="%.2f", delimiter=",")
        (seq / "language.txt").write_text(clip.prompt + "\n")
        written.append(seq)
    return written
