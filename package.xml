<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pgo_chordal</name>
  <version>0.1.0</version>
  <description>
    3D pose-graph optimisation back-end on the chordal error function: keeps the pose graph
    built from odometry and loop closures, re-optimises it with Gauss-Newton and publishes
    the corrected trajectory, the map -> odom correction, graph markers and diagnostics.
  </description>
  <maintainer email="pgo_chordal@example.com">pgo_chordal maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- pgo_chordal/core/accel/_kernels.c, the solver's per-edge kernels (optional: numpy fallback without it) -->
  <build_depend>python3-dev</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <!-- map -> odom on /tf (the node falls back to ~/map_to_odom only without them) -->
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <!-- launch/pgo_chordal.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
