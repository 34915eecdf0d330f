"""Tracking benchmark layouts on disk, detected from the folder, as one ``Sequence`` type.

Supported layouts (``load_dataset`` tries them in this order):

* **dark** — UAVDark135, UAVDark70, DarkTrack2021, NAT2021, NAT2021-L:
  ``<root>/data_seq/<seq>/*.jpg`` with ``<root>/anno/<seq>.txt``; optional per-sequence attribute rows in
  ``anno/att/<seq>.txt`` or ``att/<seq>.txt``. ``<root>`` may also hold exactly one folder that has them
  (``NAT2021/data_seq``), and ``data_seq/<group>/<seq>`` with ``anno/<group>/<seq>.txt`` is accepted.
* **mmot** — the multimodal release with prompts: ``<root>/<seq>/imgs/*.jpg``, ``groundtruth_rect.txt``,
  ``attributes.txt`` (one comma-separated 0/1 row), ``language.txt``.
* **otb** — OTB / UAV123 / DTB70 per-sequence folders: ``<root>/<seq>/img/*.jpg`` and
  ``groundtruth_rect.txt`` (comma, tab or space separated, CRLF tolerated, fractional values allowed).
* **got10k** — one split folder: ``<split>/<seq>/*.jpg``, ``groundtruth.txt`` (one row on the test split),
  ``absence.label`` (absent frames become NaN rows, which the metrics drop as got10k does), ``list.txt``.
* **lasot** — ``<root>/<class>/<class>-<n>/img/*.jpg``, ``groundtruth.txt``, ``nlp.txt`` (the language);
  ``testing_set.txt`` at the root, when present, restricts to the test sequences.

The attribute column order depends on the dataset (``ATTRIBUTE_SCHEMES``), chosen from the root folder's name.
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")

# Column order of the attribute rows (MMOT toolkit ``att_dict``; it spells "Illumilation").
DARK_ATTRIBUTES = ("Viewpoint_change", "Fast_motion", "Low_resolution", "Occlusion", "Illumination_variation")
NAT_ATTRIBUTES = ("Aspect_ratio_change", "Background_clutter", "Camera_motion", "Fast_motion", "Full_occlusion",
                  "Illumination_variation", "Low_ambient_intensity", "Out_of_view", "Partial_occlusion",
                  "Scale_variation", "Similar_object", "Viewpoint_change")
ATTRIBUTE_SCHEMES: dict[str, tuple[str, ...]] = {
    "uavdark135": DARK_ATTRIBUTES, "uavdark70": DARK_ATTRIBUTES, "darktrack2021": DARK_ATTRIBUTES,
    "nat2021": NAT_ATTRIBUTES, "nat2021l": NAT_ATTRIBUTES,
}


class LayoutError(ValueError):
    """A folder matches no supported layout, or a file in it is malformed."""


@dataclass(frozen=True, eq=False)
class Sequence:
    """One tracking sequence: frame paths, ``gt`` [N, 4] x,y,w,h (NaN rows = target absent), metadata.

    ``gt`` may have a single row (GOT-10k test split: only the initial box is published).
    """

    name: str
    frames: tuple[Path, ...]
    gt: np.ndarray
    language: str = ""
    attributes: Mapping[str, bool] = field(default_factory=dict)
    dataset: str = ""

    def __post_init__(self) -> None:
        if not self.frames:
            raise LayoutError(f"sequence {self.name!r}: no frames")
        if self.gt.ndim != 2 or self.gt.shape[1] != 4 or len(self.gt) == 0:
            raise LayoutError(f"sequence {self.name!r}: gt must be [N, 4], got shape {self.gt.shape}")
        if len(self.gt) not in (1, len(self.frames)):
            raise LayoutError(f"sequence {self.name!r}: {len(self.frames)} frames but {len(self.gt)} "
                              "ground-truth rows (expected one per frame, or only the first)")

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def init_box(self) -> tuple[float, float, float, float]:
        """The first-frame box every OPE run starts from."""
        x, y, w, h = (float(v) for v in self.gt[0])
        return (x, y, w, h)

    @property
    def has_full_gt(self) -> bool:
        """Whether every frame has ground truth (so the sequence can be scored locally)."""
        return len(self.gt) == len(self.frames)

    def read_frame(self, index: int) -> np.ndarray:
        """Frame ``index`` as RGB uint8."""
        path = self.frames[index]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OSError(f"sequence {self.name!r}: cannot read frame {index} at {path}")
        return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def dataset_key(name: str) -> str:
    """Normalised dataset name (``NAT2021-L`` -> ``nat2021l``) used to pick the attribute scheme."""
    return re.sub(r"[^a-z0-9]", "", name.lower())


def attribute_scheme(dataset: str) -> tuple[str, ...] | None:
    key = dataset_key(dataset)
    if key in ATTRIBUTE_SCHEMES:
        return ATTRIBUTE_SCHEMES[key]
    # "UAVDark135_test", "NAT2021-test": match on the known prefix, longest first.
    for known in sorted(ATTRIBUTE_SCHEMES, key=len, reverse=True):
        if key.startswith(known):
            return ATTRIBUTE_SCHEMES[known]
    return None


def read_boxes(path: Path) -> np.ndarray:
    """x,y,w,h rows separated by commas, tabs or spaces; CRLF and blank lines tolerated; 'nan' allowed."""
    rows = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\t ;]+", line) if p]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise LayoutError(f"{path}:{lineno}: expected 4 numbers x,y,w,h, got {line!r}") from None
        if len(values) != 4:
            raise LayoutError(f"{path}:{lineno}: expected 4 numbers x,y,w,h, got {len(values)}: {line!r}")
        rows.append(values)
    if not rows:
        raise LayoutError(f"{path}: no boxes")
    return np.asarray(rows, dtype=float)


def read_attributes(path: Path, dataset: str) -> dict[str, bool]:
    """One 0/1 row (comma or space separated) named by the dataset's scheme (``att_<i>`` if unknown)."""
    text = Path(path).read_text().split("\n")[0]
    try:
        flags = [bool(int(float(v))) for v in re.split(r"[,\t ]+", text.strip()) if v]
    except ValueError:
        raise LayoutError(f"{path}: expected one row of 0/1 attribute flags, got {text.strip()!r}") from None
    names = attribute_scheme(dataset)
    if names is None or len(names) != len(flags):
        if names is not None:
            log.warning("%s: %d attribute flags but %s has %d attributes; naming them att_<i>",
                        path, len(flags), dataset, len(names))
        names = tuple(f"att_{i}" for i in range(len(flags)))
    return dict(zip(names, flags))


