"""MambaTrack night UAV tracker on the ROS 2 graph."""

__version__ = "0.1.0"
