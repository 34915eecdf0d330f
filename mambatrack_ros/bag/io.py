"""rosbag2 reading and writing (sqlite3 and mcap) on `rosbags`, with rclpy message classes.

Bags hold CDR bytes made by `rclpy.serialization.serialize_message`, so the bag tools, the node and the
tests share one set of message classes (and `msg_adapters`). rosbags only supplies the container and the
message definitions written into it: standard types from its Jazzy type store, vision_msgs from the .msg
files the vision_msgs build installed (no type store ships them).

Every failure to read or write a bag is a `BagError` naming the bag and what is wrong with it.
"""
from __future__ import annotations

import importlib
import logging
import os
import queue
import sys
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from rclpy.serialization import deserialize_message, serialize_message
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

log = logging.getLogger(__name__)

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
# Packages whose definitions no rosbags type store has; registered from their installed .msg files.
_EXTRA_PACKAGES = ("vision_msgs",)


class BagError(RuntimeError):
    """A bag that cannot be opened, read or written; the message names the bag and the reason."""


@dataclass(frozen=True)
class BagMessage:
    topic: str
    msgtype: str
    """rosbag2 type name, e.g. ``sensor_msgs/msg/Image``."""
    stamp_ns: int
    """The bag's record time of the message (not its header stamp)."""
    raw: bytes


def msg_dir(package: str) -> Path:
    """Installed ``share/<package>/msg`` found through the ament index (AMENT_PREFIX_PATH, then this
    interpreter's prefix, which is where a venv install of the ROS wheels puts it).
    """
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    for prefix in prefixes:
        marker = Path(prefix, "share", "ament_index", "resource_index", "packages", package)
        folder = Path(prefix, "share", package, "msg")
        if marker.exists() and folder.is_dir():
            return folder
    raise BagError(f"message definitions of {package} not found under {prefixes} (share/{package}/msg); "
                   "build it with `make vision_msgs`")


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The Jazzy type store plus the installed definitions of vision_msgs."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for package in _EXTRA_PACKAGES:
        types: dict = {}
        for path in sorted(msg_dir(package).glob("*.msg")):
            types.update(get_types_from_msg(path.read_text(), f"{package}/msg/{path.stem}"))
        store.register(types)
    return store


def _rihs01(msgdef: Any, msgtype: str) -> str:
    """The type hash of a copied definition. A bare .mcap file (no metadata.yaml beside it, as other recorders
    and a copied-out file leave it) has the definitions but not their hashes, which a rosbag2 bag must carry.
    """
    if msgdef.format.name != "MSG":
        return typestore().hash_rihs01(msgtype)  # an IDL definition: only a type this store knows has a hash
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(msgdef.data, msgtype))
    return store.hash_rihs01(msgtype)


