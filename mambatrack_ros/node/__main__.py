"""``mambatrack_node`` and ``python -m mambatrack_ros.node``: run the node until SIGINT or SIGTERM."""
from __future__ import annotations

import sys
import traceback

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from mambatrack_ros.runtime_threads import prepare_environment


def main(args: list[str] | None = None) -> int:
    prepare_environment()  # before torch is imported
    rclpy.init(args=args)
    from mambatrack_ros.node.node import MambaTrackNode  # after init: torch import is slow, fail fast on bad args

    try:
        node = MambaTrackNode()
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        return 0
    except Exception as err:  # bad parameters, a checkpoint that does not load, CUDA requested but absent
        # ValueError: a parameter; RuntimeError: CheckpointError or CUDA absent. Their text says it all.
        detail = "" if isinstance(err, (ValueError, RuntimeError)) else "\n" + traceback.format_exc()
        rclpy.logging.get_logger("mambatrack").fatal(f"cannot start: {type(err).__name__}: {err}{detail}")
        rclpy.try_shutdown()
        return 1
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        node.get_logger().info("mambatrack stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
