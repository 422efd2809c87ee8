# ROS 2 Jazzy's tf2_msgs CMakeLists.txt (ros2/geometry2, branch jazzy; BSD 3-Clause, Copyright (c) 2008,
# Willow Garage, Inc.) with only msg/TFMessage.msg: no TF2Error.msg, FrameGraph.srv or
# LookupTransform.action, no linter tests, no ros1_bridge mapping rule. See package.xml.
cmake_minimum_required(VERSION 3.5)
project(tf2_msgs)

# Default to C++17
if(NOT CMAKE_CXX_STANDARD)
  set(CMAKE_CXX_STANDARD 17)
  set(CMAKE_CXX_STANDARD_REQUIRED ON)
endif()
if(CMAKE_COMPILER_IS_GNUCXX OR CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  add_compile_options(-Wall -Wextra -Wpedantic -Wnon-virtual-dtor -Woverloaded-virtual)
endif()

find_package(ament_cmake)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES builtin_interfaces geometry_msgs
)

ament_package()