def _frames_in(folder: Path) -> tuple[Path, ...]:
    """The frames in numeric order (``2.jpg`` before ``10.jpg``, as ffmpeg's ``%d.jpg`` names them); hidden files
    (macOS's ``._0001.jpg``) are not frames.
    """
    return tuple(sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
                         and not p.name.startswith(".")), key=lambda p: _natural_key(p.name)))


def _natural_key(name: str) -> list[int | str]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _startable(seq: Sequence) -> Sequence:
    """``seq``, when its first ground-truth box can start a run (every OPE run starts from it)."""
    x, y, w, h = seq.gt[0]
    if not (np.isfinite(seq.gt[0]).all() and w > 0 and h > 0):
        raise LayoutError(f"sequence {seq.name!r}: the first ground-truth box {x:g},{y:g},{w:g},{h:g} is not a "
                          "start box (finite, width and height > 0)")
    return seq


def _attempt(load: Callable[[], Sequence], where: Path) -> Sequence | str:
    """One sequence of a dataset, or why it cannot be run: a bad sequence (OTB's David, whose ground truth starts
    at frame 300) must not stop the rest of the dataset from loading (`load_dataset` says what it skipped).
    """
    try:
        return _startable(load())
    except LayoutError as err:
        return f"{where}: {err}"


