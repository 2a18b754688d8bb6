<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hapfi_ros</name>
  <version>0.1.0</version>
  <description>HAPFI (History-Aware Planning based on Fused Information): a learned next-sub-goal
    planner for embodied instruction following on ROS 2 topics, with ALFRED replay, training and scoring.</description>
  <maintainer email="hapfi-ros@example.org">hapfi_ros developers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- detections_format: vision_msgs (apt install ros-jazzy-vision-msgs); the planner runs without it -->
  <depend>vision_msgs</depend>
  <exec_depend>python3-pytorch</exec_depend>
  <exec_depend>python3-tokenizers</exec_depend>
  <exec_depend>python3-safetensors</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-mcap</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
