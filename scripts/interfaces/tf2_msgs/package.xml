<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!--
  ROS 2 Jazzy's tf2_msgs (ros2/geometry2, branch jazzy, 0.36.4; BSD 3-Clause, Copyright (c) 2008,
  Willow Garage, Inc.), reduced to the one message the pip set-up needs: msg/TFMessage.msg, unchanged,
  so the generated type has Jazzy's type hash and interoperates with a ROS install's tf2_msgs over DDS.
  Not on the package registry as a wheel; scripts/build_interfaces.sh builds it into the venv.
  Left out of Jazzy's package: TF2Error.msg, FrameGraph.srv, LookupTransform.action, the linter
  tests and the ros1_bridge mapping rule.
-->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.4</version>
  <description>
    tf2_msgs
  </description>

  <maintainer email="alejandro@openrobotics.org">Alejandro Hernandez Cordero</maintainer>
  <maintainer email="clalancette@openrobotics.org">Chris Lalancette</maintainer>

  <license>BSD</license>
  <url type="website">http://www.ros.org/wiki/tf2_msgs</url>

  <author>Eitan Marder-Eppstein</author>
  <author email="tfoote@osrfoundation.org">Tully Foote</author>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>

</package>
