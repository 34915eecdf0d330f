"""The network's convolutional parts run by onnxruntime, for inference on the CPU.

Why: at batch 1, eager PyTorch spends most of a small convolutional network's time between its ops, and
onnxruntime runs the same graph 3-4 times faster (the NanoTrack v3 stem on a 256 crop: 5.7 against 21.5 ms
on this loaded 2-core machine). Exported are the visual stem, the centre head's towers, the ``ban`` box branch,
the fused path (``MambaTrack.fuse``: the matching aids, the Vim layers and the CMM) and the enhancer; the graphs
with selective scans are cut at them, and the compiled scan kernel runs the scans (``onnx_segments``).

The graphs are exported from the weights just loaded, when the tracker loads its checkpoint, so nothing has to
be kept in step with the ``.pt`` file; ``onnx_cache`` keeps them between runs under a key of those weights and
this code (an export takes about 2 s, a cached graph milliseconds). A part that fails to export stays in torch,
with the reason logged.
"""
from __future__ import annotations

import io
import logging
import time
import warnings
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from mambatrack_ros.model import onnx_cache, onnx_segments
from mambatrack_ros.model.onnx_segments import SegmentedPart
from mambatrack_ros.types import RUNTIMES

log = logging.getLogger(__name__)


class OnnxPart(nn.Module):
    """Stands in for a frozen module: same tensors in and out, run by an onnxruntime session."""

    def __init__(self, session: object, name: str) -> None:
        super().__init__()
        self.session, self.name = session, name
        self._inputs = [value.name for value in session.get_inputs()]

    def forward(self, *xs: Tensor) -> Tensor:
        feeds = {name: x.detach().float().contiguous().numpy() for name, x in zip(self._inputs, xs)}
        (out,) = self.session.run(None, feeds)
        return torch.from_numpy(out)

    def extra_repr(self) -> str:
        return f"{self.name}, onnxruntime"


def export_part(module: nn.Module, examples: tuple[Tensor, ...], name: str,
                threads: int) -> tuple[OnnxPart | SegmentedPart, bool]:
    """``module`` run by onnxruntime, and whether its graph came from the cache. The batch of each input stays
    dynamic, and the height and width of an image (one graph for template and search crops). A module with
    selective scans is cut at them (``onnx_segments``). Idle intra-op threads sleep instead of spinning, as
    torch's do here (OMP PASSIVE).
    """
    key = onnx_cache.graph_key(module, examples, name)
    graph = onnx_cache.load(key)
    if graph is not None:
        try:
            return _part(graph, threads, name), True
        except Exception as exc:  # a truncated or foreign file: onnx and onnxruntime raise their own types
            log.warning("%s: the cached ONNX graph does not load (%s: %s); exporting it again", name,
                        type(exc).__name__, exc)
    try:  # before tracing: torch's exporter traces the whole module, then fails for want of onnx
        import onnx  # noqa: F401
    except ImportError as exc:
        raise OnnxMissing(str(exc)) from exc
    buffer = io.BytesIO()
    names = [f"x{i}" for i in range(len(examples))]
    axes = {n: {0: "batch", 2: "height", 3: "width"} if x.dim() == 4 else {0: "batch"} for n, x in zip(names, examples)}
    with warnings.catch_warnings():  # the TorchScript exporter is deprecated; the new one needs onnxscript
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), examples, buffer, input_names=names, dynamic_axes=axes, dynamo=False)
    graph = buffer.getvalue()
    if onnx_segments.SCAN_TYPE.encode() in graph:  # only a scan node names the op; split parses the graph once
        graph = onnx_segments.pack(*onnx_segments.split(graph))
    part = _part(graph, threads, name)
    onnx_cache.store(key, graph)
    return part, False


class OnnxMissing(ImportError):
    """A part's graph is not in the cache, and exporting it needs the ``onnx`` package, which is not installed."""


def _part(graph: bytes, threads: int, name: str) -> OnnxPart | SegmentedPart:
    """An ONNX graph's session, or the pieces of one cut at its scans (``onnx_segments.pack``)."""
    if graph.startswith(onnx_segments.PACKED):
        return SegmentedPart(graph, lambda piece: _session(piece, threads), name)
    return OnnxPart(_session(graph, threads), name)


class SizeGuard(nn.Module):
    """An exported image part for inputs whose sides are multiples of ``multiple``, ``module`` itself for any other:
    the export fixed the padding that the sides it traced needed (none).
    """

    def __init__(self, part: nn.Module, module: nn.Module, multiple: int) -> None:
        super().__init__()
        self.part, self.module, self.multiple = part, module, multiple

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        return self.part(x) if h % self.multiple == 0 and w % self.multiple == 0 else self.module(x)


def _session(graph: bytes, threads: int) -> object:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    return ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])


@dataclass(frozen=True)
class _Swap:
    """One part to export: the module, its example inputs, and how the exported part takes its place."""

    module: nn.Module
    examples: tuple[Tensor, ...]
    install: Callable[[nn.Module], None]
    inside: str | None = None
    """A part whose graph holds this one too: when that part is swapped, this one is not exported."""


