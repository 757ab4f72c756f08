"""Load a recorded run (rosbag2 directory, MCAP storage) into per-sample numpy arrays.

ROS-free: no rclpy import. CDR is decoded with rosbags' Jazzy typestore
(``get_typestore(Stores.ROS2_JAZZY)``), so this works on any machine with the venv's PyPI packages.

Reading
-------
* A complete bag (``metadata.yaml`` present, every MCAP file ends with its footer magic) is read
  with ``rosbags.rosbag2.Reader``.
* Otherwise (a crashed recorder: no summary/footer, possibly a partial last chunk; or no
  ``metadata.yaml``; or rosbags refuses the bag) every MCAP file is read as a stream of top-level
  records up to the first incomplete or corrupt one (:func:`scan_mcap`, on the project's one
  tolerant reader :mod:`lepex_ros.bag.mcap_scan`), and :attr:`RunData.warnings` names the cut:
  file, byte offset of the end of the last complete record, file size, messages recovered. Chunks
  are all-or-nothing (CRC-checked), so a chunk cut in the middle is dropped whole; messages in
  earlier chunks are all returned.

Alignment
---------
Every per-sample message carries in ``header.stamp`` the stamp of the driver sample it answers
(docs/ros_interfaces.md). :attr:`RunData.samples` is the sorted array of the distinct
``/lepex/measurement`` stamps (int64 ns); every other per-sample topic is placed on that grid by
exact stamp equality, NaN (and ``has_<topic>`` False) where a sample got no message. Messages
whose stamp is no recorded measurement's are dropped and counted in a warning.

A repeated stamp (lockstep re-publishes an unanswered sample with the same stamp, and "a repeated
stamp *replaces* the earlier message", see nodes/hydraulic_driver.py): for measurement, truth and
estimate the **last** message of a stamp (in log-time order) is kept; for the valve command the
**first** one (the one the driver applied; the driver ignores later ones). Duplicates are counted
in a warning.

The reference is one value per sample too, derived from the recorded ``/lepex/reference``
previews with the controller's rule (docs/ros_interfaces.md, :mod:`lepex_ros.interfaces`): for
sample k the newest preview (in log-time order) whose first stamp is <= k, its point i =
round((k - start) / T) and a second-order Taylor step dt = k - (start + i T) from it
(:func:`~lepex_ros.interfaces.preview_taylor`, the controller's own expression, so the values are
bit-identical to what it computed from the same preview). A sample past the end of that preview
has no reference (NaN, ``has_reference`` False: the controller held 0 V there). T is the
preview's spacing (time_from_start), or for one-point previews the median sample period. A bag
of the one-point-per-sample design (each message at its sample's stamp, ``lepex run`` before
previews, and the in-process loop still) gives, by the same rule, each sample its own message
(dt = 0), the last one of a repeated stamp. Previews that break the layout (joint name, spacing,
non-finite values) are skipped with a warning, as the controller rejects them. Caveat: the
controller used the newest preview it had *received* when it answered k; right after a profile
switch (published 2 samples ahead) a sample may have been answered before the switch's preview
arrived, which the recording cannot tell (the derived reference then shows the new profile one
or two samples early).

Namespaces
----------
The contract's topics are relative (:mod:`lepex_ros.interfaces`): a stack in namespace ``/left``
records ``/left/lepex/measurement`` etc. A bag may hold several stacks (one recorder for both
ankles). :func:`load_run` reads one: ``namespace`` names it; without it, a bag whose loop topics
are all of one namespace gives that one (``/`` for the bags of one ankle), a bag of several is
refused with :class:`NamespaceError` listing them. ``required`` names contract topics (relative,
or as named in the default namespace): they are looked up in the chosen namespace.
:attr:`RunData.topic_counts` is keyed by the bag's names; a contract name (``lepex/estimate``,
``/lepex/estimate``) finds the chosen namespace's topic too.

Clocks and latency
------------------
``*_log_ns`` are the bag's log times (the recorder's receive time on its node clock);
``samples`` are the driver's stamps. Stamps are classified ``"wall"`` (epoch ns, >= 1e17 ns, i.e.
after 1973) or ``"sim"`` (sim time k*T): wall stamps mean a ``realtime`` run, sim stamps a
``lockstep`` run (override with ``load_run(..., mode=...)``).

* ``latency_stamp_s = cmd_log - stamp(measurement)``: the true sample-to-command latency, from the
  driver's sampling instant to the command's arrival, when stamps and log times are on the same
  clock, i.e. in **realtime** mode with the recorder on the wall clock of the same host (no
  ``use_sim_time``). Meaningless in lockstep with a wall-clock recorder (it is ~ the epoch).
* ``latency_log_s = cmd_log - measurement_log``: both receive times on the recorder's clock, so
  always consistent; it starts at the measurement's arrival at the recorder, so it omits the
  driver -> recorder transport of the measurement (an under-estimate by ~ tens of us in realtime).
  The only measure in **lockstep** (sim-time stamps). A log time is the time the recorder's
  callback ran, so both ends carry the recorder's executor delays (messages waiting in the same
  executor round are logged in callback order, not arrival order). If the recorder itself ran on sim time
  (``use_sim_time``: log times follow /clock), it is quantised to /clock steps and says nothing
  about computation time (a warning says so).
* ``sample_to_command_latency_s`` is the meaningful one: ``latency_stamp_s`` in realtime,
  ``latency_log_s`` in lockstep (:attr:`RunData.latency_source` says which).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from dataclasses import replace as _replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml

__all__ = [
    "BagDataError",
    "CONTRACT_TYPES",
    "FIELD_DOC",
    "MISSING_NS",
    "MissingTopicsError",
    "NamespaceError",
    "TopicCounts",
    "bag_namespaces",
    "REQUIRED_TOPICS",
    "RunData",
    "McapScan",
    "load_run",
    "scan_mcap",
]

# The contract of docs/ros_interfaces.md, shared with the nodes (lepex_ros.interfaces is ROS-free).
from ..bag.mcap_scan import MCAP_MAGIC, McapScan, read_mcap_messages_tolerant  # noqa: E402,F401
from ..interfaces import COMMAND_TOPIC, ESTIMATE_TOPIC, MEASUREMENT_TOPIC, REFERENCE_TOPIC  # noqa: E402
from ..interfaces import (COMMAND_NAMES, ESTIMATE_NAMES, ESTIMATE_NAMES_V1, JOINT_STATE,  # noqa: E402,F401
                          JOINT_TRAJECTORY, MEASUREMENT_NAMES, REFERENCE_JOINT, TRUTH_NAMES)
from ..interfaces import LOOP_TOPIC_TYPES as CONTRACT_TYPES  # noqa: E402
from ..interfaces import SIM_TRUTH_TOPIC as TRUTH_TOPIC  # noqa: E402
from ..interfaces import (WALL_CLOCK_MIN_NS, Preview, PreviewError, check_preview, decode_preview,  # noqa: E402
                          preview_from_msg, preview_index, preview_taylor)
from ..interfaces import (DEFAULT_NAMESPACE, contract_topic, namespace_of, normalize_namespace,  # noqa: E402
                          qualify)

REQUIRED_TOPICS = (MEASUREMENT_TOPIC, ESTIMATE_TOPIC, REFERENCE_TOPIC, COMMAND_TOPIC)


REFERENCE_JOINTS = [REFERENCE_JOINT]

MISSING_NS = np.iinfo(np.int64).min  # the *_log_ns value of a sample without that message

FIELD_DOC = {
    "t_s": "stamp - first stamp [s] (float64)",
    "period_s": "stamp[k] - stamp[k-1] [s]; NaN at k = 0",
    "joint_angle_rad": "measurement position[0]: ankle angle phi [rad]",
    "cylinder_position_m": "measurement position[1]: x_c [m]",
    "force_meas_N": "measurement position[2]: F_L = A1 p_A - A2 p_B from the measured pressures [N]",
    "pressure_A_Pa": "measurement position[3] [Pa]",
    "pressure_B_Pa": "measurement position[4] [Pa]",
    "u_applied_V": "measurement position[5]: valve voltage held over [t_k, t_k+1) [V]",
    "joint_velocity_rad_s": "measurement velocity[0] [rad/s]",
    "cylinder_velocity_m_s": "measurement velocity[1] [m/s]",
    "cylinder_accel_m_s2": "measurement effort[1]: x_c'' as the driver measured it [m/s^2] (NaN: none "
                           "carried, the nodes used the joint model's)",
    "force_true_N": "/lepex/sim_truth position[0]: true F_L [N] (NaN if not recorded)",
    "spool_true_A": "/lepex/sim_truth position[1]: true x_v [A] (NaN if not recorded)",
    "force_hat_N": "/lepex/estimate position[0]: F_L_hat [N]",
    "spool_hat_A": "/lepex/estimate position[1]: x_v_hat [A]",
    "residual_force_N_s": "/lepex/estimate velocity[0]: residual of dF_L/dt [N/s]",
    "residual_spool_A_s": "/lepex/estimate velocity[1]: residual of dx_v/dt [A/s]",
    "innovation_N": "/lepex/estimate effort[0] [N]",
    "residual_force_accel_N_s2": "/lepex/estimate effort[1]: rate of the force residual [N/s^2]",
    "leakage_level": "/lepex/estimate position[2]: the leakage-rescheduling level the observer used (NaN: not recorded)",
    "ref_N": "reference r at the stamp [N]: the newest /lepex/reference preview starting at or before it, "
             "point round((k - start)/T), Taylor to k (the controller's rule)",
    "ref_rate_N_s": "reference r' at the stamp [N/s] (same rule)",
    "ref_accel_N_s2": "reference r'' at the stamp [N/s^2] (same rule)",
    "u_cmd_V": "/lepex/valve_command position[0]: the answer to this sample, for [t_k+1, t_k+2) [V]",
    "latency_stamp_s": "command log time - measurement stamp [s] (meaningful in realtime)",
    "latency_log_s": "command log time - measurement log time [s] (meaningful in lockstep)",
    "sample_to_command_latency_s": "latency_stamp_s in realtime, latency_log_s in lockstep [s]",
    "has_truth": "bool: a /lepex/sim_truth message answers this sample",
    "has_estimate": "bool: a /lepex/estimate message answers this sample",
    "has_reference": "bool: a recorded /lepex/reference preview covers this sample",
    "has_command": "bool: a /lepex/valve_command message answers this sample",
    "measurement_log_ns": "int64 bag log time (recorder receive time) of the measurement [ns]",
    "truth_log_ns": "int64 log time of the truth message [ns]; MISSING_NS if none",
    "estimate_log_ns": "int64 log time of the estimate [ns]; MISSING_NS if none",
    "reference_log_ns": "int64 log time of the preview the reference comes from [ns]; MISSING_NS if none",
    "command_log_ns": "int64 log time of the valve command [ns]; MISSING_NS if none",
}


class BagDataError(RuntimeError):
    """The bag cannot be read or does not follow the interface contract (the text says why)."""


class MissingTopicsError(BagDataError):
    """Required topics are absent from the bag (or have no message). ``missing`` names them."""

    def __init__(self, bag: Path, missing: Sequence[str], present: dict[str, int]):
        self.bag = Path(bag)
        self.missing = tuple(missing)
        self.present = dict(present)
        desc = []
        for topic in self.missing:
            desc.append(f"{topic} (listed, but no message)" if topic in self.present else topic)
        have = ", ".join(f"{t} ({n})" for t, n in sorted(self.present.items())) or "none"
        super().__init__(f"bag {self.bag}: missing required topic(s): {', '.join(desc)}; "
                         f"topics with message counts in the bag: {have}")


class NamespaceError(BagDataError):
    """The bag holds the loop topics of several namespaces and none was chosen, or not the one
    chosen. ``namespaces``: those found, sorted."""

    def __init__(self, bag: Path, namespaces: Sequence[str], wanted: str | None):
        self.bag, self.namespaces, self.wanted = Path(bag), tuple(namespaces), wanted
        found = ", ".join(self.namespaces)
        if wanted is None:
            text = (f"bag {self.bag} holds the loop topics of {len(self.namespaces)} stacks, namespaces {found}: "
                    f"choose one (lepex analyze --namespace NAME; load_run(..., namespace=NAME))")
        else:
            text = f"bag {self.bag} has no loop topic in namespace {wanted}; namespaces in the bag: {found}"
        super().__init__(text)


class TopicCounts(dict):
    """Messages per topic, keyed by the bag's (fully qualified) names. A missing key that is a
    contract topic (``lepex/estimate`` or ``/lepex/estimate``) is looked up in the run's namespace."""

    def __init__(self, counts, namespace: str = DEFAULT_NAMESPACE):
        super().__init__(counts)
        self.namespace = namespace

    def _here(self, key):
        rel = contract_topic(key) if isinstance(key, str) else None
        return None if rel is None else qualify(rel, self.namespace)

    def __missing__(self, key):
        here = self._here(key)
        if here is None or here == key or not dict.__contains__(self, here):
            raise KeyError(key)
        return dict.__getitem__(self, here)

    def get(self, key, default=None):
        try:
            return self[key]
        except KeyError:
            return default


