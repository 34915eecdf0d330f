r"""``mambatrack-eval``: run trackers on a benchmark folder (plain and/or darkened) and write the report.

Example::

    mambatrack-eval --dataset ../shared/data/tracking --tracker mambatrack:tiny \
        --tracker nano:../shared/data/models/nanotrack_v2 --tracker mil --protocol both --jobs 2 --out eval_out

Results land in ``OUT/results/<tag>/<tracker>/<seq>.txt`` (rerunning resumes), reports in
``OUT/report/<tag>/``; ``<tag>`` is the dataset name, ``-dark<seed>`` for the darkened-day protocol and
``-first<N>`` with ``--max-frames``. With several darkening seeds (``--darken-seed 0,1,2``) each seed has its own
report and ``<dataset>-dark0+1+2`` pools them. ``--start-jitter 0,1,2`` runs every protocol once per seed from a
first box moved by up to a pixel (``runner.jittered_start``), tagged ``-jit<seed>``, and pools those too
(``-jit0+1+2``). The overall tables are also printed to stdout.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mambatrack_ros.cli_args import argument_type
from mambatrack_ros.datasets.sequences import Sequence, load_dataset
from mambatrack_ros.evaluation.report import (
    TrackerEvaluation,
    evaluate_folder,
    markdown_report,
    pool_runs,
    write_report,
)
from mambatrack_ros.evaluation.runner import RunOptions, run_tracker
from mambatrack_ros.evaluation.trackers import TrackerSpec, check_available, parse_tracker_spec
from mambatrack_ros.runtime_threads import add_threads_argument, apply_threads

log = logging.getLogger("mambatrack_ros.evaluation")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mambatrack-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, type=Path, help="benchmark root (layout detected) or one sequence")
    p.add_argument("--dataset-name", default="", help="name for tables and the attribute scheme "
                   "(UAVDark135, UAVDark70, DarkTrack2021, NAT2021, NAT2021-L); default: the folder's name")
    p.add_argument("--tracker", action="append", required=True, metavar="SPEC",
                   type=argument_type(parse_tracker_spec, "tracker spec"),
                   help="mambatrack[:CKPT][,OPTION=VALUE..][,language=on|off][,name=..] (OPTION: a tracker option, "
                        "e.g. enhance=never, device=cpu, score_threshold=0.2) | nano[:DIR] | nano3[:DIR] | mil | "
                        "csrt | kcf | results:DIR[,name=..]  (repeat for several)")
    p.add_argument("--protocol", choices=("plain", "darkened", "both"), default="plain",
                   help="darkened: frames darkened by datasets.darken with a fixed seed per sequence")
    p.add_argument("--darken-seed", type=parse_seeds, default=[0], metavar="SEED[,SEED..]",
                   help="base seed of the darkened-day protocol; several (0,1,2) run it once per seed and add a "
                        "report pooled over them, since one darkening of a small set is one roll of its luck")
    p.add_argument("--start-jitter", type=parse_seeds, default=[], metavar="SEED[,SEED..]",
                   help="run each protocol once per seed from a first box moved by up to a pixel per side, and "
                        "pool them: a deterministic tracker's AUC hangs on rounding, so one run is one roll of it")
    p.add_argument("--sequences", default="", help="comma-separated subset of sequence names")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each sequence")
    p.add_argument("--jobs", type=int, default=1, help="sequences tracked in parallel processes")
    add_threads_argument(p)  # with --jobs N > 1, 0 shares the CPUs between the N processes
    p.add_argument("--invalid-gt", choices=("exclude", "pysot"), default="exclude",
                   help="frames without a valid ground-truth box: dropped (got10k) or counted as pysot does")
    p.add_argument("--out", type=Path, default=Path("eval_out"))
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def parse_seeds(text: str) -> list[int]:
    """``--darken-seed``, ``--start-jitter``: one seed or distinct comma-separated seeds."""
    try:
        seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a seed or seeds such as 0,1,2, got {text!r}") from None
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"a seed is given twice in {text!r}")
    return seeds


def _select(sequences: list[Sequence], names: str) -> list[Sequence]:
    if not names:
        return sequences
    wanted = [n.strip() for n in names.split(",") if n.strip()]
    by_name = {s.name: s for s in sequences}
    unknown = [n for n in wanted if n not in by_name]
    if unknown:
        raise ValueError(f"--sequences: unknown {unknown}; the dataset has {sorted(by_name)[:10]}")
    return [by_name[n] for n in wanted]


def _names(dataset: str, seeds: list[int], jitters: list[int], max_frames: int | None) -> tuple[str, str]:
    """(folder tag, report title) of a protocol: plain (no darkening seeds) or darkened with one seed or several
    pooled, from the ground truth's first box or from jittered ones (one seed, or several pooled).
    """
    def tagged(prefix: str, values: list[int]) -> str:
        return f"-{prefix}{'+'.join(map(str, values))}" if values else ""

    def seeds_text(values: list[int]) -> str:
        return f"{'seed' if len(values) == 1 else 'pooled over seeds'} {', '.join(map(str, values))}"

    tag = dataset + tagged("dark", seeds) + tagged("jit", jitters) + (f"-first{max_frames}" if max_frames else "")
    notes = ([f"darkened, {seeds_text(seeds)}"] if seeds else []) + (
        [f"start jittered, {seeds_text(jitters)}"] if jitters else [])
    return tag, dataset + (f" ({'; '.join(notes)})" if notes else "")


def run_protocol(sequences: list[Sequence], specs: list[TrackerSpec], dataset: str, options: RunOptions,
                 args: argparse.Namespace) -> list[TrackerEvaluation]:
    """Run, score and report one protocol; prints its overall table and returns its evaluations."""
    tag, title = _names(dataset, [] if options.darken_seed is None else [options.darken_seed],
                        [] if options.start_jitter is None else [options.start_jitter], options.max_frames)
    results = args.out / "results" / tag
    evaluations = []
    for spec in specs:
        run_tracker(spec, sequences, results, options, jobs=args.jobs, progress=not args.no_progress,
                    threads=args.threads)
        folder = Path(spec.target) if spec.kind == "results" else results / spec.name
        evaluations.append(evaluate_folder(spec.name, folder, sequences, options.max_frames, args.invalid_gt))
    _report(args.out / "report" / tag, title, evaluations)
    return evaluations


def run_starts(sequences: list[Sequence], dataset: str, darken_seed: int | None,
               args: argparse.Namespace) -> list[TrackerEvaluation]:
    """One protocol from the ground truth's first box, or once per ``--start-jitter`` seed and pooled."""
    jitters = args.start_jitter or [None]
    runs = {f"start {jitter}": run_protocol(sequences, args.tracker, dataset, RunOptions(
        darken_seed=darken_seed, max_frames=args.max_frames, start_jitter=jitter), args) for jitter in jitters}
    if len(runs) == 1:
        return next(iter(runs.values()))
    pooled = pool_runs(runs)
    tag, title = _names(dataset, [] if darken_seed is None else [darken_seed], args.start_jitter, args.max_frames)
    _report(args.out / "report" / tag, title, pooled)
    return pooled


