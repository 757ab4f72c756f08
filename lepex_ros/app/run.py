"""``lepex run``: start every node of ``launch_spec`` as its own process, run, stop cleanly, measure.

Processes start in the spec's order (recorder first, driver last) with one parameter file; the run
is over when the driver's diagnostics say ``finished: true``. Then every process gets SIGINT in
reverse order (driver first: valve safe; recorder last: bag closed), waited for, SIGKILLed if it
hangs, and the metrics are computed from the recorded bag alone.

A stack in a namespace (``StackSpec.namespace``, ``lepex run --namespace left``): every process gets
``--ros-args -r __ns:=/left -r /clock:=/left/clock`` (:meth:`StackSpec.ros_args`), and the monitor
watches that stack's topics and the statuses named ``left/...`` on the one /diagnostics, so two
``lepex run`` in one domain watch each their own stack.
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .launch_spec import StackSpec
from ..interfaces import DIAGNOSTICS_TOPIC, MEASUREMENT_TOPIC, qualify, status_prefix

STOP_TIMEOUT_S = 10.0



def stop_process(p: subprocess.Popen, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGINT, wait, SIGKILL what hangs (a child of this process, by PID); its exit code."""
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    return p.returncode


def executable_path(name: str) -> Path:
    """The node executable next to this interpreter (a venv's bin/, or colcon's lib/lepex_ros)."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return here
    found = __import__("shutil").which(name)
    if found:
        return Path(found)
    raise FileNotFoundError(f"node executable {name!r} not found next to {sys.executable} or on PATH")


def ros_env(domain_id: int | None = None, localhost_only: bool = True) -> dict[str, str]:
    """Environment for the stack: its own ROS_DOMAIN_ID and, by default, localhost-only discovery."""
    env = dict(os.environ)
    if domain_id is None:
        domain_id = int(env.get("ROS_DOMAIN_ID", "")) if env.get("ROS_DOMAIN_ID", "").isdigit() else random.randint(1, 100)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    if localhost_only:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class StackProcesses:
    """The running processes of one stack, stopped by PID whatever happens."""

    spec: StackSpec
    env: dict
    log_dir: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    exit_codes: dict[str, int] = field(default_factory=dict)

    def start(self, params_file: Path, names: list[str] | None = None) -> None:
        """Start the named nodes (default all, in spec order) that are not running yet."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for node in self.spec.nodes:
            if node.name in self.procs or (names is not None and node.name not in names):
                continue
            log = open(self.log_dir / f"{node.name}.log", "wb")
            cmd = [str(executable_path(node.executable)), "--ros-args", *self.spec.ros_args(),
                   "--params-file", str(params_file)]
            self.procs[node.name] = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                                     stdin=subprocess.DEVNULL)
            log.close()

    def dead(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() is not None]

    def stop(self) -> None:
        """SIGINT in reverse start order, wait, SIGKILL what hangs. Safe to call twice."""
        for name in reversed(list(self.procs)):
            self.exit_codes[name] = stop_process(self.procs[name])

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""


class Monitor:
    """A small rclpy participant of ``lepex run`` in the stack's domain: graph and diagnostics."""

    def __init__(self, env: dict, driver: str = "hydraulic_driver", namespace: str = "/"):
        self._old = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
        os.environ.update({k: env[k] for k in self._old if k in env})
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from ..ros.node_utils import DIAGNOSTICS_QOS

        self._rclpy = rclpy
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("lepex_run_monitor", context=self.ctx)
        self.namespace = namespace
        prefix = status_prefix(namespace)       # statuses of this stack only (others may share /diagnostics)
        self.driver = prefix + driver
        self.recorder = prefix + "bag_recorder"
        self.driver_status: dict = {}
        self.recorder_status: dict = {}
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag, DIAGNOSTICS_QOS)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            if st.name.startswith(f"{self.driver}:"):
                self.driver_status = {kv.key: kv.value for kv in st.values}
                self.driver_status["_message"] = st.message
            elif st.name == self.recorder:
                self.recorder_status = {kv.key: kv.value for kv in st.values}

    def close(self) -> None:
        self._rclpy.try_shutdown(context=self.ctx)
        for k, v in self._old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _spin_until(self, done, procs: StackProcesses, timeout_s: float, what: str, allow_exit=()) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.1)
            if done():
                return
            dead = [n for n in procs.dead() if n not in allow_exit]
            if dead:
                raise RuntimeError(f"node(s) exited early: {', '.join(dead)}\n" +
                                   "\n".join(f"--- {n}.log ---\n{procs.log_tail(n)}" for n in dead))
        raise RuntimeError(f"{what} within {timeout_s:.0f} s")

    def wait_for_graph(self, expected: dict[str, tuple[int, int]], procs: StackProcesses, timeout_s: float) -> None:
        """Until every topic has at least (publishers, subscribers) in the graph, plus a settle time
        for the endpoints to match (messages sent before a match are lost on volatile topics)."""
        def ok():
            return all(self.node.count_publishers(t) >= p and self.node.count_subscribers(t) >= s
                       for t, (p, s) in expected.items())
        self._spin_until(ok, procs, timeout_s, "the nodes did not discover each other")
        recording = {t: p for t, (p, s) in expected.items() if p > 0}
        if recording and any(n.executable == "bag_recorder" for n in procs.spec.nodes):
            # the graph lists endpoints before DDS matched them: wait until the recorder's readers
            # matched every writer that is up (measured: a valve_command reader unmatched for a whole run)
            def matched():
                st = self.recorder_status
                return all(int(st.get(f"matched_{t}", "0")) >= p for t, p in recording.items())
            self._spin_until(matched, procs, timeout_s, "the recorder did not match the publishers "
                             f"{sorted(recording)} (its last status: {self.recorder_status})")
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle:
            self.executor.spin_once(timeout_sec=0.05)

    def wait_for_recording(self, samples: int, procs: StackProcesses, stall_s: float = 2.5) -> bool:
        """After the run: until the recorder's diagnostics count ``samples`` measurements, or its count
        has not grown for ``stall_s`` (1 Hz diagnostics); True if it got them all. The recorder lags
        the loop by design (nice 19 in realtime; a lockstep loop outruns it): stopping it at once
        lost the last samples of a run (measured: 11 of 1001 in a composed lockstep run)."""
        key = f"count_{qualify(MEASUREMENT_TOPIC, self.namespace)}"
        last, since = -1, time.monotonic()
        while time.monotonic() - since < stall_s:
            self.executor.spin_once(timeout_sec=0.1)
            got = self.recorder_status.get(key, "")
            n = int(got) if got.isdigit() else -1
            if n >= samples:
                return True
            if n != last:
                last, since = n, time.monotonic()
            if "bag_recorder" in procs.dead():
                return False
        return False

    def wait_until_finished(self, procs: StackProcesses, timeout_s: float, allow_exit=()) -> dict:
        """Until the driver's diagnostics say ``finished: true``; returns its last values.

        A process in ``allow_exit`` may end before that (a fault-injection test killed it)."""
        try:
            self._spin_until(lambda: self.driver_status.get("finished") == "true", procs, timeout_s,
                             "the run did not finish", allow_exit)
        except RuntimeError as exc:
            st = self.driver_status
            raise RuntimeError(f"{exc} (last driver status: {st.get('_message', 'none')}, "
                               f"sample {st.get('sample', '?')})") from None
        return dict(self.driver_status)