# --------------------------------------------------------------------------- decoding per topic

class _Bad(ValueError):
    pass


def _seq(values, n: int, what: str, *, pad: bool = False) -> list[float]:
    values = [float(v) for v in values]
    if len(values) < n:
        if not pad:
            raise _Bad(f"{what} has {len(values)} values, expected {n}")
        values += [math.nan] * (n - len(values))
    return values[:n]


def _names(msg, expected: list[str], what: str) -> None:
    if list(msg.name) != expected:
        raise _Bad(f"{what}: names {list(msg.name)} != {expected}")


def _decode_measurement(msg) -> list[float]:
    _names(msg, MEASUREMENT_NAMES, "measurement")
    return (_seq(msg.position, 6, "measurement position") + _seq(msg.velocity, 2, "measurement velocity")
            + _seq(msg.effort, 2, "measurement effort", pad=True)[1:])     # x_c'', NaN when not carried


def _decode_truth(msg) -> list[float]:
    _names(msg, TRUTH_NAMES, "sim_truth")
    return _seq(msg.position, 2, "sim_truth position")


def _decode_estimate(msg) -> list[float]:
    if list(msg.name) == ESTIMATE_NAMES_V1:     # recorded before the estimate carried its leakage level
        return (_seq(msg.position, 2, "estimate position") + _seq(msg.velocity, 2, "estimate velocity", pad=True)
                + _seq(msg.effort, 2, "estimate effort", pad=True) + [math.nan])
    _names(msg, ESTIMATE_NAMES, "estimate")
    pos = _seq(msg.position, 3, "estimate position")
    return (pos[:2] + _seq(msg.velocity, 2, "estimate velocity", pad=True)
            + _seq(msg.effort, 2, "estimate effort", pad=True) + pos[2:])


