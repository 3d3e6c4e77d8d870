<launch>
  <!-- pomona's picking node on the topics of the RealSense ROS driver. Start the camera with depth
       aligned to colour first, e.g.  roslaunch realsense2_camera rs_camera.launch align_depth:=true
       Then:  roslaunch pomona_ros pomona.launch [camera:=camera] [model:=/path/checkpoint.pt]
       Outputs: /pomona/picking_poses, /pomona/markers, /pomona/overlay, /pomona/picking, /diagnostics. -->
  <arg name="camera" default="camera"/>
  <arg name="model" default="builtin"/>
  <arg name="input_size" default=""/>
  <arg name="slop" default="0.01"/>
  <arg name="device" default="cpu"/>

  <node name="pomona" pkg="pomona_ros" type="pomona_node" output="screen" required="true">
    <param name="color_topic" value="/$(arg camera)/color/image_raw"/>
    <param name="depth_topic" value="/$(arg camera)/aligned_depth_to_color/image_raw"/>
    <param name="info_topic" value="/$(arg camera)/color/camera_info"/>
    <param name="slop" type="double" value="$(arg slop)"/>
    <param name="model" type="str" value="$(arg model)"/>
    <param name="input_size" type="str" value="$(arg input_size)"/>
    <param name="device" type="str" value="$(arg device)"/>
  </node>
</launch>
