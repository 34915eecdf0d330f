# Position in the image plane (pixels) and rotation about it (radians).
vision_msgs/Point2D position
float64 theta
