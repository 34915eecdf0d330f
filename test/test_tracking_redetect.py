"""Global re-detection: the window layout, the round-robin scan and its confirmation, and the Tracker using them.

The tracker tests run a stand-in network with a known answer (``ColourSpotNet``: a cell scores how much of
the prompt's colour the crop holds there), so they can say where the target must be found; the shipped
weights are tested on generated flights in test_default_weights.py.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.tracking.redetect import OVERLAP, RedetectScan, limit_scale, window_centres
from mambatrack_ros.tracking.tracker import Tracker, TrackerConfig, TrackState

H, W = 360, 640
SIDE = 24
COLOURS = {"red": (255, 0, 0), "green": (0, 255, 0), "blue": (0, 0, 255)}


@pytest.mark.parametrize("height,width,side", [(360, 640, 144.0), (720, 1280, 100.0), (100, 700, 150.0),
                                               (50, 60, 200.0)])
def test_windows_tile_the_whole_frame_with_overlap(height, width, side):
    centres = window_centres(height, width, side)
    step = side * (1 - OVERLAP)
    for axis, extent in ((0, width), (1, height)):
        values = np.unique(centres[:, axis])
        if extent <= side:
            assert values.tolist() == [extent / 2]
            continue
        assert values[0] == pytest.approx(side / 2) and values[-1] == pytest.approx(extent - side / 2)
        assert np.diff(values).max() <= step + 1e-9, "neighbours overlap by OVERLAP: a target lies whole in one"
    ys, xs = np.mgrid[0:height:7, 0:width:7]  # every pixel lies inside a window
    points = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    assert np.abs(points[:, None, :] - centres[None]).max(axis=2).min(axis=1).max() <= side / 2 + 1e-6


def test_scan_goes_round_robin_nearest_first_and_covers_the_frame():
    box = (40.0, 300.0, 24.0, 24.0)  # bottom left
    scan = RedetectScan(H, W, box, 6.0, 3)
    assert scan.side == pytest.approx(144.0) and len(scan) == len(window_centres(H, W, 144.0))
    frames = math.ceil(len(scan) / 3)
    seen, coverage = [], [scan.coverage]
    for _ in range(frames):
        sources = scan.next_sources()
        assert len(sources) <= 3 and all(s[2:] == (24.0, 24.0) for s in sources)
        seen += [(s[0] + 12.0, s[1] + 12.0) for s in sources]
        assert scan.search(sources) == tuple(scan.window(s) for s in sources)
        coverage.append(scan.coverage)
    assert coverage[0] == 0.0 and coverage[-1] == 1.0 and np.all(np.diff(coverage) >= 0)
    seen += [(s[0] + 12.0, s[1] + 12.0) for s in scan.next_sources()]
    order = [tuple(scan.centres[k % len(scan)]) for k in range(len(seen))]
    assert seen == order and sorted(seen[:len(scan)]) == sorted(map(tuple, scan.centres.tolist())), \
        "round-robin: each window once per sweep, then the sweep starts over"
    distances = [math.hypot(x - 52.0, y - 312.0) for x, y in seen[:len(scan)]]
    assert distances == sorted(distances), "nearest to the loss first"
    again = scan.next_sources()
    x, y, side, _ = scan.window(again[0])
    assert side == scan.side and (x + side / 2, y + side / 2) == (again[0][0] + 12.0, again[0][1] + 12.0)


def test_after_a_full_sweep_windows_come_every_interval_frames():
    scan = RedetectScan(H, W, (40.0, 300.0, 24.0, 24.0), 6.0, 3, interval=4)
    sweep = math.ceil(len(scan) / 3)
    counts = [len(scan.next_sources()) for _ in range(sweep + 12)]
    assert counts[:sweep] == [3] * sweep, "the first sweep searches windows on every frame"
    assert counts[sweep:] == [0, 0, 0, 3] * 3
    assert scan.coverage == 0.0, "frames without windows search nothing new"
    every = RedetectScan(H, W, (40.0, 300.0, 24.0, 24.0), 6.0, 3)
    assert all(len(every.next_sources()) == 3 for _ in range(sweep + 12)), "interval 1: every frame"
    with pytest.raises(ValueError, match="interval"):
        RedetectScan(H, W, (0.0, 0.0, 10.0, 10.0), 6.0, 2, interval=0)


def test_a_long_loss_costs_one_crop_between_window_frames():
    """After the first sweep the lost search runs alone on interval - 1 frames out of interval."""
    net = ColourSpotNet()
    tracker = spot_tracker(net, redetect_windows=3, redetect_interval=3)
    lose(tracker)
    sweep = math.ceil(len(tracker._scan_for(frame_with())) / 3)
    del net.forwards[:]
    results = [tracker.update(frame_with()) for _ in range(sweep + 6)]
    assert net.forwards == [4] * sweep + [1, 1, 4] * 2
    assert all(r.state is TrackState.REDETECTING for r in results) and results[-1].coverage == 1.0
    assert [len(r.searched) for r in results[sweep:]] == [1, 1, 4] * 2, "the lost search alone, then windows"
    found = [tracker.update(frame_with(("red", 100.0, 80.0))) for _ in range(2)]
    assert found[-1].state is TrackState.TRACKING, "the lost search still finds it on a frame without windows"


@pytest.mark.parametrize("windows,crops,batches", [(2, 1, [1, 1]), (3, 2, [2, 2]), (2, 3, [3, 3]), (2, 0, [3, 3])])
def test_a_crop_budget_caps_every_lost_frame(windows, crops, batches):
    """Within a budget smaller than the lost search plus the windows, the lost search takes every other frame
    and windows the rest; the windows still sweep the whole frame, and the lost search still finds the target."""
    net = ColourSpotNet()
    tracker = spot_tracker(net, redetect_windows=windows, redetect_crops=crops)
    lose(tracker)
    scan = tracker._scan_for(frame_with())
    del net.forwards[:]
    results = [tracker.update(frame_with()) for _ in range(2 * len(scan))]
    assert net.forwards == batches * len(scan), "every lost frame within the budget"
    lost_search = scan.window(scan.origin)
    with_it = [lost_search in r.searched for r in results]
    assert with_it == ([True] * len(results) if batches[0] > windows else [True, False] * len(scan))
    assert results[-1].coverage == 1.0, "the windows still sweep the whole frame"
    assert tracker.update(frame_with(("red", 100.0, 80.0))).candidate is not None, "found by the lost search"


def test_candidate_needs_the_threshold_and_confirmation_in_a_row():
    scan = RedetectScan(H, W, (300.0, 160.0, 30.0, 20.0), 6.0, 2)
    assert not scan.propose((1.0, 2.0, 3.0, 4.0), 0.49, 0.5) and scan.candidate is None
    assert scan.propose((1.0, 2.0, 3.0, 4.0), 0.5, 0.5) and scan.candidate == (1.0, 2.0, 3.0, 4.0)
    assert not scan.confirm((2.0, 2.0, 3.0, 4.0), 0.9, 0.5, frames_needed=2)
    assert scan.candidate == (2.0, 2.0, 3.0, 4.0), "the candidate follows the target while it is confirmed"
    assert scan.confirm((3.0, 2.0, 3.0, 4.0), 0.6, 0.5, frames_needed=2)
    scan.propose((1.0, 2.0, 3.0, 4.0), 0.8, 0.5)
    assert not scan.confirm((1.0, 2.0, 3.0, 4.0), 0.2, 0.5, frames_needed=1) and scan.candidate is None
    with pytest.raises(RuntimeError, match="without a candidate"):
        scan.confirm((1.0, 2.0, 3.0, 4.0), 0.9, 0.5, 1)
    with pytest.raises(ValueError, match="windows_per_frame"):
        RedetectScan(H, W, (0.0, 0.0, 10.0, 10.0), 6.0, 0)


@pytest.mark.parametrize("changes,field", [({"redetect_windows": -1}, "redetect_windows"),
                                           ({"redetect_windows": 1.5}, "redetect_windows"),
                                           ({"redetect_confirm_frames": 0}, "redetect_confirm_frames"),
                                           ({"redetect_interval": 0}, "redetect_interval"),
                                           ({"redetect_crops": -1}, "redetect_crops"),
                                           ({"redetect_threshold": 1.5}, "redetect_threshold")])
def test_config_validates_the_redetect_options(changes, field):
    with pytest.raises(ValueError, match=f"TrackerConfig.{field}"):
        TrackerConfig(**changes)


class ColourSpotNet(torch.nn.Module):
    """A network with a known answer, on real tensors: a cell's score is the mean of the prompt's colour
    channel over its 16x16 pixels (any channel's maximum for a prompt naming no colour); the box is centred on
    the cell, sized from the share of the crop in that colour (one square target per crop)."""

    def __init__(self) -> None:
        super().__init__()
        self.config = get_preset("tiny")
        self.forwards: list[int] = []  # batch size of each call

    def encode_prompt(self, prompt: str, device) -> torch.Tensor:
        return torch.tensor([[float(name in prompt) for name in COLOURS]], device=device)

    def template_features(self, template: torch.Tensor) -> torch.Tensor:
        return template

    def enhance(self, crops: torch.Tensor) -> torch.Tensor:  # no enhancer: the crops as they are
        return crops

    def track(self, template_feat: torch.Tensor, search: torch.Tensor, text_feat: torch.Tensor | None = None) -> dict:
        self.forwards.append(len(search))
        if not text_feat.any():
            colour = search.max(dim=1, keepdim=True).values
        else:
            colour = (search * text_feat[:, :, None, None]).sum(1, keepdim=True)
        feat = self.config.feat_size
        score = F.avg_pool2d(colour, search.shape[-1] // feat)
        side = (colour > 0.5).float().mean(dim=(1, 2, 3)).sqrt().clamp(min=1 / feat)
        size = side[:, None, None, None].expand(-1, 2, feat, feat)
        return {"score_map": score, "size_map": size, "offset_map": torch.full_like(size, 0.5)}


def frame_with(*targets: tuple[str, float, float]) -> np.ndarray:
    """A black frame with SIDE-pixel squares of the named colours at (x, y)."""
    frame = np.zeros((H, W, 3), np.uint8)
    for colour, x, y in targets:
        frame[int(y):int(y) + SIDE, int(x):int(x) + SIDE] = COLOURS[colour]
    return frame


def iou(a, b) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[0] + a[2], b[0] + b[2]), min(a[1] + a[3], b[1] + b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def spot_tracker(net: ColourSpotNet, **changes) -> Tracker:
    options = {"device": "cpu", "enhance_mode": "never", "lost_frames": 2, "min_box_size": 4.0, "redetect_windows": 0,
               "redetect_crops": 0, "size_calibration": 0.0,  # no crop budget unless a test sets one: every window
               **changes}  # every frame; no first-frame search (the forwards are counted), and no size bias to undo
    return Tracker(TrackerConfig(**options), model=net)


def lose(tracker: Tracker, colour: str = "red", start=(100.0, 80.0)) -> list:
    """Start on a square, then show empty frames until the tracker has given it up."""
    tracker.initialize(frame_with((colour, *start)), (*start, float(SIDE), float(SIDE)), prompt=f"the {colour} box")
    assert tracker.update(frame_with((colour, *start))).state is TrackState.TRACKING
    return [tracker.update(frame_with()) for _ in range(tracker.config.lost_frames)]


def test_lost_target_is_found_again_anywhere_in_the_frame_after_confirmation():
    net = ColourSpotNet()
    tracker = spot_tracker(net, redetect_windows=3)
    lost = lose(tracker)
    assert [r.state for r in lost] == [TrackState.TRACKING, TrackState.REDETECTING] and not lost[-1].searched
    away = (560.0, 300.0)  # far outside the lost search (6x around the last box)
    results = [tracker.update(frame_with())]
    assert len(results[0].searched) == 4 and net.forwards[-1] == 4, "the lost search and 3 windows, batched"
    assert results[0].searched[0] == tracker._scan.window(lost[-1].box), "the lost search comes first"
    while not results or results[-1].state is not TrackState.TRACKING:
        results.append(tracker.update(frame_with(("red", *away))))
        assert len(results) <= 20, "not found again"
    candidate_at = next(i for i, r in enumerate(results) if r.candidate is not None)
    assert len(results) == candidate_at + 2, "the frame after the candidate confirms it"
    found, confirmed = results[-2:]
    assert found.state is TrackState.REDETECTING and iou(found.candidate, (*away, SIDE, SIDE)) > 0.5
    assert any(x <= away[0] and away[0] + SIDE <= x + s and y <= away[1] and away[1] + SIDE <= y + s
               for x, y, s, _ in found.searched), "found in one of the windows searched on that frame"
    assert confirmed.searched == () and confirmed.coverage == 0.0 and iou(confirmed.box, (*away, SIDE, SIDE)) > 0.5
    coverage = [lost[-1].coverage] + [r.coverage for r in results[:-1]]
    assert coverage[0] == 0 and np.all(np.diff(coverage) > 0) and coverage[-1] <= 1
    assert all(0 <= x and 0 <= y and x + s <= W + 1 and y + s <= H + 1 or s > min(H, W)
               for r in results for x, y, s, _ in r.searched)

    off = spot_tracker(ColourSpotNet())  # the same flight without re-detection stays lost
    assert lose(off)[-1].state is TrackState.LOST
    assert all(off.update(frame_with(("red", *away))).state is TrackState.LOST for _ in range(len(results) + 5))


def test_a_look_alike_seen_once_does_not_take_the_track():
    tracker = spot_tracker(ColourSpotNet(), redetect_windows=100)  # the whole frame every frame
    last = lose(tracker)[-1]
    flash = tracker.update(frame_with(("red", 500.0, 250.0)))
    assert flash.state is TrackState.REDETECTING and flash.candidate is not None
    gone = tracker.update(frame_with())
    assert gone.state is TrackState.REDETECTING and gone.candidate is None
    assert gone.box == flash.box == last.box, "still the last confident box"
    assert tracker.update(frame_with()).searched, "scanning again"


@pytest.mark.parametrize("blue_at,red_at", [((560.0, 300.0), (300.0, 200.0)), ((300.0, 200.0), (560.0, 300.0))])
def test_the_prompt_ranks_the_windows(blue_at, red_at):
    """Started on a blue square with a prompt naming it; a red look-alike and the blue target come back in
    different windows of the same frame: the track resumes on the blue one, wherever it is."""
    tracker = spot_tracker(ColourSpotNet(), redetect_windows=100, redetect_confirm_frames=2)
    lose(tracker, "blue")
    both = frame_with(("blue", *blue_at), ("red", *red_at))
    results = [tracker.update(both) for _ in range(3)]
    assert [r.state for r in results] == [TrackState.REDETECTING, TrackState.REDETECTING, TrackState.TRACKING]
    x, y, w, h = results[-1].box  # on the blue square (the stand-in locates to a 16-pixel cell)
    assert math.dist((x + w / 2, y + h / 2), (blue_at[0] + SIDE / 2, blue_at[1] + SIDE / 2)) < SIDE / 2


def test_redetection_never_runs_while_tracking():
    """Same frames, re-detection on and off: the same boxes and network calls as long as the target is held."""
    path = [(100.0 + 6 * i, 80.0 + 3 * i) for i in range(25)]
    runs = []
    for windows in (0, 4):
        net = ColourSpotNet()
        tracker = spot_tracker(net, redetect_windows=windows)
        tracker.initialize(frame_with(("green", *path[0])), (*path[0], float(SIDE), float(SIDE)), prompt="green")
        results = [tracker.update(frame_with(("green", *p))) for p in path[1:]]
        assert all(r.state is TrackState.TRACKING and not r.searched and r.coverage == 0.0 for r in results)
        runs.append(([r.box for r in results], net.forwards))
    assert runs[0] == runs[1] and set(runs[1][1]) == {1}


def test_switching_redetection_at_run_time_renames_the_lost_state():
    tracker = spot_tracker(ColourSpotNet())
    assert lose(tracker)[-1].state is TrackState.LOST
    tracker.reconfigure(tracker.config.replace(redetect_windows=2))
    assert tracker.state is TrackState.REDETECTING and tracker.update(frame_with()).searched
    tracker.reconfigure(tracker.config.replace(redetect_windows=0))
    assert tracker.state is TrackState.LOST
    result = tracker.update(frame_with(("red", 100.0, 80.0)))
    assert result.state is TrackState.TRACKING and not result.searched, "the lost search recovers at once again"


def test_window_scale_stays_near_the_start_size():
    start = (100.0, 100.0, 20.0, 10.0)
    assert limit_scale((50.0, 50.0, 30.0, 15.0), start) == (50.0, 50.0, 30.0, 15.0)
    x, y, w, h = limit_scale((0.0, 0.0, 160.0, 80.0), start)  # grew 8x while drifting: back to 2x
    assert (w, h) == pytest.approx((40.0, 20.0)) and (x + w / 2, y + h / 2) == pytest.approx((80.0, 40.0))
    assert limit_scale((0.0, 0.0, 4.0, 2.0), start)[2:] == pytest.approx((10.0, 5.0))


def test_warm_up_runs_every_batch_size_of_a_track_and_leaves_the_tracker_idle():
    net = ColourSpotNet()
    tracker = spot_tracker(net, redetect_windows=3)
    tracker.set_prompt("the red box")
    tracker.warm_up()
    assert net.forwards == [1, 4], "tracking, then the lost search with its 3 windows (no enhancer pass: never)"
    assert tracker.state is TrackState.IDLE and tracker.prompt == "the red box"
    net.forwards.clear()
    tracker.reconfigure(tracker.config.replace(enhance_mode="always"))
    tracker.warm_up()
    assert net.forwards == [1, 4] * 2, "the same again with the enhancer's output"
    lose(tracker)
    with pytest.raises(RuntimeError, match="idle"):
        tracker.warm_up()
