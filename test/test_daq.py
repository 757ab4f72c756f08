"""The daq backend without ROS: calibration, rig_daq.yaml validation, the emulator, sensor faults.

The closed loop here is ``core.sim.run_closed_loop`` stepping a DaqDriver on an in-process rig
emulator (``LocalEmulatedDevice``), i.e. the same objects the driver node steps, minus the topics.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from lepex_ros.core.params import ParameterError, yaml_load
from lepex_ros.core.scenarios import get_scenario
from lepex_ros.core.sim import run_closed_loop
from lepex_ros.daq.calibration import INPUTS, daq_config_from_mapping, load_daq_config
from lepex_ros.daq.device import AnalogChannel, DeviceError, SampleMissed
from lepex_ros.daq.driver import DaqDriver, make_device
from lepex_ros.daq.emulator import (EmulatedDevice, LocalEmulatedDevice, RigEmulator, parse_fault, serve,
                                    truth_metrics)
from lepex_ros.daq.velocity import AlphaBeta

REPO = Path(__file__).resolve().parent.parent
DAQ_YAML = REPO / "config" / "rig_daq.yaml"


@pytest.fixture(scope="module")
def daq():
    return load_daq_config(DAQ_YAML)


@pytest.fixture(scope="module")
def raw():
    return yaml_load(DAQ_YAML.read_text())       # reads 2.625e6 as a number (YAML 1.2), as the loader does


def closed_loop(cfg, daq, scenario, duration_s=3.0, faults=(), clock="scan", start=None):
    emu = RigEmulator(cfg, daq, scenario=scenario, clock=clock, faults=[parse_fault(f) for f in faults], start=start)
    drv = DaqDriver(cfg, daq, LocalEmulatedDevice(emu))
    res = run_closed_loop(cfg, get_scenario(scenario), "adaptive", duration_s=duration_s, driver=drv)
    return emu, drv, res


# ----------------------------------------------------------------------------- calibration
@pytest.mark.parametrize("name", list(INPUTS))
def test_input_calibration_round_trip(daq, name):
    """physical -> volts -> counts -> volts -> physical within half a count; the rails clip."""
    cal = daq.inputs[name]
    ch = cal.channel_spec(name)
    lo, hi = sorted((cal.to_physical(ch.range_V[0]), cal.to_physical(ch.range_V[1])))
    x = np.linspace(lo, hi, 1001)
    back = np.array([cal.to_physical(ch.to_volts(ch.to_counts(cal.to_volts(v)))) for v in x])
    assert_allclose(back, x, rtol=0, atol=0.5 * ch.lsb_V * abs(cal.gain) * (1 + 1e-9))
    assert ch.to_counts(cal.to_volts(hi + (hi - lo))) == ch.maxdata and ch.to_counts(cal.to_volts(lo - (hi - lo))) == 0
    assert ch.maxdata == 2**16 - 1


def test_output_calibration_round_trip(daq):
    cal = daq.outputs["valve"]
    ch = cal.channel_spec("valve")
    u = np.linspace(-10, 10, 2001)
    back = np.array([cal.to_physical(ch.to_volts(ch.to_counts(cal.to_volts(v)))) for v in u])
    assert_allclose(back, u, atol=0.5 * ch.lsb_V * (1 + 1e-9))
    assert ch.to_counts(0.0) in (32767, 32768)        # 0 V is the mid-scale count of a +-10 V D/A


def test_pressures_give_the_load_force(cfg, daq):
    """F_L = A1 p_A - A2 p_B from the converted pressures (eq. 1's load force)."""
    emu, drv, _ = closed_loop(cfg, daq, "robust", duration_s=0.05)
    m = drv.meas
    assert m.force_N == pytest.approx(cfg.plant.area_A_m2 * m.pressure_A_Pa - cfg.plant.area_B_m2 * m.pressure_B_Pa)
    log = emu.log.arrays()
    # the measured pressure is the true one within noise (420 Pa) + half a count (200 Pa)
    assert abs(m.pressure_A_Pa - log["true_pressure_A_Pa"][-1]) < 5 * 420 + 200
    assert math.isnan(m.true_force_N) and math.isnan(m.true_spool_A), "a rig has no truth"


# ----------------------------------------------------------------------------- rig_daq.yaml errors
@pytest.mark.parametrize("edit, key, problem", [
    (lambda d: d["analog_inputs"]["pressure_A"].update(units="bar"), "analog_inputs.pressure_A.units", "wrong unit"),
    (lambda d: d["analog_inputs"]["pressure_B"].update(channel=0), "analog_inputs.pressure_B.channel", "duplicate channel"),
    (lambda d: d["analog_inputs"]["joint_angle"].update(range_max_V=-10.0), "analog_inputs.joint_angle.range_max_V",
     "violates a constraint"),
    (lambda d: d["analog_inputs"]["joint_angle"].update(bits=40), "analog_inputs.joint_angle.bits", "out of range"),
    (lambda d: d["analog_inputs"]["joint_angle"].update(gian=1.0), "analog_inputs.joint_angle.gian", "unknown key"),
    (lambda d: d["analog_inputs"].pop("cylinder_position"), "analog_inputs.cylinder_position", "missing required key"),
    (lambda d: d["analog_outputs"]["valve"].pop("gain"), "analog_outputs.valve.gain", "missing required key"),
    (lambda d: d["device"].update(driver="nidaq"), "device.driver", "not an allowed choice"),
    (lambda d: d["filter"].update(velocity_bandwidth_hz=0.0), "filter.velocity_bandwidth_hz", "out of range"),
    (lambda d: d["filter"].update(velocity_method="magic"), "filter.velocity_method", "not an allowed choice"),
    (lambda d: d["filter"].update(kinematic_order=5), "filter.kinematic_order", "out of range"),
    (lambda d: d["emulator"].update(scenario="robust_kinematic"), "emulator.scenario", "not an allowed choice"),
    (lambda d: d.update(extras={}), "extras", "unknown key"),
    (lambda d: d["digital_outputs"]["pump_enable"].update(channel=0), "digital_outputs.pump_enable.channel",
     "duplicate channel"),
])
def test_bad_daq_config_names_key_value_and_range(raw, edit, key, problem):
    doc = copy.deepcopy(raw)
    edit(doc)
    with pytest.raises(ParameterError) as e:
        daq_config_from_mapping(doc, "rig_test.yaml")
    assert e.value.key == key and e.value.problem == problem and e.value.source == "rig_test.yaml"
    assert str(e.value).startswith(f"rig_test.yaml: {key}: {problem}: got ")


def test_bad_daq_yaml_file(tmp_path):
    p = tmp_path / "rig_daq.yaml"
    p.write_text("device: {driver: comedi\nanalog_inputs: [")
    with pytest.raises(ParameterError, match=r"rig_daq.yaml: <file>: YAML syntax error"):
        load_daq_config(p)
    with pytest.raises(ParameterError, match=r"cannot read"):
        load_daq_config(tmp_path / "missing.yaml")


# ----------------------------------------------------------------------------- tracking on the emulator
def test_emulator_tracking_within_1_5x_of_the_sim_backend(cfg, daq):
    """The paper's 200 sin(3 pi t) N on the same plant and sensors: the daq backend on the emulator
    (16-bit A/D on pressures, position and angle, noise, velocity from the position filter) against
    the sim backend; true force, max |e| over t >= 1 s."""
    for scenario, sim_cfg in (("robust", cfg),
                              # the paper's eq. (1) plant with the rig's 16-bit noisy pressure sensors in both
                              ("paper", cfg.replace(**{"sensors.pressure_noise_std_Pa": 420.0, "sensors.adc_bits": 16}))):
        sim = run_closed_loop(sim_cfg, get_scenario(scenario), "adaptive", duration_s=3.0).metrics["max_abs_error_N"]
        emu, drv, res = closed_loop(cfg, daq, scenario)
        tm = truth_metrics(emu.log.arrays(), res.trace["t_s"], res.trace["ref_N"], 1.0, 10.0)
        assert drv.fault is None, f"{scenario}: {drv.fault}"
        assert tm["emulator_true_max_abs_error_N"] <= 1.5 * sim, (scenario, tm["emulator_true_max_abs_error_N"], sim)
        assert tm["emulator_true_max_abs_error_N"] < 1.0       # and the paper's accuracy class (0.774 N)


@pytest.mark.parametrize("scenario", ["robust", "paper"])
def test_the_emulator_starts_at_rest_at_0V(cfg, daq, scenario):
    """The emulator holds 0 V on the valve until the first write (D/A 0 V, enables low), so its plant
    starts at the rest state at 0 V: spool closed, both chambers at p_s/2 (the leakage equilibrium of
    a closed valve), (A1 - A2) p_s/2 on the cylinder and the joint where that balances gravity; the
    state derivative with the valve closed is ~0. The old start (held_force) is no rest at 0 V."""
    p = cfg.plant
    emu = RigEmulator(cfg, daq, scenario=scenario)
    assert emu.start == daq.emulator.start == "valve_closed"
    assert emu.valve_voltage() == 0.0
    pl = emu.plant
    o = pl.out
    assert o.spool_A == 0.0
    assert o.force_N == pytest.approx((p.area_A_m2 - p.area_B_m2) * p.supply_pressure_Pa / 2, rel=1e-12)  # 316.25 N
    if scenario == "robust":
        assert o.pressure_A_Pa == pytest.approx(p.supply_pressure_Pa / 2, rel=1e-12)
        assert o.pressure_B_Pa == pytest.approx(p.supply_pressure_Pa / 2, rel=1e-12)
    scale = [1.0, 1.0, 1.0, 1.0] if scenario == "paper" else [1.0, 1.0, p.supply_pressure_Pa, p.supply_pressure_Pa, 1e-3]
    dx = pl._rhs(pl.x, 0.0)
    assert all(abs(d) / s < 1e-9 for d, s in zip(dx, scale)), dx       # phi', phi'', F' or p', x_v' at 0 V
    assert 0.3 < o.joint_angle_rad < p.joint_angle_limit_rad
    # the scans: at rest, 100 scans at 0 V keep the true force within 1e-6 N of the start
    for _ in range(100):
        emu.scan()
        emu.step_ahead()
    log = emu.log.arrays()
    assert np.abs(log["true_force_N"] - log["true_force_N"][0]).max() < 1e-6
    assert np.all(log["valve_applied_V"] == 0.0)
    # the old start, kept as an option: at rest holding 0 N with the spool open, no rest at 0 V
    old = RigEmulator(cfg, daq, scenario=scenario, start="held_force")
    assert old.plant.out.force_N == pytest.approx(0.0, abs=1e-6)
    dx_old = old.plant._rhs(old.plant.x, 0.0)
    assert abs(dx_old[-1]) / scale[-1] > 0.1       # the spool closes at once: x_v' = -x_v / tau
    with pytest.raises(ValueError, match="allowed: valve_closed, held_force"):
        RigEmulator(cfg, daq, scenario=scenario, start="open")


def test_the_offline_daq_loop_starts_bumpless(cfg, daq):
    """core.sim.run_closed_loop stepping a DaqDriver on the emulator (robust): the rig starts at 316 N
    (the closed valve) and the delivered reference blends from the first measured force into the
    profile over loop.start_blend_s (0.2 s), so the whole-run error against it (max_abs_error_all_N:
    measured force - the reference the loop was given, t >= 0) is within 5 N (1.10 N measured). Before
    (the emulator at rest holding 0 N with the spool open, no blend) it was 124.9 N at t = 3 ms; the
    closed-valve start without the blend is 316 N at t = 0."""
    T_b = cfg.loop.start_blend_s
    emu, drv, res = closed_loop(cfg, daq, "robust", duration_s=1.0)
    tr, m = res.trace, res.metrics
    assert drv.fault is None
    assert tr["ref_N"][0] == tr["force_meas_N"][0]                    # starts from the measured force
    assert tr["force_meas_N"][0] == pytest.approx(316.25, abs=2.0)
    assert m["eval_start_s"] == 0.0 and m["max_abs_error_all_N"] <= 5.0, m["max_abs_error_all_N"]
    tm = truth_metrics(emu.log.arrays(), tr["t_s"], tr["ref_N"], 0.0, 10.0)
    assert tm["emulator_true_max_abs_error_all_N"] <= 5.0
    profile = get_scenario("robust").reference
    after = tr["t_s"] >= T_b
    assert np.array_equal(tr["ref_N"][after], [profile.sample(t)[0] for t in tr["t_s"][after]])   # the profile's floats
    # without the change: both halves fail
    c0 = cfg.replace(**{"loop.start_blend_s": 0.0})
    _, _, old = closed_loop(c0, daq, "robust", duration_s=0.1, start="held_force")
    assert old.metrics["max_abs_error_all_N"] > 100.0                  # 124.9 N at t = 3 ms
    _, _, closed = closed_loop(c0, daq, "robust", duration_s=0.1)
    assert closed.metrics["max_abs_error_all_N"] > 300.0               # 316 N at t = 0


def test_a_wearer_on_the_rig_needs_the_kinematic_velocity_filter(cfg, daq):
    """The emulator's `wearer` plant (a person moves the ankle) through the rig's A/D: the model-aided
    velocity filter predicts with the joint model, which has no person in it, and the nodes take x_c''
    from that model too: 22.2 N max true error (3 s, t >= 1 s). `filter.velocity_method: kinematic`
    (the sim's kinematic filter; the measurement carries its x_c''): 1.28 N. On `robust` (the cylinder
    alone moves the joint) the model-aided filter stays the better one: 0.445 N against 0.597 N."""
    import dataclasses

    def kinematic(d):
        return dataclasses.replace(d, filter=dataclasses.replace(d.filter, velocity_method="kinematic"))

    got = {}
    for scenario in ("wearer", "robust"):
        for name, d in (("model", daq), ("kinematic", kinematic(daq))):
            emu, drv, res = closed_loop(cfg, d, scenario)
            assert drv.fault is None, (scenario, name, drv.fault)
            got[scenario, name] = truth_metrics(emu.log.arrays(), res.trace["t_s"], res.trace["ref_N"], 1.0,
                                                10.0)["emulator_true_max_abs_error_N"]
    assert got["wearer", "kinematic"] < 2.0 and got["wearer", "model"] > 10.0, got
    assert got["robust", "kinematic"] < 1.0 and got["robust", "model"] < got["robust", "kinematic"], got
    # the driver node warns at configure when a wearer scenario meets the model-aided filter
    from lepex_ros.core.components.driver import check_settings, velocity_mismatch

    for scenario, d, warned in (("wearer", daq, True), ("wearer", kinematic(daq), False), ("robust", daq, False),
                                ("robust_kinematic", daq, True)):
        drv = DaqDriver(cfg, d, LocalEmulatedDevice(RigEmulator(cfg, d, scenario="robust")))
        note = velocity_mismatch(check_settings({"backend": "daq", "scenario": scenario}, cfg), drv)
        assert bool(note) == warned and (not warned or "filter.velocity_method: kinematic" in note), (scenario, note)
    # what the driver puts into the measurement: the filter's x_c'' (kinematic), NaN (model)
    for d, carried in ((kinematic(daq), True), (daq, False)):
        drv = DaqDriver(cfg, d, LocalEmulatedDevice(RigEmulator(cfg, d, scenario="wearer")))
        drv.enable()
        accel = []
        for _ in range(20):
            accel.append(drv.sample().cylinder_accel_m_s2)
            drv.advance(0.0)
        assert all(math.isfinite(a) for a in accel[1:]) if carried else all(math.isnan(a) for a in accel)


def test_plain_difference_velocity_would_fail(cfg, daq):
    """Why the velocity filter is model-aided: a difference filter lets the position's quantisation
    through into x_c', and this loop is that sensitive (documented in daq/velocity.py). Measured, 2 s
    `paper`: 6.17 N against 0.43 N with the model-aided filter (14.6 / 0.39 N without the NN's delay
    compensation)."""
    class DifferenceVelocity:
        cylinder_accel_m_s2 = math.nan      # none: the nodes take the joint model's

        def __init__(self, T):
            self.T, self.last, self.v = T, None, 0.0

        def update(self, phi, xc, force):
            a = math.exp(-2 * math.pi * 150.0 * self.T)
            if self.last is not None:
                self.v = a * self.v + (1 - a) * (xc - self.last[1]) / self.T
            self.last = (phi, xc)
            return 0.0, self.v

    def run(difference: bool) -> float:
        emu = RigEmulator(cfg, daq, scenario="paper")
        drv = DaqDriver(cfg, daq, LocalEmulatedDevice(emu))
        if difference:
            drv.velocity = DifferenceVelocity(drv.T)
        res = run_closed_loop(cfg, get_scenario("paper"), "adaptive", duration_s=2.0, driver=drv)
        return truth_metrics(emu.log.arrays(), res.trace["t_s"], res.trace["ref_N"], 1.0, 10.0)["emulator_true_max_abs_error_N"]

    plain, aided = run(True), run(False)
    assert plain > 2.0 and plain > 10.0 * aided, (plain, aided)     # past the 2 N threshold


def test_alpha_beta_has_no_lag_with_the_true_acceleration():
    T = 1e-3
    f = AlphaBeta(T, 20.0)
    t = np.arange(2000) * T
    w = 3 * math.pi
    x, v, a = np.sin(w * t), w * np.cos(w * t), -w * w * np.sin(w * t)
    est = [f.update(x[k], 0.5 * (a[k - 1] + a[k]) if k else 0.0) for k in range(len(t))]
    assert np.abs(np.array(est[500:]) - v[500:]).max() < 2e-3 * w   # vs a lag of 1/(2 pi 20 Hz): 7.5 % of w


# ----------------------------------------------------------------------------- sensor faults
FAULT_AT = 1500


@pytest.mark.parametrize("spec, kind, channel, budget", [
    (f"open:pressure_B@{FAULT_AT}", "rail", "pressure_B", 2),
    (f"spike:pressure_A@{FAULT_AT}=8e6", "rate", "pressure_A", 2),
    (f"spike:joint_angle@{FAULT_AT}=0.3", "rate", "joint_angle", 2),
    (f"drop@{FAULT_AT}", "missed", "device", 2),
    # a frozen reading is by definition only seen after frozen_samples identical readings
    (f"stuck:pressure_A@{FAULT_AT}", "frozen", "pressure_A", 25 + 1),
])
def test_each_injected_fault_ends_in_the_safe_state(cfg, daq, spec, kind, channel, budget):
    emu, drv, res = closed_loop(cfg, daq, "robust", duration_s=2.0, faults=[spec])
    f = drv.fault
    assert f is not None and f.kind == kind and f.channel == channel, f
    assert FAULT_AT <= f.sample < FAULT_AT + budget
    assert channel in str(f) and kind in str(f)
    log = emu.log.arrays()
    safe = (log["valve_applied_V"] == 0.0) & (log["valve_enable"] == 0) & (log["pump_enable"] == 0)
    first_safe = int(np.argmax(safe[FAULT_AT:])) + FAULT_AT
    assert safe[first_safe:].all(), "the safe state latches"
    assert first_safe - FAULT_AT <= budget, f"safe from scan {first_safe}, fault at {FAULT_AT}"
    assert not safe[FAULT_AT - 100:FAULT_AT].any(), "no false alarm before the fault"
    # the measurement reports 0 V from the sample after the detection on
    u = res.trace["u_V"]
    assert (u[f.sample + 1:] == 0.0).all() and u[f.sample - 1] != 0.0
    drv.enable()
    assert not drv.enabled, "enable() is refused while a fault is latched"


def test_no_false_alarm_over_a_run(cfg, daq):
    _, drv, _ = closed_loop(cfg, daq, "robust", duration_s=4.0)
    assert drv.fault is None and drv.detector.missed_total == 0


def test_out_of_range_and_missed_limit(cfg, daq):
    """A reading beyond the plausible range (inside the converter's) is out_of_range; a missed-scan
    limit of 2 tolerates two missed scans in a row, not three."""
    narrow = dataclasses.replace(daq, inputs={**daq.inputs, "joint_angle": dataclasses.replace(
        daq.inputs["joint_angle"], physical_min=-0.02, physical_max=0.02)})
    _, drv, _ = closed_loop(cfg, narrow, "robust", duration_s=1.0)
    assert drv.fault is not None and drv.fault.kind == "out_of_range" and drv.fault.channel == "joint_angle"
    tolerant = dataclasses.replace(daq, faults=dataclasses.replace(daq.faults, missed_samples_limit=2))
    _, drv, _ = closed_loop(cfg, tolerant, "robust", duration_s=1.0, faults=["drop@300+2"])
    assert drv.fault is None and drv.missed == 2
    _, drv, _ = closed_loop(cfg, tolerant, "robust", duration_s=1.0, faults=["drop@300+3"])
    assert drv.fault is not None and drv.fault.kind == "missed" and drv.fault.sample == 302


@pytest.mark.parametrize("bad", ["stuck@10", "melt:pressure_A@10", "open:pressure_C@10", "spike:pressure_A@x",
                                 "spike:pressure_A@10=big", "open:pressure_A@-1"])
def test_bad_fault_specs(bad):
    with pytest.raises(ValueError, match="allowed: KIND:CHANNEL@SCAN"):
        parse_fault(bad)


def test_fault_spec_defaults():
    assert parse_fault("drop@5").n_scans == 1 and parse_fault("drop@5").channel == "*"
    assert parse_fault("stuck:pressure_A@5").n_scans == 0          # for ever
    f = parse_fault("spike:joint_angle@7+3=0.5")
    assert (f.kind, f.channel, f.start_scan, f.n_scans, f.value) == ("spike", "joint_angle", 7, 3, 0.5)


# ----------------------------------------------------------------------------- socket transport
@pytest.fixture
def served(cfg, daq, tmp_path):
    """A RigEmulator served on a socket in a thread, and a twin in-process emulator (same seed)."""
    path = str(tmp_path / "rig.sock")
    emu = RigEmulator(cfg, daq, scenario="robust", faults=[parse_fault("drop@3")])
    stop = threading.Event()
    ready = threading.Event()
    th = threading.Thread(target=serve, args=(emu, path, stop, ready.set), daemon=True)
    th.start()
    assert ready.wait(5.0)
    yield path, emu, RigEmulator(cfg, daq, scenario="robust", faults=[parse_fault("drop@3")])
    stop.set()
    th.join(5.0)


def test_socket_device_equals_the_in_process_one(daq, served):
    path, emu, twin = served
    dev = EmulatedDevice(daq.channels(), path)
    dev.open()
    local = LocalEmulatedDevice(twin)
    assert dev.scan_clocked and dev.info["scenario"] == "robust"
    a, b = [0.0] * 4, [0.0] * 4
    for k in range(6):
        for d in (dev, local):
            d.write_digital((True, True))
            d.write_analog((0.5 * k,))
        if k == 3:
            with pytest.raises(SampleMissed):
                dev.read_analog(a)
            with pytest.raises(SampleMissed):
                local.read_analog(b)
            continue
        dev.read_analog(a)
        local.read_analog(b)
        assert a == b
    st = dev.status()
    assert st["scans"] == 6 and st["digital"] == {"valve_enable": True, "pump_enable": True}
    assert st["valve_applied_V"] == pytest.approx(2.5, abs=1e-3)
    dev.inject("open:pressure_A@6")
    dev.read_analog(a)
    assert a[0] == 0.0
    dev.close()


def test_socket_device_refuses_another_channel_map(daq, served):
    path, _, _ = served
    other = dataclasses.replace(daq, inputs={**daq.inputs, "joint_angle": dataclasses.replace(
        daq.inputs["joint_angle"], channel=7)})
    dev = EmulatedDevice(other.channels(), path)
    with pytest.raises(DeviceError, match="channel map differs from the emulator's"):
        dev.open()


def test_missing_emulator_and_lost_emulator(cfg, daq, tmp_path):
    dev = make_device(daq, "emulated", str(tmp_path / "nobody.sock"))
    with pytest.raises(DeviceError, match=r"nobody.sock: cannot connect .*is the rig emulator running"):
        DaqDriver(cfg, daq, dev)
    # an emulator that goes away mid-run: the next scan is a device fault, the rig is safe
    path = str(tmp_path / "rig.sock")
    emu = RigEmulator(cfg, daq, scenario="robust")
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=serve, args=(emu, path, stop, ready.set), daemon=True)
    th.start()
    assert ready.wait(5.0)
    drv = DaqDriver(cfg, daq, make_device(daq, "emulated", path))
    drv.enable()
    drv.sample()
    drv.commit(1.0)
    stop.set()
    th.join(5.0)
    t0 = time.monotonic()
    drv.sample()
    assert drv.fault is not None and drv.fault.kind in ("device", "missed"), drv.fault
    assert time.monotonic() - t0 < 2.0
    drv.commit(2.0)
    assert drv.u_now_V == 0.0


def test_missing_comedi_gives_a_clear_error(cfg, daq):
    d = dataclasses.replace(daq, device=dataclasses.replace(daq.device, filename="/dev/comedi_lepex_missing"))
    dev = make_device(d, "comedi")
    with pytest.raises(DeviceError) as e:
        DaqDriver(cfg, d, dev)
    msg = str(e.value)
    assert "/dev/comedi_lepex_missing" in msg
    assert ("comedilib library missing" in msg) or ("cannot open /dev/comedi_lepex_missing" in msg)


def test_analog_channel_counts():
    ch = AnalogChannel("x", 0, (-10.0, 10.0), 16)
    assert ch.to_counts(-10.0) == 0 and ch.to_counts(10.0) == 65535 and ch.to_counts(99.0) == 65535
    assert ch.to_volts(0) == -10.0 and ch.to_volts(65535) == 10.0
