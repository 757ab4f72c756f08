"""``lepex run``: start every node of ``launch_spec`` as its own process, run, stop cleanly, measure.

Processes start in the spec's order (recorder first, driver last) with one parameter file; the run
is over when the driver's diagnostics say ``finished: true``. Then every process gets SIGINT in
reverse order (driver first: valve safe; recorder last: bag closed), waited for, SIGKILLed if it
hangs, and the metrics are computed from the recorded bag alone.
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

STOP_TIMEOUT_S = 10.0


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

    def start(self, params_file: Path) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for node in self.spec.nodes:
            log = open(self.log_dir / f"{node.name}.log", "wb")
            cmd = [str(executable_path(node.executable)), "--ros-args", "-r", f"__node:={node.name}",
                   "--params-file", str(params_file)]
            self.procs[node.name] = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                                     stdin=subprocess.DEVNULL)
            log.close()

    def dead(self) -> list[str]:
        return [name for name, p in self.procs.items() if p.poll() is not None]

    def stop(self) -> None:
        """SIGINT in reverse start order, wait, SIGKILL what hangs. Safe to call twice."""
        for name in reversed(list(self.procs)):
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=STOP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            self.exit_codes[name] = p.returncode

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""


def wait_until_finished(env: dict, procs: StackProcesses, timeout_s: float, driver: str = "hydraulic_driver") -> dict:
    """Listen on /diagnostics (in ``env``'s domain) until the driver reports ``finished: true``.

    Returns the driver's last diagnostic values. Raises RuntimeError if a node dies or on timeout.
    """
    old = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ.update({k: env[k] for k in old if k in env})
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context

    from .ros.node_utils import DIAGNOSTICS_QOS

    ctx = Context()
    rclpy.init(context=ctx)
    last: dict = {}
    try:
        node = rclpy.create_node("lepex_run_monitor", context=ctx)

        def on_diag(msg):
            for st in msg.status:
                if st.name.startswith(f"{driver}:"):
                    last.clear()
                    last.update({kv.key: kv.value for kv in st.values})
                    last["_message"] = st.message

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, DIAGNOSTICS_QOS)
        executor = rclpy.executors.SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.2)
            if last.get("finished") == "true":
                return dict(last)
            dead = procs.dead()
            if dead:
                raise RuntimeError(f"node(s) exited early: {', '.join(dead)}\n" +
                                   "\n".join(f"--- {n}.log ---\n{procs.log_tail(n)}" for n in dead))
        raise RuntimeError(f"the run did not finish within {timeout_s:.0f} s (last driver status: "
                           f"{last.get('_message', 'none')}, sample {last.get('sample', '?')})")
    finally:
        rclpy.try_shutdown(context=ctx)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
