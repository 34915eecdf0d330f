"""Selective scan speed: the sequential reference against the compiled CPU kernel.

Prints, per thread count and shape, the forward (inference, no autograd), forward with autograd and backward
times of both paths and the speed-ups, as medians and as best runs, plus the forward max abs error.
Reference and fast runs are interleaved round by round so that both see the same load on a shared machine;
the load average is printed too (on a busy machine, 2-thread runs also wait for the second thread to be
scheduled, which the best runs mostly leave out).

    .venv/bin/python benchmarks/bench_scan.py                 # 2 threads, then 1; Vim-S and language shapes
    .venv/bin/python benchmarks/bench_scan.py --threads 2 --rounds 3
"""
from __future__ import annotations

import argparse
import os
import statistics
import time
from dataclasses import dataclass
from typing import Callable

import torch

from mambatrack_ros.model.selective_scan import _FastScan, fast_scan_available, fast_scan_error, selective_scan_ref


@dataclass(frozen=True)
class Shape:
    name: str
    batch: int
    dim: int
    length: int
    d_state: int
    groups: int = 0  # 0: B, C as (B, N, L); else (B, G, N, L)


SHAPES = (
    Shape("Vim-S, one direction", 1, 768, 320, 16),
    Shape("Vim-S, both directions fused (G=2)", 1, 1536, 320, 16, groups=2),
    Shape("language encoder (mamba-130m)", 1, 1536, 16, 16),
)


def make_inputs(s: Shape, seed: int = 0) -> tuple:
    """Inputs shaped and scaled like a Mamba layer at init (softplus dt in ~[1e-3, 0.1], A = -(1..N))."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(s.batch, s.dim, s.length, generator=g)
    delta = torch.randn(s.batch, s.dim, s.length, generator=g) * 0.5
    A = -torch.arange(1, s.d_state + 1, dtype=torch.float32).repeat(s.dim, 1)
    bc_shape = (s.batch, s.groups, s.d_state, s.length) if s.groups else (s.batch, s.d_state, s.length)
    B = torch.randn(*bc_shape, generator=g)
    C = torch.randn(*bc_shape, generator=g)
    D = torch.ones(s.dim)
    z = torch.randn(s.batch, s.dim, s.length, generator=g)
    delta_bias = torch.rand(s.dim, generator=g) * -4.0 - 2.5  # softplus(-6.5 .. -2.5) ~ 1.5e-3 .. 0.08
    return u, delta, A, B, C, D, z, delta_bias, True


def fast(*args):
    return _FastScan.apply(*args)


def timed(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def fwd_bwd_ms(scan: Callable, args: tuple) -> tuple[float, float]:
    """(forward with autograd, backward) ms of one training-style call."""
    leaves = [a.detach().clone().requires_grad_(True) if isinstance(a, torch.Tensor) else a for a in args]
    t0 = time.perf_counter()
    out = scan(*leaves)
    t1 = time.perf_counter()
    out.backward(torch.ones_like(out))
    t2 = time.perf_counter()
    return (t1 - t0) * 1e3, (t2 - t1) * 1e3


def bench_shape(s: Shape, rounds: int, fast_per_round: int) -> None:
    args = make_inputs(s)
    with torch.no_grad():
        err = (selective_scan_ref(*args) - fast(*args)).abs().max().item()
    kinds = ("ref_inf", "fast_inf", "ref_fwd", "ref_bwd", "fast_fwd", "fast_bwd")
    times: dict[str, list[float]] = {k: [] for k in kinds}
    for _ in range(rounds):
        with torch.no_grad():
            times["ref_inf"].append(timed(lambda: selective_scan_ref(*args)))
            for _ in range(fast_per_round):
                times["fast_inf"].append(timed(lambda: fast(*args)))
        f, b = fwd_bwd_ms(selective_scan_ref, args)
        times["ref_fwd"].append(f)
        times["ref_bwd"].append(b)
        for _ in range(fast_per_round):
            f, b = fwd_bwd_ms(fast, args)
            times["fast_fwd"].append(f)
            times["fast_bwd"].append(b)
    med = {k: statistics.median(v) for k, v in times.items()}
    best = {k: min(v) for k, v in times.items()}
    shape = f"B={s.batch} D={s.dim} L={s.length} N={s.d_state}" + (f" G={s.groups}" if s.groups else "")
    print(f"\n{s.name} ({shape}); forward max abs error {err:.2e}")
    print(f"  {'':20s}{'median: ref ms':>15s}{'fast ms':>9s}{'speed-up':>9s}{'best: ref ms':>14s}{'fast ms':>9s}"
          f"{'speed-up':>9s}")
    for label, key in (("forward (no grad)", "inf"), ("forward (autograd)", "fwd"), ("backward", "bwd")):
        cells = ""
        for stat in (med, best):
            r, f = stat[f"ref_{key}"], stat[f"fast_{key}"]
            cells += f"{r:15.2f}{f:9.3f}{r / f:8.1f}x" if stat is med else f"{r:14.2f}{f:9.3f}{r / f:8.1f}x"
        print(f"  {label:20s}{cells}")
    print(f"  ({rounds} reference / {rounds * fast_per_round} fast runs)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--rounds", type=int, default=7, help="reference runs per shape (median)")
    parser.add_argument("--fast-per-round", type=int, default=5, help="fast runs per reference run")
    opts = parser.parse_args()
    t0 = time.perf_counter()
    if not fast_scan_available():
        raise SystemExit(f"no compiled kernel to compare: {fast_scan_error()}")
    print(f"fast kernel loaded in {time.perf_counter() - t0:.3f} s; "
          f"torch {torch.__version__}, CPU capability {torch.backends.cpu.get_cpu_capability()}")
    for threads in opts.threads:
        torch.set_num_threads(threads)
        print(f"\n=== {torch.get_num_threads()} thread(s); load average {os.getloadavg()[0]:.1f} "
              f"on {os.cpu_count()} CPUs ===")
        for s in SHAPES:
            bench_shape(s, opts.rounds, opts.fast_per_round)
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
