<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>mambatrack_ros</name>
  <version>0.1.0</version>
  <description>
    MambaTrack (dual-enhancement night UAV single-object tracking: low-light image enhancement plus a
    language prompt) as a ROS 2 node, with rosbag replay, OPE evaluation and training tools.
  </description>
  <maintainer email="mambatrack-ros@example.invalid">mambatrack_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- setup.py compiles the scan kernel against torch at build time -->
  <build_depend>python3-torch</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>vision_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- Optional: the `tokenizers` pip package (real GPT-NeoX tokenizer); without it a built-in one is used. -->
  <!-- onnxruntime runs the tracker's network around its selective scans on the CPU (about 2x the frame rate;
       without it the network runs in torch, with an info line), and NanoTrack v3, the evaluation peer
       (mambatrack-eval nano3). Exporting the graphs, and nano3, also need the `onnx` pip package (no rosdep key). -->
  <exec_depend>python3-onnxruntime-pip</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>geometry_msgs</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-yaml</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
