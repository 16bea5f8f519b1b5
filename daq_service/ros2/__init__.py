"""ROS 2 without a ROS installation: the messages (rosbags' typestore and CDR) and rmw_zenoh's wire."""
