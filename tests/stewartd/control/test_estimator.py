"""Velocity estimator (stewartd.control.estimator) against the filter's analytic behaviour.

The filtered derivative is ``H(s) = w^2 s / (s^2 + 2 zeta w s + w^2)`` on the leg length,
discretised with a zero-order hold (ZOH) on the sampled length. Two consequences of the ZOH
set the tolerances below, both small at the motion bed's 1 kHz and 25 Hz (w dt = 0.157):

* half a sample of phase, ``omega dt / 2`` (3.1 mrad at 1 Hz): a lead, because
  ``update(y_k)`` returns the state at ``t_(k+1)`` with ``y_k`` held over the step;
* on a ramp the held input is a staircase, whose sawtooth ripple the filter turns into a
  velocity bias at the sample instants: the estimate converges to
  ``v (1 - x^2/12 + (4 zeta^2 - 1) x^4/720 - (16 zeta^4 - 12 zeta^2 + 1) x^6/30240 + O(x^8))``
  with ``x = w dt``, not to v itself: the staircase is the ramp minus a sawtooth
  ``v dt (1/2 - sum_n sin(2 pi n t/dt) / (pi n))``, and at the sample instants the filter's
  response to the sawtooth is ``-v dt sum_n Im H(2 pi n/dt) / (pi n)``; expanding ``H`` in
  ``w / omega`` gives the odd powers, and the sums of ``1/n^2, 1/n^4, 1/n^6`` the 1/12, 1/720,
  1/30240. That is -0.21 % at 1 kHz: 0.3 mm/s at the rig's 0.15 m/s, a few N through Kv.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.signal import cont2discrete

from stewartd.control.estimator import VelocityEstimator
from stewartd.rig.loader import load_rig

MOTION_BED = Path(__file__).resolve().parents[3] / "config" / "motion-bed.toml"


@pytest.fixture(scope="module")
def raw_rig():
    return load_rig(MOTION_BED, overrides=['estimator.kind="raw-difference"'])


def run(est, ys):
    """Velocity estimates (N, 6) for lengths ys (N, 6); update() returns its own buffer."""
    return np.array([est.update(y).copy() for y in ys])


def filter_w_zeta(rig):
    return 2 * math.pi * rig.estimator.cutoff_hz, rig.estimator.damping


def lvdt_step_m(rig):
    """One AD step of the LVDT in metres: the stroke over the AD codes the LVDT range spans."""
    lo, hi = rig.io.lvdt_range_v
    return rig.legs.stroke_m / ((hi - lo) / rig.io.ad_step_v)


def test_the_configured_filter_is_the_filtered_derivative(motion_bed, raw_rig):
    assert VelocityEstimator(motion_bed).kind == "filtered-derivative"
    assert VelocityEstimator(raw_rig).kind == "raw-difference"
    assert VelocityEstimator(motion_bed).dt_s == 1.0 / motion_bed.loop.rate_hz
    assert VelocityEstimator(motion_bed, dt_s=0.004).dt_s == 0.004


# ---------------------------------------------------------------------------------------------
# First update


@pytest.mark.parametrize("kind", ["filtered-derivative", "raw-difference"])
def test_first_update_returns_zeros_and_no_spike_follows(motion_bed, raw_rig, kind):
    rig = motion_bed if kind == "filtered-derivative" else raw_rig
    est = VelocityEstimator(rig)
    y = np.array([1.1, 1.3, 1.5, 1.7, 1.9, 1.45])  # far from the zero initial state
    first = est.update(y).copy()
    np.testing.assert_array_equal(first, np.zeros(6))
    # held still: the state starts at rest on the measurement, so nothing moves. Filtered:
    # Phi[1,0] y + Gamma[1] y cancels to rounding, ~1e-14 m/s for y ~ 2 m
    after = run(est, [y] * 50)
    np.testing.assert_allclose(after, 0.0, atol=1e-12)
    est.reset(y + 0.1)  # a reset re-seeds the state the same way
    np.testing.assert_allclose(est.update(y + 0.1), 0.0, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Raw difference


@settings(max_examples=60, deadline=None, derandomize=True)
@given(ys=st.lists(arrays(np.float64, 6, elements=st.floats(1.1, 1.9)), min_size=2, max_size=12),
       dt=st.sampled_from([None, 0.0005, 0.002]))
def test_raw_difference_is_the_backward_difference_exactly(raw_rig, ys, dt):
    est = VelocityEstimator(raw_rig, dt_s=dt)
    step = 1.0 / raw_rig.loop.rate_hz if dt is None else dt
    out = run(est, ys)
    np.testing.assert_array_equal(out[0], np.zeros(6))
    for k in range(1, len(ys)):
        np.testing.assert_array_equal(out[k], (ys[k] - ys[k - 1]) / step)  # the same operations


def test_raw_difference_of_one_lvdt_step_is_the_documented_spike(motion_bed, raw_rig):
    """Module docstring: one AD step (0.195 mm) differenced at 1 kHz is 0.195 m/s."""
    q = lvdt_step_m(motion_bed)
    assert q == pytest.approx(0.8 / 4096, rel=1e-12)  # 0.8 m stroke over 2^12 codes
    assert q == pytest.approx(0.195e-3, rel=2e-3)  # the docstring's rounded 0.195 mm
    est = VelocityEstimator(raw_rig)
    y = np.full(6, 1.5)
    est.update(y)
    spike = est.update(y + q)
    np.testing.assert_allclose(spike, q * raw_rig.loop.rate_hz, rtol=1e-9)  # 1.5 m + q rounds


# ---------------------------------------------------------------------------------------------
# Filtered derivative: ramp, sine, noise


def ramp_bias(w, zeta, dt):
    """Estimate / v on a ramp in steady state, to O((w dt)^8) (module docstring)."""
    x = w * dt
    z2 = zeta * zeta
    return 1 - x**2 / 12 + (4 * z2 - 1) * x**4 / 720 - (16 * z2 * z2 - 12 * z2 + 1) * x**6 / 30240


def zoh_ramp_steady_state(w, zeta, dt, v):
    """Velocity state of the ZOH-discretised filter on y_k = y0 + v k dt, in steady state:
    x_k = c0 + k c1 with (I - Phi) c1 = Gamma v dt (= [v dt, 0], unit DC gain) and
    (I - Phi) c0 = Gamma y0 - c1, whose velocity part is -[(I - Phi)^-1 c1]_1 (independent of y0).
    Phi, Gamma from scipy's ZOH, independently of the estimator's own discretisation."""
    A = np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]])
    B = np.array([[0.0], [w * w]])
    Phi, Gamma, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), dt, method="zoh")
    c1 = np.linalg.solve(np.eye(2) - Phi, Gamma[:, 0] * v * dt)
    assert c1 == pytest.approx([v * dt, 0.0], rel=1e-9, abs=1e-15)  # unit DC gain, zero velocity
    return -np.linalg.solve(np.eye(2) - Phi, c1)[1]


@settings(max_examples=25, deadline=None, derandomize=True)
@given(v=st.floats(-0.2, 0.2).filter(lambda v: abs(v) > 1e-3), y0=st.floats(1.1, 1.9),
       dt=st.sampled_from([None, 0.0005, 0.002]))
def test_filtered_derivative_of_a_ramp_converges_to_its_zoh_steady_state(motion_bed, v, y0, dt):
    est = VelocityEstimator(motion_bed, dt_s=dt)
    dt = est.dt_s
    n = int(round(0.6 / dt))
    ys = [np.full(6, y0 + v * k * dt) for k in range(n)]
    out = run(est, ys)
    w, zeta = filter_w_zeta(motion_bed)
    tail = out[int(round(0.5 / dt)):]  # after 0.5 s: the transient exp(-zeta w t) is 1e-24
    # converged: the estimate no longer moves (rounding of y ~ 2 m over dt: ~1e-12 m/s)
    assert np.ptp(tail) <= 1e-9 * max(1.0, abs(v))
    # the ZOH discrete steady state, by hand; 1e-9 relative covers the ramp's rounding
    np.testing.assert_allclose(tail, zoh_ramp_steady_state(w, zeta, dt, v), rtol=1e-9, atol=1e-12)
    # and its closed form: the next term is ~x^8 / 1.2e6 < 1e-10 at x = w dt <= 0.31, and the
    # rounding of a 2 m length over dt is ~1e-11 of v >= 1 mm/s: 1e-9
    np.testing.assert_allclose(tail / v, ramp_bias(w, zeta, dt), rtol=0, atol=1e-9)
    # the bias is what keeps it from v: -(w dt)^2 / 12 = -0.21 % at 1 kHz
    assert abs(tail[-1, 0] / v - 1) <= 1.05 * (w * dt) ** 2 / 12


def test_ramp_estimate_is_not_exactly_v_but_within_a_quarter_percent(motion_bed):
    """The lead's expectation "exact in steady state" holds for the continuous filter only:
    at 1 kHz the ZOH staircase costs (w dt)^2 / 12 = 0.206 % (see the module docstring)."""
    est = VelocityEstimator(motion_bed)
    v, dt = 0.15, est.dt_s
    out = run(est, [np.full(6, 1.2 + v * k * dt) for k in range(600)])
    err = out[-1] / v - 1
    np.testing.assert_array_less(np.abs(err), 2.5e-3)
    np.testing.assert_array_less(2.0e-3, np.abs(err))  # and really biased: not a rounding


@pytest.mark.parametrize("f_hz", [0.2, 0.6, 1.0])
def test_filtered_derivative_of_a_sine_matches_the_analytic_response(motion_bed, f_hz):
    est = VelocityEstimator(motion_bed)
    dt = est.dt_s
    amp = 0.02  # m
    settle = 0.5  # s: the transient exp(-zeta w t) is 1e-24 by then
    periods = 2
    t = np.arange(0.0, settle + periods / f_hz, dt)
    phase0 = 0.3  # rad: not starting at a zero crossing
    ys = 1.5 + amp * np.sin(2 * math.pi * f_hz * t + phase0)
    out = run(est, np.repeat(ys[:, None], 6, axis=1))[:, 2]
    keep = t >= settle
    tt = t[keep][: int(round(periods / f_hz / dt))]  # an integer number of periods
    arg = 2 * math.pi * f_hz * tt + phase0
    X = np.column_stack([np.sin(arg), np.cos(arg)])
    (a, b), *_ = np.linalg.lstsq(X, out[keep][: len(tt)], rcond=None)
    gain, phase = math.hypot(a, b) / amp, math.atan2(b, a)
    w, zeta = filter_w_zeta(motion_bed)
    s = 1j * 2 * math.pi * f_hz
    H = w * w * s / (s * s + 2 * zeta * w * s + w * w)
    # 1 %: the ZOH costs (w dt)^2 / 12 = 0.2 % of the gain and half a sample of phase
    # (omega dt / 2 <= 3.1 mrad, 0.2 % of the ~1.5 rad phase); the rest is rounding
    assert gain == pytest.approx(abs(H), rel=0.01)
    assert phase == pytest.approx(float(np.angle(H)), rel=0.01)
    # the phase error is half a sample, a lead: update(y_k) returns the state at t_(k+1) with
    # y_k held over [t_k, t_(k+1)), one sample early less the hold's half sample late
    lead = phase - float(np.angle(H))
    assert 0.5 * math.pi * f_hz * dt <= lead <= 1.5 * math.pi * f_hz * dt
    # and the gain at 1 Hz is the derivative's: |H| ~ omega, 0.2 % low at 1/25 of the cutoff
    assert abs(H) == pytest.approx(2 * math.pi * f_hz, rel=0.01)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_filtered_derivative_cuts_quantisation_noise_tenfold(motion_bed, raw_rig, seed):
    """A leg held still, read with uniform noise of one LVDT step: raw differencing gives
    sqrt(2) q / sqrt(12) / dt = 80 mm/s rms; the 25 Hz filter must be 10x quieter."""
    q = lvdt_step_m(motion_bed)
    rng = np.random.default_rng(seed)
    n = 4000
    ys = 1.5 + rng.uniform(-q / 2, q / 2, size=(n, 6))
    skip = 100  # 0.1 s: the filter's start-up transient (exp(-zeta w t) = 1.5e-5)
    raw = run(VelocityEstimator(raw_rig), ys)[skip:]
    filt = run(VelocityEstimator(motion_bed), ys)[skip:]
    rms_raw = float(np.sqrt(np.mean(raw**2)))
    rms_filt = float(np.sqrt(np.mean(filt**2)))
    dt = 1.0 / motion_bed.loop.rate_hz
    # 23 400 correlated samples: the rms estimate is within a few percent of the theory
    assert rms_raw == pytest.approx(math.sqrt(2) * q / math.sqrt(12) / dt, rel=0.05)
    assert rms_filt * 10 <= rms_raw
    # and the filtered estimate has no mean (a still leg): |mean| far below the rms
    assert abs(float(filt.mean())) < 0.1 * rms_filt
