"""The topic contract in code (docs/ros_interfaces.md in prose): names, types, field layouts.

ROS-free, so the nodes, the conversions and the offline analysis share one definition.
"""
import re as _re

# Loop topics are *relative* names: a node resolves them in its namespace, so one stack per joint
# runs under /left, /right, ... and the default namespace "/" gives "/lepex/measurement" etc. as
# before (the shipped bags hold those). Rules: docs/ros_interfaces.md, "Namespaces".
MEASUREMENT_TOPIC = "lepex/measurement"
SIM_TRUTH_TOPIC = "lepex/sim_truth"
ESTIMATE_TOPIC = "lepex/estimate"
REFERENCE_TOPIC = "lepex/reference"
COMMAND_TOPIC = "lepex/valve_command"
# Absolute on purpose. /clock: rclpy's TimeSource subscribes to the absolute "/clock" whatever the
# namespace, so a namespaced stack remaps it for every node (:func:`namespace_remaps`).
# /diagnostics: one global topic that an aggregator reads; each status names its stack instead
# (:func:`status_prefix`).
CLOCK_TOPIC = "/clock"
DIAGNOSTICS_TOPIC = "/diagnostics"

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

LOOP_TOPIC_TYPES = {
    MEASUREMENT_TOPIC: JOINT_STATE,
    SIM_TRUTH_TOPIC: JOINT_STATE,
    ESTIMATE_TOPIC: JOINT_STATE,
    REFERENCE_TOPIC: JOINT_TRAJECTORY,
    COMMAND_TOPIC: JOINT_STATE,
}
RECORDED_TOPICS = {**LOOP_TOPIC_TYPES, DIAGNOSTICS_TOPIC: DIAGNOSTIC_ARRAY}

# ------------------------------------------------------------------ namespaces (docs/ros_interfaces.md)
DEFAULT_NAMESPACE = "/"
_NS_TOKEN = _re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
NAMESPACE_RULE = ("'' or '/' (the default namespace), or tokens of letters, digits and '_' not starting "
                  "with a digit, separated by '/', e.g. left or /exo/left")


def normalize_namespace(namespace) -> str:
    """The absolute form of a stack's namespace: ``None``, ``''``, ``'/'`` -> ``'/'``; ``'left'``,
    ``'/left'``, ``'left/'`` -> ``'/left'``. ValueError names the value and :data:`NAMESPACE_RULE`
    (the ROS 2 name rules, rcl_validate_namespace, without ``~`` and substitutions)."""
    text = "" if namespace is None else str(namespace).strip()
    body = text.strip("/")
    if not body:
        if text not in ("", "/"):
            raise ValueError(f"namespace {namespace!r}: allowed {NAMESPACE_RULE}")
        return DEFAULT_NAMESPACE
    tokens = body.split("/")
    if not all(_NS_TOKEN.fullmatch(t) for t in tokens) or text.startswith("//") or text.endswith("//"):
        raise ValueError(f"namespace {namespace!r}: allowed {NAMESPACE_RULE}")
    return "/" + "/".join(tokens)


def qualify(topic: str, namespace: str = DEFAULT_NAMESPACE) -> str:
    """The fully qualified name of ``topic`` in ``namespace`` (as rcl expands it, without remaps):
    an absolute name is itself, a relative one goes under the namespace."""
    if topic.startswith("/"):
        return topic
    ns = normalize_namespace(namespace)
    return f"{ns.rstrip('/')}/{topic}"


def qualified_topics(topics, namespace: str = DEFAULT_NAMESPACE):
    """:func:`qualify` over a mapping's keys (values kept) or a sequence (a list)."""
    if isinstance(topics, dict):
        return {qualify(t, namespace): v for t, v in topics.items()}
    return [qualify(t, namespace) for t in topics]


def contract_topic(name: str) -> str | None:
    """The contract's name of a topic named relative or fully qualified in any namespace
    (``/left/lepex/measurement`` -> ``lepex/measurement``; ``/clock``, ``/diagnostics`` themselves);
    None for a topic not in the contract."""
    if name in (CLOCK_TOPIC, DIAGNOSTICS_TOPIC) or name in LOOP_TOPIC_TYPES:
        return name
    for rel in LOOP_TOPIC_TYPES:
        if name.endswith("/" + rel):
            return rel
    return None