def _decode_preview(data: bytes, out: Preview) -> Preview:
    """A recorded preview (CDR bytes) into ``out``: numpy on the bytes, rosbags for other encodings."""
    try:
        return decode_preview(data, out)
    except PreviewError:
        if len(data) >= 4 and data[1] == 1:
            raise
    return preview_from_msg(_typestore().deserialize_cdr(data, CONTRACT_TYPES[REFERENCE_TOPIC]), out)


def _check_recorded_preview(p: Preview, grid_period_ns: int | None) -> None:
    """The controller's layout checks (names, spacing: the samples' period within 1 % where that is
    known, finite values; no plausibility bounds). ``grid_period_ns`` None: realtime stamps, whose
    spacing is the wall clock's (a stalled run skips deadlines), not the period: the preview's own
    even spacing is checked only."""
    n = p.n
    T = round(int(p.tfs_ns[n - 1]) / (n - 1)) if n > 1 else (grid_period_ns or 1_000_000)
    if n > 1 and grid_period_ns is not None and abs(T - grid_period_ns) > grid_period_ns // 100:
        raise PreviewError(f"reference preview: points {T} ns apart, the samples {grid_period_ns} ns")
    check_preview(p, T)


def _decode_command(msg) -> list[float]:
    _names(msg, COMMAND_NAMES, "valve command")
    return _seq(msg.position, 1, "valve command position")


