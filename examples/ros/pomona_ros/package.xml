<?xml version="1.0"?>
<!-- A minimal ROS 1 package around `pomona ros-node`, so roslaunch can start it: put this folder in a
     catkin workspace's src/ or on ROS_PACKAGE_PATH. pomona itself is installed with pip (see README). -->
<package format="2">
  <name>pomona_ros</name>
  <version>0.1.0</version>
  <description>pomona's apple picking-point node: RGB-D topics in, picking poses, markers, overlay and JSON out.</description>
  <maintainer email="maintainers@users.noreply.example">pomona developers</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>message_filters</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
</package>
