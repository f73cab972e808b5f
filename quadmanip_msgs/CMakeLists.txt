cmake_minimum_required(VERSION 3.8)
project(quadmanip_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Measurement.msg"
  "msg/GroundTruth.msg"
  "msg/ActuatorCommand.msg"
  "msg/TaskReference.msg"
  "msg/JointAccelCommand.msg"
  "msg/DObOutput.msg"
  "msg/EnvironmentEstimate.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
