"""The rclpy node (``mambatrack_node``) and the per-frame pipeline it shares with the bag replay."""
