"""The DDS environment our commands and tests run the ROS graph in, set in this one place.

DDS stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), on a random domain of its own, with
Fast DDS and our shared-memory profile (``params/fastdds.xml``: 1 MB camera frames otherwise go over UDP).
Only what is unset is set, so a user's choice (``ROS_DOMAIN_ID=0`` to watch a demo) wins; the test session
forces the discovery range, so no test can ever talk to another machine.
"""
from __future__ import annotations

import os
import random
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]
PROFILE = "params/fastdds.xml"


def installed_file(relative: str) -> Path | None:
    """A file the package installs to share/mambatrack_ros (a colcon install), else the source tree's copy."""
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory("mambatrack_ros")) / relative
        if share.is_file():
            return share
    except (ImportError, LookupError, OSError):  # no ament index, AMENT_PREFIX_PATH unset, not installed
        pass
    source = PACKAGE_ROOT / relative
    return source if source.is_file() else None


def local_dds_environment(force_localhost: bool = False) -> str | None:
    """Set the DDS environment variables that are unset (the discovery range always with ``force_localhost``)
    before rclpy is imported, for this process and its children; returns a warning when the profile is
    found neither installed nor in the source tree, else None.
    """
    if force_localhost or "ROS_AUTOMATIC_DISCOVERY_RANGE" not in os.environ:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 101)))
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if "FASTRTPS_DEFAULT_PROFILES_FILE" in os.environ:
        return None
    profile = installed_file(PROFILE)
    if profile is None:
        return (f"{PROFILE} found neither in share/mambatrack_ros nor in the source tree; camera frames over "
                "512 KiB go over UDP (set FASTRTPS_DEFAULT_PROFILES_FILE)")
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    return None
