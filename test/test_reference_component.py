"""core.components.reference: the force_reference node's profile limits and preview shaping, stepped
with explicit stamps (no ROS): what is refused and why, the rate limit from the previous preview, the
force clip winning over the rate limit, and what is counted. The node over topics: test_reference_preview.py."""
import math

import numpy as np
import pytest

from lepex_ros.core.components.reference import (check_preview_limits, continuity, derived_force_limit_N,
                                                 force_limit_N, preview_points, profile_extremes,
                                                 profile_violation, shape_preview, StartBlend, start_blend)
from lepex_ros.core.params import Config
from lepex_ros.core.references import SineReference, StepReference, parse_reference_spec
from lepex_ros.interfaces import PreviewRing

T = 1_000_000
T0 = 1_797_000_000_000_000_000
PLANT = Config().plant


def test_profiles_beyond_the_limits_are_refused_naming_the_limit():
    sine = SineReference(amplitude_N=200.0, frequency_hz=1.5)
    assert profile_extremes(sine) == pytest.approx((200.0, 200.0 * 3.0 * math.pi))
    assert profile_violation(sine, 0.0, 2e5, PLANT) == ""
    assert "beyond force_limit_N = 150 N" in profile_violation(sine, 150.0, 2e5, PLANT)
    assert "(derived: 0.9 A1 p_s)" in profile_violation(SineReference(amplitude_N=1e9), 0.0, 0.0, PLANT)
    assert force_limit_N(0.0, PLANT) == derived_force_limit_N(PLANT) and force_limit_N(5.0, PLANT) == 5.0
    step = StepReference(amplitude_N=100.0, rise_s=0.0)
    assert "an ideal step: give it a rise_s" in profile_violation(step, 0.0, 2e5, PLANT)
    assert profile_violation(step, 0.0, 0.0, PLANT) == ""          # no rate limit: accepted


def test_preview_limits_are_checked_against_the_grid_and_the_current_profile():
    ok = {"preview_horizon_s": 0.1, "preview_period_s": 0.02, "force_limit_N": 0.0, "rate_limit_N_s": 2e5}
    check_preview_limits(ok, 1e-3, parse_reference_spec("sine"), PLANT)
    assert preview_points(0.1, 1e-3) == 101
    with pytest.raises(ValueError, match="must be below preview_horizon_s"):
        check_preview_limits({**ok, "preview_period_s": 0.1}, 1e-3, None, PLANT)
    with pytest.raises(ValueError, match="more than"):
        check_preview_limits({**ok, "preview_horizon_s": 100.0}, 1e-3, None, PLANT)
    with pytest.raises(ValueError, match="refused: the current profile"):
        check_preview_limits({**ok, "force_limit_N": 10.0}, 1e-3, parse_reference_spec("sine"), PLANT)


def test_a_preview_is_rate_limited_from_the_last_one_sent_and_clipped_to_the_force_limit():
    """A step of 100 N at t = 0 with a 20 kN/s limit: 20 N per sample from the measured force (0 N),
    counted from the first point; the next preview, 5 samples on, continues from the first one's
    point one period before its start; a 50 N force limit clips (and wins over the rate)."""
    step = StepReference(offset_N=0.0, amplitude_N=100.0, time_s=0.0, rise_s=0.0)
    n = 11
    r, dr, ddr = np.zeros(n), np.zeros(n), np.zeros(n)
    last, dt = continuity(PreviewRing(size=4), T0, T, 0.0, 1000.0)
    assert (last, dt) == (0.0, 1e-3)                    # the first preview: from the measured force
    clipped, limited = shape_preview(step, T0, T0, T, 1000.0, 2e4, last, dt, T0, r, dr, ddr)
    np.testing.assert_allclose(r[:6], [20.0, 40.0, 60.0, 80.0, 100.0, 100.0])
    assert dr[0] == 2e4 and ddr[0] == 0.0 and (clipped, limited) == (0, 4)    # the 5th point reaches 100 N
    sent = PreviewRing(size=4)
    sent.spare().set_points(T0, T, r, dr, ddr)
    sent.commit()
    start = T0 + 2 * T                                  # the next preview overlaps the first
    last, dt = continuity(sent, start, T, math.nan, 1000.0)
    assert last == 40.0 and dt == pytest.approx(1e-3)    # the first one's r one period before its start
    clipped, limited = shape_preview(step, T0, start, T, 50.0, 2e4, last, dt, T0 + n * T, r, dr, ddr)
    np.testing.assert_allclose(r[:3], [50.0, 50.0, 50.0])       # 60 N rate-limited, then clipped to 50 N
    assert (clipped, limited) == (2, 2)                  # counted from T0 + 11 T on: its last 2 points, each both
    assert continuity(PreviewRing(size=4), T0, T, 2000.0, 1000.0)[0] is None   # a force beyond the limit: free start


