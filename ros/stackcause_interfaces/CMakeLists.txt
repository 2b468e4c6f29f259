cmake_minimum_required(VERSION 3.8)
project(stackcause_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(action_msgs REQUIRED)

# The order matters for nothing but readability; type hashes depend only on the definitions
# (see type_hashes.json, which the stackcause tests check the served hashes against).
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Block.msg"
  "msg/BlockSpec.msg"
  "msg/Tower.msg"
  "msg/NoiseModel.msg"
  "msg/Probability.msg"
  "msg/BlockFall.msg"
  "msg/BlockPosition.msg"
  "msg/Candidate.msg"
  "msg/Cause.msg"
  "msg/Error.msg"
  "msg/WorkerStatus.msg"
  "srv/Stability.srv"
  "srv/Status.srv"
  "action/Place.action"
  "action/Explain.action"
  DEPENDENCIES builtin_interfaces std_msgs geometry_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
