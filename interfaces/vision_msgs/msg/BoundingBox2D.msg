# An image-plane box given by its centre pose and its full extent, in pixels.
vision_msgs/Pose2D center
float64 size_x
float64 size_y
