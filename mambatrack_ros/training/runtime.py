"""What both stages share: devices and DDP, the optimiser and schedule, AMP, checkpoints and resume, logs.

One loop serves stage 1 (enhancer) and stage 2 (tracker); a stage only says how a batch becomes a loss.
Resume restores model, optimiser, LR schedule, AMP scaler, step and history from one file, so a killed
run continues at the same step as if it had never stopped.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, Sampler

from mambatrack_ros import __version__
from mambatrack_ros.model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from mambatrack_ros.runtime_threads import apply_threads
from mambatrack_ros.training.plot import plot_curves

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Everything a run needs; stored in each checkpoint so a resumed run is the same run."""

    stage: str = "tracker"
    preset: str = "tiny"
    out: str = "runs/tracker"
    steps: int = 1000
    batch_size: int = 16
    lr: float = 4e-4
    backbone_lr_mult: float = 0.1  # the paper's, for a pretrained Vim; use 1.0 when training from scratch
    weight_decay: float = 1e-4
    grad_clip: float = 0.1
    lr_drop_at: float = 0.8  # step decay (OSTrack: epoch 40 of 50), as a fraction of `steps`
    lr_drop_factor: float = 0.1
    amp: bool = True  # CUDA only; ignored on CPU
    workers: int = 0
    seed: int = 0
    threads: int = 0  # torch CPU threads per process; 0 = leave torch's default
    log_every: int = 10
    ckpt_every_s: float = 300.0
    data: list[str] = field(default_factory=lambda: ["synthetic:1"])
    init: str = ""  # checkpoint to start from (weights only; e.g. the stage-1 enhancer)
    dark_prob: float = 0.5
    aspect_jitter: float = 0.0  # log-normal sigma of a pair's stretch (sampling.PairConfig); 0 = off
    enhance_prob: float = 0.0  # stage 2: share of night crops passed through the frozen enhancer
    distill: str = ""  # stage 2: nanotrackv3.pth, the day teacher of the stem distillation ("" = off)
    distill_weight: float = 1.0
    distill_response_weight: float = 0.0  # stage 2: the ban aid's response pulled to the teacher's (0 = off)
    stem_weights: str = ""  # nanotrackv3.pth: the pretrained stem of a model built fresh or from --init
    ban_weights: str = ""  # nanotrackv3.pth: the pretrained head of the ban matching aid (after the stem's)
    box: str = ""  # the model's box part (ModelConfig.box: center, ban, center+ban); "" = the preset's
    box_weights: str = ""  # nanotrackv3.pth: the pretrained box branch of `box: ban` (after the stem's)
    train_only: str = ""  # comma-separated model parts (e.g. "box"): everything else frozen ("" = all train)
    stem_freeze_steps: int = 0  # steps with the pretrained stem frozen
    stem_lr_mult: float = 0.1  # the stem's lr factor once it trains (NanoTrack: 0.1 for its backbone)
    val_every: int = 0  # steps between validations (0: only at the end)
    teacher: str = ""  # stage 2: a tracker checkpoint whose daylight answers the student learns ("" = off)
    teacher_weight: float = 1.0
    gt_weight: float = 1.0  # stage 2: weight of the ground-truth losses (0 with a teacher: its answers only)
    depth: int = 0  # Vim layers instead of the preset's (a student shallower than its teacher); 0 = the preset's
    crop: int = 128  # stage 1: training crop side
    val_pairs: int = 48  # stage 1: held-out pairs scored by PSNR / SSIM
    feature_weight: float = 0.0  # stage 1: weight of the stem-feature term (0 = L1 only)
    mild_prob: float = 0.2  # stage 1: share of barely darkened pairs
    val: list[str] = field(default_factory=list)  # stage 2: validation sets, as given
    val_dark: list[str] = field(default_factory=list)  # stage 2: validation sets scored darkened
    val_frames: int = 0  # stage 2: frames scored per validation sequence (0: all)
    val_seqs: int = 0  # stage 2: sequences scored per validation set (0: all)
    val_enhance: str = "never"  # stage 2: the tracker's enhance_mode during validation

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> Dist:
    """Single process, or DDP when started by `torchrun` (NCCL on GPUs, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{local}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    return Dist(rank=int(os.environ.get("RANK", "0")), world=world, local_rank=local, device=device)


def teardown_distributed() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


PRETRAINED_PARTS = (".backbone.stem.", ".backbone.ban.head.", ".box.branch.")


def param_groups(model: nn.Module, cfg: TrainConfig, scheduled: tuple[str, ...] = ()) -> list[dict]:
    """AdamW groups: the pretrained parts (the visual stem, the ban aid's NanoTrack head, the box branch) at
    `lr * stem_lr_mult`, the rest of the backbone at `lr * backbone_lr_mult`; no weight decay on norms, biases,
    A_log and D (Mamba's convention).

    Frozen parameters are left out, except those under a `scheduled` prefix: a stage unfreezes them later
    (`Stage.at_step`), and AdamW skips a parameter while it has no gradient.
    """
    groups: dict[tuple[str, bool], list[nn.Parameter]] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad and not (scheduled and name.startswith(scheduled)):
            continue
        no_decay = p.ndim <= 1 or name.endswith(("A_log", ".D", "A_b_log", ".D_b")) or "pos_embed" in name
        pretrained = any(prefix in f".{name}" for prefix in PRETRAINED_PARTS)
        part = "stem" if pretrained else "backbone" if "backbone" in name else "rest"
        groups.setdefault((part, no_decay), []).append(p)
    mult = {"stem": cfg.stem_lr_mult, "backbone": cfg.backbone_lr_mult, "rest": 1.0}
    return [{"params": ps, "lr": cfg.lr * mult[part], "weight_decay": 0.0 if nd else cfg.weight_decay,
             "name": f"{part}{'/no_decay' if nd else ''}"} for (part, nd), ps in sorted(groups.items())]


def make_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.StepLR:
    drop = max(1, int(round(cfg.steps * cfg.lr_drop_at)))
    return torch.optim.lr_scheduler.StepLR(opt, step_size=drop, gamma=cfg.lr_drop_factor)


def retime_schedule(sched: torch.optim.lr_scheduler.StepLR, cfg: TrainConfig, step: int) -> None:
    """A resumed run may be given another ``--steps`` (to fit the time left): the drop moves with it.

    Only a drop still ahead can move; one already taken stays taken.
    """
    drop = max(1, int(round(cfg.steps * cfg.lr_drop_at)))
    if drop == sched.step_size:
        return
    if step >= min(drop, sched.step_size):
        raise ValueError(f"cannot move the learning-rate drop from step {sched.step_size} to {drop} at step "
                         f"{step}: one of them has passed; resume with the original --steps / --lr-drop-at")
    log.info("run length changed: learning-rate drop moved from step %d to %d", sched.step_size, drop)
    sched.step_size = drop


class StepSampler(Sampler[int]):
    """Pair indices for steps `start..steps` of this rank: step s, rank r, slot j -> (s * world + r) * n + j.

    Every pair of the run has its own index, so ranks never share a pair and a resumed run picks up at the
    very pair the interrupted one would have drawn next, without replaying the data before it.
    """

    def __init__(self, start: int, steps: int, per_rank: int, rank: int, world: int):
        self.start, self.steps, self.n, self.rank, self.world = start, steps, per_rank, rank, world

    def __iter__(self) -> Iterator[int]:
        for s in range(self.start, self.steps):
            base = (s * self.world + self.rank) * self.n
            yield from range(base, base + self.n)

    def __len__(self) -> int:
        return max(0, self.steps - self.start) * self.n


@dataclass
class Stage:
    """How a stage turns a batch into a loss. `module` is what DDP wraps (its forward returns
    `(loss, stats)`); `model` is the MambaTrack whose weights are saved.
    """

    model: nn.Module
    module: nn.Module
    dataset: Dataset
    validate: Callable[[nn.Module], dict[str, float]] | None = None
    select_metric: str = ""  # higher is better; the best checkpoint is kept as best.pt
    aux: nn.Module | None = None  # trained alongside but not part of the model (a distillation head)
    at_step: Callable[[int], None] | None = None  # called before each step (e.g. unfreezes the stem)
    scheduled: tuple[str, ...] = ()  # parameter prefixes that `at_step` may unfreeze (in the optimiser)


MAY_CHANGE = frozenset({"out", "workers", "threads", "log_every", "ckpt_every_s", "val_every", "steps", "lr_drop_at"})
"""Options a resumed run may change: where it writes, how fast it reads, how often it logs, saves and validates;
``steps`` and ``lr_drop_at`` move the learning-rate drop, which `retime_schedule` allows while it is ahead."""


def _flag(name: str, value: Any) -> tuple[str, Any]:
    """The command-line spelling of a config field and its value (``amp`` is given as ``--no-amp``)."""
    return ("--no-amp", not value) if name == "amp" else (f"--{name.replace('_', '-')}", value)


def check_same_run(path: Path, stored: dict[str, Any], cfg: TrainConfig) -> None:
    """Refuse to resume with options other than the run's: the optimiser and data would go on as before while
    ``last.pt`` recorded the new values. Fields a checkpoint predates are not compared.
    """
    changed = []
    for name, value in cfg.to_dict().items():
        if name in MAY_CHANGE or name not in stored or stored[name] == value:
            continue
        (flag, old), (_, new) = _flag(name, stored[name]), _flag(name, value)
        changed.append(f"{flag} {old!r} -> {new!r}")
    if changed:
        raise ValueError(f"{path}: this run was started with other options ({', '.join(changed)}); resume with "
                         "the run's own options, or start a new run in another --out")


def load_training_state(path: Path, cfg: TrainConfig, device: torch.device) -> tuple[nn.Module, dict]:
    """Model and training state of a checkpoint; a checkpoint of another preset or stage, or of the same stage
    with other options, is refused.
    """
    model = load_checkpoint(path, device=device, expect_preset=cfg.preset)
    state = read_checkpoint(path, expect_preset=cfg.preset).get("training")
    if not state:
        raise CheckpointError(f"{path}: has model weights but no training state; pass it as --init, not --resume")
    if state["config"]["stage"] != cfg.stage:
        raise CheckpointError(f"{path}: is a {state['config']['stage']!r} stage checkpoint; this run is "
                              f"stage {cfg.stage!r}")
    check_same_run(path, state["config"], cfg)
    return model, state


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM (a scheduler's preemption): the run saved `last.pt` at a step boundary and stopped."""


class _StopFlag:
    """Signal handlers only raise this flag; the loop stops between steps, so the saved step count and the
    optimiser state always agree.
    """

    def __init__(self) -> None:
        self.signal = ""

    def __call__(self, signum: int, frame: Any) -> None:
        self.signal = signal.Signals(signum).name


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[_StopFlag]:
    """SIGINT and SIGTERM raise the flag while the loop runs (handlers can only be set from the main thread)."""
    stop = _StopFlag()
    main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class _Run:
    """What a run's steps update, and what ``last.pt`` keeps of it, so that a resumed run is the same run."""

    def __init__(self, cfg: TrainConfig, stage: Stage, d: Dist, state: dict) -> None:
        self.cfg, self.stage, self.d, self.out = cfg, stage, d, Path(cfg.out)
        self.module: nn.Module = stage.module
        if d.world > 1:
            # parameters that `at_step` freezes and unfreezes get no gradient part of the time
            self.module = DistributedDataParallel(
                stage.module, device_ids=[d.device.index] if d.device.type == "cuda" else None,
                find_unused_parameters=bool(stage.scheduled))
        self.opt = torch.optim.AdamW(param_groups(stage.module, cfg, stage.scheduled), lr=cfg.lr,
                                     weight_decay=cfg.weight_decay)
        self.sched = make_scheduler(self.opt, cfg)
        self.use_amp = cfg.amp and d.device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.step, self.history, self.best = 0, {"train": [], "val": []}, -math.inf
        if state:
            self.opt.load_state_dict(state["optimizer"])
            self.sched.load_state_dict(state["scheduler"])
            retime_schedule(self.sched, cfg, state["step"])
            self.scaler.load_state_dict(state["scaler"])
            self.step, self.history, self.best = state["step"], state["history"], state.get("best", -math.inf)
            if stage.aux is not None and "aux" in state:
                stage.aux.load_state_dict(state["aux"])
        self.first_step = self.step

    def save(self, name: str) -> Path:
        path = self.out / name
        if self.d.main:
            aux = {"aux": self.stage.aux.state_dict()} if self.stage.aux is not None else {}
            save_checkpoint(path, self.stage.model, extra={"training": {
                "config": self.cfg.to_dict(), "step": self.step, "optimizer": self.opt.state_dict(),
                "scheduler": self.sched.state_dict(), "scaler": self.scaler.state_dict(), "history": self.history,
                "best": self.best, "version": __version__, **aux}})
        return path

    def validate(self) -> None:
        """Score the stage's validation sets (main rank only); ``best.pt`` when the selection metric improved."""
        if self.stage.validate is None or not self.d.main:
            return
        model = self.stage.model
        model.eval()
        with torch.no_grad():
            scores = self.stage.validate(model)
        model.train()
        self.history["val"].append({"step": self.step, **scores})
        log.info("step %d validation %s", self.step, json.dumps({k: round(v, 4) for k, v in scores.items()}))
        metric = scores.get(self.stage.select_metric, -math.inf)
        if metric > self.best:
            self.best = metric
            self.save("best.pt")

    def train(self, batches: Iterator, stop: _StopFlag) -> None:
        """Steps until ``cfg.steps``: logs every ``log_every``, validates every ``val_every``, saves ``last.pt``
        every ``ckpt_every_s``; on a signal, saves and raises ``Interrupted`` at the step boundary.
        """
        cfg = self.cfg
        self.stage.model.train()
        t_start = t_ckpt = t_log = time.monotonic()
        window: dict[str, float] = {}
        while self.step < cfg.steps:
            if stop.signal:
                if self.d.main:
                    log.warning("%s at step %d: saved %s; continue with --resume", stop.signal, self.step,
                                self.save("last.pt"))
                teardown_distributed()
                raise Interrupted(stop.signal)
            if self.stage.at_step is not None:
                self.stage.at_step(self.step)
            for k, v in self._step(next(batches)).items():
                window[k] = window.get(k, 0.0) + v
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                t_log = self._log(window, t_start, t_log)
                window = {}
            if cfg.val_every and self.step % cfg.val_every == 0 and self.step < cfg.steps:
                self.save("last.pt")  # first, so that a validation that fails costs no training
                t_ckpt = time.monotonic()
                self.validate()
            if time.monotonic() - t_ckpt > cfg.ckpt_every_s:
                self.save("last.pt")
                t_ckpt = time.monotonic()

    def _step(self, batch: Any) -> dict[str, float]:
        """One optimiser step on ``batch``; the stage's statistics and the gradient norm before clipping."""
        with torch.autocast(device_type=self.d.device.type, dtype=torch.float16, enabled=self.use_amp):
            loss, stats = self.module(batch)
        self.opt.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.opt)
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.stage.module.parameters(), self.cfg.grad_clip))
        self.scaler.step(self.opt)
        self.scaler.update()
        self.sched.step()
        self.step += 1
        return {**{k: float(v) for k, v in stats.items()}, "grad_norm": grad_norm}

    def _log(self, window: dict[str, float], t_start: float, t_log: float) -> float:
        """The window's means into the history, and one progress line (main rank); returns the time now."""
        cfg, step = self.cfg, self.step
        n = cfg.log_every if step % cfg.log_every == 0 else step % cfg.log_every
        mean = {k: v / n for k, v in window.items()}
        self.history["train"].append({"step": step, **mean})
        now = time.monotonic()
        if self.d.main:
            rate = n * cfg.batch_size / max(now - t_log, 1e-9)
            eta = (cfg.steps - step) * (now - t_start) / max(step - self.first_step, 1)
            print(f"[{cfg.stage}] step {step}/{cfg.steps} " + " ".join(f"{k} {v:.4f}" for k, v in mean.items())
                  + f" lr {self.sched.get_last_lr()[0]:.2e} {rate:.1f} pairs/s eta {eta / 60:.1f} min", flush=True)
        return now


