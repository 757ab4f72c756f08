"""The floor of ``lepex bench``: a bare rclpy ping-pong at 1 kHz between two processes.

What the stack's sample-to-command latency cannot go below with rclpy on this machine: the same
message types, QoS, executors and threading as the stack, without any of its computation.

``ping`` (driver-like, ``python -m lepex_ros.app.bench.floor ping``)
    A dedicated thread ticks every T on absolute ``clock_nanosleep`` deadlines (the driver's
    :class:`~lepex_ros.rt.timing.Ticker`), stamps a measurement-shaped JointState with the wall clock
    (``time.time_ns``), and publishes it as raw CDR (``ros.codecs``) with the driver's writer QoS,
    at the driver's scheduling (SCHED_FIFO 80 where permitted). Like the driver it takes the replies by
    polling, at each tick, a ``COMMAND_QOS`` subscription owned by a node no executor spins; their
    arrival is the DDS ``received_timestamp`` (the *transport* round trip). The main thread spins a
    the driver's EventsExecutor serving a second, raw reply
    subscription that logs each reply with the node clock in its callback, exactly as
    ``bag_recorder`` logs the command (same QoS, ``raw=True``, ``get_clock().now()``).
``echo`` (controller-like, ``python -m lepex_ros.app.bench.floor echo``)
    A node run by :func:`lepex_ros.ros.node_utils.run_node`, i.e. the controller's executor
    (``make_executor()``: the EventsExecutor unless ``LEPEX_EXECUTOR=single``), that answers each
    measurement with a command-shaped JointState carrying the same header stamp, raw CDR both ways,
    at the controller's scheduling (SCHED_FIFO 78 where permitted).

Round trip = reply log time - stamp, the definition of the stack's ``latency_stamp_s`` (command log
time in the recorder - measurement stamp), so stack p99 / floor p99 compares like with like. The
ping writes its raw arrays to an ``.npz``; :func:`floor_metrics` turns them into the summary, with
the same functions ``lepex run`` uses (``latency_stats_ms``, ``period_stats``).

The floor's own topics (``/lepex_floor/...``) keep it apart from a stack in the same domain.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

RT_CHAIN_ENV = "LEPEX_FLOOR_RT_CHAIN"   # set by lepex bench --rt-chain: the floor at the stack's priorities
MEASUREMENT_TOPIC = "/lepex_floor/measurement"
COMMAND_TOPIC = "/lepex_floor/valve_command"
PERIOD_NS = 1_000_000
MATCH_TIMEOUT_S = 30.0
SETTLE_S = 0.5                    # after matching, as run.Monitor.wait_for_graph
DRAIN_S = 0.3                     # after the last tick: the last replies still arrive
STOP_TIMEOUT_S = 10.0
_CDR_STAMP = struct.Struct("<iI")  # header.stamp (sec, nanosec) right after the 4-byte CDR_LE encapsulation


# ----------------------------------------------------------------------------- ping (driver-like)
def run_ping(duration_s: float, out: Path, period_ns: int = PERIOD_NS) -> int:
    import numpy as np
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import JointState

    from ...core.loop import Measurement
    from ...interfaces import COMMAND_NAMES, MEASUREMENT_NAMES
    from ...nodes.bag_recorder import SUBSCRIPTION_QOS
    from ...rt.timing import AbsoluteSleeper, Ticker
    from ...ros import conversions as conv
    from ...ros.codecs import JointStateCodec, encode_measurement
    from ...ros.node_utils import COMMAND_QOS, LOOP_QOS, LOOP_WRITER_QOS, make_executor, take_all
    from ...ros.scheduling import CHAIN_PRIORITY, apply_scheduling

    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda signum, frame: stop.set())
    rclpy.init(args=["lepex_floor_ping"], signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("lepex_floor_driver")
    poll_node = rclpy.create_node("_lepex_floor_driver_commands", use_global_arguments=False,
                                  enable_rosout=False, start_parameter_services=False)
    pub = node.create_publisher(JointState, MEASUREMENT_TOPIC, LOOP_WRITER_QOS)
    poll_sub = poll_node.create_subscription(JointState, COMMAND_TOPIC, lambda msg: None, COMMAND_QOS, raw=True)
    now = node.get_clock().now
    n = int(round(duration_s * 1e9 / period_ns)) + 1
    # raw timings, preallocated and touched now (np.full), so the ping's RSS stays flat while it runs
    cap = n + 64
    stamps, ticks, log_stamp, log_time, poll_stamp, poll_recv = (np.full(cap, -1, dtype=np.int64) for _ in range(6))
    count = {"tick": 0, "log": 0, "poll": 0}

    def on_reply(data: bytes) -> None:                # the recorder's way: raw, node clock in the callback
        t = now().nanoseconds
        i = count["log"]
        if i < cap:
            sec, nsec = _CDR_STAMP.unpack_from(data, 4)
            log_stamp[i], log_time[i] = sec * 1_000_000_000 + nsec, t
            count["log"] = i + 1

    log_sub = node.create_subscription(JointState, COMMAND_TOPIC, on_reply, SUBSCRIPTION_QOS, raw=True)
    executor = make_executor()                        # the driver's (EventsExecutor)
    executor.add_node(node)
    # the driver's scheduling (ros.scheduling: SCHED_FIFO 80 on every thread), as far as permitted
    scheduling = apply_scheduling(CHAIN_PRIORITY["hydraulic_driver"] if os.environ.get(RT_CHAIN_ENV) else 0)
    overruns = [0]
    failure: list[str] = []

    def sampling() -> None:
        ticker = Ticker(period_ns)                     # the driver's deadlines, late wake-ups skipped as there
        codec, reply_codec = JointStateCodec(MEASUREMENT_NAMES, "measurement"), JointStateCodec(COMMAND_NAMES)
        meas = Measurement(force_N=500.0, pressure_A_Pa=2.0e6, pressure_B_Pa=1.0e6)
        ticker.start()
        k = 0
        try:
            while k < n and not stop.is_set():
                overruns[0] += ticker.wait()
                tick = ticker.now_ns
                stamp = time.time_ns()
                for reply, info in take_all(poll_sub):     # as the driver's polled reader (ros.codecs.take_commands)
                    j = count["poll"]
                    if j < cap:
                        poll_stamp[j] = conv.stamp_to_ns(reply_codec.decode(reply).header.stamp)
                        poll_recv[j] = info.get("received_timestamp", 0) or stamp
                        count["poll"] = j + 1
                meas.sample, meas.time_s = k, k * period_ns * 1e-9
                pub.publish(encode_measurement(meas, stamp, codec))
                stamps[k], ticks[k] = stamp, tick
                k += 1
                count["tick"] = k
                ticker.advance()
        except Exception as exc:  # noqa: BLE001 - reported in the result
            failure.append(repr(exc))

    code = 0
    try:
        t_end = time.monotonic() + MATCH_TIMEOUT_S
        while not (pub.get_subscription_count() >= 1 and poll_sub.get_publisher_count() >= 1
                   and log_sub.get_publisher_count() >= 1):
            executor.spin_once(timeout_sec=0.05)
            if stop.is_set() or time.monotonic() > t_end:
                print(f"lepex_floor ping: no echo matched within {MATCH_TIMEOUT_S:g} s", file=sys.stderr)
                return 2
        settle = time.monotonic() + SETTLE_S
        while time.monotonic() < settle:
            executor.spin_once(timeout_sec=0.05)
        thread = threading.Thread(target=sampling, name="lepex_floor_sampling", daemon=True)
        wall0 = time.time_ns()
        thread.start()
        from rclpy.task import Future
        never = Future()
        while thread.is_alive():                       # as the driver: whole windows, not one event per call
            executor.spin_until_future_complete(never, timeout_sec=0.5)
        wall1 = time.time_ns()
        drain = time.monotonic() + DRAIN_S
        while time.monotonic() < drain:
            executor.spin_once(timeout_sec=0.02)
        with poll_sub.handle:                          # replies to the last sample(s), for the transport figures
            while (taken := poll_sub.handle.take_message(poll_sub.msg_type, True)) is not None and count["poll"] < cap:
                j = count["poll"]
                poll_stamp[j] = _CDR_STAMP.unpack_from(taken[0], 4)[0] * 1_000_000_000 + _CDR_STAMP.unpack_from(taken[0], 4)[1]
                poll_recv[j] = taken[1].get("received_timestamp", 0) or time.time_ns()
                count["poll"] = j + 1
        out.parent.mkdir(parents=True, exist_ok=True)
        nt, nl, npl = count["tick"], count["log"], count["poll"]
        np.savez(out, stamps=stamps[:nt], ticks=ticks[:nt], log_stamp=log_stamp[:nl], log_time=log_time[:nl],
                 poll_stamp=poll_stamp[:npl], poll_recv=poll_recv[:npl],
                 meta=np.array(json.dumps({
                     "period_ns": period_ns, "requested_samples": n, "overruns": overruns[0],
                     "wall_start_ns": wall0, "wall_end_ns": wall1, "interrupted": stop.is_set(),
                     "failure": failure[0] if failure else "", "timing": AbsoluteSleeper().method,
                     "executor": type(executor).__name__, "scheduling": scheduling})))
        code = 1 if failure else 0
    finally:
        executor.shutdown(timeout_sec=1.0)
        poll_node.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()
    return code


# ----------------------------------------------------------------------------- echo (controller-like)
def run_echo() -> int:
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from ...ros.codecs import COMMAND, stamp_ns
    from ...ros.node_utils import COMMAND_WRITER_QOS, LOOP_QOS, run_node
    from ...ros.scheduling import CHAIN_PRIORITY

    class EchoNode(Node):
        """Answers each measurement with a command of the same stamp (the controller without its core),
        raw CDR both ways as the controller."""

        def __init__(self):
            super().__init__("lepex_floor_echo")
            self._pub = self.create_publisher(JointState, COMMAND_TOPIC, COMMAND_WRITER_QOS)
            self.create_subscription(JointState, MEASUREMENT_TOPIC, self._on_measurement, LOOP_QOS, raw=True)

        def _on_measurement(self, data: bytes) -> None:
            self._pub.publish(COMMAND.encode(stamp_ns(data), (0.0,)))

    # the controller's scheduling (run_node applies rt_priority: SCHED_FIFO 78 where permitted)
    return run_node(EchoNode, args=["lepex_floor_echo", "--ros-args", "-p",
                                    f"rt_priority:={CHAIN_PRIORITY['force_controller'] if os.environ.get(RT_CHAIN_ENV) else 0}"])


# ----------------------------------------------------------------------------- metrics
def floor_metrics(npz_path: str | Path, delay_samples: int = 1) -> dict:
    """Summary of one ping run: round trip (reply log time - stamp, the stack's latency definition),
    transport round trip (DDS arrival at the ping's polled reader - stamp), late replies (reply logged
    after the stamp of sample k+d, the stack's ``late_command_ratio``), and the tick periods."""
    import numpy as np

    from ...core.metrics import latency_stats_ms, period_stats

    z = np.load(npz_path)
    meta = json.loads(str(z["meta"]))
    stamps = z["stamps"]
    N = stamps.size
    if N < 2:
        raise RuntimeError(f"floor ping recorded {N} sample(s) ({meta.get('failure') or 'interrupted?'})")

    def align(reply_stamps, times):
        """Per sample: the first reply time of its stamp (MISSING where none), like bagdata's command."""
        t = np.full(N, np.iinfo(np.int64).max, dtype=np.int64)
        if reply_stamps.size:
            order = np.argsort(times, kind="stable")
            rs, rt = reply_stamps[order], times[order]
            _, first = np.unique(rs, return_index=True)
            rs, rt = rs[first], rt[first]
            pos = np.searchsorted(stamps, rs)
            hit = pos < N
            hit[hit] = stamps[pos[hit]] == rs[hit]
            t[pos[hit]] = rt[hit]
        return t

    missing = np.iinfo(np.int64).max
    d = max(1, int(delay_samples))
    out: dict = {"n_samples": int(N), "requested_samples": meta["requested_samples"], "overruns": meta["overruns"],
                 "wall_start_ns": meta["wall_start_ns"], "wall_end_ns": meta["wall_end_ns"],
                 "timing": meta["timing"], "ping_executor": meta["executor"], "failure": meta["failure"],
                 "interrupted": meta["interrupted"], "delay_samples": d}
    for key, rstamp, rtime in (("", z["log_stamp"], z["log_time"]), ("transport_", z["poll_stamp"], z["poll_recv"])):
        t = align(rstamp, rtime)
        has = t != missing
        lat = (t[has] - stamps[has]) / 1e9
        out[f"{key}round_trip_ms"] = latency_stats_ms(lat)
        late = ~has[:-d] | (t[:-d] > stamps[d:]) if N > d else np.zeros(0, bool)
        out[f"{key}late_reply_ratio"] = float(np.mean(late)) if late.size else None
        out[f"{key}missing_replies"] = int((~has).sum())
    out.update(period_stats((stamps - stamps[0]) / 1e9, meta["period_ns"] / 1e9))
    return out


# ----------------------------------------------------------------------------- orchestration
def _stop(p: subprocess.Popen) -> int:
    """SIGINT, wait, SIGKILL what hangs (this process's own child, by PID)."""
    from ..run import stop_process
    return stop_process(p, STOP_TIMEOUT_S)


def run_floor(duration_s: float, env: dict, work_dir: Path, *, delay_samples: int = 1, on_started=None,
              timeout_s: float | None = None) -> dict:
    """Start echo then ping (same environment: domain, localhost discovery), wait for the ping to
    finish, stop both by PID whatever happens, and return :func:`floor_metrics` plus exit codes.

    ``on_started({"floor_echo": Popen, "floor_ping": Popen})`` is called once both run (e.g. to
    sample their CPU and memory).
    """
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    npz = work_dir / "floor.npz"
    if npz.exists():
        npz.unlink()
    timeout_s = timeout_s or (MATCH_TIMEOUT_S + SETTLE_S + 30.0 + 2.0 * duration_s)
    procs: dict[str, subprocess.Popen] = {}
    base = [sys.executable, "-m", "lepex_ros.app.bench.floor"]
    try:
        for name, args in (("floor_echo", ["echo"]),
                           ("floor_ping", ["ping", "--duration", repr(float(duration_s)), "--out", str(npz)])):
            with open(work_dir / f"{name}.log", "wb") as log:
                procs[name] = subprocess.Popen(base + args, env=env, stdout=log, stderr=subprocess.STDOUT,
                                               stdin=subprocess.DEVNULL)
        if on_started is not None:
            on_started(dict(procs))
        try:
            procs["floor_ping"].wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"floor ping did not finish within {timeout_s:.0f} s (logs in {work_dir})") from None
        if procs["floor_echo"].poll() is not None:
            raise RuntimeError(f"floor echo exited early with {procs['floor_echo'].returncode}:\n"
                               + (work_dir / "floor_echo.log").read_text(errors="replace")[-2000:])
    finally:
        codes = {name: _stop(p) for name, p in reversed(list(procs.items()))}
    if codes.get("floor_ping") != 0 or not npz.exists():
        raise RuntimeError(f"floor ping failed (exit {codes.get('floor_ping')}):\n"
                           + (work_dir / "floor_ping.log").read_text(errors="replace")[-2000:])
    m = floor_metrics(npz, delay_samples)
    m["exit_codes"] = codes
    return m


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lepex_ros.app.bench.floor", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="role", required=True)
    ping = sub.add_parser("ping", help="the driver-like side: 1 kHz measurements, replies logged")
    ping.add_argument("--duration", type=float, required=True, help="seconds of 1 kHz sampling")
    ping.add_argument("--out", type=Path, required=True, help="raw arrays (.npz)")
    ping.add_argument("--period-ns", type=int, default=PERIOD_NS)
    sub.add_parser("echo", help="the controller-like side: answers each measurement")
    args = parser.parse_args(argv)
    if args.role == "ping":
        return run_ping(args.duration, args.out, args.period_ns)
    return run_echo()


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