@dataclass(frozen=True)
class _Spec:
    key: str
    topic: str
    fields: tuple[str, ...]
    decode: Callable
    keep: str   # which message of a repeated stamp: "last" | "first"; "preview": the reference rule


SPECS = (
    _Spec("measurement", MEASUREMENT_TOPIC,
          ("joint_angle_rad", "cylinder_position_m", "force_meas_N", "pressure_A_Pa", "pressure_B_Pa",
           "u_applied_V", "joint_velocity_rad_s", "cylinder_velocity_m_s", "cylinder_accel_m_s2"),
          _decode_measurement, "last"),
    _Spec("truth", TRUTH_TOPIC, ("force_true_N", "spool_true_A"), _decode_truth, "last"),
    _Spec("estimate", ESTIMATE_TOPIC,
          ("force_hat_N", "spool_hat_A", "residual_force_N_s", "residual_spool_A_s", "innovation_N",
           "residual_force_accel_N_s2", "leakage_level"), _decode_estimate, "last"),
    _Spec("reference", REFERENCE_TOPIC, ("ref_N", "ref_rate_N_s", "ref_accel_N_s2"), None, "preview"),
    _Spec("command", COMMAND_TOPIC, ("u_cmd_V",), _decode_command, "first"),
)


@lru_cache(maxsize=None)
def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


# --------------------------------------------------------------------------- tolerant MCAP reading

def scan_mcap(path: str | Path, sink: Callable[[str, int, bytes], None]) -> McapScan:
    """Read every message of an MCAP file's data section, also of a file cut short (crash),
    calling ``sink(topic, log_time_ns, data)``; stop at the first incomplete or corrupt record
    (the project's one tolerant reader, :mod:`lepex_ros.bag.mcap_scan`, read on to the footer).
    Returns the :class:`~lepex_ros.bag.mcap_scan.McapScan` (``footer`` False, and ``reason``,
    when the footer was not reached; ``complete`` False when messages were lost). Raises
    :class:`BagDataError` only if the file is not an MCAP file at all.
    """
    path = Path(path)
    scan = McapScan(path)
    for topic, log_ns, data in read_mcap_messages_tolerant(path, scan, to_footer=True):
        sink(topic, log_ns, data)
    if scan.reason.startswith("not an MCAP file"):
        raise BagDataError(f"{path}: not an MCAP file (bad or missing magic)")
    return scan


