"""The only code that touches ROS message fields."""
