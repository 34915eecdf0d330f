# A class hypothesis together with the 6D pose it implies (unstamped; the parent carries the frame).
vision_msgs/ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