@lru_cache(maxsize=None)
def message_class(msgtype: str) -> type:
    """The rclpy class of a rosbag2 type name (``pkg/msg/Name``); BagError when not installed."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise BagError(f"message type {msgtype!r} is not of the form package/msg/Name")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.msg"), parts[2])
    except (ImportError, AttributeError) as err:
        raise BagError(f"message type {msgtype!r} has no Python class in this environment ({err})") from None


def type_name(msg_or_class: Any) -> str:
    """rosbag2 type name of an rclpy message or class (``sensor_msgs/msg/Image``)."""
    cls = msg_or_class if isinstance(msg_or_class, type) else type(msg_or_class)
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def _lone_storage_file(folder: Path) -> Path:
    """A bag folder copied without its metadata.yaml still holds its storage file, which opens on its own."""
    files = sorted(p.name for p in folder.iterdir() if p.suffix in (".mcap", ".db3"))
    if len(files) != 1:
        raise BagError(f"bag {folder}: no metadata.yaml, and " + (
            f"{len(files)} storage files ({', '.join(files)}): give the one to read" if files
            else "no .mcap or .db3 file: not a rosbag2 bag"))
    log.info("bag %s has no metadata.yaml: reading %s on its own", folder, files[0])
    return folder / files[0]


class BagReader:
    """A rosbag2 bag opened for reading: a bag folder (with metadata.yaml) or a single .mcap / .db3 file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"bag {self.path}: no such file or folder")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            self.path = _lone_storage_file(self.path)
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as err:  # rosbags, sqlite3, mcap and yaml each raise their own types
            raise BagError(f"bag {self.path}: cannot open ({type(err).__name__}: {err}); "
                           "is it a complete rosbag2 (sqlite3 or mcap) bag?") from err
        self.topics: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self._connections: dict[str, list] = {}
        for conn in self._reader.connections:
            if self.topics.setdefault(conn.topic, conn.msgtype) != conn.msgtype:
                raise BagError(f"bag {self.path}: topic {conn.topic} has two types, "
                               f"{self.topics[conn.topic]} and {conn.msgtype}")
            self.counts[conn.topic] = self.counts.get(conn.topic, 0) + conn.msgcount
            self._connections.setdefault(conn.topic, []).append(conn)

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._reader.is_open:
            self._reader.close()

    @property
    def start_ns(self) -> int:
        return int(self._reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self._reader.end_time)

    def describe(self) -> str:
        """``topic (type, N msgs)`` for every topic: what an error about a missing topic should list."""
        if not self.topics:
            return "no topics"
        return ", ".join(f"{t} ({self.topics[t]}, {self.counts[t]} msgs)" for t in sorted(self.topics))

    def require(self, topic: str, msgtypes: Iterable[str] | None = None) -> str:
        """The type of ``topic``; BagError listing the bag's topics when it is absent or of another type."""
        if topic not in self.topics:
            raise BagError(f"bag {self.path} has no topic {topic}; it has: {self.describe()}")
        allowed = tuple(msgtypes or ())
        if allowed and self.topics[topic] not in allowed:
            raise BagError(f"bag {self.path}: topic {topic} is {self.topics[topic]}, expected one of {allowed}")
        return self.topics[topic]

    def connection(self, topic: str):
        """The first rosbags connection of ``topic`` (its definition and hash, for copying it)."""
        self.require(topic)
        return self._connections[topic][0]

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in record-time order."""
        chosen = list(self.topics) if topics is None else list(topics)
        conns = [c for t in chosen for c in self._connections.get(t, [])]
        if not conns:
            return
        try:
            for conn, stamp, raw in self._reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(raw))
        except Exception as err:
            raise BagError(f"bag {self.path}: unreadable data ({type(err).__name__}: {err}); "
                           "the bag may be truncated or corrupt") from err

    def decode(self, message: BagMessage) -> Any:
        """The rclpy message of a bag message; BagError when its bytes do not parse as its type."""
        try:
            return deserialize_message(message.raw, message_class(message.msgtype))
        except BagError:
            raise
        except Exception as err:
            raise BagError(f"bag {self.path}: a {message.msgtype} message on {message.topic} at "
                           f"{message.stamp_ns} ns does not decode ({err}); the bag may be corrupt") from err


class BagWriter:
    """A new rosbag2 bag folder (rosbag2 version 9, as Jazzy writes) with mcap or sqlite3 storage."""

    def __init__(self, path: str | Path, storage: str = "mcap") -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f"storage {storage!r} is not one of {sorted(STORAGES)}")
        if self.path.exists():
            raise BagError(f"bag {self.path} already exists; choose another output or remove it")
        self.storage = storage
        self._connections: dict[str, Any] = {}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = Writer(self.path, version=9, storage_plugin=STORAGES[storage])
            self._writer.open()
        except Exception as err:
            raise BagError(f"bag {self.path}: cannot create ({type(err).__name__}: {err})") from err

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml); idempotent."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    @property
    def topics(self) -> dict[str, str]:
        return {t: c.msgtype for t, c in self._connections.items()}

    def add_topic(self, topic: str, msgtype: str, like: Any = None) -> None:
        """Declare ``topic``; ``like`` is a rosbags connection to copy the definition from (when copying
        topics out of another bag, possibly of types this environment does not know).
        """
        if topic in self._connections:
            if self._connections[topic].msgtype != msgtype:
                raise BagError(f"bag {self.path}: topic {topic} already has type {self._connections[topic].msgtype}")
            return
        try:
            if like is not None and like.msgdef.data:
                conn = self._writer.add_connection(topic, msgtype, msgdef=like.msgdef.data,
                                                   rihs01=like.digest or _rihs01(like.msgdef, msgtype))
            else:
                conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
        except Exception as err:
            raise BagError(f"bag {self.path}: cannot add topic {topic} of type {msgtype} "
                           f"({type(err).__name__}: {err})") from err
        self._connections[topic] = conn

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialise an rclpy message onto ``topic`` (declared on first use) at record time ``stamp_ns``."""
        if topic not in self._connections:
            self.add_topic(topic, type_name(msg))
        self.write_raw(topic, stamp_ns, serialize_message(msg))

    def write_raw(self, topic: str, stamp_ns: int, raw: bytes) -> None:
        """CDR bytes onto a declared topic."""
        self._writer.write(self._connections[topic], int(stamp_ns), raw)


