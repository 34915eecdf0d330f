"""Header and stamp helpers: stamps are integer nanoseconds of ROS time everywhere outside messages."""
from __future__ import annotations

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header

from .errors import MessageFieldError

_NS = 1_000_000_000
_MAX_NS = (2**31) * _NS  # builtin_interfaces/Time.sec is int32


def stamp_to_time(stamp_ns: int) -> Time:
    """A builtin_interfaces/Time for a non-negative nanosecond count."""
    stamp_ns = int(stamp_ns)
    if not 0 <= stamp_ns < _MAX_NS:
        raise MessageFieldError("builtin_interfaces/Time", "sec", stamp_ns // _NS, "stamp out of int32 seconds range")
    return Time(sec=stamp_ns // _NS, nanosec=stamp_ns % _NS)


def make_header(stamp_ns: int, frame_id: str = "") -> Header:
    """A std_msgs/Header from ROS time in nanoseconds."""
    return Header(stamp=stamp_to_time(stamp_ns), frame_id=str(frame_id))


def stamp_ns(header_or_stamp: Header | Time) -> int:
    """Nanoseconds of a Header's stamp or of a Time."""
    stamp = header_or_stamp.stamp if isinstance(header_or_stamp, Header) else header_or_stamp
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def copy_header(header: Header) -> Header:
    """An independent copy, so a published header cannot change under a later writer."""
    return Header(stamp=Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec), frame_id=header.frame_id)


def header_of(msg) -> Header:
    """The header of any stamped message (or of a msg_adapters.cdr view of one)."""
    return msg.header


def message_stamp_ns(msg) -> int:
    """ROS time of a stamped message, in nanoseconds."""
    return stamp_ns(msg.header)


def make_clock(stamp_ns: int) -> Clock:
    """A rosgraph_msgs/Clock for /clock, as a bag player publishes it for use_sim_time."""
    return Clock(clock=stamp_to_time(stamp_ns))
