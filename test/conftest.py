"""Test session set-up: DDS stays on loopback, on a domain of its own, with our Fast DDS profile; exported ONNX
graphs go to a folder of this run, not the user's cache.
"""
import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

from mambatrack_ros.model.onnx_cache import CACHE_ENV
from mambatrack_ros.ros_env import local_dds_environment

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

# Set before any test imports rclpy, so every node of this run (and every child process) inherits them.
_warning = local_dds_environment(force_localhost=True)
assert _warning is None, _warning

os.environ[CACHE_ENV] = tempfile.mkdtemp(prefix="mambatrack-test-cache-")  # inherited by the nodes tests start
atexit.register(shutil.rmtree, os.environ[CACHE_ENV], ignore_errors=True)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared public data folder; tests that need it skip cleanly when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA
