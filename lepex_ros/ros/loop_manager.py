"""``lepex_loop``: the loop manager, one process stepping the four loop nodes in one thread.

The controller_manager of this stack (ros2_control's shape, in Python). One process holds the four
node objects, each with its own name, parameters, services and /diagnostics (``ros2 node list``
shows ``hydraulic_driver``, ``rbf_observer``, ``force_reference``, ``force_controller``); the three
compute nodes are built ``stepped`` (no loop subscriptions at all), and every 1 ms the driver's
sampling thread (its SCHED_FIFO priority: ``sampling_priority``) runs, in this order::

    driver.read       sample the plant / DAQ at t_k (limits, sensor faults)
    observer.step     the ObserverComponent: input checks, stamp gate, latches, the estimate
    reference.step    the force_reference node: a new preview when one is due (limits, clipping)
    controller.step   the ControllerComponent: its own input checks, stamp matching, the command
    driver.write      commit the command for the next sample (saturation, watchdog, e-stop)

The whole tick is :meth:`LoopManager.tick`, which the driver's sampling thread
(:func:`lepex_ros.rt.timing.run_sampling`) calls instead of its own topic tick; the three middle
calls are :meth:`LoopManager.answer`. Each node's policy is exactly what the node applies to its topics in the separate-process
stack (the same component objects and the same value checks, ``core.checks``), so the faults
behave alike: a bad measurement is rejected by observer and controller, counted, the sample goes
unanswered and the driver's watchdog holds then ramps to 0 V; a diverged observer's fault flag
makes the controller answer 0 V; and so on (docs/safety.md).

What this process adds:

- **One lock, one tick boundary.** The four nodes share the driver's lock: the tick holds it, and
  every executor-thread callback of the four nodes (parameter changes, ``~/reset``, ``~/estop``,
  diagnostics) takes it, so a parameter change is applied between two ticks, never inside one.
  A rebuild (e.g. a new controller) delays the next tick by the time it takes.
- **Outputs off the tick.** Measurements, truth, estimates, previews and commands are handed to an
  :class:`Outbox` (a deque); its thread publishes them for the recorder once the tick has answered
  its sample. The tick never waits on DDS (measured, 20 s runs: deadline misses 0.92 -> 0.82 %,
  latency p50 0.45 -> 0.30 ms against publishing the measurement in the tick).
- **A step that raises** puts the valve safe at that tick (0 V for it, and the e-stop latched
  from the next commit on) and reports ERROR on the driver's /diagnostics naming the node and the
  exception (``loop_fault``); ``~/reset_estop`` clears it. Stepping goes on, so each node's own
  diagnostics keep reporting.

Namespaces (``lepex run --in-process --namespace left``, launch ``namespace:=left``): the process gets
``--ros-args -r __ns:=/left -r /clock:=/left/clock``; rcl applies a global ``__ns`` remap to every
node of the context, so all four nodes (and the driver's private command node, built in the
driver's namespace) are ``/left/...``, publish ``/left/lepex/...`` and report ``left/...`` statuses.
:func:`build_loop_nodes` also takes ``namespace=`` (given to every node) for a process built in code.

Stamps: with the ``sim`` backend a sample's stamp is ``t_first + k T`` (wall-clock epoch ns; the
plant's own clock, which advances exactly T per tick); a tick's lateness is in the driver's
``deadline_misses`` / ``overruns``, not in the stamps. This is what makes ``lepex run --in-process``
equal ``lepex sim`` (the reference is sampled at k T, not at a jittered wake-up time). With the
``daq`` backend the stamp is the tick's deadline on the wall clock (skipped deadlines included).
"""
from __future__ import annotations

import sys
import threading
import time
import traceback
from collections import deque
from typing import Optional

import rclpy
from rclpy.signals import SignalHandlerOptions

from ..core.params import ParameterError

__all__ = ["Outbox", "LoopManager", "build_loop_nodes", "main", "NODE_ORDER"]

NODE_ORDER = ("rbf_observer", "force_reference", "force_controller")   # the step order after driver.read


