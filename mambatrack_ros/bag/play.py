"""``mambatrack-play BAG``: publish a bag onto the live ROS graph at its recorded rate, like ``ros2 bag play``.

Messages go out as their recorded CDR bytes (no decoding), paced by their record times divided by
``--rate``, with /clock (rosgraph_msgs/Clock) so nodes started with ``use_sim_time:=true`` run on bag
time. QoS: reliable, keep-last 10 (as ``ros2 bag play`` offers by default), ``--best-effort`` for the image
topics; String and RegionOfInterest topics are offered transient-local (latched), so a node that asks for
a latched prompt (our node does) matches, and one that subscribes late still gets the last prompt.

Topics that cannot be played are left out with one warning each: a type with no Python class here, and a
recorded /clock while the player publishes its own (the two would send ROS time back and forth).
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock

from mambatrack_ros.bag import topics as T
from mambatrack_ros.bag.io import BagError, BagMessage, BagReader, message_class
from mambatrack_ros.cli_args import in_range, non_negative_float, positive_float
from mambatrack_ros.node.shm import segment_bytes
from msg_adapters import make_clock

log = logging.getLogger(__name__)

LATCHED_TYPES = (T.STRING_TYPE, T.ROI_TYPE)
CLOCK_TOPIC = "/clock"


def publisher_qos(msgtype: str, best_effort_images: bool = False) -> QoSProfile:
    if msgtype in LATCHED_TYPES:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    reliability = (ReliabilityPolicy.BEST_EFFORT if best_effort_images and msgtype in T.IMAGE_TYPES
                   else ReliabilityPolicy.RELIABLE)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=reliability,
                      durability=DurabilityPolicy.VOLATILE)


@dataclass
class PlayStats:
    published: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0
    max_lag_ms: float = 0.0
    """Largest delay of a publish behind its schedule (the machine could not keep up when large)."""


class BagPlayer:
    """Publishes a bag's messages from ``node``; ``play()`` blocks until done or ``stop()``.

    ``remap`` renames topics (bag name -> graph name). ``on_publish(message, wall_ns)`` is called right
    after each publish, e.g. to measure end-to-end latency against the node's outputs.

    ``lead_s``: wall seconds added between a prompt / ROI that precedes the first image and that image. A
    freshly matched reliable reader can get its first sample a few hundred ms late; a ROI that lands after
    the first frames starts the track on a later frame with the first frame's box.
    """

    def __init__(self, node: Node, reader: BagReader, *, rate: float = 1.0, topics: Sequence[str] | None = None,
                 remap: dict[str, str] | None = None, clock: bool = True, clock_hz: float = 40.0,
                 best_effort_images: bool = False, lead_s: float = 0.0) -> None:
        if not in_range(rate, positive=True):
            raise ValueError(f"rate={rate!r}: must be a finite number > 0")
        if not in_range(lead_s, positive=False):
            raise ValueError(f"lead_s={lead_s!r}: must be a finite number >= 0")
        self.lead_s = float(lead_s)
        if clock and not in_range(clock_hz, positive=True):
            raise ValueError(f"clock_hz={clock_hz!r}: must be a finite number > 0")
        self.node, self.reader, self.rate = node, reader, float(rate)
        chosen = list(reader.topics) if topics is None else list(topics)
        self.remap = dict(remap or {})
        for topic in [*chosen, *self.remap]:
            reader.require(topic)
        classes = self._playable(chosen, clock)
        self.topics = list(classes)
        self._stop = threading.Event()
        self._segment_bytes = segment_bytes()
        self._oversize_warned: set[str] = set()
        self._clock_period = 1.0 / clock_hz if clock else None
        self._clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, 10) if clock else None
        self._pubs = {t: node.create_publisher(cls, self.remap.get(t, t),
                                               publisher_qos(reader.topics[t], best_effort_images))
                      for t, cls in classes.items()}

    def _playable(self, chosen: Sequence[str], clock: bool) -> dict[str, type]:
        """The rclpy class of each chosen topic that can be played, warning once for each left out; BagError
        when none of them has a message (a --loop over nothing would spin forever).
        """
        classes = {}
        for topic in dict.fromkeys(chosen):
            if clock and self.remap.get(topic, topic) == CLOCK_TOPIC:
                log.warning("%s not played: the player publishes its own /clock, and the recorded one between its "
                            "ticks would send ROS time back and forth (--no-clock plays the recorded one)", topic)
                continue
            try:
                classes[topic] = message_class(self.reader.topics[topic])
            except BagError as err:
                log.warning("%s not played: %s", topic, err)
        if not any(self.reader.counts[t] for t in classes):
            raise BagError(f"bag {self.reader.path}: nothing to play, no messages on a playable topic of "
                           f"{', '.join(chosen)}; it has: {self.reader.describe()}")
        return classes

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    @property
    def image_topics(self) -> list[str]:
        return [t for t in self.topics if self.reader.topics[t] in T.IMAGE_TYPES]

    def wait_for_subscribers(self, timeout: float, topics: Sequence[str] | None = None) -> list[str]:
        """Wait until each of ``topics`` (default: the image topics) has a subscriber; returns those without."""
        wanted = list(topics) if topics is not None else self.image_topics
        unknown = sorted(set(wanted) - set(self._pubs))
        if unknown:
            raise BagError(f"cannot wait for subscribers of {unknown}: not among the played topics {self.topics}")
        deadline = time.monotonic() + timeout
        while True:
            missing = [t for t in wanted if self._pubs[t].get_subscription_count() == 0]
            if not missing or time.monotonic() >= deadline or self._stop.is_set():
                return missing
            self._publish_clock(self.reader.start_ns)  # a recorder on sim time subscribes from the first /clock on
            time.sleep(0.05)

    def _check_size(self, msg: BagMessage) -> None:
        """One warning per topic whose messages do not fit the shared-memory segment (lost silently over UDP)."""
        if len(msg.raw) > self._segment_bytes and msg.topic not in self._oversize_warned:
            self._oversize_warned.add(msg.topic)
            log.warning("%s: a %d-byte message is larger than the %d-byte Fast DDS shared-memory segment "
                        "(FASTRTPS_DEFAULT_PROFILES_FILE=%s): it goes over UDP and may be lost without a word; raise "
                        "<segment_size> in a copy of the profile above it, in every process", msg.topic, len(msg.raw),
                        self._segment_bytes, os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "unset"))

    def _publish_clock(self, bag_ns: int) -> None:
        if self._clock_pub is not None:
            self._clock_pub.publish(make_clock(bag_ns))

    def play(self, on_publish: Callable[[BagMessage, int], None] | None = None) -> PlayStats:
        stats = PlayStats(published={t: 0 for t in self.topics})
        wall0 = bag0 = None
        last_clock = 0.0
        images = self.image_topics
        commands = [t for t in self.topics if self.reader.topics[t] in LATCHED_TYPES]
        msg_ns = 0  # stamp of the last message published
        for msg in self.reader.messages(self.topics):
            if wall0 is None:
                wall0, bag0 = time.monotonic(), msg.stamp_ns
            if msg.topic in images and not any(stats.published[t] for t in images) \
                    and any(stats.published[t] for t in commands):
                wall0 += self.lead_s  # the first image, after a prompt / ROI
            due = wall0 + (msg.stamp_ns - bag0) / 1e9 / self.rate
            while (now := time.monotonic()) < due and not self._stop.is_set():
                if self._clock_period is not None and now - last_clock >= self._clock_period:
                    # max: during a lead the clock holds at the last message instead of going back
                    self._publish_clock(max(msg_ns, bag0 + int((now - wall0) * self.rate * 1e9)))
                    last_clock = now
                time.sleep(min(due - now, self._clock_period or 0.05))
            if self._stop.is_set():
                break
            stats.max_lag_ms = max(stats.max_lag_ms, (time.monotonic() - due) * 1e3)
            msg_ns = msg.stamp_ns
            self._publish_clock(msg_ns)
            self._check_size(msg)
            self._pubs[msg.topic].publish(msg.raw)
            stats.published[msg.topic] += 1
            if on_publish is not None:
                on_publish(msg, time.time_ns())
        stats.seconds = 0.0 if wall0 is None else time.monotonic() - wall0
        return stats


def parse_remap(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        src, sep, dst = item.partition(":=")
        if not (src and sep and dst):
            raise argparse.ArgumentTypeError(f"remap {item!r}: expected FROM:=TO")
        out[src] = dst
    return out


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(our arguments, the ``--ros-args ... [--]`` sections). Only the sections go to rclpy: rcl reads any
    other FROM:=TO word as a (deprecated) remap of its own, and ``remove_ros_args`` drops it, which left
    ``--remap /camera/image:=/cam`` without its value.
    """
    ours: list[str] = []
    ros: list[str] = []
    in_ros = False
    for word in argv:
        in_ros = in_ros or word == "--ros-args"
        (ros if in_ros else ours).append(word)
        in_ros = in_ros and word != "--"
    return ours, ros


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mambatrack-play", description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path, help="rosbag2 folder, or a .mcap / .db3 file")
    p.add_argument("-r", "--rate", type=positive_float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--topics", nargs="+", help="play only these topics (default: all)")
    p.add_argument("--remap", nargs="+", action="extend", default=[], metavar="FROM:=TO",
                   help="publish the bag's topic FROM under the name TO")
    p.add_argument("--no-clock", action="store_true",
                   help="do not publish /clock (a /clock recorded in the bag is then played)")
    p.add_argument("--clock-hz", type=positive_float, default=40.0, help="/clock rate between messages (default 40)")
    p.add_argument("--best-effort", action="store_true", help="offer the image topics best effort")
    p.add_argument("--wait-subscribers", type=non_negative_float, default=0.0, metavar="SECONDS",
                   help="first wait up to this long until the --wait-topics have a subscriber (/clock holds at the "
                        "bag's start meanwhile)")
    p.add_argument("--wait-topics", nargs="+", help="topics --wait-subscribers waits for (default: the image topics)")
    p.add_argument("--lead", type=non_negative_float, default=0.5, metavar="SECONDS",
                   help="wait this long between a prompt / ROI that precedes the first image and that image "
                        "(default 0.5: the node must have the ROI before its frame)")
    p.add_argument("--loop", action="store_true",
                   help="play the bag again and again until interrupted (/clock goes back to its start each time)")
    p.add_argument("--linger", type=non_negative_float, default=0.5, metavar="SECONDS",
                   help="keep the publishers up this long after the last message (reliable delivery)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    prog, *rest = sys.argv if argv is None else ["mambatrack-play", *argv]
    ours, ros = split_ros_args(rest)
    args = build_parser().parse_args(ours)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        remap = parse_remap(args.remap)
        reader = BagReader(args.bag)
    except (BagError, argparse.ArgumentTypeError) as err:
        print(f"mambatrack-play: error: {err}", file=sys.stderr)
        return 1
    # rclpy's own handler would shut the context down under a publish (RCLError: publisher's context is
    # invalid): until the player exists a signal is a KeyboardInterrupt, then it only stops the player
    rclpy.init(args=[prog, *ros], signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    node = Node("mambatrack_play")
    try:
        player = BagPlayer(node, reader, rate=args.rate, topics=args.topics, remap=remap,
                           clock=not args.no_clock, clock_hz=args.clock_hz, best_effort_images=args.best_effort,
                           lead_s=args.lead)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, frame: player.stop())
        if args.wait_subscribers > 0:
            missing = player.wait_for_subscribers(args.wait_subscribers, args.wait_topics)
            if missing:
                log.warning("no subscriber after %.1f s on %s; playing anyway", args.wait_subscribers, missing)
        print(f"playing {args.bag} at rate {args.rate:g}{' in a loop' if args.loop else ''}: {reader.describe()}",
              flush=True)
        stats = player.play()
        while args.loop and not player.stopped:
            stats = player.play()
        if player.stopped:
            print("mambatrack-play: interrupted", file=sys.stderr)
            return 0 if args.loop else 130  # a loop ends no other way
        time.sleep(args.linger)
    except (BagError, ValueError) as err:
        print(f"mambatrack-play: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mambatrack-play: interrupted", file=sys.stderr)
        return 0 if args.loop else 130
    finally:
        reader.close()
        node.destroy_node()
        rclpy.try_shutdown()
    counts = ", ".join(f"{t} {n}" for t, n in stats.published.items())
    print(f"played {sum(stats.published.values())} messages in {stats.seconds:.1f} s ({counts}); "
          f"largest lag behind schedule {stats.max_lag_ms:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
