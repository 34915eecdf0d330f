"""Score result folders and write the report: Markdown tables, JSON, success / precision plots.

Per-attribute scores come in two conventions, both labelled in the report:

* **selected** (usual protocol): curves averaged over the sequences that have the attribute;
* **MMOT**: the MMOT toolkit averages over *all* sequences with zero rows for the others, which scales
  each attribute score by (#with attribute / #sequences). Use it only to compare with numbers from that
  toolkit (MambaTrack's paper).
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mambatrack_ros.datasets.sequences import Sequence, attribute_scheme, read_boxes
from mambatrack_ros.evaluation.metrics import (
    NORM_PRECISION_THRESHOLDS,
    PRECISION_THRESHOLDS,
    SUCCESS_THRESHOLDS,
    InvalidGT,
    OPEScores,
    aggregate,
    ope_scores,
)
from mambatrack_ros.evaluation.plots import Curve, plot_curves

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackerEvaluation:
    tracker: str
    per_sequence: dict[str, OPEScores]
    overall: OPEScores
    attributes: dict[str, OPEScores] = field(default_factory=dict)
    attributes_mmot: dict[str, OPEScores] = field(default_factory=dict)
    fps: float = float("nan")


def attribute_names(sequences: list[Sequence]) -> list[str]:
    """Attributes present in the dataset, in the dataset's column order when known."""
    seen: list[str] = []
    for seq in sequences:
        seen.extend(a for a in seq.attributes if a not in seen)
    scheme = attribute_scheme(sequences[0].dataset) if sequences else None
    if scheme is not None:
        return [a for a in scheme if a in seen] + [a for a in seen if a not in scheme]
    return seen


def attribute_scores(per_sequence: dict[str, OPEScores], sequences: list[Sequence]
                     ) -> tuple[dict[str, OPEScores], dict[str, OPEScores]]:
    """(selected, MMOT) scores per attribute, over the sequences that carry it."""
    selected, mmot = {}, {}
    for att in attribute_names(sequences):
        chosen = [per_sequence[s.name] for s in sequences if s.attributes.get(att) and s.name in per_sequence]
        if chosen:
            selected[att] = aggregate(chosen)
            mmot[att] = aggregate(chosen, total=len(per_sequence))
    return selected, mmot


def _mean_fps(folder: Path, sequences: list[Sequence]) -> float:
    """MMOT's speed: per sequence mean(1 / t) over frames with t > 0, then the mean over sequences."""
    speeds = []
    for seq in sequences:
        path = folder / "times" / f"{seq.name}_time.txt"
        if path.is_file():
            times = np.loadtxt(path, ndmin=1)
            times = times[times > 0]
            if len(times):
                speeds.append(float(np.mean(1.0 / times)))
    return float(np.mean(speeds)) if speeds else float("nan")


def evaluate_folder(tracker: str, folder: Path | str, sequences: list[Sequence], max_frames: int | None = None,
                    invalid_gt: InvalidGT = "exclude") -> TrackerEvaluation:
    """Score ``folder/<seq>.txt`` for every sequence; a missing or short file is an error naming it."""
    folder = Path(folder)
    per_seq: dict[str, OPEScores] = {}
    missing = []
    for seq in sequences:
        if not seq.has_full_gt:
            log.warning("%s: only the first ground-truth box is known; not scored", seq.name)
            continue
        path = folder / f"{seq.name}.txt"
        if not path.is_file():
            missing.append(path.name)
            continue
        n = len(seq) if max_frames is None else min(len(seq), max_frames)
        boxes = read_boxes(path)
        if len(boxes) < n or (max_frames is None and len(boxes) != n):
            raise ValueError(f"{path}: {len(boxes)} boxes but the sequence has {n} frames")
        per_seq[seq.name] = ope_scores(boxes[:n], seq.gt[:n], invalid_gt=invalid_gt)
    if missing:
        raise FileNotFoundError(f"{folder}: no results for {len(missing)} sequence(s): {', '.join(missing[:5])}"
                                + (" ..." if len(missing) > 5 else ""))
    if not per_seq:
        raise ValueError(f"{folder}: no sequence with full ground truth to score")
    scored = [s for s in sequences if s.name in per_seq]
    selected, mmot = attribute_scores(per_seq, scored)
    return TrackerEvaluation(tracker, per_seq, aggregate(per_seq.values()), selected, mmot,
                             _mean_fps(folder, scored))


def pool_runs(runs: dict[str, list[TrackerEvaluation]]) -> list[TrackerEvaluation]:
    """One evaluation per tracker over several runs of the same sequences, such as the darkened protocol under
    several seeds: each sequence of each run counts once, so the overall is the mean over the runs, and one
    darkening's luck on a small set weighs 1 / len(runs). Keys label the runs in the per-sequence names
    (``seq (seed 1)``); attribute tables are left out.
    """
    labelled = [(label, e) for label, evaluations in runs.items() for e in evaluations]
    pooled = []
    for name in dict.fromkeys(e.tracker for _, e in labelled):
        per_seq = {f"{seq} ({label})": scores for label, e in labelled if e.tracker == name
                   for seq, scores in e.per_sequence.items()}
        fps = [e.fps for _, e in labelled if e.tracker == name and np.isfinite(e.fps)]
        pooled.append(TrackerEvaluation(name, per_seq, aggregate(per_seq.values()),
                                        fps=float(np.mean(fps)) if fps else float("nan")))
    return pooled


def _fmt(v: float) -> str:
    return "—" if not np.isfinite(v) else f"{v:.3f}"