class BagThread:
    """Owns a `BagWriter` on a thread of its own and writes what is queued to it, in order.

    Why: sqlite3 connections work only on the thread that made them, a recorder's callback that waits for
    the disk would hold up the executor, and a replay's frame need not wait for its bag write (copying a
    1280x720 frame into the bag takes milliseconds the network could use). ``strict=False`` (the recorder)
    logs a write's error and goes on; ``strict=True`` (the replay) stops writing at the first and raises it
    from the next call or `close`. ``max_queue`` bounds the memory a slow disk can fill (0 = unbounded).
    """

    def __init__(self, path: str | Path, storage: str = "mcap", *, strict: bool = False,
                 max_queue: int = 0) -> None:
        self.path = Path(path)
        self.topics: set[str] = set()
        self._strict = strict
        self._queue: queue.Queue = queue.Queue(max_queue)
        self._ready = threading.Event()
        self._error: BagError | None = None
        self._thread = threading.Thread(target=self._run, args=(storage,), name="bag-writer", daemon=True)
        self._thread.start()
        self._ready.wait()
        self._raise()

    def _run(self, storage: str) -> None:
        try:
            writer = BagWriter(self.path, storage)
        except BagError as err:
            self._error = err
            self._ready.set()
            return
        self._ready.set()
        try:
            while (item := self._queue.get()) is not None:
                if self._error is not None:
                    continue  # strict and failed: drain without writing, so put() never blocks forever
                op, args = item
                try:
                    getattr(writer, op)(*args)
                except Exception as exc:  # any failure of a write must reach the caller or the log
                    err = exc if isinstance(exc, BagError) else BagError(
                        f"bag {self.path}: {op} on {args[0]} failed ({type(exc).__name__}: {exc})")
                    if self._strict:
                        self._error = err
                    else:
                        log.error("%s", err)
        finally:
            writer.close()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def _put(self, op: str, *args: Any) -> None:
        self._raise()
        self._queue.put((op, args))

    def add_topic(self, topic: str, msgtype: str, like: Any = None) -> None:
        self.topics.add(topic)
        self._put("add_topic", topic, msgtype, like)

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """As `BagWriter.write`, serialised on the writer's thread (declares ``topic`` on first use)."""
        self.topics.add(topic)
        self._put("write", topic, stamp_ns, msg)

    def write_raw(self, topic: str, stamp_ns: int, raw: bytes) -> None:
        self._put("write_raw", topic, stamp_ns, raw)

    def close(self, timeout: float = 60.0) -> None:
        """Write what is queued, finish the bag, and stop the thread; a strict writer's error is raised."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout)
        self._raise()