def has_footer(path: Path) -> bool:
    """The MCAP file ends with its magic: summary and footer were written (a complete file)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            if fh.tell() < 2 * len(MCAP_MAGIC) + 37:
                return False
            fh.seek(-len(MCAP_MAGIC), 2)
            return fh.read() == MCAP_MAGIC
    except OSError:
        return False


# --------------------------------------------------------------------------- reading a bag

@dataclass
class _RawBag:
    messages: dict[str, tuple[list[int], list[bytes]]]
    types: dict[str, str]
    listed: dict[str, int]       # topic -> messages read (0: listed, but none read)
    source: str
    complete: bool
    warnings: list[str]


def _load_metadata(bag: Path, warnings: list[str]) -> dict | None:
    path = bag / "metadata.yaml"
    if not path.is_file():
        return None
    try:
        info = yaml.safe_load(path.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
        if not isinstance(info, dict):
            raise TypeError("not a mapping")
        return info
    except Exception as exc:   # noqa: BLE001
        warnings.append(f"{path}: unreadable rosbag2 metadata ({type(exc).__name__}: {exc}); ignored")
        return None


def _read_bag(bag: Path, wanted: Callable[[str], bool]) -> _RawBag:
    """Messages of every topic ``wanted(topic)`` accepts (log times, bytes), types, counts."""
    warnings: list[str] = []
    if bag.is_file():
        if bag.suffix != ".mcap":
            raise BagDataError(f"{bag}: expected a rosbag2 directory or an .mcap file")
        meta, files = None, [bag]
        warnings.append(f"{bag}: a bare MCAP file (no rosbag2 metadata.yaml)")
    elif bag.is_dir():
        meta = _load_metadata(bag, warnings)
        files = []
        if meta is not None:
            storage = meta.get("storage_identifier", "mcap")
            if storage != "mcap":
                raise BagDataError(f"bag {bag}: storage {storage!r} is not supported (only mcap)")
            files = [bag / Path(p).name for p in meta.get("relative_file_paths") or []]
            if missing := [p.name for p in files if not p.is_file()]:
                warnings.append(f"bag {bag}: files listed in metadata.yaml are missing: {missing}")
                files = [p for p in files if p.is_file()]
        else:
            warnings.append(f"bag {bag}: no usable metadata.yaml; reading every *.mcap file in it")
        if not files:
            files = sorted(bag.glob("*.mcap"))
        if not files:
            raise BagDataError(f"bag {bag}: no MCAP file found")
    else:
        raise BagDataError(f"bag {bag} does not exist")

    meta_types: dict[str, str] = {}
    listed: dict[str, int] = {}
    if meta is not None:
        for entry in meta.get("topics_with_message_count") or []:
            try:
                tm = entry["topic_metadata"]
                meta_types[tm["name"]] = tm["type"]
                listed[tm["name"]] = 0
            except (KeyError, TypeError):
                continue

    messages: dict[str, tuple[list[int], list[bytes]]] = {t: ([], []) for t in listed if wanted(t)}

    if meta is not None and bag.is_dir() and all(has_footer(p) for p in files):
        try:
            from rosbags.rosbag2 import Reader
            types: dict[str, str] = {}
            with Reader(bag) as reader:
                for conn in reader.connections:
                    types.setdefault(conn.topic, conn.msgtype)
                    listed.setdefault(conn.topic, 0)
                conns = [c for c in reader.connections if wanted(c.topic)]
                logs: dict[str, list[int]] = {c.topic: [] for c in conns}
                datas: dict[str, list[bytes]] = {c.topic: [] for c in conns}
                if conns:
                    for conn, log_ns, data in reader.messages(connections=conns):
                        logs[conn.topic].append(log_ns)
                        datas[conn.topic].append(bytes(data))
            for t in logs:
                messages[t] = (logs[t], datas[t])
            return _RawBag(messages, {**meta_types, **types}, _counted(listed, messages), "rosbags",
                           True, warnings)
        except Exception as exc:   # noqa: BLE001 - fall back to the stream reader
            warnings.append(f"bag {bag}: rosbags Reader failed ({type(exc).__name__}: {exc}); "
                            "read with the tolerant MCAP stream reader instead")
            messages = {t: ([], []) for t in listed if wanted(t)}

    def sink(topic: str, log_ns: int, data: bytes) -> None:
        entry = messages.get(topic)
        if entry is None:
            if not wanted(topic):
                return
            entry = messages[topic] = ([], [])
        entry[0].append(log_ns)
        entry[1].append(data)

    complete = True
    types = dict(meta_types)
    for path in files:
        scan = scan_mcap(path, sink)
        for topic, schema in scan.types.items():
            types.setdefault(topic, schema)
            listed.setdefault(topic, 0)
        if not scan.footer:
            if not scan.complete:
                complete = False
            warnings.append(scan.describe())
        if scan.n_orphans:
            warnings.append(f"{path.name}: {scan.n_orphans} message(s) of an undeclared channel skipped")
    return _RawBag(messages, types, _counted(listed, messages), "mcap-stream", complete, warnings)


def _counted(listed: dict[str, int], messages: dict[str, tuple[list, list]]) -> dict[str, int]:
    out = dict(listed)
    for topic, (logs, _) in messages.items():
        if logs or topic in out:
            out[topic] = len(logs)
    return out


# --------------------------------------------------------------------------- alignment

def _dedupe(stamps: np.ndarray, logs: np.ndarray, keep: str) -> np.ndarray:
    """Indices of one message per distinct stamp (the first or last in log-time order, ties in
    read order), sorted by stamp."""
    order = np.lexsort((np.arange(stamps.size), logs))
    if keep == "last":
        order = order[::-1]
    _, first = np.unique(stamps[order], return_index=True)
    return order[first]


def _reference_fields(spec: _Spec, messages: tuple[list[int], list[bytes]], samples: np.ndarray,
                      warnings: list[str], counts: dict[str, int]) -> dict[str, np.ndarray]:
    """The reference fields on the sample grid from the recorded previews (module docstring).

    Two passes over the messages so that memory does not grow with the run: the first decodes
    and checks each preview into one reused buffer, keeping its start, length and spacing; then
    every sample is given its preview (newest in log order starting at or before it); the second
    pass decodes only the previews some sample uses and reads their points."""
    logs_list, datas = messages
    N = samples.size
    grid_T = int(round(float(np.median(np.diff(samples))))) if N > 1 else 1_000_000
    grid_T = max(grid_T, 1) if not (N and int(samples[0]) >= WALL_CLOCK_MIN_NS) else None
    M = len(datas)
    order = np.lexsort((np.arange(M), np.asarray(logs_list, dtype=np.int64))) if M else np.zeros(0, dtype=np.int64)
    starts = np.zeros(M, dtype=np.int64)
    npts = np.zeros(M, dtype=np.int64)
    period = np.ones(M, dtype=np.int64)
    ok = np.zeros(M, dtype=bool)
    buf = Preview()
    bad, first_error = 0, ""
    for j, m in enumerate(order.tolist()):           # j: log order
        try:
            p = _decode_preview(datas[m], buf)
            _check_recorded_preview(p, grid_T)
        except Exception as exc:   # noqa: BLE001 - a bad message is skipped and counted, as the controller does
            bad += 1
            first_error = first_error or f"{type(exc).__name__}: {exc}"
            continue
        starts[j], npts[j], period[j], ok[j] = p.start_ns, p.n, p.period_ns, True
    if bad:
        warnings.append(f"{spec.topic}: {bad} of {M} message(s) could not be decoded or break the preview "
                        f"contract, skipped (first: {first_error})")
    counts[spec.topic] = int(ok.sum())
    logs = np.asarray(logs_list, dtype=np.int64)[order] if M else np.zeros(0, dtype=np.int64)
    good = np.flatnonzero(ok)                        # log-order indices of the valid previews
    has = np.zeros(N, dtype=bool)
    log_out = np.full(N, MISSING_NS, dtype=np.int64)
    cols = {name: np.full(N, np.nan) for name in spec.fields}
    if good.size:
        by_start = good[np.argsort(starts[good], kind="stable")]
        newest = np.maximum.accumulate(by_start)     # newest (log order) among those starting <= each
        pos = np.searchsorted(starts[by_start], samples, side="right") - 1
        cand = pos >= 0
        use = np.full(N, -1, dtype=np.int64)
        use[cand] = newest[pos[cand]]
        k = np.flatnonzero(cand)
        j = use[k]
        i = preview_index(samples[k], starts[j], period[j])
        covered = i < npts[j]
        k, j, i = k[covered], j[covered], i[covered]
        has[k] = True
        log_out[k] = logs[j]
        dt = (samples[k] - (starts[j] + i * period[j])) / 1e9
        point = np.empty((3, k.size))
        srt = np.argsort(j, kind="stable")
        js = j[srt]
        bounds = np.flatnonzero(np.diff(js)) + 1
        for a, b in zip(np.concatenate(([0], bounds)).tolist(), np.concatenate((bounds, [js.size])).tolist()):
            if a == b:
                continue
            p = _decode_preview(datas[int(order[js[a]])], buf)
            sel = srt[a:b]
            ii = i[sel]
            point[0, sel], point[1, sel], point[2, sel] = p.r[ii], p.dr[ii], p.ddr[ii]
        r, dr, ddr = preview_taylor(point[0], point[1], point[2], dt)
        for name, values in zip(spec.fields, (r, dr, ddr)):
            cols[name][k] = values
    if M and (short := N - int(has.sum())):
        warnings.append(f"{spec.topic}: {short} of {N} samples are covered by no preview (NaN there)")
    return {**cols, f"has_{spec.key}": has, f"{spec.key}_log_ns": log_out}


def _classify_clock(ns: int) -> str:
    return "wall" if ns >= WALL_CLOCK_MIN_NS else "sim"


@dataclass(eq=False)
class RunData:
    """One recorded run on the measurement grid.

    ``samples``: sorted distinct measurement stamps (int64 ns). ``fields``: per-sample arrays of
    the same length (float64 values, NaN where missing; bool ``has_*``; int64 ``*_log_ns``), see
    :data:`FIELD_DOC`. A field reads as ``run.force_meas_N`` or ``run["force_meas_N"]``.
    ``mode``: ``"lockstep"`` or ``"realtime"``; ``stamp_clock`` / ``log_clock``: ``"sim"`` or
    ``"wall"``; ``source``: ``"rosbags"`` or ``"mcap-stream"``; ``complete``: False when the
    recording was cut short (``warnings`` names the cut); ``topic_counts``: messages decoded per
    topic (every topic in the bag, 0 for the ones not decoded or without messages; a :class:`TopicCounts`);
    ``namespace``: the stack's namespace the run was read from (``/`` by default)."""

    bag_dir: Path
    samples: np.ndarray
    fields: dict[str, np.ndarray]
    mode: str
    stamp_clock: str
    log_clock: str
    source: str
    complete: bool
    topic_counts: dict[str, int]
    warnings: list[str]
    namespace: str = DEFAULT_NAMESPACE

    def __len__(self) -> int:
        return int(self.samples.size)

    def __getitem__(self, name: str) -> np.ndarray:
        if name in ("samples", "stamp_ns"):
            return self.samples
        try:
            return self.fields[name]
        except KeyError:
            raise KeyError(f"RunData has no field {name!r}; fields: {sorted(self.fields)}") from None

    def __getattr__(self, name: str):
        fields = self.__dict__.get("fields")
        if fields is not None and name in fields:
            return fields[name]
        raise AttributeError(f"RunData has no attribute or field {name!r}")

    @property
    def n(self) -> int:
        return int(self.samples.size)

    @property
    def has_truth(self) -> bool:
        """True when /lepex/sim_truth answers at least one sample."""
        return bool(self.fields["has_truth"].any())

    @property
    def latency_source(self) -> str:
        """``"stamp"`` (realtime: command log - measurement stamp) or ``"log"`` (lockstep: command
        log - measurement log): what ``sample_to_command_latency_s`` is."""
        return "stamp" if self.mode == "realtime" else "log"

    @property
    def latency_s(self) -> np.ndarray:
        return self.fields["sample_to_command_latency_s"]

    def as_dict(self) -> dict[str, np.ndarray]:
        """``{"stamp_ns": samples, **fields}`` (the arrays themselves, not copies)."""
        return {"stamp_ns": self.samples, **self.fields}

    def to_dataframe(self):
        """A pandas DataFrame, one row per sample, indexed by ``stamp_ns``, one column per field.
        Raises ImportError (with what to do) when pandas is not installed."""
        try:
            import pandas as pd
        except ImportError as exc:
            raise ImportError(
                "RunData.to_dataframe() needs pandas, which is not installed in this environment "
                "(pip install pandas); RunData.as_dict() gives the same columns as numpy arrays") from exc
        return pd.DataFrame(dict(self.fields), index=pd.Index(self.samples, name="stamp_ns"))


