"""Characterisation figures (stewartd/studies/characterisation.py) against signals whose answers
are known by hand, and the runner (stewartd/runtime/characterise.py) on the SIL rig for one
sinusoid and one report."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.rig.kinematics import jacobian
from stewartd.studies import characterisation as ch


def test_third_octaves_are_the_preferred_series():
    f = ch.third_octaves()
    assert f[:4] == [0.1, 0.126, 0.158, 0.2] and f[-3:] == [12.6, 15.8, 20.0]
    assert len(f) == 24  # ten a decade: 0.1 ... 20 Hz
    assert 1.0 in f and 3.16 in f


@settings(max_examples=40, deadline=None)
@given(st.floats(0.05, 3.0), st.floats(-170.0, 170.0), st.floats(0.2, 15.0), st.floats(-1.0, 1.0))
def test_the_fundamental_gives_gain_and_phase_of_a_known_sinusoid(gain, phase_deg, f, offset):
    """Over whole periods the least-squares fundamental is exact (to rounding: 1e-9), whatever
    the offset and a harmonic beside it."""
    t = np.linspace(0.0, 4.0 / f, 4000, endpoint=False)  # four whole periods
    w = 2 * math.pi * f
    x = np.sin(w * t)
    y = offset + gain * np.sin(w * t + math.radians(phase_deg)) + 0.3 * np.sin(3 * w * t)
    ratio, phase = ch.response_point(t, x, y, f)
    assert ratio == pytest.approx(gain, rel=1e-6, abs=1e-9)
    assert phase == pytest.approx(phase_deg, abs=1e-5)


def test_crossings_interpolate_in_log_frequency_by_hand():
    f = [1.0, 2.0, 4.0]
    # falls from 0.9 at 2 Hz to 0.5 at 4 Hz: 0.708 is 48 % of the way, in log f
    frac = (0.9 - ch.MINUS_3DB) / (0.9 - 0.5)
    want = math.exp(math.log(2.0) + frac * (math.log(4.0) - math.log(2.0)))
    assert ch.crossing(f, [1.0, 0.9, 0.5], ch.MINUS_3DB) == pytest.approx(want, rel=1e-12)
    assert ch.crossing(f, [1.0, 0.9, 0.8], ch.MINUS_3DB) is None  # not in the range
    assert ch.crossing(f, [-10.0, -60.0, -120.0], -90.0) == pytest.approx(
        math.exp(math.log(2) + 0.5 * math.log(2)), rel=1e-12)
    assert ch.interpolate_log(f, [0.0, -30.0, -60.0], 1.0) == 0.0
    assert ch.interpolate_log(f, [0.0, -30.0, -60.0], 8.0) is None


def test_phases_are_unwrapped_across_frequency():
    got = ch.unwrap_deg([-100.0, -170.0, 160.0, 100.0])  # the last two are -200 and -260
    assert got == pytest.approx([-100.0, -170.0, -200.0, -260.0])


def test_hysteresis_of_a_backlash_by_hand_and_of_a_pure_delay_is_none_of_it():
    """A backlash of width b on a triangle of peak-to-peak 2A: the rising and falling
    responses at the centre differ by b, so hysteresis b / 2A; a pure delay opens a gap of
    4 delay / period, which the delay search takes out."""
    t = np.arange(0, 20.0, 0.001)
    period, A, b = 10.0, 1.0, 0.1
    phase = (t / period) % 1.0
    x = A * np.where(phase < 0.25, 4 * phase, np.where(phase < 0.75, 2 - 4 * phase, 4 * phase - 4))
    y = np.empty_like(x)
    y[0] = x[0]
    for k in range(1, len(x)):  # the backlash (play) operator
        y[k] = min(max(y[k - 1], x[k] - b / 2), x[k] + b / 2)
    assert ch.hysteresis(x[10000:], y[10000:]) == pytest.approx(b / (2 * A), rel=1e-3)
    d = 200  # 0.2 s
    delayed = np.concatenate([np.zeros(d), x[:-d]])
    assert ch.hysteresis(x[10000:], delayed[10000:]) == pytest.approx(4 * 0.2 / period, rel=1e-2)
    assert ch.hysteresis(x[10000:], delayed[10000:], max_shift=500) == pytest.approx(0.0, abs=1e-9)


def test_time_to_63_percent_of_a_first_order_step_is_its_time_constant():
    t = np.arange(0, 2.0, 0.001)
    tau = 0.15
    y = 2.0 * (1 - np.exp(-t / tau))
    assert ch.time_to_fraction(t, y, 2.0, 1 - math.exp(-1)) == pytest.approx(tau, abs=0.001)
    spiky = y.copy()
    spiky[5] = 5.0  # a noise spike is not the response
    assert ch.time_to_fraction(t, spiky, 2.0, 1 - math.exp(-1)) == pytest.approx(tau, abs=0.001)


def test_noise_ratio_of_a_sine_with_known_noise():
    rng = np.random.default_rng(1)
    t = np.arange(0, 10.0, 0.001)
    a = 2.0 * np.sin(2 * math.pi * 0.5 * t)
    noise = rng.normal(0.0, 0.1, len(t))
    assert ch.noise_ratio(t, a + noise, 0.5) == pytest.approx(0.1 / (2.0 / math.sqrt(2)), rel=0.03)


def test_dof_limits_by_hand(motion_bed):
    lim = ch.dof_limits(motion_bed)
    J = jacobian(motion_bed, np.zeros(6))
    h, w = motion_bed.hydraulics, motion_bed.workspace
    heave_flow = (math.pi / 2) * h.pump_flow_m3_s / (h.piston_area_m2 * np.abs(J[:, 2]).sum())
    assert lim["heave"].velocity == pytest.approx(min(heave_flow, w.max_leg_speed_m_s / np.abs(J[:, 2]).max()))
    assert lim["heave"].velocity == pytest.approx(heave_flow)  # the pump binds heave
    assert lim["roll"].acceleration == pytest.approx(w.max_leg_accel_m_s2 / np.abs(J[:, 3]).max())
    assert lim["roll"].position == pytest.approx(math.radians(motion_bed.pose_limits.roll_deg))
    # the amplitude caps: position at low frequency, velocity, then acceleration
    heave = lim["heave"]
    assert ch.test_amplitude(heave, 0.1, 0.01) == pytest.approx(0.1 * heave.position)
    wv = 2 * math.pi * 1.0
    assert ch.test_amplitude(heave, 0.1, 1.0) == pytest.approx(0.1 * heave.velocity / wv)
    wa = 2 * math.pi * 50.0
    assert ch.test_amplitude(heave, 0.1, 50.0) == pytest.approx(0.1 * heave.acceleration / wa**2)


def test_a_streamed_sinusoid_through_the_loop(motion_bed):
    """One point of the describing function on the SIL rig: the loop follows a stream (no
    trajectory, so nothing to look ahead in), and the response is the plant's, consistent
    with the loop's own measured pose (FK of the 12-bit LVDTs: 0.2 mm quanta)."""
    from stewartd.runtime.characterise import Bench, sine_point

    bench = Bench(motion_bed, "pd")
    try:
        seen = []
        real_step = bench._step

        def step():
            seen.append((bench.loop.trajectory, bench.loop.busy))
            real_step()

        bench._step = step
        lim = ch.dof_limits(motion_bed)["heave"]
        amp = ch.test_amplitude(lim, 0.1, 2.0)
        trace, win = sine_point(bench, 2, amp, 2.0, quick=True)
        assert trace.fault is None
        assert all(traj is None and not busy for traj, busy in seen)
        ratio, phase = ch.response_point(trace.t_s[win], trace.command[win, 2], trace.pose[win, 2], 2.0)
        # a streamed PD at 2 Hz: attenuated and lagging, but there (the quick run's 0.45 / -72)
        assert 0.2 < ratio < 1.0 and -120.0 < phase < -20.0, (ratio, phase)
        np.testing.assert_allclose(bench.loop.pose_meas[2], bench.asm.board.truth.pose[2], atol=5e-4)
    finally:
        bench.close()


