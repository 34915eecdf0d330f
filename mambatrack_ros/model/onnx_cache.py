"""Exported ONNX graphs kept between runs, so a node or command starts without re-exporting them.

Why: exporting the stem, the ``ban`` aid and the head took about 2 s of a node's 5 s start on this 2-core machine,
and the export gives the same graph every time for the same weights and code. A graph is stored under a key that
covers everything the export reads: the part's name, class, structure and weights, the example input shapes, the
source of ``mambatrack_ros/model`` and torch's version. Any change there is a new key, so a stale graph is never
used; an unreadable one is exported again. A graph cut at its selective scans is kept as its pieces
(``onnx_segments.pack``), so a start does not import onnx to cut it again.

Where: ``$MAMBATRACK_CACHE_DIR/onnx`` if that is set (empty: no cache), else ``$XDG_CACHE_HOME/mambatrack_ros/onnx``
or ``~/.cache/mambatrack_ros/onnx``. At most ``MAX_GRAPHS`` graphs are kept, the least recently used go first.
"""
from __future__ import annotations

import functools
import hashlib
import logging
import os
import sys
import tempfile
from pathlib import Path

import torch
from torch import Tensor, nn

log = logging.getLogger(__name__)

CACHE_ENV = "MAMBATRACK_CACHE_DIR"
MAX_GRAPHS = 60  # about 12 checkpoints' worth (5 parts each, 0.3-1.3 MB a graph)
_warned_unwritable = False


def cache_dir() -> Path | None:
    """The folder graphs are kept in, or None when the cache is turned off (``MAMBATRACK_CACHE_DIR=``)."""
    if CACHE_ENV in os.environ:
        chosen = os.environ[CACHE_ENV].strip()
        return Path(chosen).expanduser() / "onnx" if chosen else None
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(base) / "mambatrack_ros" / "onnx"


@functools.lru_cache(maxsize=1)
def _source_digest() -> str:
    """The model code's digest: an edited module must not reuse a graph exported from the old one."""
    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def graph_key(module: nn.Module, examples: tuple[Tensor, ...], name: str) -> str:
    """A digest of everything ``torch.onnx.export`` reads to make ``module``'s graph."""
    digest = hashlib.sha256()
    cls = type(module)
    for text in (name, f"{_importable_name(cls.__module__)}.{cls.__qualname__}", repr(module), torch.__version__,
                 _source_digest(), repr([tuple(x.shape) for x in examples])):
        digest.update(text.encode())
        digest.update(b"\0")
    for key, value in module.state_dict().items():
        value = value.detach().to("cpu").contiguous()
        digest.update(f"{key}:{value.dtype}:{tuple(value.shape)}".encode())
        digest.update(value.view(-1).view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    return digest.hexdigest()[:32]


def _importable_name(module: str) -> str:
    """The name a module run by ``python -m`` (as ``__main__``: the install step) has when imported, so that the
    graphs it stores are the ones a node looks up.
    """
    spec = getattr(sys.modules.get(module), "__spec__", None) if module == "__main__" else None
    return spec.name if spec is not None else module


def load(key: str) -> bytes | None:
    """The stored graph for ``key``, or None (no cache, not stored yet, or unreadable)."""
    folder = cache_dir()
    if folder is None:
        return None
    path = folder / f"{key}.onnx"
    try:
        graph = path.read_bytes()
    except OSError:
        return None
    try:
        os.utime(path)  # recently used: the last to be pruned
    except OSError:  # a read-only cache still serves its graphs
        pass
    return graph


def store(key: str, graph: bytes) -> None:
    """Keep ``graph`` under ``key`` (written whole, then renamed, so a reader never sees half a file)."""
    global _warned_unwritable
    folder = cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, suffix=".part", delete=False) as tmp:
            tmp.write(graph)
        os.replace(tmp.name, folder / f"{key}.onnx")
        _prune(folder)
    except OSError as exc:
        if not _warned_unwritable:
            _warned_unwritable = True
            log.warning("cannot keep exported ONNX graphs in %s (%s): every start exports them again; set %s to a "
                        "writable folder, or to nothing to turn the cache off", folder, exc, CACHE_ENV)


def _prune(folder: Path) -> None:
    graphs = []
    for path in folder.glob("*.onnx"):
        try:
            graphs.append((path.stat().st_mtime, path))
        except OSError:  # removed by another process meanwhile
            continue
    for _, old in sorted(graphs, reverse=True)[MAX_GRAPHS:]:
        old.unlink(missing_ok=True)
