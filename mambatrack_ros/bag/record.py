"""``mambatrack-record``: record live topics to a bag (a topic list, or all), until SIGINT or ``--duration``.

Subscriptions are raw (the CDR bytes go to the bag undecoded), created as topics appear on the graph, with
the publishers' QoS (reliable only when every publisher is, latched only when every publisher is), the
rule ``ros2 bag record`` follows so that it matches every publisher. Record time is the receive time on the
node's clock: system time, or bag time from /clock with ``--use-sim-time``; then, as ``ros2 bag record``,
nothing is subscribed before the first /clock (a message stamped 0 would start the bag in 1970). The look
for new topics and ``--duration`` run on the steady clock either way: sim time may stand still.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from mambatrack_ros.bag.io import BagError, BagThread, message_class, typestore
from mambatrack_ros.cli_args import positive_float

log = logging.getLogger(__name__)

SKIPPED_BY_ALL = ("/rosout", "/parameter_events")


def subscriber_qos(node: Node, topic: str) -> QoSProfile:
    """A QoS that matches every current publisher of ``topic``."""
    pubs = node.get_publishers_info_by_topic(topic)
    reliable = bool(pubs) and all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs)
    latched = bool(pubs) and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class BagRecorder:
    """Records topics seen by ``node`` into a new bag at ``path``; callbacks run on the node's executor.

    ``topics=None`` records every topic (except /rosout and /parameter_events); otherwise the listed ones,
    each subscribed once it has a publisher. ``on_message(topic, record_ns, raw)`` sees every message.
    """

    def __init__(self, node: Node, path: str | Path, topics: Sequence[str] | None = None, *,
                 storage: str = "mcap", discovery_period: float = 0.2,
                 on_message: Callable[[str, int, bytes], None] | None = None) -> None:
        self.node = node
        self.topics = None if topics is None else [t if t.startswith("/") else "/" + t for t in topics]
        self.counts: dict[str, int] = {}
        self._on_message = on_message
        self._subs: dict[str, object] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._bag = BagThread(Path(path), storage)
        self.discover()
        self._timer = node.create_timer(discovery_period, self.discover, clock=Clock(clock_type=ClockType.STEADY_TIME))

    @property
    def subscribed(self) -> list[str]:
        return sorted(t for t, sub in self._subs.items() if sub is not None)

    def discover(self) -> None:
        """Subscribe to wanted topics that have appeared since the last look (on sim time, once /clock has come)."""
        if self.node.get_clock().now().nanoseconds == 0:
            return
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self._subs or not self._wanted(topic):
                continue
            if not self.node.get_publishers_info_by_topic(topic):
                # Only subscribers so far (the node's init_roi, say): the QoS must follow the publisher,
                # or a volatile reader made now would miss a latched message published before it matched.
                continue
            self._subs[topic] = None  # decided once: recorded from now on, or refused with one warning
            if len(types) != 1:
                log.warning("topic %s has several types %s; not recorded", topic, types)
                continue
            if types[0] not in typestore().types:
                log.warning("topic %s not recorded: no message definition of %s is known", topic, types[0])
                continue
            try:
                cls = message_class(types[0])
            except BagError as err:
                log.warning("topic %s not recorded: %s", topic, err)
                continue
            self._bag.add_topic(topic, types[0])
            self.counts[topic] = 0
            self._subs[topic] = self.node.create_subscription(
                cls, topic, lambda raw, t=topic: self._record(t, raw), subscriber_qos(self.node, topic), raw=True)
            log.info("recording %s (%s)", topic, types[0])

    def _wanted(self, topic: str) -> bool:
        return topic not in SKIPPED_BY_ALL if self.topics is None else topic in self.topics

    def _record(self, topic: str, raw: bytes) -> None:
        stamp = self.node.get_clock().now().nanoseconds
        with self._lock:
            if self._closed:
                return
            self._bag.write_raw(topic, stamp, raw)
            self.counts[topic] += 1
        if self._on_message is not None:
            self._on_message(topic, stamp, raw)

    def close(self) -> None:
        """Stop recording and finish the bag (call with the executor stopped, or from its thread)."""
        with self._lock:
            self._closed = True
        self.node.destroy_timer(self._timer)
        for sub in self._subs.values():
            if sub is not None:
                self.node.destroy_subscription(sub)
        self._bag.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mambatrack-record", description=__doc__.split("\n\n")[0])
    p.add_argument("topics", nargs="*", help="topics to record")
    p.add_argument("-a", "--all", action="store_true",
                   help="record every topic but /rosout and /parameter_events (/clock too, as ros2 bag record -a; "
                        "mambatrack-play skips it while it publishes its own)")
    p.add_argument("-o", "--output", type=Path, required=True, help="bag folder to create")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    p.add_argument("-d", "--duration", type=positive_float, help="stop after this many seconds (of steady time)")
    p.add_argument("--use-sim-time", action="store_true",
                   help="stamp with /clock time instead of system time; nothing is recorded before the first /clock")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    full = list(sys.argv if argv is None else ["mambatrack-record", *argv])
    args = build_parser().parse_args(remove_ros_args(full)[1:])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if bool(args.topics) == args.all:
        print("mambatrack-record: error: give topics to record, or --all (not both)", file=sys.stderr)
        return 2
    rclpy.init(args=full, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("mambatrack_record",
                parameter_overrides=[Parameter("use_sim_time", value=True)] if args.use_sim_time else [])
    try:
        recorder = BagRecorder(node, args.output, None if args.all else args.topics, storage=args.storage)
    except BagError as err:
        print(f"mambatrack-record: error: {err}", file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()
        return 1
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    spinner = threading.Thread(target=_spin, args=(executor,), daemon=True)
    spinner.start()
    print(f"recording {'all topics' if args.all else ' '.join(args.topics)} to {args.output}"
          f"{' from the first /clock on' if args.use_sim_time else ''}", flush=True)
    started = time.monotonic()
    stop.wait(args.duration)
    executor.shutdown(timeout_sec=2.0)
    spinner.join(timeout=5.0)
    recorder.close()
    node.destroy_node()
    rclpy.try_shutdown()
    counts = ", ".join(f"{t} {n}" for t, n in sorted(recorder.counts.items())) or "nothing"
    print(f"recorded {time.monotonic() - started:.1f} s to {args.output}: {counts}", flush=True)
    return 0


def _spin(executor: SingleThreadedExecutor) -> None:
    try:
        executor.spin()
    except ExternalShutdownException:
        pass


if __name__ == "__main__":
    sys.exit(main())