class Outbox:
    """Publishes what the tick produced from a thread of its own (the tick only appends to a deque).

    ``put(publisher, data)`` queues one serialized message; ``flush()`` (once per tick) wakes the
    publishing thread. ``published`` and ``queued_max`` report in the driver's diagnostics.
    """

    def __init__(self, name: str = "lepex_loop_outbox"):
        self._queue: deque = deque()
        self._wake = threading.Event()
        self._stop = False
        self.published = 0
        self.failed = 0
        self.queued_max = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, publisher, data: bytes) -> None:
        self._queue.append((publisher, data))

    def flush(self) -> None:
        n = len(self._queue)
        if n:
            if n > self.queued_max:
                self.queued_max = n
            self._wake.set()

    def _run(self) -> None:
        q, wake = self._queue, self._wake
        while True:
            wake.wait()
            wake.clear()
            while q:
                pub, data = q.popleft()
                try:
                    pub.publish(data)
                    self.published += 1
                except Exception as exc:  # noqa: BLE001 - a destroyed publisher at shutdown; never the tick's problem
                    self.failed += 1
                    self.last_error = repr(exc)
            if self._stop:
                return

    def close(self, timeout_s: float = 1.0) -> None:
        """Publish what is queued, then stop the thread."""
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=timeout_s)


class LoopManager:
    """Steps observer, reference and controller for each sample the driver reads (module docstring).

    ``driver``: a :class:`~lepex_ros.nodes.hydraulic_driver.HydraulicDriver`; the three others the
    node objects built with ``stepped=True`` and ``lock=driver.loop_lock``. :meth:`answer` runs in
    the driver's sampling thread with that lock held.
    """

    def __init__(self, driver, observer, reference, controller, outbox: Outbox):
        self.driver, self.observer, self.reference, self.controller = driver, observer, reference, controller
        self.outbox = outbox
        self._base = None          # (wall ns, deadline ns, plant sample) of this activation's first tick
        self.nodes = (observer, reference, controller)
        self.fault = ""            # the last step exception, until ~/reset_estop clears it
        self.faults = 0            # step exceptions in all
        self.samples = 0
        self.unanswered = 0        # samples the controller did not answer at their tick (rejected, waiting)
        driver.attach_loop(self)

    @property
    def publishers(self) -> list:
        """The loop publishers of the stepped nodes (the driver waits for their readers before sampling)."""
        return [n.loop_publisher for n in self.nodes]

    def reset(self) -> None:
        """Every re-activation starts the stamps, observer, reference time base and controller afresh
        (seeded weights); the first activation finds the nodes fresh already."""
        self._base = None
        if not self.samples:
            return
        for n in self.nodes:
            n.restart_stepped()

    def tick(self, now_ns: int, deadline_ns: int) -> None:
        """One tick of the sampling thread (the driver's lock held), in the module docstring's order:
        commit the answer to the previous sample, read sample k (stamped after the commit), hand
        measurement and truth to the outbox, answer it."""
        core = self.driver.core
        core.commit_tick(now_ns)
        stamp = self.stamp(deadline_ns)
        m = core.read(stamp, now_ns, count_misses=True)
        for pub, data in self.driver.sample_messages(m, stamp):
            self.outbox.put(pub, data)
        if not core.sampling:           # the last sample: no answer (and no flush) follows it
            self.outbox.flush()
            return
        self.answer_tick(stamp, m, deadline_ns)

    def stamp(self, deadline_ns: int) -> int:
        """This tick's sample stamp (module docstring): sim, the plant's clock t_first + k T; daq, the
        tick's deadline on the wall clock. The base is set at an activation's first tick."""
        core = self.driver.core
        hw = core.hw
        if self._base is None:
            self._base = (time.time_ns(), deadline_ns, hw.k)
        wall0, deadline0, k0 = self._base
        if core.settings.backend == "sim":
            return wall0 + (hw.k - k0) * core.period_ns
        return wall0 + (deadline_ns - deadline0)

    def answer_tick(self, stamp_ns: int, m, deadline_ns: int) -> None:
        """The command answering sample ``m`` given to the driver's component; none (the tick is late
        at the next commit) if it has none. Latency: the tick's deadline -> the command computed
        (wake-up lateness included): the stamps are the plant's clock (sim), which a stall does not
        move, so stamp -> now would measure the stall for ever."""
        u = self.answer(stamp_ns, m)
        done = time.monotonic_ns()
        self.driver.core.local_answer(stamp_ns, u, done, done - deadline_ns)

    def answer(self, stamp_ns: int, m) -> Optional[float]:
        """The command answering sample ``m`` (stamp ``stamp_ns``), or None if the controller has none
        for it (the driver then counts the tick late: hold, then the watchdog's ramp to 0 V)."""
        self.samples += 1
        stage = NODE_ORDER[0]
        try:
            est = self.observer.step(stamp_ns, m)
            stage = NODE_ORDER[1]
            preview = self.reference.step(stamp_ns, m.force_N)
            stage = NODE_ORDER[2]
            u = self.controller.step(stamp_ns, m, est, preview)
        except Exception as exc:  # noqa: BLE001 - any failure of a node's step: the valve safe now
            self.faults += 1
            text = f"{stage} step raised {exc!r} at stamp {stamp_ns} ns"
            if not self.fault:      # logged once per fault, with where it was raised
                where = traceback.extract_tb(exc.__traceback__)[-1]
                self.driver.get_logger().error(f"loop manager: {text} ({where.filename}:{where.lineno} in "
                                               f"{where.name}): valve 0 V, e-stop latched (~/reset_estop clears it)")
            self.fault = text
            self.driver.core.latch_loop_fault(text)
            return 0.0
        finally:
            self.outbox.flush()
        if u is None:
            self.unanswered += 1
        return u

    def clear_fault(self) -> None:
        self.fault = ""

    def values(self) -> dict[str, str]:
        """The manager's part of the driver's /diagnostics."""
        ob = self.outbox
        return {"loop_manager": "stepping " + ", ".join(NODE_ORDER), "loop_fault": self.fault or "none",
                "loop_step_exceptions": str(self.faults), "loop_unanswered_samples": str(self.unanswered),
                "outbox_published": str(ob.published), "outbox_failed": str(ob.failed),
                "outbox_queued_max": str(ob.queued_max)}