def _first_existing(folder: Path, names: tuple[str, ...]) -> Path | None:
    return next((folder / n for n in names if (folder / n).is_file()), None)


def _read_text(path: Path | None) -> str:
    return path.read_text(errors="replace").strip() if path is not None else ""


def ground_truth_file(folder: Path) -> Path | None:
    """A sequence folder's ground truth: ``groundtruth_rect.txt`` or ``groundtruth.txt``, else (OTB's multi-target
    folders) the first target's ``groundtruth_rect.1.txt``.
    """
    found = _first_existing(folder, ("groundtruth_rect.txt", "groundtruth.txt"))
    extra = sorted(folder.glob("groundtruth_rect.*.txt")) if found is None else []
    return found or (extra[0] if extra else None)


def frame_files(folder: Path) -> tuple[Path, ...]:
    """A sequence folder's frames, from ``img/``, ``imgs/`` or the folder itself; LayoutError when there are none."""
    img_dir = next((folder / d for d in ("img", "imgs") if (folder / d).is_dir()), folder)
    frames = _frames_in(img_dir)
    if not frames:
        raise LayoutError(f"{folder}: no {'/'.join(IMAGE_SUFFIXES)} frames in {img_dir}")
    return frames


def load_sequence(folder: Path | str, dataset: str = "") -> Sequence:
    """A self-contained sequence folder (OTB/UAV123, MMOT, GOT-10k or LaSOT style)."""
    folder = Path(folder)
    gt_path = ground_truth_file(folder)
    if gt_path is None:
        raise LayoutError(f"{folder}: expected groundtruth_rect.txt or groundtruth.txt in a sequence folder")
    frames = frame_files(folder)
    gt = read_boxes(gt_path)
    absence = folder / "absence.label"
    if absence.is_file() and len(gt) == len(frames):
        absent = np.loadtxt(absence, dtype=int, ndmin=1).astype(bool)
        if len(absent) == len(gt):
            gt[absent] = np.nan
    att_path = _first_existing(folder, ("attributes.txt",))
    return Sequence(
        name=folder.name, frames=frames, gt=gt,
        language=_read_text(_first_existing(folder, ("language.txt", "nlp.txt"))),
        attributes=read_attributes(att_path, dataset) if att_path else {},
        dataset=dataset,
    )


def _dark_root(root: Path) -> Path | None:
    if (root / "data_seq").is_dir() and (root / "anno").is_dir():
        return root
    inner = [d for d in root.iterdir() if d.is_dir() and (d / "data_seq").is_dir() and (d / "anno").is_dir()]
    return inner[0] if len(inner) == 1 else None


def _load_dark(root: Path, dataset: str) -> list[Sequence | str]:
    base = _dark_root(root) or root
    seqs: list[Sequence | str] = []
    for anno in sorted((base / "anno").rglob("*.txt")):
        rel = anno.relative_to(base / "anno")
        if "att" in rel.parts[:-1]:
            continue
        seq_dir = base / "data_seq" / rel.with_suffix("")
        if not seq_dir.is_dir():
            seqs.append(f"{anno}: no frame folder {seq_dir} for this annotation")
            continue
        att = next((p for p in (base / "anno" / "att" / rel, base / "att" / rel) if p.is_file()), None)
        seqs.append(_attempt(lambda: Sequence(
            name=rel.with_suffix("").name, frames=_frames_in(seq_dir), gt=read_boxes(anno),
            language=_read_text(_first_existing(seq_dir, ("language.txt",))),
            attributes=read_attributes(att, dataset) if att else {}, dataset=dataset), anno))
    return seqs


def _seq_dirs(root: Path) -> list[Path]:
    return sorted(d for d in root.iterdir() if d.is_dir()
                  and _first_existing(d, ("groundtruth_rect.txt", "groundtruth.txt")) is not None)


