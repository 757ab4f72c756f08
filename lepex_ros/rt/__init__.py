"""Realtime support without ROS: timing of the sampling thread (:mod:`lepex_ros.rt.timing`)."""
