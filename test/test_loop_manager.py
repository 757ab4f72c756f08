"""ros.loop_manager: the four loop nodes in one process, observer / reference / controller stepped by hand.

The tier between the components (test_observer_component, test_controller_component) and the full
stack (test_stack): the real node objects, built ``stepped`` as ``lepex_loop`` builds them, stepped
with explicit stamps through :meth:`LoopManager.answer` against a SimDriver; no executor spins and
no message is received, so every assertion is on samples and states. What the outbox would publish
is captured instead of published.
"""
import math
import os
import threading

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from lepex_ros.core.checks import NON_FINITE
from lepex_ros.core.loop import SimDriver
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.ros import codecs
from lepex_ros.ros.loop_manager import NODE_ORDER, build_loop_nodes
from ros_test_utils import free_domain

T_NS = 1_000_000
STAMP0 = 1_797_000_000_000_000_000      # a wall-clock epoch stamp (realtime), like the driver's


class Captured:
    """The outbox's stand-in: what each node would publish, in order (publisher topic, bytes)."""

    published = failed = queued_max = 0

    def __init__(self):
        self.sent = []

    def put(self, pub, data):
        self.sent.append((pub.topic_name, data))

    def flush(self):
        pass

    def close(self, timeout_s=1.0):
        pass

    def topic(self, name):
        return [d for t, d in self.sent if t == name]


@pytest.fixture(scope="module")
def ros_context():
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = int(free_domain([200 + (os.getpid() + i) % 15 for i in range(15)]))
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    yield context
    rclpy.shutdown(context=context)


@pytest.fixture
def loop(ros_context, cfg):
    """(driver node, manager, captured outputs) for the robust scenario; nodes destroyed after."""
    overrides = [Parameter(k, value=v) for k, v in cfg.flat().items()]
    overrides += [Parameter("scenario", value="robust")]
    driver, manager = build_loop_nodes(context=ros_context, parameter_overrides=overrides)
    manager.outbox.close()
    cap = Captured()
    manager.outbox = cap
    for n in manager.nodes:
        n._outbox = cap
    yield driver, manager, cap
    for n in manager.nodes:
        n.destroy_node()
    driver.destroy_node()


def _run(manager, cfg, n, bad=None, stamp0=STAMP0):
    """Step ``n`` samples of a robust SimDriver through the manager as the driver's tick does
    (read, answer, commit); ``bad``: {k: field} to make non-finite in sample k. Returns the answers."""
    drv = SimDriver(cfg.replace(**{"loop.delay_samples": 1}), get_scenario("robust"))
    answers = []
    u_prev = drv.u_now_V
    for k in range(n):
        m = drv.sample()
        if bad and k in bad:
            setattr(m, bad[k], math.nan)
        u = manager.answer(stamp0 + k * T_NS, m)
        answers.append(u)
        drv.advance(u if u is not None else u_prev)      # the driver holds when a sample goes unanswered
        u_prev = u if u is not None else u_prev
    return answers