def build_loop_nodes(**node_kwargs):
    """The driver, the three stepped nodes and their manager (``node_kwargs``, e.g. ``context``,
    ``parameter_overrides``: given to every node; default: this process's context and arguments)."""
    from ..nodes.force_controller import ForceControllerNode
    from ..nodes.force_reference import ForceReferenceNode
    from ..nodes.hydraulic_driver import HydraulicDriver
    from ..nodes.rbf_observer import RbfObserverNode

    driver = HydraulicDriver(**node_kwargs)
    outbox = Outbox()
    built = []
    try:
        for cls in (RbfObserverNode, ForceReferenceNode, ForceControllerNode):
            built.append(cls(stepped=True, lock=driver.loop_lock, outbox=outbox, **node_kwargs))
    except BaseException:
        for n in built:
            n.destroy_node()
        driver.destroy_node()
        outbox.close()
        raise
    return driver, LoopManager(driver, *built, outbox=outbox)


def main(args=None) -> int:
    """Run the four loop nodes in this process until SIGINT/SIGTERM (``ros.spin.spin_with_driver``)."""
    from ..nodes.hydraulic_driver import GIL_SWITCH_INTERVAL_S
    from .spin import spin_with_driver

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        driver, manager = build_loop_nodes()
    except ParameterError as exc:
        rclpy.logging.get_logger("lepex_loop").fatal(f"refusing to start: {exc}")
        rclpy.try_shutdown()
        return 2
    try:
        return spin_with_driver(driver, manager.nodes, executor_kind="events", before_destroy=manager.outbox.close)
    finally:
        manager.outbox.close()          # idempotent; covers a failure before the spin


if __name__ == "__main__":
    sys.exit(main())
