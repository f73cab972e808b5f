<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quadmanip_control</name>
  <version>0.1.0</version>
  <description>DOb inner loops, attitude loop, allocation, task-space impedance law and reference trajectories (cores) with their nodes.</description>
  <maintainer email="maintainers@quadmanip.dev">quadmanip maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>quadmanip_model</exec_depend>
  <exec_depend>quadmanip_msgs</exec_depend>
  <exec_depend>quadmanip_ros</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