def namespace_of(name: str) -> str | None:
    """The namespace of a fully qualified loop topic (``/left/lepex/measurement`` -> ``/left``,
    ``/lepex/measurement`` -> ``/``); None for another name."""
    rel = contract_topic(name)
    if rel is None or rel not in LOOP_TOPIC_TYPES or not name.startswith("/"):
        return None
    ns = name[:-len(rel) - 1] or DEFAULT_NAMESPACE
    try:
        return normalize_namespace(ns)
    except ValueError:
        return None


def status_prefix(namespace: str) -> str:
    """What a DiagnosticStatus ``name`` and ``hardware_id`` start with in ``namespace``: ``''`` in
    the default namespace (names as before: ``hydraulic_driver: loop``), else the namespace without
    its leading slash and a slash (``left/hydraulic_driver: loop``), so statuses of several stacks
    on the one /diagnostics stay apart (diagnostic_aggregator's analyzers match name prefixes)."""
    ns = normalize_namespace(namespace)
    return "" if ns == DEFAULT_NAMESPACE else ns[1:] + "/"


def namespace_remaps(namespace: str) -> list[tuple[str, str]]:
    """The remap rules every process of a stack in ``namespace`` gets (none in the default one):
    ``__ns`` (global to the process, so it moves every node of lepex_stack / lepex_loop too) and
    ``/clock`` -> ``<ns>/clock``, so each lockstep driver's sim time and every TimeSource of its
    stack (rclpy subscribes to the absolute /clock) stay on the stack's own clock topic."""
    ns = normalize_namespace(namespace)
    if ns == DEFAULT_NAMESPACE:
        return []
    return [("__ns", ns), (CLOCK_TOPIC, qualify(CLOCK_TOPIC.lstrip("/"), ns))]

# JointState `name` layouts (position / velocity / effort meanings: docs/ros_interfaces.md)
MEASUREMENT_NAMES = ["ankle", "cylinder", "load_force", "pressure_A", "pressure_B", "valve"]
TRUTH_NAMES = ["load_force", "spool"]
# the estimate carries the leakage-rescheduling level its observer used (position[2], an integer), so the
# controller applies the same design at the same sample (docs/ros_interfaces.md); bags recorded before
# 2026-12-24 17:40 UTC hold the two-joint layout, which still parses (no level: the controller's own)
ESTIMATE_NAMES = ["load_force", "spool", "leakage"]
ESTIMATE_NAMES_V1 = ["load_force", "spool"]
COMMAND_NAMES = ["valve"]
REFERENCE_JOINT = "load_force"


# ------------------------------------------------------------------ the reference preview
# /lepex/reference carries a *preview* of the coming reference (docs/ros_interfaces.md): one
# JointTrajectory whose header.stamp is the stamp of its first point (a sample stamp), points
# every sample period T with positions [r], velocities [r'], accelerations [r''] and
# time_from_start = i T. A sample of stamp k takes its reference from the newest preview whose
# first stamp is <= k (preview_point + preview_taylor). The code below is ROS-free (struct and
# numpy) so the controller and the offline analysis share one definition of the rule and of the
# byte layout.
import struct as _struct

import numpy as _np

WALL_CLOCK_MIN_NS = 10**17       # stamps from here on are epoch (wall clock, realtime) ns, not sim time k T
PREVIEW_MAX_POINTS = 10_000      # a longer preview is refused (layout): 10 s at 1 kHz
PREVIEW_SPACING_TOL_NS = 1_000   # |time_from_start[i] - i T| allowed (a publisher rounding float seconds)
PREVIEW_POINT_FIELDS = ("r", "dr", "ddr")


class PreviewError(ValueError):
    """A preview that breaks the contract; ``reason`` is one of the conversions' REASONS
    (``layout``, ``non_finite``, ``out_of_range``, ``stamp_future``)."""

    def __init__(self, message: str, reason: str = "layout"):
        super().__init__(message)
        self.reason = reason


