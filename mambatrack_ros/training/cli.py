"""`mambatrack-train`: stage 1 (`enhancer`), stage 2 (`tracker`), `export` of a release checkpoint, and the data
helpers `render` (generated flights), `stretch` (shape-validation copies) and `sheet` (an enhancer contact sheet).

Multi-GPU / multi-node: start the same command with `torchrun --nproc_per_node N ...`; on CPU, DDP runs
over gloo. `--resume auto` continues from `<out>/last.pt` when it exists.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import torch
from torch import nn

from mambatrack_ros.model.ban import load_nanotrack_head
from mambatrack_ros.model.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_matching,
    read_checkpoint,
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


def _common(p: argparse.ArgumentParser, stage: str) -> None:
    d = TrainConfig()
    p.add_argument("--preset", default=d.preset, help="model preset (tiny, paper)")
    p.add_argument("--out", default=f"runs/{stage}", help="run folder: checkpoints, history.json, curves.png")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="global batch (split over DDP ranks)")
    p.add_argument("--lr", type=float, default=d.lr if stage == "tracker" else 2e-4)
    p.add_argument("--backbone-lr-mult", type=float, default=d.backbone_lr_mult,
                   help="backbone lr factor (0.1 = the paper's, for a pretrained Vim; 1.0 from scratch)")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip", type=float, default=d.grad_clip if stage == "tracker" else 1.0)
    p.add_argument("--lr-drop-at", type=float, default=d.lr_drop_at, help="fraction of steps where lr x0.1")
    p.add_argument("--no-amp", action="store_true", help="disable mixed precision on GPU")
    p.add_argument("--workers", type=int, default=d.workers, help="data loader processes")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads per process (0: default)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--log-every", type=int, default=d.log_every)
    p.add_argument("--ckpt-every-s", type=float, default=d.ckpt_every_s, help="seconds between last.pt saves")
    p.add_argument("--val-every", type=int, default=d.val_every, help="steps between validations (0: at end)")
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
    enh.add_argument("--crop", type=int, default=128, help="training crop side")
    enh.add_argument("--val-pairs", type=int, default=48, help="held-out pairs scored by PSNR / SSIM")
    enh.add_argument("--feature-weight", type=float, default=0.0,
                     help="weight of the stem-feature term: the frozen stem of --init reads the enhanced crop as "
                          "it reads the normal-light one (0 = L1 only, as stage 1 always was)")
    enh.add_argument("--mild-prob", type=float, default=0.2,
                     help="share of barely darkened pairs (keeps well-lit regions unchanged)")
    trk = sub.add_parser("tracker", help="stage 2: the tracker (L1 5, GIoU 2, focal 1.5)")
    _common(trk, "tracker")
    trk.add_argument("--dark-prob", type=float, default=0.5, help="share of daylight pairs darkened")
    trk.add_argument("--aspect-jitter", type=float, default=0.0,
                     help="log-normal sigma of a stretch of both frames of a pair, so the size head meets new "
                          "target shapes (0 = off)")
    trk.add_argument("--enhance-prob", type=float, default=0.0,
                     help="share of night pairs passed through the frozen enhancer")
    trk.add_argument("--distill", default="", metavar="PTH",
                     help="nanotrackv3.pth: the day teacher whose stem features the student's stem learns on "
                          "darkened crops (pairs with a daylight original only)")
    trk.add_argument("--distill-weight", type=float, default=1.0, help="weight of the distillation loss")
    trk.add_argument("--distill-response-weight", type=float, default=0.0,
                     help="weight of the response-map distillation: the ban aid's foreground map on the night "
                          "crops pulled to the day teacher's (needs --distill and the ban aid; 0 = off)")
    trk.add_argument("--teacher", default="", metavar="CKPT",
                     help="a tracker checkpoint (e.g. the shipped tiny.pt), frozen: on each pair's daylight crops its "
                          "fused features, score and box maps are what the student learns on its own crops")
    trk.add_argument("--teacher-weight", type=float, default=1.0, help="weight of the --teacher terms")
    trk.add_argument("--gt-weight", type=float, default=1.0,
                     help="weight of the ground-truth losses (0 with --teacher: the teacher's answers only)")
    trk.add_argument("--depth", type=int, default=0,
                     help="Vim layers instead of the preset's (0: the preset's); --init fills the first ones")
    trk.add_argument("--stem-weights", default="", metavar="PTH",
                     help="nanotrackv3.pth: load the pretrained stem (presets with the nanotrack_v3 stem)")
    trk.add_argument("--ban-weights", default="", metavar="PTH",
                     help="nanotrackv3.pth: load its head into the ban matching aid (match pixelwise+ban or ban), "
                          "read through the stem's own 1x1 projection")
    trk.add_argument("--box", default="", choices=("", *BOXES),
                     help="the box part instead of the preset's: center (the centre head's towers), ban (NanoTrack "
                          "v3's box branch on the stem maps) or center+ban (both, fused)")
    trk.add_argument("--box-weights", default="", metavar="PTH",
                     help="nanotrackv3.pth: load its box branch into the ban box part (--box ban or center+ban), "
                          "read through the stem's own 1x1 projection")
    trk.add_argument("--train-only", default="", metavar="PARTS",
                     help="comma-separated model parts that train (e.g. box); everything else stays frozen")
    trk.add_argument("--stem-freeze-steps", type=int, default=0, help="steps with the stem frozen at the start")
    trk.add_argument("--stem-lr-mult", type=float, default=TrainConfig().stem_lr_mult,
                     help="the stem's lr factor once it trains")
    trk.add_argument("--val", action="append", default=[], metavar="PATH",
                     help="sequences to score OPE AUC on during training (synthetic cache or sequence folders)")
    trk.add_argument("--val-dark", action="append", default=[], metavar="PATH",
                     help="sequences to score as well darkened, as mambatrack-eval --protocol darkened (seed 0)")
    trk.add_argument("--val-frames", type=int, default=0, help="score only the first N frames (0: all)")
    trk.add_argument("--val-seqs", type=int, default=0, help="score only the first N sequences of each set (0: all)")
    trk.add_argument("--val-enhance", default="never", choices=ENHANCE_MODES,
                     help="the tracker's enhance_mode during validation")
    sheet = sub.add_parser("sheet", help="enhancer contact sheet on unpaired low-light photos")
    sheet.add_argument("checkpoint")
    sheet.add_argument("images", help="a folder of low-light photos (searched recursively)")
    sheet.add_argument("--out", default="enhancer_sheet.png")
    sheet.add_argument("--count", type=int, default=8, help="photos on the sheet (evenly spread)")
    ren = sub.add_parser("render", help="render generated night flights once into a cache folder")
    ren.add_argument("out", help="cache folder (<seed>.npy + <seed>.json)")
    ren.add_argument("--seeds", default="1000:1066", help="FIRST:END (end excluded)")
    ren.add_argument("--fps", type=float, default=30.0)
    ren.add_argument("--frames", type=int, default=100)
    ren.add_argument("--target", default="random", choices=("vehicle", "person", "random"))
    ren.add_argument("--out-of-view", action="store_true", help="the drone looks away once (NaN ground truth)")
    ren.add_argument("--export", default="", help="also write the flights as OTB-layout sequences here")
    st = sub.add_parser("stretch", help="validation copies of sequences stretched wide and tall (target shapes)")
    st.add_argument("source", help="a dataset folder (any layout mambatrack-eval reads)")
    st.add_argument("out", help="where <seq>_wide and <seq>_tall are written (OTB layout)")
    st.add_argument("--factor", type=float, default=2.0)
    exp = sub.add_parser("export", help="strip the training state: a release checkpoint for weights/")
    exp.add_argument("checkpoint")
    exp.add_argument("output")
    exp.add_argument("--preset", default="", help="refuse a checkpoint of another preset")
    exp.add_argument("--card", default="", help="JSON file of facts (data, steps, metrics) stored as 'card'")
    exp.add_argument("--enhancer", default="", help="take the enhancer (mlle.*) from this stage-1 checkpoint")
    exp.add_argument("--half", action="store_true", help="store weights as fp16 (half the file; loaded as fp32)")
    exp.add_argument("--box-weights", default="", help="nanotrackv3.pth: add its box branch, fused with the centre "
                     "head's box by agreement (box: center+ban), untrained")
    exp.add_argument("--box-agreement", type=float, default=ModelConfig.box_agreement,
                     help="with --box-weights: the log size ratio at which the branch's weight falls to 1/e")
    return ap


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
                       gt_weight=getattr(args, "gt_weight", 1.0), depth=getattr(args, "depth", 0))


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


def _resume_path(args: argparse.Namespace) -> str:
    if args.resume == "auto":
        last = Path(args.out) / "last.pt"
        return str(last) if last.is_file() else ""
    return args.resume


def enhancer_stage(args: argparse.Namespace, cfg: TrainConfig):
    specs = [data_spec.parse_spec(s, data_spec.ENHANCER_KINDS) for s in cfg.data]
    if not specs:
        raise SystemExit("mambatrack-train enhancer: give at least one --data day=PATH or --data lol=PATH")
    if args.feature_weight > 0 and not cfg.init:
        raise SystemExit("mambatrack-train enhancer: --feature-weight needs --init, the tracker whose stem reads "
                         "the crops")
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
    pairs = stage1.held_out_pairs(val, args.val_pairs) if (val.day or val.captured) else []

    def build(resumed: nn.Module | None, d: Dist) -> Stage:
        model = _initial_model(cfg, resumed, d.device)
        train_only(model, ["mlle"])  # the rest frozen with its statistics: --feature-weight runs the stem
        validate = (lambda m: stage1.image_scores(pairs, lambda ims: stage1.enhance_uint8(m, ims, d.device))
                    ) if pairs else None
        pairs_ds = stage1.EnhancerPairs(train, size=args.crop, seed=cfg.seed, mild_prob=args.mild_prob)
        return Stage(model, stage1.EnhancerObjective(model, args.feature_weight), pairs_ds,
                     validate, "psnr_enhancer")
    return build


def tracker_stage(args: argparse.Namespace, cfg: TrainConfig):
    from mambatrack_ros.training.validation import load_val_clips, validate_sets

    specs = [data_spec.parse_spec(s, data_spec.TRACKER_KINDS) for s in cfg.data]
    if not specs:
        raise SystemExit("mambatrack-train tracker: give at least one --data KIND[=PATH][:WEIGHT]")
    sources = [(data_spec.build_tracker_source(s, load_cache), s.weight) for s in specs]
    named = [(Path(p).name, p, None) for p in args.val] + [(f"{Path(p).name}-dark", p, 0) for p in args.val_dark]
    if len({name for name, _, _ in named}) < len(named):
        raise SystemExit(f"mambatrack-train tracker: two validation sets share a folder name: {named}")
    val_sets = {name: load_val_clips(p, darken_seed=seed)[:args.val_seqs or None] for name, p, seed in named}
    val_cfg = TrackerConfig(enhance_mode=args.val_enhance)
    pair_cfg = PairConfig(dark_prob=cfg.dark_prob, aspect_jitter=cfg.aspect_jitter)

    def build(resumed: nn.Module | None, d: Dist) -> Stage:
        model = _initial_model(cfg, resumed, d.device)
        model.requires_grad_(True)
        freeze_for_stage2(model)
        if cfg.train_only:
            train_only(model, cfg.train_only.split(","))
        validate = (lambda m: validate_sets(m, val_sets, args.val_frames, val_cfg)) if val_sets else None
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


def export(args: argparse.Namespace) -> Path:
    """Model weights + config + preset + version (+ a card), without optimiser state: small and final."""
    model = load_checkpoint(args.checkpoint, device="cpu", expect_preset=args.preset or None)
    source = read_checkpoint(args.checkpoint)
    extra = {"trained": source["trained"] if "trained" in source and "training" not in source  # a release file
             else {"tracker": _summary(source.get("training", {}))}}
    if args.box_weights:
        model = with_box_branch(model, args.box_weights, args.box_agreement)
        extra["trained"]["box"] = {"source": Path(args.box_weights).name, "trained": False,
                                   "agreement": args.box_agreement}
    if args.enhancer:
        take_enhancer(model, args.enhancer)
        extra["trained"]["enhancer"] = _summary(read_checkpoint(args.enhancer).get("training", {}))
    if args.card:
        extra["card"] = json.loads(Path(args.card).read_text())
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, model, extra=extra, half=args.half)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) from {args.checkpoint}")
    return out


def render(args: argparse.Namespace) -> None:
    from mambatrack_ros.synthetic.night_flight import NightFlightConfig
    from mambatrack_ros.training.synthetic_cache import export_sequences, render_cache

    first, _, end = args.seeds.partition(":")
    seeds = list(range(int(first), int(end))) if end else [int(first)]
    config = NightFlightConfig(fps=args.fps, num_frames=args.frames, target=args.target, out_of_view=args.out_of_view)
    render_cache(args.out, seeds, config)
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

    files = data_spec.image_files(args.images)
    picked = [files[i] for i in np.linspace(0, len(files) - 1, min(args.count, len(files))).round().astype(int)]
    image, stats = contact_sheet(load_checkpoint(args.checkpoint), [read_rgb(p) for p in picked])
    cv2.imwrite(args.out, cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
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
        build = enhancer_stage(args, cfg) if args.command == "enhancer" else tracker_stage(args, cfg)
        final = run(cfg, build, resume=_resume_path(args))
    except (CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"mambatrack-train: error: {exc}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        print(f"mambatrack-train: stopped by {exc}; resume with --resume auto", file=sys.stderr)
        return 130
    print(f"done: {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
