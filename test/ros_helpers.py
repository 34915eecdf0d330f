"""Helpers for tests that run ROS nodes in child processes and talk to them over DDS from the test.

``RosClient`` owns its own rclpy context (so several test modules can use one each in the same pytest run)
and spins it in a background thread; ``Collector`` gathers messages of one topic (bounded); ``NodeProcess``
starts ``sys.executable ...`` with the conftest environment, captures its log output to a file and stops it
with SIGINT. Nothing here mocks ROS: every message crosses the real middleware.
"""
from __future__ import annotations

import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions

from mambatrack_ros.demo.child import LoggedChild

if TYPE_CHECKING:
    import numpy as np

REPO = Path(__file__).resolve().parents[1]


def wait_until(predicate: Callable[[], Any], timeout: float, interval: float = 0.02, what: str = "condition") -> Any:
    """Poll until ``predicate()`` is truthy and return it; AssertionError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


class Collector:
    """Messages of one subscription with their receive time (``time.time_ns()``), newest last, bounded."""

    def __init__(self, maxlen: int) -> None:
        self._items: deque[tuple[int, Any]] = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.total = 0
        self.subscription: Any = None

    def _on_message(self, msg: Any) -> None:
        with self._cond:
            self._items.append((time.time_ns(), msg))
            self.total += 1
            self._cond.notify_all()

    @property
    def messages(self) -> list[Any]:
        with self._cond:
            return [msg for _, msg in self._items]

    @property
    def timed(self) -> list[tuple[int, Any]]:
        with self._cond:
            return list(self._items)

    def clear(self) -> None:
        with self._cond:
            self._items.clear()

    def wait_for(self, predicate: Callable[[Any], bool] = lambda m: True, timeout: float = 10.0,
                 what: str = "a matching message") -> Any:
        """The first collected message (oldest first) that satisfies ``predicate``, waiting up to ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for _, msg in self._items:
                    if predicate(msg):
                        return msg
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what} "
                                         f"({self.total} messages received)")
                self._cond.wait(left)


class RosClient:
    """A test-side node in a private rclpy context, spun by a background thread."""

    def __init__(self, name: str = "test_client") -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name=f"{name}-spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # context shut down under the executor at close()
            if self.context.ok():
                raise

    def __enter__(self) -> RosClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(timeout=5.0)

    def publisher(self, msg_type: type, topic: str, qos: QoSProfile | int = 10):
        return self.node.create_publisher(msg_type, topic, qos)

    def collect(self, msg_type: type, topic: str, qos: QoSProfile | int = 10, maxlen: int = 1000) -> Collector:
        collector = Collector(maxlen)
        collector.subscription = self.node.create_subscription(msg_type, topic, collector._on_message, qos)
        return collector

    def stop_collecting(self, collector: Collector) -> None:
        self.node.destroy_subscription(collector.subscription)

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = 15.0) -> None:
        wait_until(lambda: publisher.get_subscription_count() >= count, timeout,
                   what=f"{count} subscriber(s) on {publisher.topic_name}")

    def wait_for_publishers(self, topic: str, count: int = 1, timeout: float = 15.0) -> None:
        wait_until(lambda: self.node.count_publishers(topic) >= count, timeout,
                   what=f"{count} publisher(s) on {topic}")

    def call(self, srv_type: type, name: str, request: Any, timeout: float = 15.0) -> Any:
        """Call a service and return its response (AssertionError on timeout)."""
        client = self.node.create_client(srv_type, name)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise AssertionError(f"service {name} not available after {timeout:.1f} s")
            done = threading.Event()
            future = client.call_async(request)
            future.add_done_callback(lambda _: done.set())
            if not done.wait(timeout):
                raise AssertionError(f"service {name} did not answer within {timeout:.1f} s")
            return future.result()
        finally:
            self.node.destroy_client(client)


class NodeProcess(LoggedChild):
    """A Python child process (``sys.executable *args``) with stdout+stderr captured to ``log_path``."""

    def __init__(self, args: Sequence[str], log_path: Path, env: dict[str, str] | None = None,
                 cwd: Path = REPO) -> None:
        super().__init__(args, log_path, env, cwd)

    def __enter__(self) -> NodeProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def mark(self) -> int:
        """An offset into the log; pass it to ``wait_for_log`` to look only at what comes after."""
        return self.log_path.stat().st_size

    def wait_for_log(self, pattern: str, timeout: float = 30.0, start: int = 0) -> re.Match:
        """The first match of regex ``pattern`` in the log after offset ``start``; fails early if the child died."""
        regex = re.compile(pattern)

        def found() -> re.Match | None:
            match = regex.search(self.log_text(start))
            if match is None and not self.running:
                raise AssertionError(f"process exited ({self.proc.returncode}) before logging {pattern!r}:\n"
                                     f"{self.log_text()[-4000:]}")
            return match

        try:
            return wait_until(found, timeout, interval=0.05, what=f"log line {pattern!r}")
        except AssertionError as err:
            raise AssertionError(f"{err}\n--- log tail ---\n{self.log_text()[-4000:]}") from None

    def rss_bytes(self) -> int:
        """Resident memory of the child from /proc (Linux)."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise AssertionError("VmRSS not found")


def random_checkpoint(directory: Path, preset: str = "tiny", seed: int = 0) -> str:
    """A random-weight checkpoint, so node tests do not depend on trained weights."""
    import torch

    from mambatrack_ros.model.checkpoint import save_checkpoint
    from mambatrack_ros.model.mambatrack import build_model
    from mambatrack_ros.model.presets import get_preset

    torch.manual_seed(seed)
    path = Path(directory) / f"{preset}_random.pt"
    save_checkpoint(path, build_model(get_preset(preset)))
    return str(path)


def moving_square_box(i: int, height: int = 240, width: int = 320) -> tuple[float, float, float, float]:
    """Where ``moving_square(i, height, width)`` draws its square: (x, y, w, h) in pixels of that frame."""
    sx, sy = width / 320, height / 240
    return ((60 + 4 * i) * sx, 100 * sy, 40 * sx, 40 * sy)


def moving_square(i: int, height: int = 240, width: int = 320) -> "np.ndarray":
    """A textured RGB frame with a bright 40x40 square (at x = 60 + 4i, y = 100 in 320x240 units)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(7)
    frame = rng.integers(20, 90, (240, 320, 3), dtype=np.uint8)
    x, y, w, h = (int(v) for v in moving_square_box(i))
    frame[y:y + h, x:x + w] = (230, 200, 60)
    if (height, width) != (240, 320):
        frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_NEAREST)
    return frame
