"""The rclpy node (``mambatrack_node``, ``mambatrack_lifecycle_node``): parameters, topics, worker thread."""
