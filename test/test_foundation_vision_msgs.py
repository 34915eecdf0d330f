"""The vision_msgs built into the venv (or installed by ROS) is wire-compatible with Jazzy's vision_msgs 4.1.x."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy

BUILD_SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "build_vision_msgs.sh"

# The hash of a real vision_msgs 4.1.x build; equal hashes mean equal field layouts, nested types included.
DETECTION2DARRAY_HASH = "RIHS01_214274120007f4a683866481336b70310268cfa107aebe9d594a6acf75bda968"
TYPES = ("Point2D", "Pose2D", "BoundingBox2D", "ObjectHypothesis", "ObjectHypothesisWithPose", "Detection2D",
         "Detection2DArray")


def _vision_msgs():
    try:
        import vision_msgs.msg
    except ImportError as exc:  # the foundation's job; a missing build must fail loudly, not skip
        pytest.fail(f"vision_msgs does not import ({exc}); run `make vision_msgs`")
    return vision_msgs.msg


def test_all_2d_types_exist():
    msgs = _vision_msgs()
    missing = [name for name in TYPES if not hasattr(msgs, name)]
    assert not missing, f"vision_msgs lacks {missing}"


def test_detection2darray_type_hash_matches_jazzy_4_1():
    """Reads the hash the middleware announces for a live publisher, i.e. the compiled type support's."""
    msgs = _vision_msgs()
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("foundation_hash_probe", context=context)
        node.create_publisher(msgs.Detection2DArray, "/foundation/hash_probe", 1)
        infos = []
        deadline = time.monotonic() + 5.0
        while not infos and time.monotonic() < deadline:
            infos = node.get_publishers_info_by_topic("/foundation/hash_probe")
            time.sleep(0.02)
        assert infos, "own publisher never appeared in the ROS graph"
        assert infos[0].topic_type == "vision_msgs/msg/Detection2DArray"
        assert str(infos[0].topic_type_hash) == DETECTION2DARRAY_HASH
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_build_script_leaves_an_importable_vision_msgs_alone(tmp_path):
    """`make vision_msgs` must never rebuild (or shadow) a vision_msgs that already imports."""
    _vision_msgs()
    build_dir = tmp_path / "build"
    env = dict(os.environ, PYTHON=sys.executable, BUILD_DIR=str(build_dir))
    done = subprocess.run(["bash", str(BUILD_SCRIPT)], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "nothing to build" in done.stdout
    assert not build_dir.exists()
