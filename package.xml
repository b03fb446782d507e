<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>stepp</name>
  <version>0.1.0</version>
  <description>STEPP traversability estimation (DINOv2 + SLIC + autoencoder) as a wgpu compute engine: cost images, pointclouds and costmaps for the local planner from a camera, depth and odometry.</description>
  <maintainer email="stepp@example.org">stepp developers</maintainer>
  <license>MIT</license>

  <!-- What `ros2 launch stepp stepp.launch.py` needs; the node itself links no ROS library. -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <export>
    <!-- ros2-rust's convention: colcon-ros-cargo builds it with cargo-ament-build. -->
    <build_type>ament_cargo</build_type>
  </export>
</package>