def _is_lasot(root: Path) -> bool:
    return any(_first_existing(s, ("groundtruth.txt",)) and (s / "img").is_dir()
               for c in root.iterdir() if c.is_dir() for s in c.iterdir() if s.is_dir())


def _load_lasot(root: Path, dataset: str) -> list[Sequence | str]:
    wanted: set[str] | None = None
    listing = root / "testing_set.txt"
    if listing.is_file():
        wanted = {line.strip() for line in listing.read_text().splitlines() if line.strip()}
    seqs: list[Sequence | str] = []
    for cls in sorted(d for d in root.iterdir() if d.is_dir()):
        for seq_dir in _seq_dirs(cls):
            if wanted is None or seq_dir.name in wanted:
                seqs.append(_attempt(lambda: load_sequence(seq_dir, dataset), seq_dir))
    return seqs


def _load_flat(root: Path, dataset: str) -> list[Sequence | str]:
    listing = root / "list.txt"  # GOT-10k: the split's order
    dirs = _seq_dirs(root)
    if listing.is_file():
        order = [line.strip() for line in listing.read_text().splitlines() if line.strip()]
        by_name = {d.name: d for d in dirs}
        dirs = [by_name[n] for n in order if n in by_name]
    return [_attempt(lambda: load_sequence(d, dataset), d) for d in dirs]


def detect_layout(root: Path | str) -> str:
    """``dark``, ``mmot``, ``otb``, ``got10k`` or ``lasot``; ``LayoutError`` says what was expected."""
    root = Path(root)
    if not root.is_dir():
        raise LayoutError(f"{root}: not a folder")
    if _dark_root(root) is not None:
        return "dark"
    flat = _seq_dirs(root)
    if flat:
        first = flat[0]
        if (first / "imgs").is_dir():
            return "mmot"
        if (first / "img").is_dir():
            return "otb"
        if (first / "groundtruth.txt").is_file() and _frames_in(first):
            return "got10k"
    if _is_lasot(root):
        return "lasot"
    raise LayoutError(
        f"{root}: unknown dataset layout. Expected one of: data_seq/<seq>/ + anno/<seq>.txt (UAVDark135, "
        "UAVDark70, DarkTrack2021, NAT2021, NAT2021-L); <seq>/imgs/ + groundtruth_rect.txt + language.txt + "
        "attributes.txt (MMOT); <seq>/img/ + groundtruth_rect.txt (OTB, UAV123); <seq>/*.jpg + "
        "groundtruth.txt (a GOT-10k split folder); <class>/<class>-<n>/img/ + groundtruth.txt (LaSOT)")


_LOADERS: dict[str, Callable[[Path, str], list[Sequence | str]]] = {
    "dark": _load_dark, "mmot": _load_flat, "otb": _load_flat, "got10k": _load_flat, "lasot": _load_lasot,
}


def load_dataset(root: Path | str, dataset: str | None = None) -> list[Sequence]:
    """Every sequence under ``root`` (or ``root`` itself when it is one sequence's folder).

    ``dataset`` (default: the folder's name) picks the attribute scheme.
    """
    root = Path(root)
    if _first_existing(root, ("groundtruth_rect.txt", "groundtruth.txt")) is not None:
        return [_startable(load_sequence(root, dataset or root.parent.name))]  # one sequence folder given
    layout = detect_layout(root)
    loaded = _LOADERS[layout](root, dataset or root.name)
    seqs = [s for s in loaded if isinstance(s, Sequence)]
    skipped = [s for s in loaded if isinstance(s, str)]
    for reason in skipped:
        log.warning("%s; skipped", reason)
    if skipped:  # a report over fewer sequences than the benchmark has must not pass unnoticed
        log.warning("%s: %d of %d sequences skipped (above); the results cover the other %d", root, len(skipped),
                    len(loaded), len(seqs))
    if not seqs:
        raise LayoutError(f"{root}: looks like the {layout} layout but holds no complete sequence")
    log.info("%s: %d sequences (%s layout)", root, len(seqs), layout)
    return seqs