def run(cfg: TrainConfig, build_stage: Callable[[nn.Module | None, Dist], Stage], resume: str = "") -> Path:
    """Train until `cfg.steps`; returns the path of the final checkpoint (`last.pt` under `cfg.out`)."""
    if cfg.threads:  # 0 leaves torch's default, as a plain training script would
        apply_threads(cfg.threads)
    d = setup_distributed()
    log.info("%s stage: rank %d of world %d on %s", cfg.stage, d.rank, d.world, d.device)
    if cfg.batch_size % d.world:  # each rank's share would be rounded, and the run's batch not the one asked for
        raise ValueError(f"--batch-size {cfg.batch_size} does not split evenly over {d.world} processes")
    if d.main:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed + d.rank)
    resumed, state = None, {}
    if resume:
        resumed, state = load_training_state(Path(resume), cfg, d.device)
        log.info("resuming %s at step %d", resume, state["step"])
    stage = build_stage(resumed, d)
    stage.model.to(d.device)
    r = _Run(cfg, stage, d, state)
    if resume and d.main:
        _carry_best(Path(resume).parent / "best.pt", r.out / "best.pt")
    per_rank = cfg.batch_size // d.world
    loader = DataLoader(stage.dataset, batch_size=per_rank, sampler=StepSampler(r.step, cfg.steps, per_rank, d.rank,
                        d.world), num_workers=cfg.workers)
    with _stop_on_signals() as stop:
        r.train(iter(loader), stop)
    final = r.save("last.pt")  # before the final validation, so that a failing one costs no training
    validated = bool(r.history["val"]) and r.history["val"][-1]["step"] == r.step  # a finished run resumed
    if stage.validate is not None and not validated:
        r.validate()
        r.save("last.pt")  # with the final scores
    if d.main:
        write_curves(r.history, r.out, cfg.stage)
    if d.world > 1:
        dist.barrier()
    teardown_distributed()
    return final


def _carry_best(old: Path, new: Path) -> None:
    """A run resumed into another ``--out`` keeps its best score, so its ``best.pt`` must come along: a later
    validation writes one only when it beats that score, and export would find none.
    """
    if old.is_file() and not new.exists():
        shutil.copy2(old, new)


def write_curves(history: dict, out: Path, stage: str) -> Path:
    """`curves.png` (training losses) and `history.json` next to the checkpoints."""
    (out / "history.json").write_text(json.dumps(history, indent=1))
    keys = [k for k in (history["train"][0] if history["train"] else {}) if k not in ("step", "grad_norm")]
    series = {k: [(r["step"], r[k]) for r in history["train"]] for k in keys}
    for row in history["val"]:
        for k, v in row.items():
            if k != "step":
                series.setdefault(f"val {k}", []).append((row["step"], v))
    return plot_curves(series, out / "curves.png", title=f"mambatrack-train {stage}")