def bag_namespaces(topics: Iterable[str]) -> list[str]:
    """The namespaces (sorted) of the loop topics among ``topics`` (a bag's topic names)."""
    return sorted({ns for ns in map(namespace_of, topics) if ns is not None})


def _choose_namespace(bag: Path, found: list[str], namespace: str | None) -> str:
    if namespace is not None:
        ns = normalize_namespace(namespace)
        if found and ns not in found:
            raise NamespaceError(bag, found, ns)
        return ns
    if len(found) > 1:
        raise NamespaceError(bag, found, None)
    return found[0] if found else DEFAULT_NAMESPACE


def load_run(bag_dir: str | Path, *, required: Iterable[str] = REQUIRED_TOPICS,
             mode: str | None = None, namespace: str | None = None) -> RunData:
    """Read a rosbag2 directory (metadata.yaml + .mcap; a bare .mcap file also works) into a
    :class:`RunData` (see the module docstring for reading, alignment and latency).

    ``required``: contract topics that must have at least one message (default: measurement, estimate,
    reference, valve command; sim_truth is optional), else :class:`MissingTopicsError`.
    ``mode``: ``"lockstep"`` / ``"realtime"`` to override the detection from the stamps.
    ``namespace``: the stack to read (``left`` or ``/left``; module docstring, Namespaces); None: the
    only one in the bag, else :class:`NamespaceError` (ValueError for a malformed name).
    """
    bag = Path(bag_dir)
    if mode not in (None, "lockstep", "realtime"):
        raise ValueError(f"mode must be None, 'lockstep' or 'realtime', not {mode!r}")
    if namespace is not None:
        normalize_namespace(namespace)             # a malformed name fails before the bag is read
    raw = _read_bag(bag, lambda t: namespace_of(t) is not None)
    ns = _choose_namespace(bag, bag_namespaces({*raw.listed, *raw.messages}), namespace)
    specs = [_replace(s, topic=qualify(s.topic, ns)) for s in SPECS]
    required = list(dict.fromkeys(qualify(contract_topic(t) or t, ns) for t in required))
    meas_topic = specs[0].topic
    if meas_topic not in required:
        required.insert(0, meas_topic)             # it defines the sample grid
    warnings = raw.warnings
    missing = [t for t in required if not raw.messages.get(t, ([], []))[0]]
    if missing:
        raise MissingTopicsError(bag, missing, raw.listed)
    for spec in specs:
        raw.messages.setdefault(spec.topic, ([], []))
        found = raw.types.get(spec.topic)
        want = CONTRACT_TYPES[contract_topic(spec.topic)]
        if found and raw.messages[spec.topic][0] and found != want:
            raise BagDataError(f"bag {bag}: topic {spec.topic} has type {found}, the contract "
                               f"(docs/ros_interfaces.md) says {want}")

    store = _typestore()
    decoded: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    counts = dict(raw.listed)
    for spec in specs:
        if spec.decode is None:
            continue                   # the reference previews: _reference_fields below
        logs_list, datas = raw.messages[spec.topic]
        n = len(datas)
        stamps = np.empty(n, dtype=np.int64)
        values = np.full((n, len(spec.fields)), np.nan)
        ok = np.ones(n, dtype=bool)
        bad, first_error = 0, ""
        typename = CONTRACT_TYPES[contract_topic(spec.topic)]
        for i, data in enumerate(datas):
            try:
                msg = store.deserialize_cdr(data, typename)
                stamp = msg.header.stamp
                stamps[i] = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
                values[i] = spec.decode(msg)
            except Exception as exc:   # noqa: BLE001 - a bad message is skipped and counted
                ok[i] = False
                bad += 1
                first_error = first_error or f"{type(exc).__name__}: {exc}"
        if bad:
            warnings.append(f"{spec.topic}: {bad} of {n} message(s) could not be decoded or break the "
                            f"contract layout, skipped (first: {first_error})")
        logs = np.asarray(logs_list, dtype=np.int64)
        decoded[spec.key] = (stamps[ok], logs[ok], values[ok])
        counts[spec.topic] = int(ok.sum())

    # the grid: distinct measurement stamps
    m_stamps, m_logs, m_values = decoded["measurement"]
    if m_stamps.size == 0:
        raise BagDataError(f"bag {bag}: no decodable {meas_topic} message")
    idx = _dedupe(m_stamps, m_logs, "last")
    if (dups := m_stamps.size - idx.size):
        warnings.append(f"{meas_topic}: {dups} message(s) repeat a stamp (lockstep re-publication "
                        "or re-activation); the last one of each stamp is kept")
    samples = m_stamps[idx]
    N = samples.size
    fields: dict[str, np.ndarray] = {}
    fields["t_s"] = (samples - samples[0]) / 1e9
    period = np.full(N, np.nan)
    period[1:] = np.diff(samples) / 1e9
    fields["period_s"] = period
    for j, name in enumerate(specs[0].fields):
        fields[name] = m_values[idx, j].copy()
    fields["measurement_log_ns"] = m_logs[idx].copy()

    for spec in specs[1:]:
        if spec.decode is None:
            fields.update(_reference_fields(spec, raw.messages[spec.topic], samples, warnings, counts))
            continue
        stamps, logs, values = decoded[spec.key]
        has = np.zeros(N, dtype=bool)
        log_out = np.full(N, MISSING_NS, dtype=np.int64)
        cols = {name: np.full(N, np.nan) for name in spec.fields}
        if stamps.size:
            idx = _dedupe(stamps, logs, spec.keep)
            if (dups := stamps.size - idx.size):
                warnings.append(f"{spec.topic}: {dups} message(s) repeat a stamp; the {spec.keep} one of "
                                "each stamp is kept")
            su = stamps[idx]
            pos = np.searchsorted(samples, su)
            hit = pos < N
            hit[hit] = samples[pos[hit]] == su[hit]
            if (off := int((~hit).sum())):
                warnings.append(f"{spec.topic}: {off} message(s) with a stamp of no recorded measurement, "
                                "dropped")
            p, sel = pos[hit], idx[hit]
            has[p] = True
            log_out[p] = logs[sel]
            for j, name in enumerate(spec.fields):
                cols[name][p] = values[sel, j]
        if stamps.size and (short := N - int(has.sum())):
            warnings.append(f"{spec.topic}: {short} of {N} samples have no message (NaN there)")
        fields.update(cols)
        fields[f"has_{spec.key}"] = has
        fields[f"{spec.key}_log_ns"] = log_out

    has_cmd = fields["has_command"]
    cmd_log = fields["command_log_ns"]
    lat_stamp = np.full(N, np.nan)
    lat_log = np.full(N, np.nan)
    lat_stamp[has_cmd] = (cmd_log[has_cmd] - samples[has_cmd]) / 1e9
    lat_log[has_cmd] = (cmd_log[has_cmd] - fields["measurement_log_ns"][has_cmd]) / 1e9
    fields["latency_stamp_s"] = lat_stamp
    fields["latency_log_s"] = lat_log

    stamp_clock = _classify_clock(int(samples[0]))
    log_clock = _classify_clock(int(np.median(fields["measurement_log_ns"])))
    detected = "realtime" if stamp_clock == "wall" else "lockstep"
    if mode is None:
        mode = detected
    elif mode != detected:
        warnings.append(f"mode {mode!r} given, but the stamps are {stamp_clock} clock ({detected} run?)")
    fields["sample_to_command_latency_s"] = lat_stamp if mode == "realtime" else lat_log

    if stamp_clock == "sim" and samples[0] != 0:
        warnings.append(f"the first recorded sample is at sim time {samples[0] / 1e9:.9g} s, not 0 (the "
                        "recorder missed the start?): t_s counts from it, lepex sim's t from 0")
    if log_clock == "sim":
        warnings.append("the recorder ran on sim time (use_sim_time: log times follow /clock): "
                        "latency_log_s and late-command checks measure /clock steps, not computation time")
    if mode == "realtime" and log_clock != stamp_clock:
        warnings.append("realtime stamps are wall clock but the log times are not: latency_stamp_s is "
                        "meaningless")
    if mode == "realtime" and has_cmd.any() and (neg := int((lat_stamp[has_cmd] < 0).sum())):
        warnings.append(f"{neg} command(s) logged before their sample's stamp: recorder and driver "
                        "clocks disagree (different hosts?)")

    return RunData(bag, samples, fields, mode, stamp_clock, log_clock, raw.source, raw.complete,
                   TopicCounts(counts, ns), warnings, ns)
