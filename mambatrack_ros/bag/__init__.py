"""rosbag2 tools on `rosbags`: bag I/O (`io`), our bag layout (`topics`, `tracking_bag`), and the commands
`mambatrack-replay` (`replay`), `-play` (`play`), `-record` (`record`) and `-convert` (`convert`).
"""