def preview_index(k_ns, start_ns, period_ns):
    """The preview point of sample stamp ``k_ns``: round((k - start) / T) in integer ns (halves up);
    ints or int64 arrays."""
    return (k_ns - start_ns + period_ns // 2) // period_ns


def preview_taylor(r, dr, ddr, dt_s):
    """Second order Taylor step ``dt_s`` from a preview point: ``(r + dt r' + dt^2 r''/2, r' + dt r'', r'')``.

    One expression for floats and numpy arrays, so the controller (floats) and the analysis
    (arrays) give bit-identical values; ``dt_s`` 0 gives the point itself."""
    return r + dt_s * (dr + 0.5 * dt_s * ddr), dr + dt_s * ddr, ddr


class Preview:
    """One preview in preallocated arrays (grown, never shrunk, up to :data:`PREVIEW_MAX_POINTS`).

    ``start_ns`` (header.stamp), ``n`` points, ``period_ns`` (the spacing it was checked against,
    0 if unchecked), ``r``, ``dr``, ``ddr`` (float64) and ``tfs_ns`` (time_from_start, int64) in
    their first ``n`` entries; ``joint_names`` as decoded."""

    __slots__ = ("start_ns", "n", "period_ns", "r", "dr", "ddr", "tfs_ns", "joint_names", "received_ns")

    def __init__(self, capacity: int = 256):
        self.start_ns = 0
        self.n = 0
        self.period_ns = 0
        self.joint_names: list[str] = []
        self.received_ns = 0          # the receiver's own clock (monotonic), for diagnostics
        self._alloc(capacity)

    def _alloc(self, capacity: int) -> None:
        self.r = _np.zeros(capacity)
        self.dr = _np.zeros(capacity)
        self.ddr = _np.zeros(capacity)
        self.tfs_ns = _np.zeros(capacity, dtype=_np.int64)

    def reserve(self, n: int) -> None:
        if n > self.r.size:
            self._alloc(max(n, 2 * self.r.size))

    @property
    def end_ns(self) -> int:
        """Stamp of the last point (start + (n - 1) T)."""
        return self.start_ns + (self.n - 1) * self.period_ns

    def copy_from(self, other: "Preview") -> None:
        n = other.n
        self.reserve(n)
        self.start_ns, self.n, self.period_ns = other.start_ns, n, other.period_ns
        self.joint_names = list(other.joint_names)
        self.received_ns = other.received_ns
        self.r[:n], self.dr[:n], self.ddr[:n], self.tfs_ns[:n] = other.r[:n], other.dr[:n], other.ddr[:n], other.tfs_ns[:n]

    def set_points(self, start_ns: int, period_ns: int, r, dr, ddr) -> "Preview":
        """Fill from sequences (time_from_start = i T)."""
        n = len(r)
        self.reserve(n)
        self.start_ns, self.n, self.period_ns = int(start_ns), n, int(period_ns)
        self.joint_names = [REFERENCE_JOINT]
        self.r[:n], self.dr[:n], self.ddr[:n] = r, dr, ddr
        self.tfs_ns[:n] = _np.arange(n, dtype=_np.int64) * self.period_ns
        return self


def check_preview(p: Preview, period_ns: int, force_N: float = _np.inf, force_rate_N_s: float = _np.inf) -> None:
    """Check a decoded preview against the contract; sets ``p.period_ns``. Raises :class:`PreviewError`:

    - ``layout``: joint_names not [load_force], no point, more than PREVIEW_MAX_POINTS, a first
      time_from_start other than 0, points not spaced by ``period_ns`` (within
      PREVIEW_SPACING_TOL_NS) or time_from_start not increasing;
    - ``non_finite`` / ``out_of_range``: r, r' beyond ``force_N``, ``force_rate_N_s`` (NaN and inf
      fail too), r'' not finite; the text names the first bad point and value.
    """
    n = p.n
    if p.joint_names != [REFERENCE_JOINT]:
        raise PreviewError(f"reference preview: joint_names {p.joint_names} != [{REFERENCE_JOINT!r}]")
    if n < 1:
        raise PreviewError("reference preview: no point")
    if n > PREVIEW_MAX_POINTS:
        raise PreviewError(f"reference preview: {n} points, more than {PREVIEW_MAX_POINTS}")
    tfs = p.tfs_ns[:n]
    if tfs[0] != 0:
        raise PreviewError(f"reference preview: the first point's time_from_start is {int(tfs[0])} ns, not 0 "
                           "(header.stamp is the first point's stamp)")
    if n > 1:
        dev = tfs - _np.arange(n, dtype=_np.int64) * period_ns
        if not (_np.all(_np.abs(dev) <= PREVIEW_SPACING_TOL_NS) and _np.all(tfs[1:] > tfs[:-1])):
            bad = int(_np.argmax((_np.abs(dev) > PREVIEW_SPACING_TOL_NS)
                                 | _np.concatenate(([False], tfs[1:] <= tfs[:-1]))))
            raise PreviewError(f"reference preview: point {bad} at time_from_start {int(tfs[bad])} ns, expected "
                               f"{bad * period_ns} ns (points every T = {period_ns} ns, increasing)")
    p.period_ns = int(period_ns)
    r, dr, ddr = p.r[:n], p.dr[:n], p.ddr[:n]
    with _np.errstate(invalid="ignore"):
        ok = (_np.all(_np.abs(r) <= force_N) and _np.all(_np.abs(dr) <= force_rate_N_s)
              and bool(_np.all(_np.isfinite(ddr))))
    if ok:
        return
    for name, values, bound in (("r", r, force_N), ("r'", dr, force_rate_N_s), ("r''", ddr, _np.inf)):
        finite = _np.isfinite(values)
        if not finite.all():
            i = int(_np.argmin(finite))
            raise PreviewError(f"reference preview: point {i}: {name} is not finite ({values[i]})", "non_finite")
        with _np.errstate(invalid="ignore"):
            out = _np.abs(values) > bound
        if out.any():
            i = int(_np.argmax(out))
            raise PreviewError(f"reference preview: point {i}: {name} = {values[i]:.6g} is outside the plausible "
                               f"[{-bound:.6g}, {bound:.6g}]", "out_of_range")
    raise AssertionError("a failed preview check did not name its value")  # pragma: no cover


# -- byte layout (XCDR1 little endian, the encoding rclpy serializes; alignment counts from byte 4)
_CDR_LE = b"\x00\x01\x00\x00"
_U32 = _struct.Struct("<I")
_TIME = _struct.Struct("<iI")
_F64 = _struct.Struct("<d")
# one point with one value in positions, velocities, accelerations and an empty effort: its field
# offsets depend only on where it starts modulo 8 (0: layout A, 60 bytes; 4: layout B, 56 bytes;
# both end on 4 modulo 8, so every point after the first has layout B)
_POINT_FIELDS = ["pn", "pos", "vn", "vel", "an", "acc", "en", "sec", "nsec"]
_POINT_FORMATS = ["<u4", "<f8", "<u4", "<f8", "<u4", "<f8", "<u4", "<i4", "<u4"]
_POINT_A = _np.dtype({"names": _POINT_FIELDS, "formats": _POINT_FORMATS,
                      "offsets": [0, 8, 16, 24, 32, 40, 48, 52, 56], "itemsize": 60})
_POINT_B = _np.dtype({"names": _POINT_FIELDS, "formats": _POINT_FORMATS,
                      "offsets": [0, 4, 12, 20, 28, 36, 44, 48, 52], "itemsize": 56})
_FIRST_POINT = {60: _struct.Struct("<I4xdI4xdI4xdIiI"), 56: _struct.Struct("<IdI4xdI4xdIiI")}
_B_COUNT_WORDS = (0, 3, 7, 11)
_B_COUNTS = _np.array([1, 1, 1, 0], dtype=_np.uint32)


def _align(pos: int, n: int) -> int:
    """``pos`` (an index into the data) aligned to ``n`` relative to the CDR origin, byte 4."""
    return 4 + ((pos - 4 + n - 1) // n) * n


def _header_and_names(data) -> tuple[int, int, list[str], int, int]:
    """``(sec, nanosec, joint_names, n_points, index of the first point)``; PreviewError (layout) if cut."""
    size = len(data)
    try:
        if bytes(data[:4]) != _CDR_LE:
            raise PreviewError(f"reference preview: not little-endian CDR (encapsulation {bytes(data[:4]).hex()})")
        sec, nsec = _TIME.unpack_from(data, 4)
        (flen,) = _U32.unpack_from(data, 12)
        pos = 16 + flen
        pos = _align(pos, 4)
        (count,) = _U32.unpack_from(data, pos)
        pos += 4
        if count > 64:
            raise PreviewError(f"reference preview: {count} joint names")
        names = []
        for _ in range(count):
            pos = _align(pos, 4)
            (slen,) = _U32.unpack_from(data, pos)
            if slen < 1 or pos + 4 + slen > size:
                raise PreviewError("reference preview: cut inside joint_names")
            names.append(bytes(data[pos + 4:pos + 3 + slen]).decode("utf-8", "replace"))
            pos += 4 + slen
        pos = _align(pos, 4)
        (npts,) = _U32.unpack_from(data, pos)
        pos += 4
    except _struct.error:
        raise PreviewError(f"reference preview: {size} bytes, cut before its points") from None
    return sec, nsec, names, npts, pos


def _points_generic(data, pos: int, npts: int, out: Preview) -> None:
    """Walk the points one by one (any sequence lengths; effort ignored)."""
    try:
        for i in range(npts):
            vals = []
            for field in range(4):   # positions, velocities, accelerations, effort
                pos = _align(pos, 4)
                (cnt,) = _U32.unpack_from(data, pos)
                pos += 4
                if cnt:
                    pos = _align(pos, 8)
                    if pos + 8 * cnt > len(data):
                        raise PreviewError(f"reference preview: cut inside point {i}")
                    if field < 3:
                        if cnt != 1:
                            raise PreviewError(f"reference preview: point {i} has {cnt} values in "
                                               f"{('positions', 'velocities', 'accelerations')[field]}, expected 1")
                        vals.append(_F64.unpack_from(data, pos)[0])
                    pos += 8 * cnt
                elif field < 3:
                    raise PreviewError(f"reference preview: point {i} has no value in "
                                       f"{('positions', 'velocities', 'accelerations')[field]}, expected 1")
            pos = _align(pos, 4)
            sec, nsec = _TIME.unpack_from(data, pos)
            pos += 8
            out.r[i], out.dr[i], out.ddr[i] = vals
            out.tfs_ns[i] = sec * 1_000_000_000 + nsec
    except _struct.error:
        raise PreviewError("reference preview: cut inside its points") from None


def decode_preview(data, out: Preview | None = None) -> Preview:
    """Decode a serialized JointTrajectory (bytes, XCDR1 little endian) into ``out`` (or a new
    :class:`Preview`). Fast path: every point with one value in positions, velocities and
    accelerations and an empty effort (what :class:`PreviewEncoder` writes) is read with two
    strided numpy views; any other shape is walked point by point. Raises :class:`PreviewError`
    (``layout``) for a cut or malformed message or one with more than PREVIEW_MAX_POINTS points;
    nothing about the values is checked here (:func:`check_preview`)."""
    out = Preview() if out is None else out
    sec, nsec, names, npts, pos = _header_and_names(data)
    if npts > PREVIEW_MAX_POINTS:
        raise PreviewError(f"reference preview: {npts} points, more than {PREVIEW_MAX_POINTS}")
    if sec < 0 or nsec >= 1_000_000_000:
        raise PreviewError(f"reference preview: malformed stamp ({sec} s, {nsec} ns)")
    out.reserve(npts)
    out.start_ns, out.n, out.period_ns, out.joint_names = sec * 1_000_000_000 + nsec, npts, 0, names
    if npts == 0:
        return out
    first = _POINT_A if (pos - 4) % 8 == 0 else _POINT_B
    end = pos + first.itemsize + (npts - 1) * _POINT_B.itemsize
    if len(data) >= end:     # rclpy's buffers carry trailing padding (8 bytes per point beyond the first)
        pn, p0, vn, v0, an, a0, en, sec0, nsec0 = _FIRST_POINT[first.itemsize].unpack_from(data, pos)
        m = npts - 1
        rest = pos + first.itemsize
        # every later point as 14 uint32 words: the four sequence lengths at words 0, 3, 7, 11 and
        # time_from_start at 12, 13; the doubles at bytes 4, 20, 36 of the 56
        u = _np.frombuffer(data, "<u4", count=m * 14, offset=rest).reshape(m, 14)
        if pn == vn == an == 1 and en == 0 and bool((u[:, _B_COUNT_WORDS] == _B_COUNTS).all()):
            for dst, first_value, byte in ((out.r, p0, 4), (out.dr, v0, 20), (out.ddr, a0, 36)):
                dst[0] = first_value
                if m:
                    dst[1:npts] = _np.ndarray((m,), "<f8", data, rest + byte, (56,))
            out.tfs_ns[0] = sec0 * 1_000_000_000 + nsec0
            _np.add(u[:, 12].astype(_np.int64) * 1_000_000_000, u[:, 13], out=out.tfs_ns[1:npts])
            return out
    _points_generic(data, pos, npts, out)
    return out


class PreviewEncoder:
    """Serialized previews of ``n`` points every ``period_ns`` from one preallocated byte template:
    :meth:`encode` writes the stamp and the values at fixed offsets and returns ``bytes`` (what
    rclpy's ``Publisher.publish`` sends as is). The template is the serialization of a
    JointTrajectory with an empty frame_id, joint_names [load_force] and ``n`` points with
    time_from_start = i T; its padding is zero."""

    def __init__(self, n: int, period_ns: int):
        if not 1 <= n <= PREVIEW_MAX_POINTS:
            raise ValueError(f"a preview has 1 to {PREVIEW_MAX_POINTS} points, not {n}")
        self.n, self.period_ns = int(n), int(period_ns)
        name = REFERENCE_JOINT.encode() + b"\x00"
        head = bytearray(_CDR_LE) + bytearray(8) + _U32.pack(1) + b"\x00"
        head += bytes(_align(len(head), 4) - len(head))
        head += _U32.pack(1) + _U32.pack(len(name)) + name
        head += bytes(_align(len(head), 4) - len(head))
        head += _U32.pack(self.n)
        pos = len(head)
        first = _POINT_A if (pos - 4) % 8 == 0 else _POINT_B
        end = pos + first.itemsize + (self.n - 1) * _POINT_B.itemsize
        buf = bytearray(_align(end, 8))          # padded to 8 bytes, as rclpy serializes it
        buf[:pos] = head
        self._buf = buf
        self._a = _np.frombuffer(buf, dtype=first, count=1, offset=pos)
        self._b = _np.frombuffer(buf, dtype=_POINT_B, count=self.n - 1, offset=pos + first.itemsize)
        tfs = _np.arange(self.n, dtype=_np.int64) * self.period_ns
        for view, t in ((self._a, tfs[:1]), (self._b, tfs[1:])):
            view["pn"] = view["vn"] = view["an"] = 1
            view["en"] = 0
            view["sec"], view["nsec"] = _np.divmod(t, 1_000_000_000)

    def encode(self, start_ns: int, r, dr, ddr) -> bytes:
        """The serialized preview starting at ``start_ns`` with the ``n`` values of each of ``r``,
        ``dr``, ``ddr`` (sequences or arrays)."""
        _TIME.pack_into(self._buf, 4, *divmod(int(start_ns), 1_000_000_000))
        a, b = self._a, self._b
        for field, values in (("pos", r), ("vel", dr), ("acc", ddr)):
            a[field][0] = values[0]
            b[field] = values[1:self.n]
        return bytes(self._buf)


def preview_from_msg(msg, out: Preview) -> Preview:
    """Fill ``out`` from a JointTrajectory message object (rclpy's or rosbags'): any shape is read,
    every point must hold exactly one value in positions, velocities and accelerations
    (PreviewError, layout)."""
    points = msg.points
    n = len(points)
    if n > PREVIEW_MAX_POINTS:
        raise PreviewError(f"reference preview: {n} points, more than {PREVIEW_MAX_POINTS}")
    stamp = msg.header.stamp
    if stamp.sec < 0 or stamp.nanosec >= 1_000_000_000:
        raise PreviewError(f"reference preview: malformed stamp ({stamp.sec} s, {stamp.nanosec} ns)")
    out.reserve(n)
    out.start_ns, out.n, out.period_ns = stamp.sec * 1_000_000_000 + stamp.nanosec, n, 0
    out.joint_names = list(msg.joint_names)
    r, dr, ddr, tfs = out.r, out.dr, out.ddr, out.tfs_ns
    for i, p in enumerate(points):
        pos, vel, acc = p.positions, p.velocities, p.accelerations
        if not (len(pos) == len(vel) == len(acc) == 1):
            raise PreviewError(f"reference preview: point {i}: positions, velocities and accelerations need one "
                               f"value each, got {len(pos)}, {len(vel)}, {len(acc)}")
        r[i], dr[i], ddr[i] = pos[0], vel[0], acc[0]
        d = p.time_from_start
        tfs[i] = d.sec * 1_000_000_000 + d.nanosec
    return out


def preview_span_ns(data) -> tuple[int, int]:
    """``(first stamp, last point's stamp)`` of a serialized preview, from the header and the last
    point's time_from_start only (a few struct reads; for a watchdog asking "is the reference
    still ahead?"). PreviewError for a cut, malformed or empty one."""
    sec, nsec, _, npts, pos = _header_and_names(data)
    if npts == 0:
        raise PreviewError("reference preview: no point")
    start = sec * 1_000_000_000 + nsec
    first = _POINT_A if (pos - 4) % 8 == 0 else _POINT_B
    end = pos + first.itemsize + (npts - 1) * _POINT_B.itemsize
    if len(data) >= end:
        last = end - (_POINT_B.itemsize if npts > 1 else first.itemsize)
        off = (_POINT_B if npts > 1 else first).fields["sec"][1]
        tsec, tnsec = _TIME.unpack_from(data, last + off)
        return start, start + tsec * 1_000_000_000 + tnsec
    p = decode_preview(data)
    return start, start + int(p.tfs_ns[p.n - 1])


class PreviewRing:
    """The last few previews received, in arrival order, and the sampling rule.

    :meth:`spare` is the preview to decode the next message into; :meth:`commit` makes it the
    newest (the oldest one becomes the spare). A rejected message is simply not committed, so the
    stored previews stay as they were. :meth:`sample` applies the rule of the contract."""

    COVERED, BEFORE, BEYOND = 0, 1, 2

    def __init__(self, size: int = 4, capacity: int = 256):
        self._ring = [Preview(capacity) for _ in range(size)]
        self._spare = Preview(capacity)
        self.count = 0               # previews committed so far
        self.size = size

    def spare(self) -> Preview:
        return self._spare

    def commit(self) -> Preview:
        ring = self._ring
        new = self._spare
        self._spare = ring.pop(0)
        ring.append(new)
        self.count += 1
        return new

    @property
    def newest(self) -> Preview | None:
        return self._ring[-1] if self.count else None

    def stored(self) -> list[Preview]:
        """Stored previews, oldest first."""
        return self._ring[-min(self.count, self.size):]

    def find(self, k_ns: int) -> Preview | None:
        """The newest stored preview whose first stamp is <= ``k_ns``."""
        ring = self._ring
        for j in range(len(ring) - 1, len(ring) - 1 - min(self.count, self.size), -1):
            p = ring[j]
            if p.start_ns <= k_ns:
                return p
        return None

    def sample(self, k_ns: int) -> tuple[int, tuple[float, float, float]]:
        """``(COVERED, (r, r', r''))`` at stamp ``k_ns``; ``(BEFORE, ...)`` when no stored preview
        starts at or before it (none received yet); ``(BEYOND, ...)`` when the newest such preview
        ends before it (its point index is past the last one)."""
        p = self.find(k_ns)
        if p is None:
            return self.BEFORE, (0.0, 0.0, 0.0)
        T = p.period_ns
        i = preview_index(k_ns, p.start_ns, T) if T else (0 if k_ns == p.start_ns else p.n)
        if i >= p.n:
            return self.BEYOND, (0.0, 0.0, 0.0)
        r, dr, ddr = float(p.r[i]), float(p.dr[i]), float(p.ddr[i])
        dt_ns = k_ns - (p.start_ns + i * T)
        if dt_ns == 0:
            return self.COVERED, (r, dr, ddr)
        return self.COVERED, preview_taylor(r, dr, ddr, dt_ns / 1e9)