def run_stack(spec: StackSpec, params_file: Path, env: dict, log_dir: Path, timeout_s: float,
              during=None, allow_exit=()) -> tuple[dict, float, dict[str, int]]:
    """One run: every process but the loop process, the graph connected, the loop process, until the
    driver reports ``finished``; then every process stopped by PID (whatever happened).

    ``during(monitor, procs)``, if given, runs once the loop process is started (e.g. a fault to
    inject); the wait for ``finished`` follows it, tolerating the end of the processes named in
    ``allow_exit``. Returns (driver diagnostics, wall s, exit codes).
    """
    procs = StackProcesses(spec, env, log_dir)
    others = [n.name for n in spec.nodes if n.name != spec.loop_process]
    wall0 = time.monotonic()
    try:
        with Monitor(env, namespace=spec.namespace) as monitor:
            # everything but the driver first, and all of it connected, so no sample goes unrecorded
            # (composed: the recorder; the driver then waits for its measurement readers itself)
            procs.start(params_file, others)
            monitor.wait_for_graph(spec.expected_graph(), procs, timeout_s=60.0)
            procs.start(params_file)
            if during is not None:
                during(monitor, procs)
            status = monitor.wait_until_finished(procs, timeout_s, allow_exit)
            if "bag_recorder" in procs.procs and status.get("sample", "").isdigit():
                monitor.wait_for_recording(int(status["sample"]) + 1, procs)
    finally:
        procs.stop()
    return status, time.monotonic() - wall0, procs.exit_codes


class EmulatorProcess:
    """``lepex rig-emulator`` as a child process for a daq run: started before the stack, stopped by PID after.

    Its per-scan record is written to ``log_path`` (npz) when it stops.
    """

    def __init__(self, socket_path: Path, log_dir: Path, *, config: Path, daq_config: Path | None, scenario: str,
                 clock: str, faults: list[str] = (), env: dict | None = None):
        self.socket_path, self.log_path = Path(socket_path), Path(log_dir) / "rig_emulator.npz"
        self.cmd = [sys.executable, "-m", "lepex_ros.app.cli", "rig-emulator", "--config", str(config),
                    "--scenario", scenario, "--socket", str(self.socket_path), "--clock", clock,
                    "--log", str(self.log_path)]
        if daq_config is not None:
            self.cmd += ["--daq-config", str(daq_config)]
        for f in faults:
            self.cmd += ["--fault", f]
        if clock == "wall":       # the stand-in for hardware must not be starved by the SCHED_FIFO loop
            from ..daq.emulator import EMULATOR_RT_PRIORITY
            self.cmd += ["--rt-priority", str(EMULATOR_RT_PRIORITY)]
        self.log_dir, self.env = Path(log_dir), env
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 20.0) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if self.socket_path.exists():
            self.socket_path.unlink()
        with open(self.log_dir / "rig_emulator.log", "wb") as log:
            self.proc = subprocess.Popen(self.cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while not self.socket_path.exists():
            if self.proc.poll() is not None:
                raise RuntimeError(f"rig emulator exited with {self.proc.returncode}:\n"
                                   + (self.log_dir / "rig_emulator.log").read_text(errors="replace")[-2000:])
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"rig emulator did not open {self.socket_path} within {timeout_s:g} s")
            time.sleep(0.02)

    def stop(self) -> int | None:
        return None if self.proc is None else stop_process(self.proc)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
