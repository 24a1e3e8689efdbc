# The interop peer's tf2_msgs: PyPI has no ros-jazzy-tf2-msgs wheel, so the one message the simulator
# publishes on /tf is generated here from its definition (the same line as tf2_msgs/msg/TFMessage.msg), by
# the same rosidl generators that build fql_msgs. Never installed beside the package.
cmake_minimum_required(VERSION 3.8)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
