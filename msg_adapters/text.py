"""std_msgs/String in and out."""
from __future__ import annotations

from std_msgs.msg import String


def make_string(text: str) -> String:
    return String(data=str(text))


def string_text(msg: String) -> str:
    return str(msg.data)
