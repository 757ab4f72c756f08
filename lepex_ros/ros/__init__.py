"""ROS 2 glue: nodes and conversions; the algorithms live in lepex_ros.core."""
