"""``mambatrack_node`` / ``mambatrack_lifecycle_node`` (and ``python -m mambatrack_ros.node [--lifecycle]``).

Stops cleanly on SIGINT or SIGTERM at any moment: rclpy's own signal handler would shut the context down
under the worker (its next publish fails) and under the executor, so this module handles the signals
itself. While loading (imports, model) a signal interrupts at once, or at the end of an import of compiled
modules; once running it only sets a flag, the spin loop sees it within ``SPIN_PERIOD_S``, and the worker is
stopped before the context goes away.
Exit codes: 0 stopped, 1 could not start (the reason on one line), 2 bad command line.
"""
from __future__ import annotations

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from mambatrack_ros.runtime_threads import prepare_environment

SPIN_PERIOD_S = 0.1
LINGER_S = 0.3  # after the shutdown transition: time for its service answer to leave before the node goes


class Interrupted(BaseException):
    """Raised by the signal handler while loading. Not KeyboardInterrupt: CPython remembers a
    KeyboardInterrupt that passed through C-run code (torch's start-up runs some) and then ends the process
    by SIGINT (exit code -2) however the exception was handled.
    """


class StopSignal:
    """SIGINT / SIGTERM: ``Interrupted`` until ``defer()``, then only ``requested`` (checked by the loop)."""

    def __init__(self) -> None:
        self.requested = False
        self._deferred = False
        self._holding = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: object) -> None:
        self.requested = True
        if not self._holding:
            self._interrupt()

    def _interrupt(self) -> None:
        if not self._deferred:
            self._deferred = True  # once: a second signal must not interrupt the teardown
            raise Interrupted

    @contextmanager
    def held(self) -> Iterator[None]:
        """A signal inside only takes effect at its end. For imports of compiled modules: torch's runs C++
        that calls back into Python, and an exception raised there ends the process by std::terminate (rc -6).
        """
        self._holding = True
        try:
            yield
        finally:
            self._holding = False
        if self.requested:
            self._interrupt()

    def defer(self) -> None:
        self._deferred = True


def command_line_error(argv: list[str]) -> str | None:
    """Why the command line cannot work (unknown arguments, a params file that is not there), or None."""
    from rclpy.utilities import remove_ros_args

    ros = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    for flag, value in zip(ros, ros[1:]):
        if flag == "--params-file" and not Path(value).is_file():
            return f"params file {value} not found"
    try:
        extra = remove_ros_args(argv)[1:]
    except RuntimeError as err:  # RCLInvalidROSArgsError, UnknownROSArgsError: rcl's text is the reason
        return f"unknown or invalid ROS arguments: {err}"
    if extra:
        return f"unrecognized arguments: {' '.join(extra)} (node options go after --ros-args, e.g. -p name:=value)"
    return None


def main(args: list[str] | None = None, managed: bool = False) -> int:
    prepare_environment()  # before torch is imported
    stop = StopSignal()
    argv = list(sys.argv if args is None else args)
    prog = Path(argv[0]).name if argv else "mambatrack_node"
    node = None
    try:
        with stop.held():
            import rclpy
            import rclpy.logging
            from rclpy.signals import SignalHandlerOptions

            from mambatrack_ros.node.shm import clean_dead_segments

        if "--lifecycle" in argv:  # python -m mambatrack_ros.node --lifecycle
            argv.remove("--lifecycle")
            managed = True
        problem = command_line_error(argv)
        if problem is not None:
            print(f"{prog}: error: {problem}", file=sys.stderr)
            return 2
        freed = clean_dead_segments()  # before this process's own participant exists
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        if freed:
            rclpy.logging.get_logger("mambatrack").info(
                f"removed {freed / 2**20:.0f} MiB of Fast DDS shared memory left in /dev/shm by killed processes")
        with stop.held():
            from mambatrack_ros.node.node import MambaTrackNode  # after init: torch import is slow, fail fast

        node = MambaTrackNode(managed=managed)
        if not managed:
            node.start()
    except (Interrupted, KeyboardInterrupt):
        _teardown(node, None)
        if "rclpy.logging" in sys.modules:
            _logger(node).info("mambatrack stopped while starting")
        else:  # the signal came inside rclpy's import: the line rclpy would print
            print("[INFO] [mambatrack]: mambatrack stopped while starting", file=sys.stderr, flush=True)
        return 0
    except Exception as err:  # bad parameters, a checkpoint that does not load, CUDA requested but absent
        import traceback

        # ValueError: a parameter; RuntimeError: CheckpointError or CUDA absent. Their text says it all.
        detail = "" if isinstance(err, (ValueError, RuntimeError)) else "\n" + traceback.format_exc()
        _logger(node).fatal(f"cannot start: {type(err).__name__}: {err}{detail}")
        _teardown(node, None)
        return 1
    stop.defer()
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        while not stop.requested and not node.finalized.is_set():
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
        if node.finalized.is_set():
            executor.spin_once(timeout_sec=LINGER_S)
    finally:
        logger = _logger(node)
        _teardown(node, executor)
    logger.info("mambatrack stopped")
    return 0


def _logger(node):
    """The node's logger, which names its namespace (``uav1.mambatrack``), so two drones' trackers sharing a
    console can be told apart; the bare name before the node exists.
    """
    import rclpy.logging

    return node.get_logger() if node is not None else rclpy.logging.get_logger("mambatrack")


def _teardown(node, executor) -> None:
    """Worker first, then executor, node and context: nothing publishes on a context that is gone."""
    rclpy = sys.modules.get("rclpy")  # absent when a signal interrupted its import: nothing to shut down
    if rclpy is None or not hasattr(rclpy, "try_shutdown"):
        return
    if node is not None:
        node.close()
    if executor is not None:
        executor.shutdown()
    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown()


def lifecycle_main(args: list[str] | None = None) -> int:
    """``mambatrack_lifecycle_node``: the managed node, unconfigured until a manager configures it."""
    return main(args, managed=True)


if __name__ == "__main__":
    sys.exit(main())
