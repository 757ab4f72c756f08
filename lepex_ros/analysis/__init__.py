"""Offline analysis of recorded runs (rosbag2 + MCAP), ROS-free: no rclpy import.

:func:`load_run` decodes a bag directory into per-sample numpy arrays (:class:`RunData`);
:func:`run_metrics` computes from it the metrics ``lepex sim`` reports, plus timing metrics.
"""
from .bagdata import (
    BagDataError,
    MissingTopicsError,
    RunData,
    load_run,
)
from .run_metrics import run_metrics

__all__ = ["BagDataError", "MissingTopicsError", "RunData", "load_run", "run_metrics"]
