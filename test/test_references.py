"""Tests for lepex_ros.core.references (no ROS needed)."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lepex_ros.core.references import (
    REFERENCE_KINDS,
    ChirpReference,
    GaitReference,
    MultisineReference,
    ReferenceSpecError,
    SineReference,
    StepReference,
    describe_reference_kinds,
    format_reference_spec,
    make_reference,
    parse_reference_spec,
    reference_from_mapping,
    to_mapping,
)

# (reference, evaluation times, FD step). The step h is ~1e-4 of the
# shortest time scale: small truncation error, negligible rounding error.
_STEP = StepReference(amplitude_N=150.0, time_s=0.5, rise_s=0.02,
                      offset_N=10.0)
_CHIRP = ChirpReference()
FD_CASES = {
    "sine": (SineReference(amplitude_N=200.0, frequency_hz=1.5,
                           phase_rad=0.3, offset_N=-5.0),
             np.linspace(-1.0, 2.0, 157), 1e-5),
    # Inside the blend, plus the plateaus either side.
    "step": (_STEP, np.concatenate([np.linspace(0.5013, 0.5187, 41),
                                    [0.3, 0.49, 0.53, 0.9]]), 1e-7),
    # Whole sweep plus points straddling its end (not within h of 10 s,
    # where ddr legitimately jumps).
    "chirp": (_CHIRP, np.concatenate([np.linspace(0.0013, 9.97, 211),
                                      10.0 + np.array([-0.013, -0.0041,
                                                       0.0037, 0.011,
                                                       0.5, 3.3]),
                                      [-0.7, -0.2]]), 2e-6),
    "multisine": (MultisineReference(amplitudes_N=(120.0, 60.0, 15.0),
                                     frequencies_hz=(1.2, 3.1, 7.0),
                                     phases_rad=(0.1, -1.0, 2.0),
                                     offset_N=3.0),
                  np.linspace(-0.5, 3.0, 173), 1e-6),
    "gait": (GaitReference(peak_N=250.0, cadence_hz=0.9),
             np.linspace(-1.0, 3.0, 233), 1e-6),
}


def _scale(x):
    return max(float(np.max(np.abs(x))), 1.0)


@pytest.mark.parametrize("name", list(FD_CASES))
def test_derivatives_match_central_differences(name):
    ref, t, h = FD_CASES[name]
    r, dr, ddr = ref.sample_array(t)
    rp, drp, _ = ref.sample_array(t + h)
    rm, drm, _ = ref.sample_array(t - h)
    np.testing.assert_allclose((rp - rm) / (2 * h), dr,
                               rtol=0, atol=1e-6 * _scale(dr))
    np.testing.assert_allclose((drp - drm) / (2 * h), ddr,
                               rtol=0, atol=1e-6 * _scale(ddr))
    # Second difference of r alone, with a larger step against rounding.
    H = 100 * h
    r2p, _, _ = ref.sample_array(t + H)
    r2m, _, _ = ref.sample_array(t - H)
    np.testing.assert_allclose((r2p - 2 * r + r2m) / H ** 2, ddr,
                               rtol=0, atol=1e-4 * _scale(ddr))


def test_step_blend_is_c2_at_its_ends():
    # ddr is continuous (zero) at both ends of the blend; 1 ns away it is
    # a tiny fraction of its blend maximum 10 sqrt(3)/3 A/rise^2.
    ddr_max = 10 * math.sqrt(3) / 3 * _STEP.amplitude_N / _STEP.rise_s ** 2
    _, _, ddr_blend = _STEP.sample_array(np.linspace(0.5, 0.52, 20001))
    assert np.max(np.abs(ddr_blend)) == pytest.approx(ddr_max, rel=1e-6)
    for t0 in (_STEP.time_s, _STEP.time_s + _STEP.rise_s):
        for t in (t0 - 1e-9, t0 + 1e-9):
            _, dr, ddr = _STEP.sample(t)
            assert abs(dr) < 1e-6 and abs(ddr) < 1e-5 * ddr_max


def test_chirp_continuous_across_end():
    d = _CHIRP.duration_s
    eps = 1e-9
    lo, hi = _CHIRP.sample(d - eps), _CHIRP.sample(d + eps)
    assert lo[0] == pytest.approx(hi[0], abs=1e-4)
    assert lo[1] == pytest.approx(hi[1], abs=1e-3)
    # Held at f1 after the sweep: r(t + 1/f1) == r(t).
    t = d + 0.37
    np.testing.assert_allclose(_CHIRP.sample(t + 1 / _CHIRP.f1_hz),
                               _CHIRP.sample(t), atol=1e-7)


ALL_REFS = [case[0] for case in FD_CASES.values()] + [
    make_reference(k) for k in REFERENCE_KINDS] + [
    StepReference(rise_s=0.0, amplitude_N=80.0, offset_N=-3.0),
    ChirpReference(f0_hz=6.0, f1_hz=1.0, duration_s=2.0),
    MultisineReference(amplitudes_N=(50.0,), frequencies_hz=(2.0,))]


@pytest.mark.parametrize("ref", ALL_REFS, ids=repr)
def test_sample_equals_sample_array(ref):
    t = np.concatenate([np.linspace(-2.0, 12.0, 1401),
                        [0.0, 0.5, 0.52, 10.0]])
    r, dr, ddr = ref.sample_array(t)
    assert r.shape == dr.shape == ddr.shape == t.shape
    rows = [ref.sample(float(x)) for x in t]
    assert all(type(v) is float for row in rows[:5] for v in row)
    rs, drs, ddrs = (np.array(c) for c in zip(*rows))
    np.testing.assert_allclose(rs, r, rtol=1e-12, atol=1e-9 * _scale(r))
    np.testing.assert_allclose(drs, dr, rtol=1e-12, atol=1e-9 * _scale(dr))
    np.testing.assert_allclose(ddrs, ddr, rtol=1e-12,
                               atol=1e-9 * _scale(ddr))


def test_sample_array_keeps_shape():
    ref = make_reference("multisine")
    t = np.linspace(0, 1, 12).reshape(3, 4)
    assert all(x.shape == (3, 4) for x in ref.sample_array(t))
    assert all(np.ndim(x) == 0 for x in ref.sample_array(0.25))


def test_sine_defaults_are_paper_reference():
    ref = make_reference("sine")
    t = np.linspace(0.0, 4.0, 801)
    r, dr, ddr = ref.sample_array(t)
    np.testing.assert_allclose(r, 200 * np.sin(3 * np.pi * t), atol=1e-9)
    np.testing.assert_allclose(dr, 600 * np.pi * np.cos(3 * np.pi * t),
                               atol=1e-8)
    np.testing.assert_allclose(
        ddr, -1800 * np.pi ** 2 * np.sin(3 * np.pi * t), atol=1e-6)


def test_step_endpoints_exact():
    ref = make_reference("step")
    assert ref.sample(0.0) == (0.0, 0.0, 0.0)
    assert ref.sample(0.5) == (0.0, 0.0, 0.0)
    assert ref.sample(0.5 + 0.02) == (150.0, 0.0, 0.0)
    assert ref.sample(5.0) == (150.0, 0.0, 0.0)
    r, _, _ = ref.sample_array(np.array([0.0, 0.5, 0.52, 5.0]))
    assert r.tolist() == [0.0, 0.0, 150.0, 150.0]
    # Monotone blend through the midpoint.
    rb, _, _ = ref.sample_array(np.linspace(0.5, 0.52, 201))
    assert np.all(np.diff(rb) >= 0) and rb[100] == pytest.approx(75.0)


def test_ideal_step():
    ref = make_reference("step", rise_s=0, amplitude_N=40, time_s=1.0)
    assert ref.sample(0.999) == (0.0, 0.0, 0.0)
    assert ref.sample(1.0) == (40.0, 0.0, 0.0)
    r, dr, ddr = ref.sample_array(np.array([0.999, 1.0, 2.0]))
    assert r.tolist() == [0.0, 40.0, 40.0]
    assert not dr.any() and not ddr.any()


def test_gait_peak_min_and_period():
    ref = make_reference("gait", peak_N=250.0, cadence_hz=0.9)
    period = 1 / 0.9
    t = np.linspace(0.0, period, 200_001)
    r, _, _ = ref.sample_array(t)
    assert r.max() == pytest.approx(250.0, rel=1e-6)
    assert r.max() <= 250.0 * (1 + 1e-12)
    assert r.min() >= -1e-9 and r.min() < 1e-3
    # Push-off peak around mid stride, near zero in swing.
    phase_peak = t[np.argmax(r)] / period
    assert 0.4 < phase_peak < 0.6
    swing = (t / period > 0.7)
    assert r[swing].max() < 0.02 * 250.0
    for t0 in (0.0, 0.123, 0.77, 3.4):
        np.testing.assert_allclose(ref.sample(t0 + period), ref.sample(t0),
                                   rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(ref.sample(t0 + 7 * period),
                                   ref.sample(t0), rtol=1e-9, atol=1e-6)


def test_gait_scales_with_peak():
    a = make_reference("gait", peak_N=100.0)
    b = make_reference("gait", peak_N=300.0)
    np.testing.assert_allclose(np.array(b.sample(0.4)),
                               3 * np.array(a.sample(0.4)), rtol=1e-12)


@pytest.mark.parametrize("spec, expected", [
    ("sine:amplitude_N=200,frequency_hz=1.5",
     SineReference(amplitude_N=200, frequency_hz=1.5)),
    ("multisine:amplitudes_N=120|60,frequencies_hz=1.2|3.1",
     MultisineReference(amplitudes_N=(120, 60), frequencies_hz=(1.2, 3.1),
                        phases_rad=(0, 0))),
    ("step:amplitude_N=150,time_s=0.5",
     StepReference(amplitude_N=150, time_s=0.5, rise_s=0.02)),
    ("chirp:amplitude_N=150,f0_hz=0.5,f1_hz=5,duration_s=10",
     ChirpReference(amplitude_N=150, f0_hz=0.5, f1_hz=5, duration_s=10)),
    ("gait:peak_N=250,cadence_hz=0.9",
     GaitReference(peak_N=250, cadence_hz=0.9)),
    ("sine", SineReference()),
    ("gait:", GaitReference()),
    (" step : rise_s = 0 , offset_N=-2 ",
     StepReference(rise_s=0.0, offset_N=-2.0)),
    ("multisine:amplitudes_N=5,frequencies_hz=2",
     MultisineReference(amplitudes_N=(5,), frequencies_hz=(2,))),
])
def test_parse_examples(spec, expected):
    assert parse_reference_spec(spec) == expected


def test_registry_defaults_match_classes():
    for kind, (cls, defaults) in REFERENCE_KINDS.items():
        ref = make_reference(kind)
        assert isinstance(ref, cls) and ref.kind == kind
        assert ref.params() == defaults
    text = describe_reference_kinds()
    for kind, (_, defaults) in REFERENCE_KINDS.items():
        assert kind in text
        assert all(key in text for key in defaults)


def test_frozen():
    ref = make_reference("sine")
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.amplitude_N = 1.0


@pytest.mark.parametrize("spec, needles", [
    ("sine:frequency_hz=-1", ["frequency_hz", "-1", "> 0"]),
    ("sine:amplitude_N=-3", ["amplitude_N", "-3", ">= 0"]),
    ("sine:amplitude_N=abc", ["amplitude_N", "abc", "not a number"]),
    ("sine:amplitude_N=nan", ["amplitude_N", "nan", "finite"]),
    ("sine:phase_rad=inf", ["phase_rad", "inf", "finite"]),
    ("sine:amplitude_N=1|2", ["amplitude_N", "1|2", "single number"]),
    ("sine:bogus=1", ["bogus", "1", "unknown key"]),
    ("sine:amplitude_N", ["malformed", "amplitude_N"]),
    ("sine:amplitude_N=1,amplitude_N=2", ["duplicate", "amplitude_N"]),
    ("sine:amplitude_N=1,", ["malformed"]),
    ("square:amplitude_N=1", ["unknown reference kind", "square"]),
    (":amplitude_N=1", ["missing kind"]),
    ("", ["missing kind"]),
    ("step:rise_s=-0.01", ["rise_s", "-0.01", ">= 0"]),
    ("chirp:duration_s=0", ["duration_s", "0", "> 0"]),
    ("chirp:f1_hz=-5", ["f1_hz", "-5", "> 0"]),
    ("chirp:f0_hz=0", ["f0_hz", "0", "> 0"]),
    ("gait:cadence_hz=0", ["cadence_hz", "0", "> 0"]),
    ("gait:peak_N=-1", ["peak_N", "-1", ">= 0"]),
    ("multisine:amplitudes_N=1|2,frequencies_hz=1",
     ["frequencies_hz", "same length", "2"]),
    ("multisine:phases_rad=0|0|0", ["phases_rad", "same length"]),
    ("multisine:frequencies_hz=1|-2", ["frequencies_hz", "-2", "> 0"]),
    ("multisine:amplitudes_N=1||2", ["amplitudes_N", "not a number"]),
])
def test_bad_spec_errors_name_key_value_and_list_kinds(spec, needles):
    with pytest.raises(ReferenceSpecError) as info:
        parse_reference_spec(spec)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    for needle in needles:
        assert needle in msg, (needle, msg)
    # Every parse error carries the full listing of kinds and keys.
    assert describe_reference_kinds() in msg


@pytest.mark.parametrize("mapping, needles", [
    ({"kind": "sine", "frequency_hz": 0.0}, ["sine", "frequency_hz", "0.0"]),
    ({"kind": "sine", "amplitude_N": "200"}, ["amplitude_N", "'200'"]),
    ({"kind": "sine", "amplitude_N": True}, ["amplitude_N", "True"]),
    ({"kind": "sine", "freq": 2}, ["unknown key", "freq", "frequency_hz"]),
    ({"kind": "step", "rise_s": -1}, ["step", "rise_s", "-1"]),
    ({"kind": "multisine", "amplitudes_N": [1, 2],
      "frequencies_hz": [1, 2, 3]}, ["frequencies_hz", "same length"]),
    ({"kind": "multisine", "amplitudes_N": []}, ["amplitudes_N", "[]"]),
    ({"kind": "multisine", "amplitudes_N": "12"}, ["amplitudes_N", "'12'"]),
    ({"kind": "triangle"}, ["triangle", "sine", "gait"]),
    ({"amplitude_N": 3}, ["kind"]),
])
def test_mapping_errors(mapping, needles):
    with pytest.raises(ReferenceSpecError) as info:
        reference_from_mapping(mapping)
    for needle in needles:
        assert needle in str(info.value), (needle, str(info.value))


def test_direct_construction_validates():
    with pytest.raises(ReferenceSpecError, match="cadence_hz"):
        GaitReference(cadence_hz=-1.0)
    with pytest.raises(ReferenceSpecError, match="unknown key"):
        make_reference("gait", peak=3)


@pytest.mark.parametrize("ref", ALL_REFS, ids=repr)
def test_mapping_and_spec_round_trip(ref):
    m = to_mapping(ref)
    assert m["kind"] == ref.kind
    assert not any(isinstance(v, tuple) for v in m.values())
    assert reference_from_mapping(m) == ref
    assert parse_reference_spec(format_reference_spec(ref)) == ref


def test_yaml_style_mapping():
    ref = reference_from_mapping({"kind": "multisine",
                                  "amplitudes_N": [120, 60],
                                  "frequencies_hz": [1.2, 3.1]})
    assert ref.phases_rad == (0.0, 0.0)
    assert ref == parse_reference_spec(
        "multisine:amplitudes_N=120|60,frequencies_hz=1.2|3.1")
    assert to_mapping(make_reference("sine")) == {
        "kind": "sine", "amplitude_N": 200.0, "frequency_hz": 1.5,
        "phase_rad": 0.0, "offset_N": 0.0}


_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False,
                    allow_infinity=False)
_nonneg = st.floats(min_value=0.0, max_value=1e6, allow_nan=False,
                    allow_infinity=False)
_pos = st.floats(min_value=1e-6, max_value=1e4, allow_nan=False,
                 allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(amp=_nonneg, freq=_pos, phase=_finite, offset=_finite)
def test_sine_spec_round_trip(amp, freq, phase, offset):
    ref = SineReference(amplitude_N=amp, frequency_hz=freq, phase_rad=phase,
                        offset_N=offset)
    back = parse_reference_spec(format_reference_spec(ref))
    assert back == ref
    assert reference_from_mapping(to_mapping(ref)) == ref


@st.composite
def _multisine(draw):
    n = draw(st.integers(min_value=1, max_value=6))
    return MultisineReference(
        amplitudes_N=tuple(draw(st.lists(_nonneg, min_size=n, max_size=n))),
        frequencies_hz=tuple(draw(st.lists(_pos, min_size=n, max_size=n))),
        phases_rad=tuple(draw(st.lists(_finite, min_size=n, max_size=n))),
        offset_N=draw(_finite))


@settings(max_examples=200, deadline=None)
@given(ref=_multisine())
def test_multisine_spec_round_trip(ref):
    spec = format_reference_spec(ref)
    assert parse_reference_spec(spec) == ref
    assert reference_from_mapping(to_mapping(ref)) == ref
    r, dr, ddr = ref.sample(0.1)
    assert all(math.isfinite(v) for v in (r, dr, ddr))