# ----------------------------------------------------------------------------- the bumpless start
def test_start_blend_starts_at_rest_at_the_measured_force_and_is_the_profile_after_the_blend():
    """loop.start_blend_s: r = F0 + s(t/T_b) (p - F0), quintic s: r(0) = F0, r'(0) = r''(0) = 0, and from
    T_b on the profile's own floats; r', r'' the derivatives of r (finite differences)."""
    sine = SineReference(amplitude_N=200.0, frequency_hz=1.5)
    blend = StartBlend(sine, 316.25, 0.2)
    assert blend.sample(0.0) == (316.25, 0.0, 0.0)
    for t in (0.2, 0.2 + 1e-3, 0.7, 3.0):
        assert blend.sample(t) == sine.sample(t)                  # exactly, not approximately
    h = 1e-6
    for t in (0.013, 0.05, 0.1, 0.1999):
        r, dr, ddr = blend.sample(t)
        rp, drp, _ = blend.sample(t + h)
        rm, drm, _ = blend.sample(t - h)
        assert dr == pytest.approx((rp - rm) / (2 * h), rel=1e-6, abs=1e-6)
        assert ddr == pytest.approx((drp - drm) / (2 * h), rel=1e-5, abs=1e-3)
        assert min(316.25, sine.sample(t)[0]) <= r <= max(316.25, sine.sample(t)[0])   # between F0 and p
    # continuous at T_b up to r'' (the blend's s', s'' vanish there)
    below = blend.sample(0.2 - 1e-9)
    assert np.allclose(below, sine.sample(0.2), rtol=0, atol=1e-3)
    t = np.linspace(-0.01, 0.5, 511)
    arr = blend.sample_array(t)
    one = np.array([blend.sample(float(x)) for x in t]).T
    assert np.allclose(np.array(arr), one, rtol=1e-12, atol=1e-9)


def test_start_blend_only_when_the_start_is_off_the_profile_or_moving():
    """A start within loop.start_blend_min_N of r(0) (the sim backend's, at rest at the profile's start,
    with sensor noise) on a profile that starts at rest gets the profile itself; so does a blend of 0 s
    or an unknown (NaN) first force. A profile that starts faster than loop.start_blend_min_rate_N_s
    (the sine: 1885 N/s) is blended even from its own start force (a rig at rest cannot follow it)."""
    sine = SineReference(amplitude_N=200.0, frequency_hz=1.5)
    at_rest = SineReference(amplitude_N=200.0, frequency_hz=1.5, phase_rad=math.pi / 2)   # r(0) 200 N, r'(0) 0
    loop = Config().loop
    assert loop.start_blend_s == 0.2 and loop.start_blend_min_N == 1.0 and loop.start_blend_min_rate_N_s == 100.0
    assert start_blend(at_rest, 200.14, loop) is at_rest
    assert start_blend(at_rest, 199.0, loop) is at_rest
    assert start_blend(sine, math.nan, loop) is sine
    moving = start_blend(sine, 0.14, loop)
    assert isinstance(moving, StartBlend) and moving.start_force_N == 0.14
    assert moving.sample(0.0) == (0.14, 0.0, 0.0)
    rate_off = Config().replace(**{"loop.start_blend_min_rate_N_s": 1e9}).loop
    assert start_blend(sine, 0.14, rate_off) is sine and start_blend(sine, -1.0, rate_off) is sine
    b = start_blend(sine, 316.25, loop)
    assert isinstance(b, StartBlend) and b.profile is sine and b.blend_s == 0.2 and b.start_force_N == 316.25
    off = Config().replace(**{"loop.start_blend_s": 0.0}).loop
    assert start_blend(sine, 316.25, off) is sine


def test_the_node_shapes_its_first_preview_from_the_measured_force():
    """What force_reference publishes (shape_preview of start_blend): the first preview of a start at
    316 N begins at 316 N, not at the profile's 0 N, and the rate limiter has nothing to do."""
    sine = SineReference(amplitude_N=200.0, frequency_hz=1.5)
    n = 101
    r, dr, ddr = np.zeros(n), np.zeros(n), np.zeros(n)
    ref = start_blend(sine, 316.25, Config().loop)
    last, dt = continuity(PreviewRing(size=4), T0, T, 316.25, 1608.75)
    clipped, limited = shape_preview(ref, T0, T0, T, 1608.75, 2e5, last, dt, T0, r, dr, ddr)
    assert (clipped, limited) == (0, 0)
    assert r[0] == 316.25 and dr[0] == 0.0
    assert np.array_equal(r, [ref.sample(i * T / 1e9)[0] for i in range(n)])
