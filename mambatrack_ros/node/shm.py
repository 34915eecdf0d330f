"""Remove the Fast DDS shared-memory segments that killed processes left in /dev/shm.

A participant's segment (``fastrtps_<16 hex>``, 32 MiB with params/fastdds.xml) comes with a lock file
(``..._el``) that its process holds while it lives; ``kill -9`` leaves both behind, and a node restarted by a
supervisor after a crash would add 35 MB each time. The test is the one ``fastdds shm clean`` makes (an
exclusive lock succeeds only when no live process holds it), limited to segments at least ``min_age_s``
old, so a segment being created this instant, before its owner took the lock, is left alone.
"""
from __future__ import annotations

import fcntl
import os
import re
import time
import xml.etree.ElementTree as ET
from pathlib import Path

SHM_DIR = Path("/dev/shm")
DEFAULT_SEGMENT_BYTES = 512 * 1024  # Fast DDS's own, without a profile
_LOCK_FILE = re.compile(r"^fastrtps_[0-9a-f]{16}_el$")


def _owner_alive(lock_file: Path) -> bool:
    try:
        with open(lock_file, "ab") as fd:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released when the file closes
        return False
    except OSError:
        return True


def clean_dead_segments(shm_dir: Path = SHM_DIR, min_age_s: float = 1.0) -> int:
    """Delete dead segments and their lock files; the number of bytes freed."""
    freed = 0
    try:
        names = os.listdir(shm_dir)
    except OSError:  # no /dev/shm (not Linux): Fast DDS keeps its segments elsewhere
        return 0
    now = time.time()
    for name in names:
        lock = shm_dir / name
        if not _LOCK_FILE.match(name):
            continue
        try:
            if now - lock.stat().st_mtime < min_age_s or _owner_alive(lock):
                continue
            segment = shm_dir / name[:-3]
            freed += segment.stat().st_size if segment.exists() else 0
            segment.unlink(missing_ok=True)
            lock.unlink(missing_ok=True)
        except OSError:  # another process cleaned it first, or it is not ours to remove
            continue
    return freed


def segment_bytes(profile: str | None = None) -> int:
    """The shared-memory segment size the Fast DDS profile (default: $FASTRTPS_DEFAULT_PROFILES_FILE) sets.

    A sample larger than this goes over UDP instead, where it may be lost without a word at either end.
    """
    profile = profile if profile is not None else os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")
    if not profile:
        return DEFAULT_SEGMENT_BYTES
    try:
        sizes = [int(e.text) for e in ET.parse(profile).iter() if e.tag.endswith("segment_size") and e.text]
    except (OSError, ET.ParseError, ValueError):
        return DEFAULT_SEGMENT_BYTES
    return max(sizes, default=DEFAULT_SEGMENT_BYTES)