def test_the_report_has_the_harness_key_and_reads_back(tmp_path):
    from stewartd.runtime.characterise import write_report

    df = ch.describing_function_figures([0.5, 1.0, 2.0, 4.0], [1.0, 0.9, 0.6, 0.3], [-20, -45, -80, -130])
    assert df["bandwidth_minus_3db_hz"] == pytest.approx(
        math.exp(math.log(1.0) + (0.9 - ch.MINUS_3DB) / 0.3 * math.log(2.0)))
    assert 2.0 < df["minus_90deg_hz"] < 4.0 and df["phase_at_1hz_deg"] == -45
    dof = {"limits": {"position": 0.3, "velocity": 0.1, "acceleration": 3.0},
           "describing_function": {"10%": {**df, "amplitude": [0.01] * 4}},
           "linearity": {"gain_spread": 0.02}, "acceleration_noise_ratio": 0.5, "hysteresis": 0.01,
           "dynamic_threshold_s": 0.1, "repeatability": {"spread": 1e-5}, "excursion": {}}
    report = {"dofs": {"heave": dof}, "faults": [], "leg_balance": None,
              "bandwidth_minus_3db_hz": {"heave": df["bandwidth_minus_3db_hz"]},
              "stamp": {"rig": "t", "controller": "pd", "rig_file_sha256": "ab", "seed": 0,
                        "loop_rate_hz": 1000.0, "quick": True, "simulated_s": 1.0, "stream": "s"}}
    written = write_report(report, tmp_path / "r")
    back = json.loads((tmp_path / "r" / "report.json").read_text())
    assert back["bandwidth_minus_3db_hz"]["heave"] == pytest.approx(df["bandwidth_minus_3db_hz"])
    md = (tmp_path / "r" / "report.md").read_text()
    assert "| heave | 10% |" in md and (tmp_path / "r" / "bode_heave.png") in written
