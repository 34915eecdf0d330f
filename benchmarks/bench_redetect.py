"""Global re-detection on generated night flights: AUC, frames to recovery, false recoveries, live rate.

    .venv/bin/python benchmarks/bench_redetect.py [--seeds 910000:910008] [--frames 200] [--fps 10] \
        [--windows 0 2] [--intervals 1 4] [--crops 0 1] [--score-threshold 0.3] [--size-calibration 1] \
        [--lost-frames 5] [--ablate-language] [--no-out-of-view] [--threads N]

Each flight (640x360, vehicle, 3 look-alikes, the canopy, and with ``--no-out-of-view`` absent a look-away
of 20 frames: ground truth NaN while the target is out of view) is tracked from its first box with the
flight's prompt, once per ``--windows`` budget (0 = re-detection off), each budget above 0 once per
``--intervals`` value (``redetect_interval``: after a full sweep, windows only on every N-th lost frame) and
once per ``--crops`` value (``redetect_crops``: a lost frame's crop budget).
``--ablate-language`` adds each budget without the flight's prompt (the generic prompt instead: no
description). Reported per configuration, over all flights:

* AUC (MMOT conventions, out-of-view frames excluded) and its mean change against budget 0, with the standard
  error of the per-flight changes;
* frames to recovery: per reappearance (the first visible frame after the target was out of view, or
  after the canopy hid it, visibility < 0.05 -> >= 0.5), the frames until the state is ``tracking`` with IoU
  > 0.3; median per kind of event, a never-recovered event counts as infinite;
* false recoveries: the state turning to ``tracking`` on a box with IoU <= 0.1 with the target (or while
  it is out of view), and how many of them sit on a look-alike (IoU > 0.3 with one);
* candidates: re-detection proposals on the target / on a look-alike / elsewhere (the prompt ablation);
* ``Tracker.update`` mean ms on frames in the ``tracking`` and ``redetecting`` states (the live rate).

Test seeds only (910000+); training used 1000-1039 and 2000-2079, validation 900200-900205.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
from dataclasses import dataclass, field

from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as the commands do
import numpy as np  # noqa: E402

from mambatrack_ros.evaluation.metrics import iou, ope_scores  # noqa: E402
from mambatrack_ros.model.checkpoint import load_checkpoint  # noqa: E402
from mambatrack_ros.synthetic.night_flight import NightFlightConfig, NightFlightScene  # noqa: E402
from mambatrack_ros.tracking import Tracker, TrackerConfig, TrackState  # noqa: E402

RECOVERED_IOU, FALSE_IOU, DISTRACTOR_IOU = 0.3, 0.1, 0.3


@dataclass
class Tally:
    """One configuration over all flights."""

    aucs: list[float] = field(default_factory=list)
    recovery: dict[str, list[float]] = field(default_factory=lambda: {"out of view": [], "canopy": []})
    false_recoveries: int = 0
    false_on_distractor: int = 0
    candidates: dict[str, int] = field(default_factory=lambda: {"target": 0, "look-alike": 0, "elsewhere": 0})
    ms: dict[str, list[float]] = field(default_factory=lambda: {"tracking": [], "redetecting": []})


def overlaps(box, boxes: np.ndarray) -> np.ndarray:
    """IoU of one box with each row of ``boxes`` (NaN rows give 0)."""
    rows = np.nan_to_num(np.asarray(boxes, float).reshape(-1, 4))
    return iou(np.repeat(np.asarray(box, float)[None], len(rows), 0), rows)


def reappearances(gt: np.ndarray, visibility: np.ndarray) -> list[tuple[int, str]]:
    """(first visible frame, why it was gone) after the target was out of view or hidden by the canopy."""
    events, gone = [], ""
    for i in range(1, len(gt)):
        if np.isnan(gt[i, 0]):
            gone = "out of view"
        elif visibility[i] < 0.05:
            gone = gone or "canopy"
        elif gone and visibility[i] >= 0.5:
            events.append((i, gone))
            gone = ""
    return events


def track_flight(tracker: Tracker, scene: NightFlightScene, frames: list[np.ndarray], prompt: str,
                 tally: Tally) -> None:
    gt, distractors = scene.boxes, scene.distractor_boxes()
    tracker.reset()
    tracker.initialize(frames[0], tuple(gt[0]), prompt=prompt)
    boxes, states, previous, candidate = [tuple(gt[0])], [TrackState.TRACKING], TrackState.TRACKING, None
    for i in range(1, len(frames)):
        result = tracker.update(frames[i])
        boxes.append(result.box)
        states.append(result.state)
        if str(result.state) in tally.ms:
            tally.ms[str(result.state)].append(result.timings_ms["total"])
        on_target = not np.isnan(gt[i, 0]) and overlaps(result.box, gt[i])[0] > FALSE_IOU
        if previous is not TrackState.TRACKING and result.state is TrackState.TRACKING and not on_target:
            tally.false_recoveries += 1
            tally.false_on_distractor += bool((overlaps(result.box, distractors[:, i]) > DISTRACTOR_IOU).any())
        if result.candidate is not None and candidate is None:
            if not np.isnan(gt[i, 0]) and overlaps(result.candidate, gt[i])[0] > RECOVERED_IOU:
                tally.candidates["target"] += 1
            elif (overlaps(result.candidate, distractors[:, i]) > DISTRACTOR_IOU).any():
                tally.candidates["look-alike"] += 1
            else:
                tally.candidates["elsewhere"] += 1
        previous, candidate = result.state, result.candidate
    pred = np.array(boxes)
    tally.aucs.append(ope_scores(pred, gt).auc)
    hits = np.array([s is TrackState.TRACKING for s in states]) & (np.nan_to_num(iou(pred, np.nan_to_num(gt)))
                                                                  > RECOVERED_IOU)
    for start, why in reappearances(gt, scene.visibility):
        later = np.flatnonzero(hits[start:])
        tally.recovery[why].append(float(later[0]) if later.size else float("inf"))


def row(label: str, tally: Tally, baseline: Tally | None) -> str:
    auc = statistics.fmean(tally.aucs)
    delta = "" if baseline is None else paired_change(tally.aucs, baseline.aucs)
    rec = [*tally.recovery["out of view"], *tally.recovery["canopy"]]
    recovered = sum(np.isfinite(rec))
    median = " / ".join(f"{statistics.median(v):g}" if v else "-" for v in tally.recovery.values())
    ms = {k: (f"{statistics.fmean(v):.0f}" if v else "-") for k, v in tally.ms.items()}
    c = tally.candidates
    return (f"| {label} | {auc:.3f} | {delta} | {recovered}/{len(rec)} | {median} | "
            f"{tally.false_recoveries} ({tally.false_on_distractor}) | {c['target']} / {c['look-alike']} / "
            f"{c['elsewhere']} | {ms['tracking']} | {ms['redetecting']} |")


def paired_change(aucs: list[float], baseline: list[float]) -> str:
    """Mean per-flight change with its standard error: one flight can swing a set's mean by 0.3 either way, so
    a change means little without its noise (docs/redetection.md).
    """
    gains = [a - b for a, b in zip(aucs, baseline)]
    if len(gains) < 2:
        return f"{statistics.fmean(gains):+.3f} (one flight: no error)"
    return f"{statistics.fmean(gains):+.3f} ± {statistics.stdev(gains) / len(gains) ** 0.5:.3f}"


def label(windows: int, interval: int, crops: int, suffix: str) -> str:
    if not windows:
        return "off" + suffix
    return (f"redetect {windows}" + ("" if interval == 1 else f" every {interval}")
            + ("" if not crops else f", {crops} crops") + suffix)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="910000:910008", help="FIRST:END (end excluded)")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--windows", type=int, nargs="+", default=[0, 2], help="redetect_windows budgets")
    parser.add_argument("--intervals", type=int, nargs="+", default=[TrackerConfig.redetect_interval],
                        help="redetect_interval values, each with every budget above 0")
    parser.add_argument("--crops", type=int, nargs="+", default=[TrackerConfig.redetect_crops],
                        help="redetect_crops values (a lost frame's crop budget, 0: none), each with every budget "
                             "above 0")
    parser.add_argument("--threshold", type=float, default=TrackerConfig.redetect_threshold)
    parser.add_argument("--score-threshold", type=float, default=TrackerConfig.score_threshold,
                        help="score_threshold of every configuration: below it a frame counts as a miss")
    parser.add_argument("--score-relative", type=float, default=TrackerConfig.score_relative,
                        help="score_relative of every configuration: also a miss under this share of the track's "
                             "own confident score (0: off)")
    parser.add_argument("--lost-frames", type=int, default=TrackerConfig.lost_frames,
                        help="lost_frames of every configuration: consecutive misses that declare a loss")
    parser.add_argument("--size-calibration", type=float, default=TrackerConfig.size_calibration,
                        help="size_calibration of every configuration: the reported box scaled by the first "
                             "frame's size error to this power (0: off, the reports before 2026-12-22)")
    parser.add_argument("--confirm", type=int, default=TrackerConfig.redetect_confirm_frames)
    parser.add_argument("--ablate-language", action="store_true", help="also each budget with the generic prompt")
    parser.add_argument("--no-out-of-view", action="store_true", help="flights without the look-away")
    parser.add_argument("--checkpoint", default="tiny")
    add_threads_argument(parser)
    args = parser.parse_args()
    threads = apply_threads(args.threads)
    first, _, end = args.seeds.partition(":")
    seeds = range(int(first), int(end) if end else int(first) + 1)
    flight = NightFlightConfig(num_frames=args.frames, fps=args.fps, target="vehicle", num_distractors=3,
                               out_of_view=not args.no_out_of_view)
    budgets = [(n, k, c) for n in args.windows for k in (args.intervals if n else [1])
               for c in (args.crops if n else [0])]
    configs = [(label(*budget, ""), *budget, True) for budget in budgets]
    if args.ablate_language:
        configs += [(label(*budget, ", no prompt"), *budget, False) for budget in budgets]
    model = load_checkpoint(args.checkpoint)
    trackers = {name: Tracker(TrackerConfig(checkpoint=args.checkpoint, device="cpu", redetect_windows=n,
                                            redetect_interval=k, redetect_crops=c, redetect_threshold=args.threshold,
                                            redetect_confirm_frames=args.confirm,
                                            score_threshold=args.score_threshold,
                                            score_relative=args.score_relative, lost_frames=args.lost_frames,
                                            size_calibration=args.size_calibration), model=model)
                for name, n, k, c, _ in configs}
    tallies = {name: Tally() for name, *_ in configs}
    for seed in seeds:
        scene = NightFlightScene(flight, seed)
        frames = [scene.render(i) for i in range(len(scene))]
        for name, *_, language in configs:
            track_flight(trackers[name], scene, frames, scene.prompt if language else "", tallies[name])
        print(f"{scene.name}: " + ", ".join(f"{k} {t.aucs[-1]:.3f}" for k, t in tallies.items()),
              file=sys.stderr, flush=True)
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    print(f"{len(seeds)} flights ({args.seeds}, {args.frames} frames at {args.fps:g} fps, out of view: "
          f"{not args.no_out_of_view}), threshold {args.threshold}, confirm {args.confirm}, score threshold "
          f"{args.score_threshold}, score relative {args.score_relative}, lost frames {args.lost_frames}, "
          f"size calibration {args.size_calibration}, {threads} threads, "
          f"load average {load}\n")
    print("| configuration | AUC | vs off (± s.e.) | recovered | median frames to recovery (out of view / canopy) | "
          "false recoveries (on a look-alike) | candidates target / look-alike / elsewhere | ms tracking | "
          "ms redetecting |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, n, *_, language in configs:  # each against re-detection off with the same prompt use
        baseline = tallies.get("off" if language else "off, no prompt")
        print(row(name, tallies[name], None if n == 0 else baseline))
    return 0


if __name__ == "__main__":
    sys.exit(main())
