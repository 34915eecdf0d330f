"""Per-module CPU latency, frames per second and peak memory of the model presets.

    .venv/bin/python benchmarks/bench_model.py                 # both presets, one thread (the package's)
    .venv/bin/python benchmarks/bench_model.py --preset tiny --iters 50
    .venv/bin/python benchmarks/bench_model.py --runtime onnxruntime   # onnxruntime around the scans, as the tracker

Each preset runs in its own process so that its peak RSS is its own. Weights are random (speed does not
depend on them), and the presets' own box branch (the shipped tiny.pt adds the `ban` box branch: +2.5 ms a frame).
With ``--runtime onnxruntime`` the rows marked [torch] call modules the tracker only runs inside an onnxruntime
graph (the Vim layers, the aids and the CMM are in the fused path's graph). The figures depend on the machine and
on its load: say which machine and how loaded.
"""
from __future__ import annotations

import argparse
import logging
import os
import resource
import statistics
import subprocess
import sys
import time
from typing import Callable

from mambatrack_ros.runtime_threads import apply_threads, prepare_environment

prepare_environment()  # before torch is imported, as the commands do
import torch  # noqa: E402

from mambatrack_ros.model import build_model, get_preset  # noqa: E402
from mambatrack_ros.model.onnx_parts import use_onnxruntime  # noqa: E402
from mambatrack_ros.model.selective_scan import fast_scan_available  # noqa: E402


def median_ms(fn: Callable[[], object], iters: int, warmup: int = 2) -> tuple[float, float]:
    """Median wall time and median process CPU time (all threads) of one call, in ms.

    On a shared machine the wall time includes waiting for a core; the CPU time does not, so it shows
    what the call costs (wall time on an idle machine lies between CPU time / threads and CPU time).
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(iters):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - w0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def ban_rows(encoder: torch.nn.Module, feat_z: torch.Tensor, search: torch.Tensor,
             iters: int) -> dict[str, tuple[float, float]]:
    """The ``ban`` aid alone, at batch 1 and at a re-detection frame's 3 crops (the lost search and 2 windows)."""
    feat_x = encoder.stem(search)
    rows = {}
    for batch in (1, 3):
        z, x = feat_z.expand(batch, -1, -1, -1), feat_x.expand(batch, -1, -1, -1)
        rows[f"ban matching aid, batch {batch}"] = median_ms(lambda z=z, x=x: encoder.ban(z, x), iters)
    return rows


def bench(preset: str, iters: int, threads: int, runtime: str) -> None:
    threads = apply_threads(threads)
    torch.manual_seed(0)
    logging.basicConfig(level=logging.ERROR)
    model = build_model(get_preset(preset)).eval()
    runs_on = "onnxruntime" if use_onnxruntime(model, runtime) else "torch"
    cfg = model.config
    template = torch.rand(1, 3, cfg.template_size, cfg.template_size) * 0.3
    search = torch.rand(1, 3, cfg.search_size, cfg.search_size) * 0.3
    rss_built = rss_mb()
    n_z = cfg.num_template_tokens
    with torch.inference_mode():
        text = model.encode_prompt("a white car driving on the road at night")
        feat_z = model.template_features(template)
        tokens = model.backbone(feat_z, search)
        fused = model.cmm(tokens[:, n_z:], tokens[:, :n_z], text)
        s = cfg.feat_size
        feat = fused[:, : cfg.num_search_tokens].transpose(1, 2).reshape(1, -1, s, s).contiguous()
        feat_x = model.backbone.stem(search)

        slow = max(1, iters // 10)
        rows = {
            "language prompt (once per prompt)": median_ms(lambda: model.encode_prompt("a white car"), slow),
            f"MLLE template {cfg.template_size}x{cfg.template_size} (once)": median_ms(
                lambda: model.enhance(template), slow),
            f"MLLE search {cfg.search_size}x{cfg.search_size}": median_ms(lambda: model.enhance(search), slow),
            f"stem, search {cfg.search_size}x{cfg.search_size}": median_ms(lambda: model.backbone.stem(search), iters),
            f"stem, template {cfg.template_size}x{cfg.template_size}": median_ms(
                lambda: model.backbone.stem(template), iters),
            "visual encoder (stem + Vim, 320 tokens)": median_ms(lambda: model.backbone(feat_z, search), iters),
            **(ban_rows(model.backbone, feat_z, search, iters) if model.backbone.ban is not None else {}),
            "CMM": median_ms(lambda: model.cmm(tokens[:, n_z:], tokens[:, :n_z], text), iters),
            "fused path (Vim + aids + CMM, in track)": median_ms(
                lambda: model.fuse(feat_z, feat_x, text), iters),
            f"head + decode (box: {cfg.box})": median_ms(lambda: model.maps(feat, feat_z, feat_x), iters),
            "track (a frame: template features cached)": median_ms(lambda: model.track(feat_z, search, text), iters),
            "enhance(search) + track": median_ms(lambda: model.track(feat_z, model.enhance(search), text), slow),
        }
    if runs_on == "onnxruntime":
        inside = ("visual encoder", "ban matching aid", "CMM")
        rows = {(f"{name} [torch]" if name.startswith(inside) else name): v for name, v in rows.items()}
    scan = "compiled CPU kernel" if fast_scan_available() else "REFERENCE (slow) scan"
    load = os.getloadavg()[0]
    print(f"\n== preset {preset}: {threads} threads, torch {torch.__version__}, scan: {scan}, "
          f"runtime: {runs_on}, load average {load:.1f} on {os.cpu_count()} CPUs")
    print(f"{'':<50} {'wall ms':>9} {'cpu ms':>9}")
    for name, (wall, cpu) in rows.items():
        print(f"{name:<50} {wall:9.2f} {cpu:9.2f}")
    fwd = rows["track (a frame: template features cached)"][0]
    enh = rows["enhance(search) + track"][0]
    print(f"{'frames/s (wall) without enhancement':<50} {1e3 / fwd:9.1f}")
    print(f"{'frames/s (wall) with MLLE on every search':<50} {1e3 / enh:9.1f}")
    print(f"{'RSS after build / peak':<50} {rss_built:6.0f} / {rss_mb():.0f} MB")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=["tiny", "paper"], help="one preset, in this process")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--threads", type=int, default=0, help="0 (default) = the package's default, one")
    parser.add_argument("--runtime", choices=["torch", "onnxruntime"], default="torch",
                        help="what runs the network around its scans (TrackerConfig.runtime)")
    args = parser.parse_args()
    if args.preset:
        bench(args.preset, args.iters, args.threads, args.runtime)
        return 0
    for preset, iters in (("tiny", args.iters), ("paper", max(3, args.iters // 5))):
        cmd = [sys.executable, __file__, "--preset", preset, "--iters", str(iters), "--threads", str(args.threads),
               "--runtime", args.runtime]
        subprocess.run(cmd, check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