def test_stepped_nodes_answer_as_lepex_sim(loop, cfg):
    """Observer, reference (previews every 20 samples, sampled at the stamps) and controller, stepped
    in the node objects, give lepex sim's commands; again after a re-activation's reset."""
    driver, manager, cap = loop
    n = 300
    trace = run_closed_loop(cfg, get_scenario("robust"), "adaptive", duration_s=(n - 1) * 1e-3).trace
    for activation in range(2):                          # a re-activation: later stamps, a new time base
        answers = _run(manager, cfg, n, stamp0=STAMP0 + activation * 10 ** 10)
        np.testing.assert_allclose(answers, trace["u_cmd_V"], rtol=0, atol=1e-9)
        manager.reset()                                  # what the driver calls at each re-activation
    # published for the recorder: one estimate and one command per sample, a preview per 20 samples
    assert len(cap.topic("/lepex/estimate")) == len(cap.topic("/lepex/valve_command")) == 2 * n
    assert len(cap.topic("/lepex/reference")) == 2 * (n // 20)
    assert cap.topic("/lepex/valve_command")[-1] == codecs.encode_command(answers[-1], STAMP0 + 10 ** 10 + (n - 1) * T_NS)
    assert manager.samples == 2 * n and manager.unanswered == 0 and not manager.fault


def test_a_bad_measurement_is_rejected_by_both_and_goes_unanswered(loop, cfg):
    """A NaN force in one sample: observer and controller each reject it (counted, reason
    non_finite), nothing is published or answered for it (the driver holds: its watchdog's
    business), the next sample is answered again."""
    driver, manager, cap = loop
    answers = _run(manager, cfg, 60, bad={40: "force_N"})
    assert answers[40] is None and all(a is not None for i, a in enumerate(answers) if i != 40)
    obs, ctrl = manager.observer.core, manager.controller.component
    assert obs.rejects.by_reason[NON_FINITE] == 1 and ctrl.rejected["measurement"] == 1
    assert len(cap.topic("/lepex/estimate")) == len(cap.topic("/lepex/valve_command")) == 59
    assert manager.unanswered == 1


def test_the_observer_fault_flag_makes_the_controller_answer_0V(loop, cfg):
    """The observer's divergence latch (set off by a bound no innovation keeps) flags every later
    estimate invalid; the controller answers each such sample with the safe 0 V; ``~/reset`` of
    both (their services' handlers) brings commands back."""
    driver, manager, cap = loop
    drv = SimDriver(cfg.replace(**{"loop.delay_samples": 1}), get_scenario("robust"))

    def tick(k, u_prev):
        return manager.answer(STAMP0 + k * T_NS, drv.sample())

    u = drv.u_now_V
    for k in range(30):
        u = tick(k, u)
        drv.advance(u)
    [ok] = manager.observer.set_parameters([Parameter("divergence.max_innovation_N", value=1e-9)])
    assert ok.successful
    answers = []
    for k in range(30, 40):
        answers.append(tick(k, u))
        drv.advance(answers[-1])
    assert manager.observer.core.fault and answers == [0.0] * 10
    assert manager.controller.component.safe_commands == 10
    assert cap.topic("/lepex/estimate")[-1] == codecs.encode_estimate_invalid(STAMP0 + 39 * T_NS)
    [ok] = manager.observer.set_parameters([Parameter("divergence.max_innovation_N", value=2000.0)])
    for node in (manager.observer, manager.controller):
        node._on_reset(None, type("R", (), {})())
    assert not manager.observer.core.fault
    after = [tick(k, 0.0) for k in range(40, 45)]
    assert all(a is not None and a != 0.0 for a in after[1:])


def test_a_raising_step_puts_the_valve_safe_and_names_the_node(loop, cfg, monkeypatch):
    driver, manager, cap = loop
    _run(manager, cfg, 5)

    def boom(*args):
        raise RuntimeError("injected")

    monkeypatch.setattr(manager.controller.component, "on_estimate", boom)
    drv = SimDriver(cfg, get_scenario("robust"))
    u = manager.answer(STAMP0 + 10 * T_NS, drv.sample())
    assert u == 0.0 and manager.faults == 1
    assert manager.fault.startswith(f"{NODE_ORDER[2]} step raised RuntimeError('injected')")
    assert driver.core.estop and driver.core.loop_fault == manager.fault
    level, message = driver.core.summary("active", "")
    assert level == 2 and "force_controller step raised" in message      # ERROR, naming the node
    assert manager.values()["loop_fault"] == manager.fault


def test_a_parameter_change_waits_for_the_tick_boundary(loop, cfg):
    """set_parameters on a stepped node takes the manager's lock: while a tick holds it the change
    cannot land; once the tick ends it does, and the next sample uses it."""
    driver, manager, cap = loop
    _run(manager, cfg, 5)
    ctrl = manager.controller
    done = threading.Event()

    def change():
        ctrl.set_parameters([Parameter("controller_kind", value="pid")])
        done.set()

    with driver.loop_lock:                     # the tick
        t = threading.Thread(target=change)
        t.start()
        assert not done.wait(0.3)              # cannot complete inside the tick
        assert ctrl.component.kind == "adaptive"
    t.join(10.0)
    assert done.is_set() and ctrl.component.kind == "pid"


def test_outbox_publishes_everything_in_order_off_the_callers_thread():
    from lepex_ros.ros.loop_manager import Outbox

    seen = []

    class Pub:
        def __init__(self, name):
            self.name = name

        def publish(self, data):
            seen.append((self.name, data, threading.current_thread().name))

    class Broken:
        def publish(self, data):
            raise RuntimeError("destroyed")

    box = Outbox(name="test_outbox")
    a, b = Pub("a"), Pub("b")
    for i in range(50):
        box.put(a if i % 2 else b, bytes([i]))
        if i % 7 == 0:
            box.flush()
    box.put(Broken(), b"x")
    box.flush()
    box.close()
    assert [d for _, d, _ in seen] == [bytes([i]) for i in range(50)]
    assert {t for _, _, t in seen} == {"test_outbox"} and box.published == 50
    assert box.failed == 1 and "destroyed" in box.last_error and box.queued_max >= 1


def test_the_driver_treats_a_non_finite_answer_as_a_rejected_command(loop, cfg, monkeypatch):
    """A NaN from the stepped nodes (it cannot come from the components, whose latches answer 0 V,
    but the driver does not rely on that): rejected and counted like a NaN on the command topic, no
    command stored for the sample (the tick holds, then the watchdog ramps); beyond 3 in a row the
    driver's fault (its tick's 0 V condition) is on; a finite answer ends the streak."""
    driver, manager, cap = loop
    from lepex_ros.core.components.driver import check_settings
    core = driver.core
    core.configure(cfg, check_settings({"scenario": "robust"}, cfg), SimDriver(cfg, get_scenario("robust")), "sim")
    answers = iter([math.nan] * 4 + [0.5])
    monkeypatch.setattr(manager, "answer", lambda stamp, m: next(answers))
    for k in range(4):
        manager.answer_tick(STAMP0 + k * T_NS, None, 0)
    assert core.cmds == {} and core.rejected == 4 and core.reject_streak == 4
    assert "non-finite" in core.last_reject
    assert any("valve commands being rejected" in f for f in core.faults())   # the 0 V condition of the tick
    manager.answer_tick(STAMP0 + 4 * T_NS, None, 0)
    assert core.cmds[STAMP0 + 4 * T_NS][0] == 0.5 and core.reject_streak == 0