def _report(folder: Path, title: str, evaluations: list[TrackerEvaluation]) -> None:
    write_report(folder, title, evaluations)
    sys.stdout.write(markdown_report(title, evaluations, per_sequence=False) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        if args.max_frames is not None and args.max_frames < 2:
            raise ValueError(f"--max-frames must be >= 2, got {args.max_frames}")
        apply_threads(args.threads)
        for spec in args.tracker:
            check_available(spec)
        names = [s.name for s in args.tracker]
        if len(set(names)) != len(names):
            raise ValueError(f"two trackers share a name in {names}; add ,name=LABEL to one")
        sequences = _select(load_dataset(args.dataset, args.dataset_name or None), args.sequences)
        dataset = args.dataset_name or args.dataset.resolve().name
        if args.protocol != "darkened":
            run_starts(sequences, dataset, None, args)
        if args.protocol != "plain":
            dark = {f"seed {seed}": run_starts(sequences, dataset, seed, args) for seed in args.darken_seed}
            if len(dark) > 1:
                tag, title = _names(dataset, args.darken_seed, args.start_jitter, args.max_frames)
                _report(args.out / "report" / tag, title, pool_runs(dark))
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
        print(f"mambatrack-eval: error: {exc}", file=sys.stderr)
        return 2
    print(f"reports in {args.out / 'report'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
