"""`mambatrack-train`: stage 1 (`enhancer`), stage 2 (`tracker`), `export` of a release checkpoint, and the data
helpers `render` (generated flights), `stretch` (shape-validation copies) and `sheet` (an enhancer contact sheet).

Multi-GPU / multi-node: `torchrun --nproc_per_node N --no-python mambatrack-train ...` (torchrun runs a script
or, with -m, `mambatrack_ros.training.cli`; a console script needs --no-python); on CPU, DDP runs
over gloo. `--resume auto` continues from `<out>/last.pt` when it exists, with the run's own options; a new run
needs an empty (or new) `--out`.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch
from torch import nn

from mambatrack_ros.cli_args import (
    argument_type,
    checked,
    int_range,
    non_negative_float,
    number_range,
    positive_float,
    positive_int,
)
from mambatrack_ros.model.ban import load_nanotrack_head
from mambatrack_ros.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_matching,
    read_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from mambatrack_ros.model.mambatrack import build_model, with_box_branch
from mambatrack_ros.model.presets import BOXES, ModelConfig, get_preset
from mambatrack_ros.model.stems import NanoTrackStem, load_nanotrack_stem
from mambatrack_ros.tracking.tracker import TrackerConfig
from mambatrack_ros.training import data_spec
from mambatrack_ros.training import enhancer_stage as stage1
from mambatrack_ros.training.distill import StemDistillation
from mambatrack_ros.training.runtime import Dist, Interrupted, Stage, TrainConfig, run
from mambatrack_ros.training.sampling import PairConfig, PairDataset
from mambatrack_ros.training.synthetic_cache import load_cache
from mambatrack_ros.training.teacher import OutputDistillation
from mambatrack_ros.training.tracker_stage import TrackerObjective, freeze_for_stage2, stem_schedule, train_only
from mambatrack_ros.types import ENHANCE_MODES

log = logging.getLogger("mambatrack_ros.training")
MAX_CROP = 2048  # stage-1 crop side; a batch of larger ones would not fit in memory


def _seed_range(text: str) -> list[int]:
    """FIRST:END (END excluded, above FIRST) or one SEED."""
    first, colon, end = text.partition(":")
    try:
        seeds = list(range(int(first), int(end))) if colon else [int(first)]
    except ValueError:
        raise ValueError(f"expected FIRST:END or SEED (integers), got {text!r}") from None
    if not seeds:
        raise ValueError(f"expected FIRST:END with END above FIRST (END excluded), got {text!r}")
    return seeds


count = int_range(0)  # 0 = off, all or the default, as documented
# 0 (all) or at least 2, as mambatrack-eval's --max-frames: frame 1 is the given box, so alone it scores the start box
frame_count = checked(int, lambda v: v == 0 or v >= 2,
                      "0 (all frames) or an integer >= 2 (frame 1 is the given start box)", "frame count")
probability = number_range(0.0, 1.0)
crop_side = int_range(16, MAX_CROP)  # the crop drawn is at least 16 pixels; a batch of larger ones would not fit
seed_range = argument_type(_seed_range, "seed range")


def _common(p: argparse.ArgumentParser, stage: str) -> None:
    d = TrainConfig()
    p.add_argument("--preset", default=d.preset, help="model preset (tiny, paper)")
    p.add_argument("--out", default=f"runs/{stage}", help="run folder: checkpoints, history.json, curves.png")
    p.add_argument("--steps", type=positive_int, default=d.steps)
    p.add_argument("--batch-size", type=positive_int, default=d.batch_size,
                   help="global batch (split over DDP ranks)")
    p.add_argument("--lr", type=positive_float, default=d.lr if stage == "tracker" else 2e-4)
    p.add_argument("--backbone-lr-mult", type=non_negative_float, default=d.backbone_lr_mult,
                   help="backbone lr factor (0.1 = the paper's, for a pretrained Vim; 1.0 from scratch)")
    p.add_argument("--weight-decay", type=non_negative_float, default=d.weight_decay)
    p.add_argument("--grad-clip", type=positive_float, default=d.grad_clip if stage == "tracker" else 1.0)
    p.add_argument("--lr-drop-at", type=positive_float, default=d.lr_drop_at,
                   help="fraction of steps where lr x0.1")
    p.add_argument("--no-amp", action="store_true", help="disable mixed precision on GPU")
    p.add_argument("--workers", type=count, default=d.workers, help="data loader processes")
    p.add_argument("--threads", type=count, default=d.threads, help="torch CPU threads per process (0: default)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--log-every", type=positive_int, default=d.log_every)
    p.add_argument("--ckpt-every-s", type=positive_float, default=d.ckpt_every_s,
                   help="seconds between last.pt saves")
    p.add_argument("--val-every", type=count, default=d.val_every, help="steps between validations (0: at end)")
    p.add_argument("--init", default="", help="start from this checkpoint's weights (e.g. the stage-1 output)")
    p.add_argument("--resume", default="", help="checkpoint to continue, or 'auto' for <out>/last.pt if present")
    p.add_argument("--data", action="append", default=[], metavar="KIND[=PATH][:WEIGHT]",
                   help=f"training data, repeatable; kinds: "
                        f"{', '.join(data_spec.TRACKER_KINDS if stage == 'tracker' else data_spec.ENHANCER_KINDS)}")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mambatrack-train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    enh = sub.add_parser("enhancer", help="stage 1: the low-light enhancer (L1 on low/normal pairs)")
    _common(enh, "enhancer")
    enh.add_argument("--crop", type=crop_side, default=TrainConfig.crop, help="training crop side")
    enh.add_argument("--val-pairs", type=count, default=TrainConfig.val_pairs,
                     help="held-out pairs scored by PSNR / SSIM")
    enh.add_argument("--feature-weight", type=non_negative_float, default=TrainConfig.feature_weight,
                     help="weight of the stem-feature term: the frozen stem of --init reads the enhanced crop as "
                          "it reads the normal-light one (0 = L1 only, as stage 1 always was)")
    enh.add_argument("--mild-prob", type=probability, default=TrainConfig.mild_prob,
                     help="share of barely darkened pairs (keeps well-lit regions unchanged)")
    trk = sub.add_parser("tracker", help="stage 2: the tracker (L1 5, GIoU 2, focal 1.5)")
    _common(trk, "tracker")
    trk.add_argument("--dark-prob", type=probability, default=0.5, help="share of daylight pairs darkened")
    trk.add_argument("--aspect-jitter", type=non_negative_float, default=0.0,
                     help="log-normal sigma of a stretch of both frames of a pair, so the size head meets new "
                          "target shapes (0 = off)")
    trk.add_argument("--enhance-prob", type=probability, default=0.0,
                     help="share of night pairs passed through the frozen enhancer")
    trk.add_argument("--distill", default="", metavar="PTH",
                     help="nanotrackv3.pth: the day teacher whose stem features the student's stem learns on "
                          "darkened crops (pairs with a daylight original only)")
    trk.add_argument("--distill-weight", type=non_negative_float, default=1.0, help="weight of the distillation loss")
    trk.add_argument("--distill-response-weight", type=non_negative_float, default=0.0,
                     help="weight of the response-map distillation: the ban aid's foreground map on the night "
                          "crops pulled to the day teacher's (needs --distill and the ban aid; 0 = off)")
    trk.add_argument("--teacher", default="", metavar="CKPT",
                     help="a tracker checkpoint (e.g. the shipped tiny.pt), frozen: on each pair's daylight crops its "
                          "fused features, score and box maps are what the student learns on its own crops")
    trk.add_argument("--teacher-weight", type=non_negative_float, default=1.0, help="weight of the --teacher terms")
    trk.add_argument("--gt-weight", type=non_negative_float, default=1.0,
                     help="weight of the ground-truth losses (0 with --teacher: the teacher's answers only)")
    trk.add_argument("--depth", type=count, default=0,
                     help="Vim layers instead of the preset's (0: the preset's); --init fills the first ones")
    trk.add_argument("--stem-weights", default="", metavar="PTH",
                     help="nanotrackv3.pth: load the pretrained stem (presets with the nanotrack_v3 stem)")
    trk.add_argument("--ban-weights", default="", metavar="PTH",
                     help="nanotrackv3.pth: load its head into the ban matching aid (match pixelwise+ban or ban), "
                          "read through the stem's own 1x1 projection")
    trk.add_argument("--box", default="", choices=("", *BOXES), metavar="{" + ",".join(BOXES) + "}",
                     help="the box part instead of the preset's: center (the centre head's towers), ban (NanoTrack "
                          "v3's box branch on the stem maps) or center+ban (both, fused)")
    trk.add_argument("--box-weights", default="", metavar="PTH",
                     help="nanotrackv3.pth: load its box branch into the ban box part (--box ban or center+ban), "
                          "read through the stem's own 1x1 projection")
    trk.add_argument("--train-only", default="", metavar="PARTS",
                     help="comma-separated model parts that train (e.g. box); everything else stays frozen")
    trk.add_argument("--stem-freeze-steps", type=count, default=0, help="steps with the stem frozen at the start")
    trk.add_argument("--stem-lr-mult", type=non_negative_float, default=TrainConfig().stem_lr_mult,
                     help="the stem's lr factor once it trains")
    trk.add_argument("--val", action="append", default=[], metavar="PATH",
                     help="sequences to score OPE AUC on during training (synthetic cache or sequence folders)")
    trk.add_argument("--val-dark", action="append", default=[], metavar="PATH",
                     help="sequences to score as well darkened, as mambatrack-eval --protocol darkened (seed 0)")
    trk.add_argument("--val-frames", type=frame_count, default=0,
                     help="score only the first N frames, N >= 2 (0: all)")
    trk.add_argument("--val-seqs", type=count, default=0, help="score only the first N sequences of each set (0: all)")
    trk.add_argument("--val-enhance", default="never", choices=ENHANCE_MODES,
                     help="the tracker's enhance_mode during validation")
    sheet = sub.add_parser("sheet", help="enhancer contact sheet on unpaired low-light photos")
    sheet.add_argument("checkpoint")
    sheet.add_argument("images", help="a folder of low-light photos (searched recursively)")
    sheet.add_argument("--out", default="enhancer_sheet.png")
    sheet.add_argument("--count", type=positive_int, default=8, help="photos on the sheet (evenly spread)")
    ren = sub.add_parser("render", help="render generated night flights once into a cache folder")
    ren.add_argument("out", help="cache folder (<seed>.npy + <seed>.json)")
    ren.add_argument("--seeds", type=seed_range, default="1000:1066", help="FIRST:END (end excluded)")
    ren.add_argument("--fps", type=positive_float, default=30.0)
    ren.add_argument("--frames", type=positive_int, default=100)
    ren.add_argument("--target", default="random", choices=("vehicle", "person", "random"))
    ren.add_argument("--out-of-view", action="store_true", help="the drone looks away once (NaN ground truth)")
    ren.add_argument("--export", default="", help="also write the flights as OTB-layout sequences here")
    st = sub.add_parser("stretch", help="validation copies of sequences stretched wide and tall (target shapes)")
    st.add_argument("source", help="a dataset folder (any layout mambatrack-eval reads)")
    st.add_argument("out", help="where <seq>_wide and <seq>_tall are written (OTB layout)")
    st.add_argument("--factor", type=positive_float, default=2.0)
    exp = sub.add_parser("export", help="strip the training state: a release checkpoint for weights/")
    exp.add_argument("checkpoint")
    exp.add_argument("output")
    exp.add_argument("--preset", default="", help="refuse a checkpoint of another preset")
    exp.add_argument("--card", default="", help="JSON file of facts (data, steps, metrics) stored as 'card'")
    exp.add_argument("--enhancer", default="", help="take the enhancer (mlle.*) from this stage-1 checkpoint")
    exp.add_argument("--half", action="store_true", help="store weights as fp16 (half the file; loaded as fp32)")
    exp.add_argument("--box-weights", default="", help="nanotrackv3.pth: add its box branch, fused with the centre "
                     "head's box by agreement (box: center+ban), untrained")
    exp.add_argument("--box-agreement", type=positive_float, default=ModelConfig.box_agreement,
                     help="with --box-weights: the log size ratio at which the branch's weight falls to 1/e")
    return ap


_STAGE_ONLY = ("crop", "val_pairs", "feature_weight", "mild_prob", "val", "val_dark", "val_frames", "val_seqs",
               "val_enhance")
"""Options of one stage's parser that the other stage's config keeps at their defaults."""


def _config(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(stage=args.command, preset=args.preset, out=args.out, steps=args.steps,
                       batch_size=args.batch_size, lr=args.lr, backbone_lr_mult=args.backbone_lr_mult,
                       weight_decay=args.weight_decay,
                       grad_clip=args.grad_clip, lr_drop_at=args.lr_drop_at, amp=not args.no_amp,
                       workers=args.workers, seed=args.seed, threads=args.threads, log_every=args.log_every,
                       ckpt_every_s=args.ckpt_every_s, data=list(args.data), init=args.init,
                       dark_prob=getattr(args, "dark_prob", 0.0), aspect_jitter=getattr(args, "aspect_jitter", 0.0),
                       enhance_prob=getattr(args, "enhance_prob", 0.0),
                       distill=getattr(args, "distill", ""), distill_weight=getattr(args, "distill_weight", 1.0),
                       distill_response_weight=getattr(args, "distill_response_weight", 0.0),
                       stem_weights=getattr(args, "stem_weights", ""), ban_weights=getattr(args, "ban_weights", ""),
                       box=getattr(args, "box", ""), box_weights=getattr(args, "box_weights", ""),
                       train_only=getattr(args, "train_only", ""),
                       stem_freeze_steps=getattr(args, "stem_freeze_steps", 0),
                       stem_lr_mult=getattr(args, "stem_lr_mult", TrainConfig().stem_lr_mult), val_every=args.val_every,
                       teacher=getattr(args, "teacher", ""), teacher_weight=getattr(args, "teacher_weight", 1.0),
                       gt_weight=getattr(args, "gt_weight", 1.0), depth=getattr(args, "depth", 0),
                       **{name: getattr(args, name) for name in _STAGE_ONLY if hasattr(args, name)})


def _initial_model(cfg: TrainConfig, resumed: nn.Module | None, device: torch.device) -> nn.Module:
    """The resumed model, or the preset built fresh, warm-started from --init and given the --stem-weights, then
    the --ban-weights and --box-weights (which read the stem's projection, so they come last).
    """
    if resumed is not None:
        return resumed
    config = get_preset(cfg.preset)
    config = config.replace(box=cfg.box) if cfg.box else config
    model = build_model(config.replace(depth=cfg.depth) if cfg.depth else config)
    if cfg.init:
        load_matching(model, cfg.init)
    if cfg.stem_weights:
        if not isinstance(model.backbone.stem, NanoTrackStem):
            raise ValueError(f"--stem-weights: preset {cfg.preset!r} has the {model.config.stem!r} stem, "
                             "not nanotrack_v3")
        load_nanotrack_stem(model.backbone.stem, cfg.stem_weights)
    if cfg.ban_weights:
        if model.backbone.ban is None:
            raise ValueError(f"--ban-weights: preset {cfg.preset!r} has match {model.config.match!r}, without ban")
        load_nanotrack_head(model.backbone.ban.head, cfg.ban_weights, model.backbone.stem.neck)
    if cfg.box_weights:
        if model.box is None:
            raise ValueError(f"--box-weights: the model has box {model.config.box!r}, without ban (give --box ban)")
        load_nanotrack_head(model.box.branch, cfg.box_weights, model.backbone.stem.neck)
    return model.to(device)


def _resume_from(args: argparse.Namespace) -> str:
    """The checkpoint to continue, or "" for a new run. A new run needs an empty --out: in another run's folder it
    would overwrite that run's last.pt and history but leave its best.pt, which export would take for this run's.
    """
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a run folder")
    last = out / "last.pt"
    resume = (str(last) if last.is_file() else "") if args.resume == "auto" else args.resume
    if resume and Path(resume).is_dir():
        raise ValueError(f"--resume {resume}: is a folder; give its last.pt, or --resume auto with --out {resume}")
    held = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if held and not (resume and Path(resume).resolve().parent == out.resolve()):
        shown = ", ".join(held[:4]) + (", ..." if len(held) > 4 else "")
        how = "it holds no last.pt to resume" if args.resume == "auto" else "continue that run with --resume auto"
        raise ValueError(f"--out {out} is not empty ({shown}): {how}, or give another --out")
    return resume


def enhancer_stage(cfg: TrainConfig):
    specs = [data_spec.parse_spec(s, data_spec.ENHANCER_KINDS) for s in cfg.data]
    if not specs:
        raise ValueError("enhancer: give at least one --data day=PATH or --data lol=PATH")
    weighted = [text for text, spec in zip(cfg.data, specs) if spec.weight != 1.0]
    if weighted:  # every image of every source is drawn alike: a weight would be ignored
        raise ValueError(f"--data {weighted[0]!r}: the enhancer draws all its images alike and takes no :WEIGHT")
    if cfg.feature_weight > 0 and not cfg.init:
        raise ValueError("enhancer: --feature-weight needs --init, the tracker whose stem reads the crops")
    train, val = stage1.EnhancerData([], []), stage1.EnhancerData([], [])
    for spec in specs:
        if spec.kind == "day":
            t, v = data_spec.split_day_frames(spec)
            train.day.extend(t)
            val.day.extend(v)
        else:
            t, v = data_spec.split_lol(spec)
            train.captured.extend(t)
            val.captured.extend(v)
    pairs = stage1.held_out_pairs(val, cfg.val_pairs) if (val.day or val.captured) else []

    def build(resumed: nn.Module | None, d: Dist) -> Stage:
        model = _initial_model(cfg, resumed, d.device)
        train_only(model, ["mlle"])  # the rest frozen with its statistics: --feature-weight runs the stem
        validate = (lambda m: stage1.image_scores(pairs, lambda ims: stage1.enhance_uint8(m, ims, d.device))
                    ) if pairs else None
        pairs_ds = stage1.EnhancerPairs(train, size=cfg.crop, seed=cfg.seed, mild_prob=cfg.mild_prob)
        return Stage(model, stage1.EnhancerObjective(model, cfg.feature_weight), pairs_ds,
                     validate, "psnr_enhancer")
    return build


def tracker_stage(cfg: TrainConfig):
    from mambatrack_ros.training.validation import load_val_clips, validate_sets

    specs = [data_spec.parse_spec(s, data_spec.TRACKER_KINDS) for s in cfg.data]
    if not specs:
        raise ValueError("tracker: give at least one --data KIND[=PATH][:WEIGHT]")
    named = [(Path(p).name, p, None) for p in cfg.val] + [(f"{Path(p).name}-dark", p, 0) for p in cfg.val_dark]
    if len({name for name, _, _ in named}) < len(named):  # checked before the slow part: loading the data
        raise ValueError(f"tracker: two validation sets share a folder name: {named}")
    sources = [(data_spec.build_tracker_source(s, load_cache), s.weight) for s in specs]
    val_sets = {name: load_val_clips(p, darken_seed=seed)[:cfg.val_seqs or None] for name, p, seed in named}
    val_cfg = TrackerConfig(enhance_mode=cfg.val_enhance)
    pair_cfg = PairConfig(dark_prob=cfg.dark_prob, aspect_jitter=cfg.aspect_jitter)

    def build(resumed: nn.Module | None, d: Dist) -> Stage:
        model = _initial_model(cfg, resumed, d.device)
        model.requires_grad_(True)
        freeze_for_stage2(model)
        if cfg.train_only:
            train_only(model, cfg.train_only.split(","))
        validate = (lambda m: validate_sets(m, val_sets, cfg.val_frames, val_cfg)) if val_sets else None
        if cfg.distill_response_weight > 0 and not cfg.distill:
            raise ValueError("--distill-response-weight needs --distill (the teacher's weights)")
        distill = (StemDistillation(cfg.distill, model.config.embed_dim, response=cfg.distill_response_weight > 0)
                   .to(d.device) if cfg.distill else None)
        if cfg.gt_weight == 0 and not cfg.teacher:
            raise ValueError("--gt-weight 0 needs --teacher: nothing else would be learned")
        teacher = OutputDistillation(cfg.teacher, d.device) if cfg.teacher else None
        objective = TrackerObjective(model, cfg.enhance_prob, distill=distill, distill_weight=cfg.distill_weight,
                                     response_weight=cfg.distill_response_weight, teacher=teacher,
                                     teacher_weight=cfg.teacher_weight, gt_weight=cfg.gt_weight)
        freeze = cfg.stem_freeze_steps > 0
        return Stage(model, objective, PairDataset(sources, pair_cfg, length=10**9, seed=cfg.seed,
                                                   keep_day=distill is not None or teacher is not None), validate,
                     "auc", aux=distill,
                     at_step=stem_schedule(model, cfg.stem_freeze_steps) if freeze else None,
                     scheduled=("model.backbone.stem.",) if freeze else ())
    return build


def _summary(training: dict) -> dict:
    return {"step": training.get("step"), "config": training.get("config"),
            "val": (training.get("history", {}).get("val") or [])[-3:]}


def take_enhancer(model: nn.Module, path: str) -> None:
    """Copy the stage-1 enhancer into `model`; both must have the same enhancer configuration."""
    donor = load_checkpoint(path, device="cpu", expect_preset=model.config.preset)
    mine = {k: v for k, v in model.config.to_dict().items() if k.startswith("mlle_")}
    theirs = {k: v for k, v in donor.config.to_dict().items() if k.startswith("mlle_")}
    if mine != theirs:
        raise CheckpointError(f"{path}: enhancer config {theirs} differs from the tracker's {mine}")
    model.mlle.load_state_dict(donor.mlle.state_dict())


def _read_card(path: str) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:  # a JSON error alone names a line and column, not the file
        raise ValueError(f"--card {path}: {exc}") from None


def _check_export(args: argparse.Namespace, source: dict) -> None:
    """Refuse what would write a wrong release: an enhancer-stage checkpoint (its tracker weights are untrained)
    labelled as a tracker, a folder as the output (save leaves a .tmp there), or over one of its own inputs.
    """
    stage = source.get("training", {}).get("config", {}).get("stage", "tracker")
    if stage != "tracker":
        raise ValueError(f"{args.checkpoint}: is a checkpoint of the {stage!r} stage, its tracker untrained; export "
                         "a tracker-stage checkpoint (--enhancer takes the enhancer of this one)")
    out = Path(args.output)
    if out.is_dir():
        raise ValueError(f"{out}: is a folder; give the release file's name (e.g. {out / 'tiny.pt'})")
    inputs = (args.checkpoint, args.enhancer, args.box_weights)
    if any(out.resolve() == resolve_checkpoint(p).resolve() for p in inputs if p):
        raise ValueError(f"{out}: is an input of this export; write the release to another file")


def export(args: argparse.Namespace) -> Path:
    """Model weights + config + preset + version (+ a card), without optimiser state: small and final."""
    source = read_checkpoint(args.checkpoint, expect_preset=args.preset or None)
    _check_export(args, source)
    card = _read_card(args.card) if args.card else None
    model = load_checkpoint(args.checkpoint, device="cpu", expect_preset=args.preset or None)
    extra = {"trained": source["trained"] if "trained" in source and "training" not in source  # a release file
             else {"tracker": _summary(source.get("training", {}))}}
    if args.box_weights:
        model = with_box_branch(model, args.box_weights, args.box_agreement)
        extra["trained"]["box"] = {"source": Path(args.box_weights).name, "trained": False,
                                   "agreement": args.box_agreement}
    if args.enhancer:
        take_enhancer(model, args.enhancer)
        extra["trained"]["enhancer"] = _summary(read_checkpoint(args.enhancer).get("training", {}))
    if card is not None:
        extra["card"] = card
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, model, extra=extra, half=args.half)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) from {args.checkpoint}")
    return out


def render(args: argparse.Namespace) -> None:
    from mambatrack_ros.synthetic.night_flight import NightFlightConfig
    from mambatrack_ros.training.synthetic_cache import export_sequences, render_cache

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise ValueError(f"{args.out}: is a file, not a cache folder")
    config = NightFlightConfig(fps=args.fps, num_frames=args.frames, target=args.target, out_of_view=args.out_of_view)
    render_cache(args.out, args.seeds, config)
    if args.export:
        print(f"wrote {len(export_sequences(args.out, args.export))} sequences under {args.export}")


def stretch(args: argparse.Namespace) -> None:
    from mambatrack_ros.datasets.stretch import stretch_dataset

    print(f"wrote {len(stretch_dataset(args.source, args.out, args.factor))} sequences under {args.out}")


def sheet(args: argparse.Namespace) -> None:
    import cv2
    import numpy as np

    from mambatrack_ros.training.enhancer_stage import contact_sheet
    from mambatrack_ros.training.sources import read_rgb

    out = Path(args.out)
    if out.is_dir() or not cv2.haveImageWriter(str(out)):
        raise ValueError(f"--out {out}: not an image file name OpenCV can write (e.g. enhancer_sheet.png)")
    files = data_spec.image_files(args.images)
    picked = [files[i] for i in np.linspace(0, len(files) - 1, min(args.count, len(files))).round().astype(int)]
    image, stats = contact_sheet(load_checkpoint(args.checkpoint), [read_rgb(p) for p in picked])
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"--out {out}: OpenCV could not write it")
    means = {k: round(float(np.mean([s[k] for s in stats])), 1) for k in stats[0]}
    print(f"wrote {args.out} ({len(picked)} photos); mean over them: {json.dumps(means)}")


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args = parser().parse_args(argv)
    try:
        helper = {"export": export, "render": render, "sheet": sheet, "stretch": stretch}.get(args.command)
        if helper is not None:
            helper(args)
            return 0
        cfg = _config(args)
        resume = _resume_from(args)
        build = enhancer_stage(cfg) if args.command == "enhancer" else tracker_stage(cfg)
        final = run(cfg, build, resume=resume)
    except (CheckpointError, ValueError, OSError) as exc:
        print(f"mambatrack-train: error: {exc}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        print(f"mambatrack-train: stopped by {exc}; resume with --resume auto", file=sys.stderr)
        return 130
    print(f"done: {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
