"""Process scheduling of a lepex node: SCHED_FIFO priority, CPU affinity, nice (issue 11).

Every node declares three parameters (:func:`declare_scheduling`):

``rt_priority``   SCHED_FIFO priority 1..99 of every thread of the process; 0 = normal scheduling.
                  Defaults follow the loop's chain order (:data:`DEFAULT_PRIORITY`): driver 80 >
                  observer 79 > controller 78, so a stage that has work preempts the later ones
                  and nothing of the loop waits behind the recorder or the reference.
``cpu_affinity``  CPUs the process's threads may run on, e.g. ``"1"`` or ``"0,1"``; ``""`` = any.
``nice``          nice value -20..19 of every thread (SCHED_OTHER only); the recorder defaults to
                  19: it lags and catches up (its queue bridges a stall), the loop never waits for it.

Why not the chain by default yet (measured 2026-12-16 on this 2-core machine): with the chain at
SCHED_FIFO the stack still missed its budget (late commands 74-94 % with or without FIFO, idle
machine, paper, 5-10 s), because the sim backend's sampling thread is itself at 60-98 % of a
core (below), and a FIFO chain that saturates the CPU starves every normal-priority process: the
recorder lost samples and the test harnesses could not keep up. Until the loop's CPU budget is
met the defaults stay normal; the chain is one flag away.

The recorder's nice: the design is 19 (it lags through a stall and catches up from the writers'
1 s histories), but that holds only while the loop leaves it CPU. Today it does not: the realtime
sim backend's plant integration alone costs 450-650 us of CPU per 1 ms tick in the driver's
sampling thread (``SimDriver.integrate``, RK4 with 20 sub-steps in Python), and a nice-19 recorder
lost up to 25 % of the samples in realtime runs here (3807 of 4999 in the soak test). So it
defaults to 0 until the loop's CPU budget is met; ``nice: 19`` (``--sched bag_recorder.nice=19``)
selects the design.

The reference (``force_reference``) is off the per-sample path (a 100 ms preview at 50 Hz, ~0.1 ms
of work each) but must not starve: at nice 19 beside a loaded machine it managed ~5 of its 50
polls a second and the controller's preview ran out (measured in a 3 s realtime run with other
work on the machine). So it runs SCHED_FIFO 70, below the whole chain: it never preempts a loop
stage, and nothing at normal priority can hold it off for the 80 ms its preview lasts.

Measured on this 2-core machine (``../shared/rt_probe``): SCHED_FIFO in chain order with the
recorder at nice 19 is what removes the latency tail; SCHED_FIFO on the sampling thread alone makes
things worse (it starves the other stages). Linux applies a policy per thread, and threads created
later inherit the creator's, so :func:`apply_scheduling` sets every thread that exists (DDS's
included) and the node re-applies it once a second later for threads created meanwhile. What the
system refuses (no CAP_SYS_NICE, ``ulimit -r`` too low, a CPU that does not exist) is named in the
returned text (diagnostics ``scheduling``) and logged; the node runs on with what it got.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass

CHAIN_PRIORITY = {"hydraulic_driver": 80, "rbf_observer": 79, "force_controller": 78,
                  "force_reference": 70, "bag_recorder": 0}
# The defaults are normal scheduling for now (see "Why not the chain by default yet" below);
# CHAIN_PRIORITY is the design, selected per node with rt_priority (lepex run --rt-chain).
DEFAULT_PRIORITY: dict[str, int] = {}
CHAIN_NICE = {"bag_recorder": 19}
DEFAULT_NICE: dict[str, int] = {"foxglove_bridge": 19}   # bag_recorder: 19 is the design (issue 11), see below;
# foxglove_bridge (the live view, issue 14): a display may lag, the loop must not feel it
REAPPLY_AFTER_S = 1.0
OWN_SCHEDULING_TIDS: set[int] = set()   # threads that set their own (the driver's sampling thread): left alone


def setup_sampling_thread(priority: int, cpu: int, lock_memory: bool, log, process_text: str) -> str:
    """The calling thread's (the driver's sampling thread) own SCHED_FIFO ``priority`` / ``cpu`` when
    either is set (``rt.timing.realtime_setup``; then the process's scheduling leaves the thread
    alone), mlockall if asked; the text for diagnostics ``timing`` (else "as the process: ...")."""
    from ..rt.timing import realtime_setup

    own = priority > 0 or cpu >= 0
    if own:
        OWN_SCHEDULING_TIDS.add(threading.get_native_id())
    text = realtime_setup(priority, cpu, lock_memory, log)
    return text if own else f"as the process: {process_text}"


def parse_cpus(text: str) -> tuple[int, ...]:
    """``"0,1"`` -> ``(0, 1)``; ``""`` -> ``()`` (any CPU). ValueError names the bad entry."""
    text = str(text).strip()
    if not text:
        return ()
    cpus = []
    for part in text.split(","):
        part = part.strip()
        if not part.isdigit():
            raise ValueError(f"cpu_affinity {text!r}: {part!r} is not a CPU number (e.g. '1' or '0,1'; '' = any)")
        cpus.append(int(part))
    return tuple(dict.fromkeys(cpus))


@dataclass(frozen=True)
class Scheduling:
    """What a process asks for; :meth:`apply` gets it (as far as the system permits)."""

    rt_priority: int = 0
    cpus: tuple[int, ...] = ()
    nice: int = 0

    def problems(self) -> list[str]:
        out = []
        if not 0 <= self.rt_priority <= 99:
            out.append(f"rt_priority {self.rt_priority}: allowed 0 (normal) .. 99")
        if not -20 <= self.nice <= 19:
            out.append(f"nice {self.nice}: allowed -20 .. 19")
        if self.rt_priority and self.nice:
            out.append("nice applies to normal scheduling only: set rt_priority 0 or nice 0")
        return out

    def apply(self) -> str:
        """Apply to every thread of this process; the description for diagnostics (refusals named)."""
        return apply_scheduling(self.rt_priority, self.cpus, self.nice)


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task") if int(t) not in OWN_SCHEDULING_TIDS]
    except OSError:
        return [0]


def apply_scheduling(rt_priority: int = 0, cpus: tuple[int, ...] = (), nice: int = 0) -> str:
    """SCHED_FIFO ``rt_priority`` (0: SCHED_OTHER), affinity ``cpus`` (empty: any), ``nice`` on every thread.

    Returns e.g. ``"SCHED_FIFO 80, CPU 1 (14 threads)"``; what was refused is named
    (``"normal (SCHED_FIFO 80 refused: [Errno 1] Operation not permitted; docs/rig.md, rtprio)"``).
    """
    tids = _threads()
    refused: dict[str, str] = {}

    def each(what: str, fn) -> None:
        for tid in tids:
            try:
                fn(tid)
            except (OSError, ValueError, AttributeError) as exc:
                if isinstance(exc, ProcessLookupError):
                    continue                      # the thread ended meanwhile
                refused.setdefault(what, str(exc))

    parts = []
    if cpus:
        each("affinity", lambda tid: os.sched_setaffinity(tid, set(cpus)))
        parts.append(f"CPU {','.join(map(str, cpus))}" if "affinity" not in refused
                     else f"any CPU (affinity {','.join(map(str, cpus))} refused: {refused['affinity']})")
    if rt_priority > 0:
        each("fifo", lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(rt_priority))))
        parts.insert(0, f"SCHED_FIFO {rt_priority}" if "fifo" not in refused else
                     f"normal (SCHED_FIFO {rt_priority} refused: {refused['fifo']}; docs/rig.md, rtprio)")
    else:
        each("other", lambda tid: os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0)))
        if nice:
            each("nice", lambda tid: os.setpriority(os.PRIO_PROCESS, tid, int(nice)))
            parts.insert(0, f"normal, nice {nice}" if "nice" not in refused
                         else f"normal (nice {nice} refused: {refused['nice']})")
        else:
            parts.insert(0, "normal")
    return f"{', '.join(parts)} ({len(tids)} threads)"


def thread_summary() -> dict[str, int]:
    """``{"policy/priority/cpus": thread count}`` of this process (what the scheduler holds now)."""
    out: dict[str, int] = {}
    for tid in _threads():
        try:
            policy = os.sched_getscheduler(tid)
            prio = os.sched_getparam(tid).sched_priority
            cpus = "+".join(map(str, sorted(os.sched_getaffinity(tid))))
        except OSError:
            continue
        name = {os.SCHED_FIFO: "FIFO", os.SCHED_OTHER: "OTHER"}.get(policy, str(policy))
        key = f"{name}/{prio}/cpu{cpus}"
        out[key] = out.get(key, 0) + 1
    return out


def declare_scheduling(node, name: str | None = None, apply: bool = True) -> Scheduling:
    """Declare ``rt_priority``, ``cpu_affinity``, ``nice`` on ``node`` (defaults by node name), apply them
    to the process now and again after :data:`REAPPLY_AFTER_S`; returns what was asked.

    The text of what the system granted is ``node.scheduling_text`` (diagnostics ``scheduling``).
    Read at start-up only: a change needs a restart (they are read-only parameters). ``apply=False``
    only declares them (a node sharing its process with one whose scheduling applies: lepex_stack).
    """
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType

    from lepex_ros.core.params import ParameterError

    name = name or node.get_name()
    source = f"{node.get_fully_qualified_name()} (start-up parameters)"

    def declare(key, default, ptype, description):
        d = ParameterDescriptor(name=key, type=ptype, description=description, read_only=True)
        return node.declare_parameter(key, default, d).value

    prio = declare("rt_priority", int(DEFAULT_PRIORITY.get(name, 0)), ParameterType.PARAMETER_INTEGER,
                   "SCHED_FIFO priority of every thread of this process, 1..99; 0: normal scheduling "
                   "(chain order: driver 80 > observer 79 > controller 78 > reference 70)")
    cpu_text = declare("cpu_affinity", "", ParameterType.PARAMETER_STRING,
                       "CPUs this process runs on, e.g. '1' or '0,1'; '': any")
    nice = declare("nice", int(DEFAULT_NICE.get(name, 0)), ParameterType.PARAMETER_INTEGER,
                   "nice value of every thread (normal scheduling only), -20..19")
    try:
        sched = Scheduling(int(prio), parse_cpus(cpu_text), int(nice))
    except ValueError as exc:
        raise ParameterError(source, "cpu_affinity", cpu_text, "CPU numbers separated by ',' or ''", str(exc)) from None
    problems = sched.problems()
    if problems:
        raise ParameterError(source, "rt_priority/nice", (prio, nice), "rt_priority 0..99, nice -20..19, not both",
                             "; ".join(problems))
    if not apply:
        node.scheduling_text = "as the process's (lepex_stack: the driver's)"
        return sched
    text = sched.apply()
    node.scheduling_text = text
    if "refused" in text:
        node.get_logger().warning(f"scheduling: {text}")

    def reapply():
        timer.cancel()
        node.scheduling_text = sched.apply()      # DDS and executor threads created since start-up

    timer = node.create_timer(REAPPLY_AFTER_S, reapply)
    return sched


SCHED_KEYS = ("rt_priority", "cpu_affinity", "nice")


def parse_sched(entries: list[str]) -> dict:
    """The ``--sched NODE.KEY=VALUE`` option of ``lepex run`` and ``lepex bench``: ``["hydraulic_driver.rt_priority=70", ...]`` -> ``{"hydraulic_driver": {"rt_priority": 70}}``."""
    out: dict = {}
    for entry in entries:
        key, sep, value = entry.partition("=")
        node, dot, field = key.strip().rpartition(".")
        if not sep or not dot or field not in SCHED_KEYS:
            raise ValueError(f"--sched {entry!r}: expected NODE.KEY=VALUE with KEY one of {', '.join(SCHED_KEYS)}")
        if field == "cpu_affinity":
            try:
                parse_cpus(value)
            except ValueError as exc:
                raise ValueError(f"--sched {entry!r}: {exc}") from None
            out.setdefault(node, {})[field] = value.strip()
            continue
        try:
            number = int(value)
        except ValueError:
            raise ValueError(f"--sched {entry!r}: {field} must be an integer") from None
        lo, hi = (0, 99) if field == "rt_priority" else (-20, 19)
        if not lo <= number <= hi:
            raise ValueError(f"--sched {entry!r}: {field} {number} outside [{lo}, {hi}]")
        out.setdefault(node, {})[field] = number
    return out
