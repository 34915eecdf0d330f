"""Entry points of the tracking commands: the thread environment first, then the command's module (torch).

OpenMP reads OMP_WAIT_POLICY once, when torch loads it, so `prepare_environment` must run before any module
that imports torch; each command's module is therefore imported only here, inside its entry point.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable

from mambatrack_ros.runtime_threads import prepare_environment


def _command(module: str) -> Callable[[], int]:
    def run() -> int:
        prepare_environment()
        return importlib.import_module(module).main()

    run.__doc__ = f"`{module}.main` after `prepare_environment()`."
    return run


info = _command("mambatrack_ros.model.info")
replay = _command("mambatrack_ros.bag.replay")
demo = _command("mambatrack_ros.demo.demo")
evaluate = _command("mambatrack_ros.evaluation.cli")