def _row(name: str, s: OPEScores, fps: float) -> str:
    cells = [name, _fmt(s.auc), _fmt(s.precision), _fmt(s.norm_precision), _fmt(s.norm_precision_at_020),
             _fmt(s.success_50), "—" if not np.isfinite(fps) else f"{fps:.1f}"]
    return "| " + " | ".join(cells) + " |"


_HEADER = ("| Tracker | AUC | P@20px | NP (MMOT, mean 0–0.5) | NP@0.20 (pysot) | SR@0.5 | FPS |",
           "|---|---|---|---|---|---|---|")


def markdown_report(title: str, evaluations: list[TrackerEvaluation], per_sequence: bool = True) -> str:
    """The whole report as Markdown: overall table, per-attribute tables (both conventions), per sequence."""
    ranked = sorted(evaluations, key=lambda e: e.overall.auc, reverse=True)
    n_seq = ranked[0].overall.num_sequences if ranked else 0
    n_fr = ranked[0].overall.num_frames if ranked else 0
    lines = [f"## {title}", "", f"{n_seq} sequences, {n_fr} scored frames. OPE, first frame set to the ground "
             "truth; AUC = mean success over IoU thresholds 0, 0.05, …, 1 (strict >); P = centre error ≤ 20 px; "
             "NP in both published conventions.", "",
             *_HEADER]
    lines += [_row(e.tracker, e.overall, e.fps) for e in ranked]
    atts = [a for a in (ranked[0].attributes if ranked else {})]
    if atts:
        for label, key, note in (
                ("AUC per attribute (over the sequences with the attribute)", "attributes", ""),
                ("AUC per attribute, MMOT convention (zero rows for the other sequences)", "attributes_mmot",
                 "Only for comparison with MMOT-toolkit numbers: scaled by #with / #all.")):
            counts = [ranked[0].attributes[a].num_sequences for a in atts]
            lines += ["", f"### {label}", ""] + ([note, ""] if note else [])
            lines.append("| Tracker | " + " | ".join(f"{a.replace('_', ' ')} ({c})" for a, c in zip(atts, counts))
                         + " |")
            lines.append("|---" * (len(atts) + 1) + "|")
            for e in ranked:
                table = getattr(e, key)
                lines.append(f"| {e.tracker} | " + " | ".join(_fmt(table[a].auc) for a in atts) + " |")
            lines += ["", f"### P@20px per attribute ({'MMOT convention' if key.endswith('mmot') else 'selected'})",
                      "", "| Tracker | " + " | ".join(a.replace("_", " ") for a in atts) + " |",
                      "|---" * (len(atts) + 1) + "|"]
            for e in ranked:
                table = getattr(e, key)
                lines.append(f"| {e.tracker} | " + " | ".join(_fmt(table[a].precision) for a in atts) + " |")
    if per_sequence and ranked:
        lines += ["", "### Per sequence (AUC / P@20px)", "",
                  "| Sequence | " + " | ".join(e.tracker for e in ranked) + " |",
                  "|---" * (len(ranked) + 1) + "|"]
        for name in ranked[0].per_sequence:
            lines.append(f"| {name} | " + " | ".join(
                f"{_fmt(e.per_sequence[name].auc)} / {_fmt(e.per_sequence[name].precision)}" for e in ranked) + " |")
    return "\n".join(lines) + "\n"


def _plot_set(out: Path, stem: str, title: str, scores: dict[str, OPEScores]) -> list[Path]:
    succ = [Curve(n, s.auc, s.success) for n, s in scores.items()]
    prec = [Curve(n, s.precision, s.precision_curve) for n, s in scores.items()]
    norm = [Curve(n, s.norm_precision, s.norm_precision_curve) for n, s in scores.items()]
    return [
        plot_curves(out / f"{stem}success.png", f"Success plots of OPE - {title}", "Overlap threshold",
                    "Success rate", SUCCESS_THRESHOLDS, succ, np.linspace(0, 1, 11), legend_top=True),
        plot_curves(out / f"{stem}precision.png", f"Precision plots of OPE - {title}",
                    "Location error threshold (px)", "Precision", PRECISION_THRESHOLDS, prec,
                    np.arange(0, 51, 5), legend_top=False),
        plot_curves(out / f"{stem}norm_precision.png", f"Normalized precision plots of OPE - {title}",
                    "Normalized location error threshold", "Normalized precision", NORM_PRECISION_THRESHOLDS,
                    norm, np.linspace(0, 0.5, 11), legend_top=False),
    ]


def write_report(out_dir: Path | str, title: str, evaluations: list[TrackerEvaluation]) -> list[Path]:
    """``report.md``, ``scores.json``, overall plots and ``attributes/<name>_*.png`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "report.md", out / "scores.json"]
    written[0].write_text(markdown_report(title, evaluations))
    written[1].write_text(json.dumps({e.tracker: {
        "overall": e.overall.to_dict(), "fps": None if not np.isfinite(e.fps) else e.fps,
        "per_sequence": {k: v.to_dict(curves=False) for k, v in e.per_sequence.items()},
        "attributes": {k: v.to_dict() for k, v in e.attributes.items()},
        "attributes_mmot": {k: v.to_dict(curves=False) for k, v in e.attributes_mmot.items()},
    } for e in evaluations}, indent=1))
    written += _plot_set(out, "", title, {e.tracker: e.overall for e in evaluations})
    atts = list(evaluations[0].attributes) if evaluations else []
    for att in atts:
        scores = {e.tracker: e.attributes[att] for e in evaluations if att in e.attributes}
        written += _plot_set(out / "attributes", f"{att}_", f"{title} - {att.replace('_', ' ')}", scores)
    return written
