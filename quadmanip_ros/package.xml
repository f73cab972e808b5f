<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quadmanip_ros</name>
  <version>0.1.0</version>
  <description>ROS 2 adapter toolkit shared by the quadmanip nodes: topic names and QoS, declarative parameters from the one parameter file, lockstep tick buffers, executor and signal handling, diagnostics.</description>
  <maintainer email="maintainers@quadmanip.dev">quadmanip maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>quadmanip_model</exec_depend>
  <exec_depend>quadmanip_msgs</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
