"""Training pipeline: pair geometry, loss goes down, checkpoints, resume, wrong checkpoints, DDP on gloo.

Everything runs on tiny generated data (a bright box moving over a dark textured background) and a
shrunken model of the tiny preset's structure, so the whole file takes seconds of compute.
"""
from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mambatrack_ros.datasets.darken import SequenceDarkener
from mambatrack_ros.evaluation.runner import sequence_seed
from mambatrack_ros.model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint
from mambatrack_ros.model.mambatrack import build_model
from mambatrack_ros.model.presets import get_preset
from mambatrack_ros.tracking.tracker import TrackerConfig
from mambatrack_ros.training import runtime
from mambatrack_ros.training.runtime import Dist, Interrupted, Stage, TrainConfig, param_groups, run
from mambatrack_ros.training.sampling import PairConfig, PairDataset, jitter_box
from mambatrack_ros.training.sources import Clip, ClipSource
from mambatrack_ros.training.tracker_stage import TrackerObjective, freeze_for_stage2, train_only
from mambatrack_ros.training.validation import load_val_clips, validate_sets

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(embed_dim=96, depth=1, d_state=4, lm_d_model=32, lm_layers=1, lm_d_state=4, cmm_d_state=4,
             head_channels=16, max_prompt_tokens=16)


def small_model():
    torch.manual_seed(0)
    return build_model(get_preset("tiny").replace(**SMALL))


def moving_box_clip(n: int = 8, size: tuple[int, int] = (160, 120), seed: int = 0) -> Clip:
    rng = np.random.default_rng(seed)
    w, h = size
    background = cv2.GaussianBlur(rng.integers(0, 60, (h, w, 3), dtype=np.uint8), (5, 5), 0)
    frames, boxes = [], []
    for i in range(n):
        x, y = 40 + 4 * i, 40 + 2 * i
        img = background.copy()
        cv2.rectangle(img, (x, y), (x + 23, y + 15), (230, 200, 90), -1)
        frames.append(img)
        boxes.append((x, y, 24, 16))
    return Clip("moving_box", frames, np.asarray(boxes, dtype=float), "a yellow box")


def pairs(n: int = 64, seed: int = 0) -> PairDataset:
    source = ClipSource("box", [moving_box_clip()], max_gap=4)
    return PairDataset([(source, 1.0)], PairConfig(dark_prob=0.5), length=n, seed=seed)


def tracker_stage(model=None):
    def build(resumed, d: Dist) -> Stage:
        m = resumed if resumed is not None else small_model()
        return Stage(m, TrackerObjective(m), pairs())
    return build


def test_pair_geometry_puts_the_box_on_the_target():
    ds = pairs()
    for i in range(6):
        item = ds[i]
        x, y, w, h = (item["box"].numpy() * 256).round().astype(int)
        search = item["search"].permute(1, 2, 0).numpy()
        inside = search[y + 2:y + h - 2, x + 2:x + w - 2].mean()
        assert inside > search.mean() * 1.5, f"item {i}: box {x, y, w, h} is not on the bright target"
        template = item["template"].permute(1, 2, 0).numpy()
        assert template[56:72, 56:72].mean() > template.mean(), "template is not centred on the target"
    again = ds[3]
    assert torch.equal(again["search"], ds[3]["search"]), "an item must be a function of its index"


def test_aspect_jitter_stretches_the_target_and_its_box_alike():
    source = ClipSource("box", [moving_box_clip()], max_gap=4)
    plain = PairDataset([(source, 1.0)], PairConfig(dark_prob=0.0), length=40, seed=1)
    stretched = PairDataset([(source, 1.0)], PairConfig(dark_prob=0.0, aspect_jitter=0.4), length=40, seed=1)
    ratios = []
    for i in range(40):
        item = stretched[i]
        x, y, w, h = (item["box"].numpy() * 256).round().astype(int)
        search = item["search"].permute(1, 2, 0).numpy()
        assert search[y + 2:y + h - 2, x + 2:x + w - 2].mean() > search.mean() * 1.5, f"item {i}: box off target"
        ratios.append(float(item["box"][2] / item["box"][3]))
    true = float(plain[0]["box"][2] / plain[0]["box"][3])  # 24 x 16 on every frame
    assert all(abs(float(plain[i]["box"][2] / plain[i]["box"][3]) - true) < 0.05 for i in range(10))
    log_spread = np.log(np.array(ratios) / true)
    assert log_spread.std() > 0.2 and abs(log_spread.mean()) < 0.25, "the stretch must vary the shape both ways"


