# rosdep keys lepex_ros needs that ros/rosdistro's rosdep/python.yaml does not have (checked against
# rosdistro 8468e88, 2026-08-22: it has python3-rosbags-pip and mcap-ros2-support, but no key for
# the core `mcap` package the bag recorder writes with). Add this file as a source once:
#   echo "yaml file://$PWD/rosdep/lepex.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/50-lepex.list
#   rosdep update
python3-mcap-pip:
  debian:
    pip:
      packages: [mcap]
  ubuntu:
    pip:
      packages: [mcap]
  osx:
    pip:
      packages: [mcap]
# foxglove-sdk (the Foxglove WebSocket server of foxglove_bridge, issue 14): no key in rosdistro either
# (checked against the same rosdistro 8468e88; it has python3-websockets).
python3-foxglove-sdk-pip:
  debian:
    pip:
      packages: [foxglove-sdk]
  ubuntu:
    pip:
      packages: [foxglove-sdk]
  osx:
    pip:
      packages: [foxglove-sdk]
# dask + distributed (lepex campaign|sweep --engine dask, issue 15): rosdistro 8468e88 has no key for either.
python3-dask-distributed-pip:
  debian:
    pip:
      packages: [dask, distributed]
  ubuntu:
    pip:
      packages: [dask, distributed]
  osx:
    pip:
      packages: [dask, distributed]
