"""ros.scheduling: per-process SCHED_FIFO, CPU affinity and nice (issue 11, item 3).

Each case runs in a child process, so the test runner's own scheduling is never changed.
"""
import os
import subprocess
import sys
import textwrap

import pytest

from lepex_ros.app.cli import parse_sched
from lepex_ros.ros.scheduling import CHAIN_NICE, CHAIN_PRIORITY, DEFAULT_NICE, DEFAULT_PRIORITY, Scheduling, parse_cpus


def _child(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_chain_order_and_defaults():
    p = CHAIN_PRIORITY
    assert p["hydraulic_driver"] > p["rbf_observer"] > p["force_controller"] > p["force_reference"] > 0
    assert p["bag_recorder"] == 0 and CHAIN_NICE["bag_recorder"] == 19
    # the loop's nodes and the recorder: normal until the loop's CPU budget is met; the live view (not
    # in the loop, issue 14): nice 19 by default, so the loop does not feel it
    assert DEFAULT_PRIORITY == {} and DEFAULT_NICE == {"foxglove_bridge": 19}


def test_stack_spec_scheduling(cfg):
    from lepex_ros.app.launch_spec import stack_spec
    chain = stack_spec(cfg, scenario="paper", mode="realtime", record_dir="/tmp/x", rt_chain=True,
                       scheduling={"hydraulic_driver": {"cpu_affinity": "1"}})
    assert chain.node("hydraulic_driver").parameters["rt_priority"] == 80
    assert chain.node("hydraulic_driver").parameters["cpu_affinity"] == "1"
    assert chain.node("bag_recorder").parameters["nice"] == 19
    lock = stack_spec(cfg, scenario="paper", mode="lockstep", record_dir="/tmp/x", rt_chain=True)
    assert all(n.parameters["rt_priority"] == 0 and n.parameters["nice"] == 0 for n in lock.nodes)
    plain = stack_spec(cfg, scenario="paper", mode="realtime", record_dir="/tmp/x")
    assert all("rt_priority" not in n.parameters for n in plain.nodes)


def test_parse_cpus_and_problems():
    assert parse_cpus("") == ()
    assert parse_cpus("1") == (1,)
    assert parse_cpus(" 0, 1,1") == (0, 1)
    with pytest.raises(ValueError, match="'x' is not a CPU number"):
        parse_cpus("0,x")
    assert Scheduling(100).problems() == ["rt_priority 100: allowed 0 (normal) .. 99"]
    assert "nice 20" in Scheduling(0, (), 20).problems()[0]
    assert "normal scheduling only" in Scheduling(80, (), 19).problems()[0]
    assert Scheduling(80, (0,), 0).problems() == []


def test_cli_sched_entries():
    assert parse_sched(["hydraulic_driver.rt_priority=70", "bag_recorder.nice=10", "rbf_observer.cpu_affinity=0,1"]) \
        == {"hydraulic_driver": {"rt_priority": 70}, "bag_recorder": {"nice": 10}, "rbf_observer": {"cpu_affinity": "0,1"}}
    for bad in ("hydraulic_driver=80", "hydraulic_driver.prio=1", "x.rt_priority=100", "x.nice=a", "x.cpu_affinity=q"):
        with pytest.raises(ValueError, match="--sched"):
            parse_sched([bad])


def test_nice_applies_to_every_thread():
    out = _child("""
        import threading, time, os
        from lepex_ros.ros.scheduling import apply_scheduling
        ev = threading.Event()
        t = threading.Thread(target=ev.wait); t.start()
        text = apply_scheduling(0, (), 19)
        nices = {os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir('/proc/self/task')}
        ev.set(); t.join()
        print(text, '|', sorted(nices))
    """)
    text, nices = out.split("|")
    assert text.startswith("normal, nice 19 (2 threads)")
    assert nices.strip() == "[19]"


def test_fifo_on_every_thread_or_refusal_named():
    out = _child("""
        import threading, os
        from lepex_ros.ros.scheduling import apply_scheduling, thread_summary
        ev = threading.Event()
        t = threading.Thread(target=ev.wait); t.start()
        text = apply_scheduling(10, (0,), 0)
        print(text, '|', thread_summary())
        ev.set(); t.join()
    """)
    text, summary = out.split("|")
    if "refused" in text:                      # no CAP_SYS_NICE / rtprio limit: named, and the process runs on
        assert "SCHED_FIFO 10 refused" in text and "docs/rig.md" in text
    else:
        assert text.startswith("SCHED_FIFO 10, CPU 0 (2 threads)")
        assert summary.strip() == "{'FIFO/10/cpu0': 2}"


def test_own_scheduling_threads_left_alone():
    out = _child("""
        import threading, os
        from lepex_ros.ros import scheduling
        scheduling.OWN_SCHEDULING_TIDS.add(threading.get_native_id())
        print(scheduling.apply_scheduling(0, (), 5), os.getpriority(os.PRIO_PROCESS, 0))
    """)
    assert out.endswith(" 0")                  # the main thread registered itself: its nice stays 0
