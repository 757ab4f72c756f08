"""rosbag2 bags with MCAP storage, without ROS: writing (:mod:`lepex_ros.bag.writer`: ``BagWriter``,
message definitions, recovery of a cut bag) and the one tolerant reader (:mod:`lepex_ros.bag.mcap_scan`).

``python -m lepex_ros.bag recover CUT_BAG NEW_BAG`` rewrites a cut bag into a complete one.
"""
