"""diagnostic_msgs/DiagnosticArray in and out (the /diagnostics convention of diagnostic_updater)."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

from .errors import MessageFieldError
from .header import stamp_to_time

LEVELS: dict[str, int] = {"ok": 0, "warn": 1, "error": 2, "stale": 3}
_LEVEL_BYTES = {value: bytes([value]) for value in LEVELS.values()}


@dataclass(frozen=True)
class StatusView:
    name: str
    hardware_id: str
    level: str
    message: str
    values: dict[str, str]


def _format(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def make_diagnostics(stamp: int | Time, name: str, hardware_id: str, level: str | int, message: str,
                     values: Mapping[str, object]) -> DiagnosticArray:
    """One DiagnosticStatus in an array stamped with ROS time (ns or Time); level by name or number."""
    number = LEVELS.get(level) if isinstance(level, str) else level
    if number not in _LEVEL_BYTES:
        raise MessageFieldError("diagnostic_msgs/DiagnosticStatus", "level", level, f"choose one of {list(LEVELS)}")
    status = DiagnosticStatus(
        level=_LEVEL_BYTES[number], name=name, hardware_id=hardware_id, message=message,
        values=[KeyValue(key=str(k), value=_format(v)) for k, v in values.items()],
    )
    time = stamp if isinstance(stamp, Time) else stamp_to_time(stamp)
    return DiagnosticArray(header=Header(stamp=time), status=[status])


def read_diagnostics(msg: DiagnosticArray) -> list[StatusView]:
    """Every status of an array as plain Python values, for monitors and tests."""
    names = {number: name for name, number in LEVELS.items()}
    out = []
    for status in msg.status:
        raw = status.level
        number = raw[0] if isinstance(raw, (bytes, bytearray)) else int(raw)
        out.append(StatusView(status.name, status.hardware_id, names.get(number, str(number)), status.message,
                              {kv.key: kv.value for kv in status.values}))
    return out
