"""``lepex bench``: the realtime performance of the stack against the bare-rclpy floor (issues 6 and 11).

- :mod:`lepex_ros.app.bench.floor`: the floor, a two-process rclpy ping-pong with the stack's message
  types, QoS, executors and sampling-thread design at 1 kHz;
- :mod:`lepex_ros.app.bench.core`: observer + controller compute per tick without ROS;
- :mod:`lepex_ros.app.bench.run`: the ``lepex bench`` command (floor, realtime stack, core in one
  invocation), per-process CPU and RSS sampling, the JSON and docs/BENCHMARKS.md.

Importing this package imports neither rclpy nor numpy (``lepex`` builds its parser from it).
"""