def test_search_jitter_follows_ostrack_ranges():
    rng = np.random.default_rng(0)
    boxes = np.array([jitter_box((100, 100, 40, 40), rng, 0.25, 3.0) for _ in range(2000)])
    log_scale = np.log(boxes[:, 2] / 40)
    assert abs(log_scale.std() - 0.25) < 0.02
    shift = boxes[:, 0] + boxes[:, 2] / 2 - 120
    assert np.abs(shift).max() <= 1.5 * np.sqrt(boxes[:, 2] * boxes[:, 3]).max()


def optimise(objective: torch.nn.Module, batch: dict, steps: int, lr: float, stat: str = "") -> list[float]:
    """Adam steps on one batch; the loss (or the stat named ``stat``) after each forward."""
    opt = torch.optim.AdamW([p for p in objective.parameters() if p.requires_grad], lr=lr)
    values = []
    for _ in range(steps):
        loss, stats = objective(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        values.append(stats[stat] if stat else loss.item())
    return values


def test_a_few_steps_lower_the_loss():
    batch = torch.utils.data.default_collate([pairs()[i] for i in range(4)])
    losses = optimise(TrackerObjective(small_model()), batch, steps=6, lr=2e-3)
    assert losses[-1] < 0.8 * losses[0], f"loss did not go down: {losses}"


def test_train_only_changes_the_named_part_alone():
    """``--train-only box``: the box branch learns, the rest (its BatchNorm statistics too) stays as it was."""
    torch.manual_seed(0)
    model = build_model(get_preset("tiny").replace(**SMALL, box="ban"))
    train_only(model, ["box"])
    model.train()  # as the training loop does
    before = {k: v.clone() for k, v in model.state_dict().items()}
    batch = torch.utils.data.default_collate([pairs()[i] for i in range(4)])
    optimise(TrackerObjective(model), batch, steps=2, lr=2e-3)
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("box.") for k in changed), sorted(changed)[:5]
    assert not any(k.endswith("running_mean") for k in changed), "upstream's statistics are kept"
    assert next(iter(param_groups(model, TrainConfig(stem_lr_mult=0.5))))["name"].startswith("stem"), \
        "the box branch is a pretrained part, at the stem's rate"
    with pytest.raises(ValueError, match="boxes not a part of this model"):
        train_only(small_model(), ["boxes"])


def test_train_only_mlle_learns_the_enhancer_from_the_tracking_loss():
    """``--train-only mlle`` with the enhancer in the loop: the loss reaches the enhancer, nothing else changes."""
    model = small_model()
    freeze_for_stage2(model)  # as the stage builds it: the enhancer frozen first
    train_only(model, ["mlle"])
    model.train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    batch = torch.utils.data.default_collate([pairs()[i] for i in range(4)])
    batch["brightness"] = torch.zeros(4)  # every pair dark: each goes through the enhancer
    optimise(TrackerObjective(model, enhance_prob=1.0), batch, steps=2, lr=2e-3)
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("mlle.") for k in changed), sorted(changed)[:5]


def test_backbone_gets_the_lower_learning_rate():
    cfg = TrainConfig(lr=1e-3, backbone_lr_mult=0.1)
    groups = param_groups(small_model(), cfg)
    lrs = {g["name"]: g["lr"] for g in groups}
    assert lrs["backbone"] == pytest.approx(1e-4) and lrs["rest"] == pytest.approx(1e-3)
    assert all(g["weight_decay"] == 0 for g in groups if g["name"].endswith("no_decay"))


def _cfg(tmp_path: Path, steps: int, name: str = "run") -> TrainConfig:
    return TrainConfig(out=str(tmp_path / name), steps=steps, batch_size=2, log_every=1, ckpt_every_s=1e9,
                       threads=1)


def test_checkpoint_round_trip_and_curves(tmp_path):
    last = run(_cfg(tmp_path, 2), tracker_stage())
    payload = read_checkpoint(last, expect_preset="tiny")
    assert payload["training"]["step"] == 2 and payload["version"]
    model = load_checkpoint(last, expect_preset="tiny")
    for k, v in model.state_dict().items():
        assert torch.equal(v, payload["model"][k]), k
    assert (tmp_path / "run" / "curves.png").stat().st_size > 1000
    assert cv2.imread(str(tmp_path / "run" / "curves.png")) is not None


def test_resume_continues_at_the_same_step_with_the_same_optimiser(tmp_path):
    straight = read_checkpoint(run(_cfg(tmp_path, 3, "straight"), tracker_stage()))
    first = run(_cfg(tmp_path, 2, "split"), tracker_stage())
    at_two = read_checkpoint(first)["training"]
    resumed = read_checkpoint(run(_cfg(tmp_path, 3, "split"), tracker_stage(), resume=str(first)))
    assert at_two["step"] == 2 and resumed["training"]["step"] == 3
    assert [r["step"] for r in resumed["training"]["history"]["train"]] == [1, 2, 3]
    state_a, state_b = straight["training"]["optimizer"]["state"], resumed["training"]["optimizer"]["state"]
    assert state_a.keys() == state_b.keys()
    for k in state_a:
        assert state_a[k]["step"] == state_b[k]["step"] == 3
        torch.testing.assert_close(state_a[k]["exp_avg"], state_b[k]["exp_avg"])
    for k, v in straight["model"].items():
        torch.testing.assert_close(v, resumed["model"][k], msg=f"{k} differs after resume")