def _swaps(model: nn.Module) -> dict[str, _Swap]:
    """What ``use_onnxruntime`` exports, in order: the fused path first, while the parts it reads are still torch's."""
    cfg = model.config
    feat = torch.zeros(1, cfg.embed_dim, cfg.feat_size, cfg.feat_size)
    side = cfg.template_size // cfg.stride
    template = torch.zeros(1, cfg.embed_dim, side, side)
    crop = torch.zeros(1, 3, cfg.search_size, cfg.search_size)

    def replaced(name: str, *examples: Tensor, inside: str | None = None) -> _Swap:
        """The submodule at ``name``, whose exported part takes its place there."""
        parent, _, attr = name.rpartition(".")
        return _Swap(model.get_submodule(name), examples,
                     lambda part: setattr(model.get_submodule(parent), attr, part), inside)

    swaps = {"fuse": _Swap(_Fuse(model), (template, feat, torch.zeros(1, cfg.embed_dim)),
                           lambda part: setattr(model, "fuse_runner", part)),
             "backbone.stem": replaced("backbone.stem", crop),
             "head.ctr": replaced("head.ctr", feat)}
    if "center" in cfg.box_parts:
        swaps["head.offset"] = replaced("head.offset", feat)
        swaps["head.size"] = replaced("head.size", feat)
    if model.box is not None:
        swaps["box"] = replaced("box", template, feat)
    if model.backbone.ban is not None:
        swaps["backbone.ban"] = replaced("backbone.ban", template, feat, inside="fuse")
    # the enhancer pads its sides to multiples of 4 x mlle_scale, fixed in the trace
    swaps["mlle"] = _Swap(model.mlle, (crop,),
                          lambda part: setattr(model, "mlle", SizeGuard(part, model.mlle, 4 * cfg.mlle_scale)))
    return swaps


def use_onnxruntime(model: nn.Module, runtime: str = "auto") -> list[str]:
    """Swap a CPU ``MambaTrack``'s parts for onnxruntime sessions, in place; the names swapped.

    For inference only: the swapped model has no trainable stem or head. ``torch`` or a CUDA model swaps
    nothing.
    """
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if runtime == "torch" or next(model.parameters()).device.type != "cpu":
        return []
    try:
        import onnxruntime  # noqa: F401
    except ImportError as exc:
        (log.warning if runtime == "onnxruntime" else log.info)(
            "onnxruntime is not installed (%s): the whole network runs in torch, slower on the CPU", exc)
        return []
    start, threads = time.perf_counter(), torch.get_num_threads()
    swapped, cached, unexported = [], 0, []
    for name, swap in _swaps(model).items():
        if swap.inside in swapped:
            continue
        try:
            part, from_cache = export_part(swap.module, swap.examples, name, threads)
        except OnnxMissing:
            unexported.append(name)
            continue
        except Exception as exc:  # the exporter and onnxruntime raise many types; torch still runs the part
            log.warning("%s stays in torch: its onnxruntime export failed (%s: %s)", name, type(exc).__name__, exc)
            continue
        swap.install(part)
        swapped.append(name)
        cached += from_cache
    if unexported:
        log.warning("%s stay in torch, slower: their ONNX graphs are not in the cache, and exporting them needs the "
                    "onnx package: pip install onnx", ", ".join(unexported))
    log.info("onnxruntime runs %s (%d threads; %d of %d graphs from the cache, %.1f s)",
             ", ".join(swapped) or "nothing", threads, cached, len(swapped), time.perf_counter() - start)
    return swapped


class _Fuse(nn.Module):
    """``MambaTrack.fuse`` as a module to export. Its submodules are the parts the path reads, so the graph's cache
    key changes with their weights only.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.backbone, self.cmm = model.backbone, model.cmm
        object.__setattr__(self, "_fuse", model.fuse)  # not a submodule: the head and enhancer are not in this graph

    def forward(self, template_feat: Tensor, search_feat: Tensor, text_feat: Tensor) -> Tensor:
        return self._fuse(template_feat, search_feat, text_feat)


def main(argv: list[str] | None = None) -> int:
    """Export a checkpoint's graphs into the cache now, as ``make venv`` does for the shipped weights, so that the
    first node start on a new machine reads them instead of exporting (about 2 s of a cold start here).
    """
    import argparse

    from mambatrack_ros.model.checkpoint import load_checkpoint

    p = argparse.ArgumentParser(prog="python -m mambatrack_ros.model.onnx_parts", description=main.__doc__)
    p.add_argument("checkpoint", nargs="?", default="tiny", help="a preset's shipped weights or a .pt (default tiny)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    swapped = use_onnxruntime(load_checkpoint(args.checkpoint, device="cpu").eval())
    folder = onnx_cache.cache_dir()
    where = f"in {folder}" if folder else f"(no cache: {onnx_cache.CACHE_ENV} is empty)"
    print(f"{len(swapped)} graphs of {args.checkpoint!r} {where}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
