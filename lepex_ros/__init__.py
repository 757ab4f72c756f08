"""lepex_ros: force control for the hydraulic ankle joint of a lower-extremity exoskeleton."""

__version__ = "0.1.0"
