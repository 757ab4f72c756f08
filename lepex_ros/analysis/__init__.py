"""Offline analysis of recorded runs (rosbag2 + MCAP), ROS-free: no rclpy import.

:func:`load_run` decodes a bag directory into per-sample numpy arrays (:class:`RunData`);
:func:`run_metrics` computes from it the metrics ``lepex sim`` reports, plus timing metrics.

For notebooks::

    from lepex_ros import analysis
    run = analysis.load("bags/demo_run")      # RunData: named numpy arrays on the sample stamps
    run.t_s, run.force_meas_N, run["u_cmd_V"]  # or run.as_dict(); run.to_dataframe() with pandas
    m = analysis.analysis_metrics(run)         # the metrics of `lepex analyze`
    cfg = load_config("config/paper_rig.yaml")  # lepex_ros.core.params.load_config
    r = analysis.rerun_observer(run, cfg, "paper")  # what-if re-run (lepex analyze --rerun observer)

``lepex analyze`` / ``lepex export`` are in :mod:`lepex_ros.app.analyze`, the offline
re-runs in :mod:`lepex_ros.analysis.rerun`.
"""
from .bagdata import (
    BagDataError,
    MissingTopicsError,
    REQUIRED_TOPICS,
    RunData,
    load_run,
)
from .summary import analysis_metrics
from .rerun import RerunResult, rerun, rerun_controller, rerun_observer
from .run_metrics import run_metrics

__all__ = ["BagDataError", "MissingTopicsError", "RerunResult", "RunData", "analysis_metrics", "load", "load_run",
           "rerun", "rerun_controller", "rerun_observer", "run_metrics"]


def load(bag, *, mode: str | None = None, required=REQUIRED_TOPICS, namespace: str | None = None) -> RunData:
    """Load a recorded run in one call: a rosbag2 directory (or bare .mcap file), complete or cut,
    into a :class:`RunData` -- named numpy arrays (``run.force_meas_N``, ``run["ref_N"]``,
    ``run.as_dict()``; :data:`~lepex_ros.analysis.bagdata.FIELD_DOC` says what each is, with its unit)
    time-aligned on the sample stamps (``run.samples``, int64 ns; ``run.t_s`` from the first one);
    ``run.to_dataframe()`` gives a pandas DataFrame when pandas is installed. ``run.warnings``
    names a cut or anything else odd. Same as :func:`load_run` (``mode``: override lockstep/realtime
    detection; ``required``: topics that must have messages, else :class:`MissingTopicsError`;
    ``namespace``: the stack to read in a bag holding several, e.g. ``"left"``)."""
    return load_run(bag, mode=mode, required=required, namespace=namespace)