def test_curves_give_the_legend_the_width_its_names_need(tmp_path):
    from mambatrack_ros.training.plot import plot_curves

    name = "val precision/synth_val20_otb-dark"  # a validation set's name, as history.json holds them
    path = plot_curves({"Loss/total": [(1, 1.0), (2, 0.5)], name: [(1, 0.5), (2, 0.6)]}, tmp_path / "c.png")
    image = cv2.imread(str(path))
    assert image.shape[1] > 900 and (image[:, -8:] == 255).all(), "nothing drawn up to the right edge"


def test_resume_with_another_length_moves_a_learning_rate_drop_still_ahead(tmp_path):
    def cfg(steps: int, drop_at: float) -> TrainConfig:
        return TrainConfig(out=str(tmp_path / "run"), steps=steps, lr_drop_at=drop_at, lr=1e-3, batch_size=2,
                           log_every=1, ckpt_every_s=1e9, threads=1)

    first = run(cfg(2, 2.5), tracker_stage())  # drop planned at step 5, not reached
    longer = read_checkpoint(run(cfg(6, 0.6), tracker_stage(), resume=str(first)))["training"]
    assert longer["step"] == 6 and longer["scheduler"]["step_size"] == 4
    sched = longer["scheduler"]
    assert sched["_last_lr"] == pytest.approx([0.1 * lr for lr in sched["base_lrs"]]), "no drop at step 4"
    with pytest.raises(ValueError, match="cannot move the learning-rate drop from step 4 to 5 at step 6"):
        run(cfg(10, 0.5), tracker_stage(), resume=str(tmp_path / "run" / "last.pt"))


def test_resume_with_other_options_is_refused_naming_each(tmp_path):
    """The optimiser and data would go on as before while last.pt recorded the new values; cadence may change."""
    cfg = dataclasses.replace(_cfg(tmp_path, 1), lr_drop_at=5.0)  # the drop stays ahead when the run grows
    first = run(cfg, tracker_stage())
    other = dataclasses.replace(cfg, lr=1e-3, batch_size=4, seed=3)
    with pytest.raises(ValueError, match=r"other options \(--batch-size 2 -> 4, --lr 0.0004 -> 0.001, --seed 0 -> 3\)"):
        run(other, tracker_stage(), resume=str(first))
    cadence = dataclasses.replace(cfg, steps=2, log_every=2, ckpt_every_s=5.0, val_every=3)
    assert read_checkpoint(run(cadence, tracker_stage(), resume=str(first)))["training"]["step"] == 2


def test_last_pt_is_saved_before_each_validation_and_again_with_the_final_scores(tmp_path):
    def build(validate):
        def stage(resumed, d: Dist) -> Stage:
            m = resumed if resumed is not None else small_model()
            return Stage(m, TrackerObjective(m), pairs(), validate=validate, select_metric="auc")
        return stage

    def broken(model):
        raise RuntimeError("validation broke")

    with pytest.raises(RuntimeError, match="validation broke"):
        run(_cfg(tmp_path, 2, "broken"), build(broken))
    assert read_checkpoint(tmp_path / "broken" / "last.pt")["training"]["step"] == 2, "the training is kept"
    with pytest.raises(RuntimeError, match="validation broke"):  # mid-run, with no periodic save due
        run(dataclasses.replace(_cfg(tmp_path, 4, "mid"), val_every=3), build(broken))
    assert read_checkpoint(tmp_path / "mid" / "last.pt")["training"]["step"] == 3, "the training is kept"
    last = read_checkpoint(run(_cfg(tmp_path, 2), build(lambda m: {"auc": 0.5})))["training"]
    assert last["history"]["val"] == [{"step": 2, "auc": 0.5}] and last["best"] == 0.5


def test_a_resumed_run_keeps_its_best_in_a_new_folder_and_a_finished_one_is_not_scored_twice(tmp_path):
    def stage(resumed, d: Dist) -> Stage:
        m = resumed if resumed is not None else small_model()
        return Stage(m, TrackerObjective(m), pairs(), validate=lambda m: {"auc": 0.5}, select_metric="auc")

    first = run(_cfg(tmp_path, 2), stage)
    assert (tmp_path / "run" / "best.pt").is_file()
    again = read_checkpoint(run(_cfg(tmp_path, 2), stage, resume=str(first)))["training"]
    assert [v["step"] for v in again["history"]["val"]] == [2], "the finished run's final scores, once"
    moved = run(_cfg(tmp_path, 3, "moved"), stage, resume=str(first))  # no better score after the move
    assert read_checkpoint(moved)["training"]["step"] == 3
    assert read_checkpoint(tmp_path / "moved" / "best.pt")["training"]["step"] == 2, "export finds the best"


