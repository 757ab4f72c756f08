"""Where the files the package ships (config/...) are: this checkout's, else the installed package's."""
from __future__ import annotations

from pathlib import Path

__all__ = ["shipped_path"]


def shipped_path(relative: str) -> Path:
    """``relative`` (e.g. ``config/rig_daq.yaml``) in this checkout if it is there, else in the installed
    package (``<prefix>/share/lepex_ros/``, colcon or pip), else of a full ROS install (ament index);
    when none has it, the checkout's path, so the caller's error names it."""
    here = Path(__file__).resolve()
    checkout = here.parents[1] / relative
    if checkout.exists():
        return checkout
    for parent in here.parents:             # colcon: <prefix>/lib/python3.X/site-packages/lepex_ros/
        installed = parent / "share" / "lepex_ros" / relative
        if installed.exists():
            return installed
    try:
        from ament_index_python.packages import get_package_share_directory  # a full ROS install
        return Path(get_package_share_directory("lepex_ros")) / relative
    except Exception:  # noqa: BLE001 - report the checkout path: the error then names it
        return checkout
