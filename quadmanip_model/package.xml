<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quadmanip_model</name>
  <version>0.1.0</version>
  <description>The quadrotor-manipulator as math: parameters, kinematics, Jacobians, Pinocchio dynamics, input map, wind and contact models, FTRLS regressor. No rclpy.</description>
  <maintainer email="maintainers@quadmanip.dev">quadmanip maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>pinocchio</exec_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