def test_a_batch_that_does_not_split_over_the_processes_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(runtime, "setup_distributed", lambda: Dist(world=2))
    with pytest.raises(ValueError, match="--batch-size 3 does not split evenly over 2 processes"):
        run(dataclasses.replace(_cfg(tmp_path, 1), batch_size=3), tracker_stage())


def test_a_checkpoint_of_another_preset_or_stage_is_refused(tmp_path):
    last = run(_cfg(tmp_path, 1), tracker_stage())
    with pytest.raises(CheckpointError, match=r"preset 'tiny', expected 'paper'"):
        run(TrainConfig(preset="paper", out=str(tmp_path / "p"), steps=2), tracker_stage(), resume=str(last))
    with pytest.raises(CheckpointError, match=r"'tracker' stage checkpoint; this run is stage 'enhancer'"):
        run(TrainConfig(stage="enhancer", out=str(tmp_path / "e"), steps=2), tracker_stage(), resume=str(last))
    not_ours = tmp_path / "foreign.pt"
    torch.save({"model": {}}, not_ours)
    with pytest.raises(CheckpointError, match="not a mambatrack_ros checkpoint"):
        run(_cfg(tmp_path, 2, "f"), tracker_stage(), resume=str(not_ours))


def _write_sequence(folder: Path, clip: Clip) -> Path:
    (folder / "img").mkdir(parents=True)
    for i, f in enumerate(clip.frames):
        cv2.imwrite(str(folder / "img" / f"{i + 1:04d}.jpg"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    np.savetxt(folder / "groundtruth_rect.txt", clip.boxes, fmt="%d", delimiter=",")
    return folder


def test_validation_scores_each_set_and_darkens_as_the_evaluation_does(tmp_path):
    _write_sequence(tmp_path / "val" / "box", moving_box_clip())
    plain, dark = load_val_clips(tmp_path / "val"), load_val_clips(tmp_path / "val", darken_seed=0)
    darkener = SequenceDarkener(sequence_seed(0, "box"))  # what mambatrack-eval --protocol darkened applies
    for i in (0, 5):
        assert np.array_equal(dark[0].frame(i), darkener(plain[0].frame(i), i))
    assert dark[0].frame(2).mean() < 0.7 * plain[0].frame(2).mean() and not dark[0].daylight
    scores = validate_sets(small_model(), {"plain": plain, "dark": dark}, max_frames=4,
                           config=TrackerConfig(device="cpu", enhance_mode="never"))
    assert scores["auc"] == pytest.approx((scores["auc/plain"] + scores["auc/dark"]) / 2)
    assert {"precision/plain", "norm_precision/dark"} <= set(scores)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_smoke_on_cpu_gloo(tmp_path):
    seq = _write_sequence(tmp_path / "seq", moving_box_clip())
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "mambatrack_ros.training.cli", "tracker", "--out", str(out),
           "--steps", "2", "--batch-size", "2", "--log-every", "1", "--threads", "1", "--data", f"seq={seq}",
           "--val", str(seq), "--val-dark", str(seq), "--val-frames", "3"]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "world 2" in proc.stdout + proc.stderr
    state = read_checkpoint(out / "last.pt")["training"]
    assert state["step"] == 2 and state["config"]["batch_size"] == 2
    assert {"auc", "auc/seq", "auc/seq-dark"} <= set(state["history"]["val"][-1])  # one score per set, and their mean


def test_sigterm_saves_at_a_step_boundary_and_resumes(tmp_path):
    import signal

    class StopAfter(torch.utils.data.Dataset):
        """Pairs, but the third batch's first item sends this process SIGTERM (a preemption)."""

        def __init__(self):
            self.inner = pairs()

        def __len__(self):
            return len(self.inner)

        def __getitem__(self, i):
            if i == 4:
                os.kill(os.getpid(), signal.SIGTERM)
            return self.inner[i]

    def build(resumed, d):
        m = resumed if resumed is not None else small_model()
        return Stage(m, TrackerObjective(m), StopAfter())

    with pytest.raises(Interrupted, match="SIGTERM"):
        run(_cfg(tmp_path, 5), build)
    saved = read_checkpoint(tmp_path / "run" / "last.pt")["training"]
    assert saved["step"] == 3
    assert all(s["step"] == 3 for s in saved["optimizer"]["state"].values())
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
