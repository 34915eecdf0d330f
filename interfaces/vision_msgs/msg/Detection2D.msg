# One object found in an image: its class hypotheses, its box and a tracking id.
std_msgs/Header header
vision_msgs/ObjectHypothesisWithPose[] results
vision_msgs/BoundingBox2D bbox
# Identifies the object across frames (empty when not tracked).
string id
