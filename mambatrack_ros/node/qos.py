"""QoS profiles of the node's topics, chosen against the usual 'no output' QoS mismatches.

Camera input is KEEP_LAST 1 (an old frame is worth nothing, a queue only adds latency) and best effort by
default, which matches both best-effort and reliable cameras; ``image_reliability: reliable`` is for
lossless bag playback. Outputs are reliable: a reliable publisher matches every subscriber.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}


def image_qos(reliability: str) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=RELIABILITY[reliability],
                      durability=DurabilityPolicy.VOLATILE)


# The last prompt is latched: a node started after the prompt was published still receives it. Commands queue 10
# deep: each is read and checked, and the newest valid one wins (the mailbox keeps one), so a bad message right
# after a good one cannot displace it unread while the executor is busy (a model reload).
PROMPT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
DETECTIONS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)
IMAGE_OUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
# Service requests queue as rclpy's parameter services do (qos_profile_parameters): at the default depth of 10, a
# burst of calls (a fleet manager resetting every node) lost the rest, and their callers waited for ever.
SERVICE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
