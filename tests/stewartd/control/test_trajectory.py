"""Profiles and leg-space trajectories: analytic derivatives against finite differences, the ramp
window, the paper's test signal, sampling against inverse kinematics, refusals against a
brute-force search, and CSV playback with its line-numbered errors."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from stewartd.control.trajectory import (
    LEG_ROUNDING_ULPS,
    MIN_MOVE_PERIODS,
    QUINTIC_PEAK_ACCEL,
    QUINTIC_PEAK_RATE,
    QUINTIC_SAFETY,
    CsvProfile,
    JumpProfile,
    MoveProfile,
    Profile,
    Ramped,
    SineProfile,
    StepProfile,
    TrajectoryError,
    TrajectoryFileError,
    TrajectoryRefused,
    check_trajectory,
    jdot_qdot_many,
    quintic_min_duration_s,
    quintic_move_limits,
    sample,
    sample_times,
    smoothstep,
)
from stewartd.errors import StewartdError
from stewartd.rig import kinematics as kin
from stewartd.rig.kinematics import solver_of
from stewartd.rig.workspace import AXES, check_poses, sample_reachable
from stewartd.studies.scenario import load_scenario

EPS = np.finfo(float).eps

# Finite differences of evaluate() with h = 1e-5 s. Every profile below changes on time scales
# of 0.05 s or more (highest frequency 3 Hz, omega ~ 19/s; a 0.5 s smoothstep; spline rows 0.1 s
# apart), so the central difference's truncation error is about (h / 0.05 s)^2 / 6 ~ 7e-9 of
# the derivative's scale and its rounding about eps / (h / 0.05 s) ~ 1e-9 of it. 1e-6 of the
# scale leaves a margin of 100; a wrong derivative (a missing product-rule term, a 2 pi) is off
# by a large fraction of the scale.
FD_H = 1e-5
FD_RTOL = 1e-6


def assert_derivatives_match(profile, t):
    pose, rate, accel = profile.evaluate(t)
    p_plus, r_plus, _ = profile.evaluate(t + FD_H)
    p_minus, r_minus, _ = profile.evaluate(t - FD_H)
    fd_rate = (p_plus - p_minus) / (2 * FD_H)
    fd_accel = (r_plus - r_minus) / (2 * FD_H)
    rate_scale = np.abs(rate).max()
    accel_scale = np.abs(accel).max()
    assert rate_scale > 0 and accel_scale > 0  # the comparison must not be 0 == 0
    np.testing.assert_allclose(rate, fd_rate, rtol=0, atol=FD_RTOL * rate_scale)
    np.testing.assert_allclose(accel, fd_accel, rtol=0, atol=FD_RTOL * accel_scale)


def mixed_sines(duration_s=6.0):
    """All six axes, two or three sines each, up to 3 Hz: rotation and translation together, so
    every term of J and J_dot is exercised."""
    return SineProfile({
        "surge": ((0.03, 0.01), (0.3, 1.7), (0.1, 0.5)),
        "sway": ((0.02, 0.01, 0.005), (0.45, 1.1, 3.0), (1.0, 0.0, 2.0)),
        "heave": ((0.04,), (0.25,), (-0.3,)),
        "roll": ((math.radians(4), math.radians(1)), (0.35, 2.1), (0.2, 0.0)),
        "pitch": ((math.radians(3),), (0.5,), (1.3,)),
        "yaw": ((math.radians(5), math.radians(0.5)), (0.2, 2.7), (0.0, 0.7)),
    }, duration_s)


def smooth_rows(times, T):
    """Rows (M, 6) in SI of a smooth motion that starts and ends at rest: A (1 - cos(2 pi t / T))
    on surge, heave, roll and yaw; sway and pitch at 0 (left out of the file)."""
    c = 1.0 - np.cos(2 * np.pi * times / T)
    rows = np.zeros((len(times), 6))
    rows[:, 0] = 0.01 * c
    rows[:, 2] = -0.02 * c
    rows[:, 3] = math.radians(2.0) * c
    rows[:, 5] = 0.01 * c
    return rows


# -- profiles: derivatives ---------------------------------------------------------------------


def test_sine_derivatives_match_finite_differences():
    p = mixed_sines()
    assert_derivatives_match(p, np.linspace(0.01, 5.99, 997))


def test_sine_closed_form():
    # One term by hand: q = A sin(w t + phi), q' = A w cos, q'' = -A w^2 sin.
    A, f, phi = 0.03, 0.7, 0.4
    p = SineProfile({"sway": (A, f, phi)}, 10.0)
    t = np.array([0.0, 0.3, 2.5])
    w = 2 * math.pi * f
    q, qd, qdd = p.evaluate(t)
    np.testing.assert_allclose(q[:, 1], A * np.sin(w * t + phi), rtol=0, atol=1e-16)
    np.testing.assert_allclose(qd[:, 1], A * w * np.cos(w * t + phi), rtol=0, atol=1e-15)
    np.testing.assert_allclose(qdd[:, 1], -A * w * w * np.sin(w * t + phi), rtol=0, atol=1e-14)
    assert not q[:, [0, 2, 3, 4, 5]].any()


def test_step_derivatives_match_finite_differences_and_the_step_is_c2():
    p = StepProfile("pitch", math.radians(5), at_s=1.0, rise_s=0.5, duration_s=3.0)
    # Sample the rise only, away from its ends by more than h: there the third derivative
    # jumps (the step is C2, not C3), so a central difference of the acceleration straddling
    # an end would be off by O(h) rather than O(h^2).
    assert_derivatives_match(p, np.linspace(1.0 + 1e-3, 1.5 - 1e-3, 501))
    q, qd, qdd = p.evaluate(np.array([0.0, 1.0, 1.25, 1.5, 3.0]))
    A = math.radians(5)
    assert q[:, 4].tolist() == pytest.approx([0, 0, A / 2, A, A], abs=1e-15)
    # Rate and acceleration are exactly zero at both ends of the rise: no jump in either.
    assert qd[[0, 1, 3, 4], 4].tolist() == [0, 0, 0, 0]
    assert qdd[[0, 1, 3, 4], 4].tolist() == [0, 0, 0, 0]
    # Peak rate 15/8 A / rise and peak acceleration (10 / sqrt 3) A / rise^2, by hand.
    qd_mid = p.evaluate(np.array([1.25]))[1][0, 4]
    assert qd_mid == pytest.approx(15 / 8 * A / 0.5, rel=1e-12)
    s = 0.5 - math.sqrt(3) / 6  # where S'' peaks
    qdd_peak = p.evaluate(np.array([1.0 + 0.5 * s]))[2][0, 4]
    assert qdd_peak == pytest.approx(10 / math.sqrt(3) * A / 0.25, rel=1e-12)


def test_csv_derivatives_match_finite_differences():
    times = np.concatenate([[0.0], np.cumsum(np.full(30, 0.1))])
    p = CsvProfile(times, smooth_rows(times, times[-1]))
    # Midway between rows: the spline's third derivative jumps at each row, so a difference
    # across a row would be off by O(h) (see test_step_...).
    assert_derivatives_match(p, times[:-1] + 0.05)


def test_ramped_derivatives_match_finite_differences():
    p = Ramped(mixed_sines(), 1.5)
    t = np.concatenate([np.linspace(0.01, 1.49, 300), np.linspace(4.51, 5.99, 300)])
    assert_derivatives_match(p, t)  # in the ramps, where every product-rule term counts


# -- the ramp window ---------------------------------------------------------------------------


def test_ramp_is_exactly_at_rest_at_both_ends_and_changes_nothing_between():
    base = mixed_sines()
    p = Ramped(base, 1.5)
    assert p.duration_s == base.duration_s
    for t in (0.0, 6.0, -1.0, 7.0):
        q, qd, qdd = p.evaluate(np.array([t]))
        assert not q.any() and not qd.any() and not qdd.any(), t
    middle = np.linspace(1.5, 4.5, 301)
    for ramped, plain in zip(p.evaluate(middle), base.evaluate(middle)):
        np.testing.assert_array_equal(ramped, plain)  # w = 1, w' = w'' = 0 exactly
    # Inside the ramps the window is strictly between 0 and 1 and the profile is scaled by it.
    w = p.window(np.array([0.75, 5.25]))[0]
    assert w.tolist() == pytest.approx([0.5, 0.5], abs=1e-15)
    np.testing.assert_allclose(p.evaluate([0.75])[0], 0.5 * base.evaluate([0.75])[0], atol=1e-17)


def test_evaluate_holds_the_end_values_at_rest_outside_the_profile():
    p = SineProfile({"roll": (0.01, 0.3, 0.2)}, 4.0)
    q, qd, qdd = p.evaluate(np.array([-2.0, 0.0, 4.0, 9.0]))
    np.testing.assert_array_equal(q[0], q[1])
    np.testing.assert_array_equal(q[3], q[2])
    assert not qd[[0, 3]].any() and not qdd[[0, 3]].any()
    assert qd[1, 3] != 0 and qd[2, 3] != 0  # inside, the rate is the sine's
    with pytest.raises(TrajectoryError, match="finite"):
        p.evaluate(np.array([0.0, np.nan]))


def test_profiles_refuse_bad_arguments():
    with pytest.raises(TrajectoryError, match="unknown axis 'rol'"):
        SineProfile({"rol": (0.1, 1.0, 0.0)}, 5)
    with pytest.raises(TrajectoryError, match="one length"):
        SineProfile({"roll": ((0.1, 0.2), (1.0,), (0.0,))}, 5)
    with pytest.raises(TrajectoryError, match="finite"):
        SineProfile({"roll": (np.nan, 1.0, 0.0)}, 5)
    with pytest.raises(TrajectoryError, match="duration_s"):
        SineProfile({"roll": (0.1, 1.0, 0.0)}, 0)
    with pytest.raises(TrajectoryError, match="after duration_s"):
        StepProfile("heave", 0.1, at_s=4.0, rise_s=2.0, duration_s=5.0)
    with pytest.raises(TrajectoryError, match="more than half"):
        Ramped(SineProfile({"roll": (0.1, 1.0, 0.0)}, 3.0), 2.0)
    with pytest.raises(TrajectoryError, match="increase strictly"):
        CsvProfile([0.0, 1.0, 1.0], np.zeros((3, 6)))
    err = TrajectoryError("x")
    assert isinstance(err, ValueError) and isinstance(err, StewartdError)
    assert issubclass(TrajectoryRefused, ValueError) and issubclass(TrajectoryFileError, ValueError)


# -- the paper's test signal -------------------------------------------------------------------


def test_paper_angular_amplitudes_and_frequencies():
    p = SineProfile.paper_angular()
    assert p.duration_s == 30.0
    assert p.axes == ("roll", "pitch", "yaw")
    t = np.linspace(0.0, 30.0, 300_001)  # 0.1 ms apart
    q = p.evaluate(t)[0]
    assert not q[:, :3].any()
    # sin x + 0.5 sin 3x = 2.5 s - 2 s^3 with s = sin x, largest at s = sqrt(5/12):
    # 1.0758 deg, below the 1.5 deg sum of the amplitudes (the peaks of the two sines never
    # meet). Sampling 0.1 ms apart misses the peak by at most q'' dt^2 / 8 ~ 1e-9 deg.
    s = math.sqrt(5 / 12)
    peak_deg = 2.5 * s - 2 * s**3
    assert peak_deg == pytest.approx(1.07583, abs=1e-5)
    for a in (3, 4, 5):
        assert np.degrees(q[:, a].max()) == pytest.approx(peak_deg, abs=1e-6)
        assert np.degrees(q[:, a].min()) == pytest.approx(-peak_deg, abs=1e-6)
        assert np.degrees(np.abs(q[:, a]).max()) < 1.5
    for axis in ("roll", "pitch", "yaw"):
        assert p.frequencies_hz(axis) == (0.2, 0.6)
        assert p.amplitudes(axis) == pytest.approx((math.radians(1), math.radians(0.5)), rel=1e-15)
    assert p.frequencies_hz("heave") == ()
    # docs/acceptance.md's fit over a whole number of periods (30 s = 6 periods of 0.2 Hz) recovers
    # 1 deg at 0.2 Hz and 0.5 deg at 0.6 Hz, in phase with sin. The fit of exact sines on an
    # exact grid is exact to rounding; 1e-9 deg allows for the lstsq conditioning.
    tt = t[:-1]
    cols = [np.ones_like(tt)]
    for f in (0.2, 0.6):
        cols += [np.sin(2 * np.pi * f * tt), np.cos(2 * np.pi * f * tt)]
    coef = np.linalg.lstsq(np.stack(cols, axis=1), np.degrees(q[:-1, 3]), rcond=None)[0]
    np.testing.assert_allclose(coef, [0, 1.0, 0, 0.5, 0], atol=1e-9)


def test_paper_translational_amplitudes():
    p = SineProfile.paper_translational()
    assert p.axes == ("surge", "sway", "heave")
    q = p.evaluate(np.linspace(0.0, 30.0, 300_001))[0]
    s = math.sqrt(5 / 12)
    assert np.abs(q[:, :3]).max(axis=0) == pytest.approx([0.02 * (2.5 * s - 2 * s**3)] * 3,
                                                          abs=1e-9)
    assert not q[:, 3:].any()
    assert p.frequencies_hz("heave") == (0.2, 0.6)
    assert p.amplitudes("surge") == (0.02, 0.01)


# -- sampling into leg space -------------------------------------------------------------------


def test_sample_times_cover_the_profile_inclusive():
    t = sample_times(30.0, 1000.0)
    assert len(t) == 30_001 and t[0] == 0.0 and t[-1] == 30.0
    np.testing.assert_allclose(np.diff(t), 1e-3, rtol=1e-9)
    t = sample_times(0.0105, 1000.0)  # not a whole number of periods: one tick past the end
    assert len(t) == 12 and t[-1] == pytest.approx(0.011, abs=1e-15)
    np.testing.assert_allclose(t, 0.001 * np.arange(12), rtol=0, atol=1e-15)


def test_sample_matches_inverse_kinematics_and_finite_differences(motion_bed):
    rig = motion_bed
    dt = 1e-3
    traj = sample(rig, Ramped(mixed_sines(4.0), 1.0))  # the rig's loop rate, 1 kHz
    assert len(traj) == 4001 and traj.t_s[-1] == 4.0
    assert np.diff(traj.t_s) == pytest.approx(dt, rel=1e-9)
    np.testing.assert_array_equal(traj.y_d, kin.inverse_many(rig, traj.pose))
    q, qd, qdd = Ramped(mixed_sines(4.0), 1.0).evaluate(traj.t_s)
    np.testing.assert_array_equal(traj.pose, q)
    np.testing.assert_array_equal(traj.pose_accel, qdd)

    y = traj.y_d
    # Leg velocity against the central difference of y_d over the samples: truncation
    # dt^2 / 6 max|y'''|, rounding eps max|y| / dt; y''' estimated from third differences of
    # y_d (its own rounding, 8 eps y / dt^3 ~ 3e-6 m/s^3, is far below y''' ~ 1 m/s^3). Factor 2
    # for the estimate's own error.
    y3 = np.abs(np.diff(y, 3, axis=0)).max() / dt**3
    fd_v = (y[2:] - y[:-2]) / (2 * dt)
    tol_v = 2 * (dt**2 / 6 * y3 + EPS * np.abs(y).max() / dt)
    assert np.abs(traj.yd_d[1:-1] - fd_v).max() <= tol_v
    assert tol_v < 1e-3 * np.abs(traj.yd_d).max()  # the check is sharp: under 0.1 % of the speed
    # Leg acceleration against the second difference of y_d: truncation dt^2 / 12 max|y''''|,
    # rounding 4 eps max|y| / dt^2; y'''' from fourth differences (rounding 16 eps y / dt^4 ~
    # 7e-3 m/s^4, against y'''' of hundreds of m/s^4 here). The ramp window is C2, not C3: its
    # third derivative jumps where a ramp meets the plateau (t = 1 s and 3 s), and a second
    # difference straddling a jump is off by O(dt), so the stencils touching those two samples
    # are left out of the estimate and of the comparison.
    t = traj.t_s
    smooth = np.ones(len(t), dtype=bool)
    for kink in (1.0, 3.0):
        smooth &= np.abs(t - kink) > 3.5 * dt
    d4 = np.abs(np.diff(y, 4, axis=0)) / dt**4  # stencil k .. k + 4, centred on k + 2
    y4 = d4[smooth[2:-2]].max()
    fd_a = (y[2:] - 2 * y[1:-1] + y[:-2]) / dt**2  # centred on k + 1
    tol_a = 2 * (dt**2 / 12 * y4 + 4 * EPS * np.abs(y).max() / dt**2)
    assert np.abs(traj.ydd_d[1:-1] - fd_a)[smooth[1:-1]].max() <= tol_a
    assert tol_a < 1e-3 * np.abs(traj.ydd_d).max()  # sharp: under 0.1 % of the acceleration
    # The J_dot q_dot term is far above that tolerance, so leaving it out would fail above.
    jdq = traj.ydd_d - np.einsum("nij,nj->ni", kin.jacobian_many(rig, traj.pose), traj.pose_accel)
    assert np.abs(jdq).max() > 100 * tol_a


def test_vectorised_jdot_qdot_matches_the_single_pose_solver(rig):
    # Against KinematicsSolver.jacobian_and_derivative, pose by pose. Both sum a few terms of
    # size |l_dot|^2 / y ~ 1e-2 m/s^2 in a different order: 1e-15 m/s^2 is rounding.
    rng = np.random.default_rng(3)
    limits = rig.pose_limits.as_array()
    poses = rng.uniform(-0.5, 0.5, size=(50, 6)) * limits
    rates = rng.uniform(-0.3, 0.3, size=(50, 6))
    got = jdot_qdot_many(rig, poses, rates, chunk=7)  # several chunks, one ragged
    for k in range(50):
        _, _, Jd = solver_of(rig).jacobian_and_derivative(poses[k], rates[k])
        np.testing.assert_allclose(got[k], Jd @ rates[k], rtol=0, atol=1e-15)


@pytest.mark.parametrize("make", [SineProfile.paper_angular, SineProfile.paper_translational],
                         ids=["paper-angular", "paper-translational"])
def test_paper_profiles_pass_on_the_motion_bed(motion_bed, make):
    profile = Ramped.for_rig(motion_bed, make())
    start = time.perf_counter()
    traj = sample(motion_bed, profile)
    elapsed = time.perf_counter() - start
    assert len(traj) == 30_001
    # The brief's budget is ~3 s for 30 s at 1 kHz; it takes under 0.1 s on the development
    # machine, so this only catches a fall back to a Python loop.
    assert elapsed < 3.0
    assert check_trajectory(motion_bed, traj) is None
    # With the ramps it starts and ends at neutral, at rest, in leg space too.
    L0 = motion_bed.legs.neutral_length_m
    for k in (0, -1):
        np.testing.assert_allclose(traj.y_d[k], L0, atol=1e-12)
        assert not traj.yd_d[k].any() and not traj.ydd_d[k].any()


def brute_force_first_refusal(rig, traj, margin_m):
    """(index, kind, what) of the first sample that breaks a limit, one sample at a time with
    the single-pose kinematics; legs in order, workspace before speed before acceleration."""
    ws = rig.workspace
    lo, hi = rig.legs.min_length_m + margin_m, rig.legs.max_length_m - margin_m
    limits = rig.pose_limits.as_array()
    for k in range(len(traj.t_s)):
        pose, rate, accel = traj.pose[k], traj.pose_rate[k], traj.pose_accel[k]
        y = kin.inverse(rig, pose)
        for i in range(6):
            if not lo <= y[i] <= hi:
                return k, "workspace", f"leg {i + 1}"
        for a in range(6):
            if abs(pose[a]) > limits[a]:
                return k, "workspace", AXES[a]
        J = kin.jacobian(rig, pose)
        if np.linalg.cond(J) > ws.max_condition_number:
            return k, "workspace", "condition number of J"
        yd = J @ rate
        ydd = J @ accel + kin.jacobian_derivative(rig, pose, rate) @ rate
        for i in range(6):
            if abs(yd[i]) > ws.max_leg_speed_m_s:
                return k, "speed", f"leg {i + 1}"
        for i in range(6):
            if abs(ydd[i]) > ws.max_leg_accel_m_s2:
                return k, "acceleration", f"leg {i + 1}"
    return None


def test_profile_out_of_the_workspace_is_refused_at_its_first_bad_sample(motion_bed):
    rig = motion_bed
    # Heave 0.3 m with roll 20 deg (each inside its axis limit, together beyond the stroke),
    # slowly enough (0.0125 Hz) that no leg is too fast. 100 Hz keeps the brute force quick.
    profile = Ramped(SineProfile({"heave": (0.3, 0.0125, 0.0),
                                  "roll": (math.radians(20), 0.0125, 0.0)}, 40.0), 2.0)
    traj = sample(rig, profile, rate_hz=100.0)
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    err = info.value
    k, kind, what = brute_force_first_refusal(rig, traj, rig.workspace.leg_margin_m)
    assert (err.index, err.kind, err.what) == (k, kind, what)
    assert kind == "workspace" and what.startswith("leg ")
    assert err.time_s == traj.t_s[k]
    upper = rig.legs.max_length_m - rig.workspace.leg_margin_m
    leg = int(what.split()[1]) - 1
    y = traj.y_d[k, leg]
    assert err.value == y and err.limit == f"{upper:.4f} m"
    assert str(err) == (f"profile refused at t = {traj.t_s[k]:.3f} s: {what} length {y:.4f} m "
                        f"is above its limit {upper:.4f} m by {(y - upper) * 1e3:.1f} mm")
    assert isinstance(err, ValueError) and isinstance(err, StewartdError)
    # The same profile on the bare stroke is refused later, and with a 60 mm margin earlier.
    with pytest.raises(TrajectoryRefused) as bare:
        check_trajectory(rig, traj, margin_m=0.0)
    with pytest.raises(TrajectoryRefused) as wide:
        check_trajectory(rig, traj, margin_m=0.06)
    assert wide.value.time_s < err.time_s < bare.value.time_s


def test_the_earliest_refusal_wins_whatever_its_kind(motion_bed):
    rig = motion_bed
    # The slow out-of-workspace motion above (beyond the stroke from t = 9.52 s) plus sway
    # 40 mm at 1 Hz, fast enough to break the speed limit at t = 1.48 s, in the ramp-in: the
    # speed refusal comes first and is the one reported.
    profile = Ramped(SineProfile({"heave": (0.3, 0.0125, 0.0),
                                  "roll": (math.radians(20), 0.0125, 0.0),
                                  "sway": (0.04, 1.0, 0.0)}, 40.0), 2.0)
    traj = sample(rig, profile, rate_hz=100.0)
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    k, kind, what = brute_force_first_refusal(rig, traj, rig.workspace.leg_margin_m)
    assert (info.value.index, info.value.kind, info.value.what) == (k, kind, what)
    assert kind == "speed"
    first_out = check_poses(rig, traj.pose).first_failure()
    assert first_out is not None and traj.t_s[first_out] > info.value.time_s + 5.0


def test_too_fast_profile_is_refused_for_speed(motion_bed):
    rig = motion_bed
    # Heave 50 mm at 1 Hz: 0.31 m/s of heave, about 0.3 m/s a leg, twice the 0.15 m/s limit;
    # its acceleration (2 m/s^2) and its stroke are within limits.
    traj = sample(rig, Ramped(SineProfile({"heave": (0.05, 1.0, 0.0)}, 5.0), 1.0))
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    err = info.value
    k, kind, what = brute_force_first_refusal(rig, traj, rig.workspace.leg_margin_m)
    assert (err.index, err.kind, err.what, err.time_s) == (k, "speed", what, traj.t_s[k])
    assert err.value == abs(traj.yd_d[k, int(what.split()[1]) - 1]) > 0.15
    assert err.limit == "0.150 m/s"
    assert f": {what} speed " in str(err) and "m/s is above the limit 0.150" in str(err)
    assert str(err).startswith(f"profile refused at t = {traj.t_s[k]:.3f} s: ")


def test_too_hard_profile_is_refused_for_acceleration(motion_bed):
    rig = motion_bed
    # Heave 2 mm at 8 Hz: 0.1 m/s (within the speed limit) but 5 m/s^2 (above 3 m/s^2).
    traj = sample(rig, Ramped(SineProfile({"heave": (0.002, 8.0, 0.0)}, 3.0), 1.0))
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    err = info.value
    k, kind, what = brute_force_first_refusal(rig, traj, rig.workspace.leg_margin_m)
    assert (err.index, err.kind, err.what) == (k, "acceleration", what)
    assert "m/s^2 is above the limit" in str(err)
    assert np.abs(traj.yd_d).max() < rig.workspace.max_leg_speed_m_s


def test_non_finite_trajectory_is_refused(motion_bed):
    traj = sample(motion_bed, Ramped(SineProfile.paper_angular(4.0), 1.0), rate_hz=100.0)
    pose = traj.pose.copy()
    pose[57, 3] = np.nan
    yd = traj.yd_d.copy()
    yd[57] = np.nan
    bad = type(traj)(traj.t_s, pose, traj.pose_rate, traj.pose_accel, traj.y_d, yd, traj.ydd_d)
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(motion_bed, bad)
    assert info.value.index == 57 and info.value.kind == "workspace"


# -- CSV playback ------------------------------------------------------------------------------


def write_csv(tmp_path, text, name="profile.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_round_trips_and_is_smooth_between_rows(tmp_path):
    rng = np.random.default_rng(7)
    T = 3.0
    times = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.15, 40))])
    times *= T / times[-1]
    rows = smooth_rows(times, T)
    t0 = 1.5  # a recording need not start at 0: the profile starts at its first row
    lines = ["time_s, roll_deg,surge_m,heave_m,yaw_rad"]  # any order; spaces allowed
    for t, r in zip(times, rows):
        fields = (t + t0, math.degrees(r[3]), r[0], r[2], r[5])
        lines.append(",".join(repr(float(x)) for x in fields))
    path = write_csv(tmp_path, "\n".join(lines) + "\n\n")
    p = CsvProfile.from_file(path)
    assert p.duration_s == pytest.approx(T, abs=1e-12) and p.start_time_s == t0
    # At the rows: the rows themselves. The times went through t + t0 - t0 (rounding ~1e-15 s,
    # times a rate of ~0.05/s) and degrees through rad -> deg -> rad: 1e-15 is rounding.
    np.testing.assert_allclose(p.evaluate(p.times_s)[0], rows, rtol=0, atol=1e-15)
    assert not p.evaluate(p.times_s)[0][:, [1, 4]].any()  # the axes not in the file stay at 0
    # Between rows: close to the motion the rows came from, within the clamped spline's error
    # bound 5/384 h^4 max|f''''| (the motion is at rest at both ends, as the clamp assumes).
    mid = (p.times_s[:-1] + p.times_s[1:]) / 2
    h = np.diff(p.times_s).max()
    amp = np.array([0.01, 0, 0.02, math.radians(2.0), 0, 0.01])
    bound = 5 / 384 * h**4 * amp * (2 * np.pi / T) ** 4
    err = np.abs(p.evaluate(mid)[0] - smooth_rows(mid, T))
    assert (err <= bound + 1e-16).all()
    assert err.max() > 0  # a spline, not the true motion
    # C2 across every row: rate and acceleration just before and just after agree to
    # |f'''| * 2e-9 s (f''' of the spline is below 1e3 in these units).
    q_lo, r_lo, a_lo = p.evaluate(p.times_s[1:-1] - 1e-9)
    q_hi, r_hi, a_hi = p.evaluate(p.times_s[1:-1] + 1e-9)
    np.testing.assert_allclose(r_lo, r_hi, rtol=0, atol=1e-8)
    np.testing.assert_allclose(a_lo, a_hi, rtol=0, atol=1e-6)
    # Clamped: at rest at both ends, so holding the end values adds no velocity jump.
    assert not p.evaluate([0.0, T])[1].any()


CSV_HEADER = "time_s,surge_m,roll_deg\n"
BAD_FILES = [
    # (id, text, line, words in the reason)
    ("not-a-number", CSV_HEADER + "0,0,0\n0.1,abc,0\n0.2,0,0\n", 3,
     "surge_m: 'abc' is not a number"),
    ("empty-field", CSV_HEADER + "0,0,0\n0.1,0,\n0.2,0,0\n", 3, "roll_deg: '' is not a number"),
    ("nan", CSV_HEADER + "0,0,0\n0.1,0,0\n0.2,nan,0\n", 4, "surge_m: 'nan' is not finite"),
    ("inf", CSV_HEADER + "0,0,0\n0.1,0,-inf\n", 3, "roll_deg: '-inf' is not finite"),
    ("time-backwards", CSV_HEADER + "0,0,0\n0.2,0,0\n0.1,0,0\n", 4,
     "time_s 0.1 s goes back from 0.2 s on line 3"),
    ("time-repeated", CSV_HEADER + "0,0,0\n0.1,0,0\n0.1,0,0\n", 4, "time_s 0.1 s repeats 0.1 s"),
    ("too-few-fields", CSV_HEADER + "0,0,0\n0.1,0\n", 3, "missing column: 2 field(s)"),
    ("too-many-fields", CSV_HEADER + "0,0,0\n0.1,0,0,0\n", 3, "too many fields: 4"),
    ("blank-lines-count", CSV_HEADER + "0,0,0\n\n\n0.1,x,0\n", 5, "'x' is not a number"),
    ("empty-file", "", 1, "the file is empty"),
    ("header-only", CSV_HEADER, 1, "0 data row(s)"),
    ("one-row", CSV_HEADER + "0,0,0\n", 2, "1 data row(s): playback needs at least 2"),
    ("unit-mm", "time_s,roll_mm\n0,0\n1,0\n", 1,
     "unknown column 2 'roll_mm': roll is an angle: use roll_deg or roll_rad"),
    ("angle-unit-on-translation", "time_s,heave_deg\n0,0\n1,0\n", 1,
     "'heave_deg': heave is a translation: use heave_m"),
    ("unknown-column", "time_s,surge_m,flap\n0,0,0\n1,0,0\n", 1, "unknown column 3 'flap'"),
    ("no-time", "surge_m\n0\n1\n", 1, "no time_s column"),
    ("time-in-ms", "time_ms,surge_m\n0,0\n1,0\n", 1, "the time column is time_s"),
    ("repeated-axis", "time_s,roll_deg,roll_rad\n0,0,0\n1,0,0\n", 1,
     "'roll_rad' repeats 'roll_deg'"),
]


@pytest.mark.parametrize("text,line,reason", [b[1:] for b in BAD_FILES],
                         ids=[b[0] for b in BAD_FILES])
def test_csv_bad_file_is_refused_with_its_line(tmp_path, text, line, reason):
    path = write_csv(tmp_path, text)
    with pytest.raises(TrajectoryFileError) as info:
        CsvProfile.from_file(path)
    err = info.value
    assert err.line == line
    assert str(err) == f"{path}:{line}: {err.reason}"
    assert reason in err.reason
    assert isinstance(err, ValueError) and isinstance(err, StewartdError)


def test_csv_missing_file_is_refused(tmp_path):
    with pytest.raises(TrajectoryFileError, match="cannot read the file"):
        CsvProfile.from_file(tmp_path / "nope.csv")


def test_csv_degrees_and_radians_agree(tmp_path):
    deg = write_csv(tmp_path, "time_s,pitch_deg\n0,0\n1,2\n2,0\n", "deg.csv")
    rad = write_csv(tmp_path, f"time_s,pitch_rad\n0,0\n1,{math.radians(2)!r}\n2,0\n", "rad.csv")
    t = np.linspace(0, 2, 21)
    for a, b in zip(CsvProfile.from_file(deg).evaluate(t), CsvProfile.from_file(rad).evaluate(t)):
        np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-18)
    assert CsvProfile.from_file(deg).evaluate([1.0])[0][0, 4] == pytest.approx(math.radians(2))


# -- property: ramps start and end at rest -----------------------------------------------------

sine_terms = st.lists(
    st.tuples(st.floats(-0.05, 0.05), st.floats(0.0, 5.0), st.floats(-math.pi, math.pi)),
    min_size=1, max_size=4)


@settings(max_examples=60, deadline=None)
@given(terms=st.dictionaries(st.sampled_from(AXES), sine_terms, min_size=1, max_size=6),
       duration_s=st.floats(0.5, 40.0), ramp_fraction=st.floats(0.01, 0.5))
def test_ramped_sines_start_and_end_at_rest(terms, duration_s, ramp_fraction):
    axes = {a: tuple(zip(*ts)) for a, ts in terms.items()}
    base = SineProfile(axes, duration_s)
    p = Ramped(base, ramp_fraction * duration_s)
    T = p.duration_s
    q, qd, qdd = p.evaluate(np.array([0.0, T, -1.0, T + 1.0]))
    assert not q.any() and not qd.any() and not qdd.any()
    # Everywhere the window only scales the profile down: |q_r| <= |q| exactly, since
    # 0 <= w <= 1 holds in floating point and rounding is monotone.
    t = np.linspace(0.0, T, 201)
    assert (np.abs(p.evaluate(t)[0]) <= np.abs(base.evaluate(t)[0])).all()


# -- what the loop commands between samples ----------------------------------------------------

HEAVE_25MM = np.array([0.0, 0.0, 0.025, 0.0, 0.0, 0.0])
ROLL_5DEG = np.array([0.0, 0.0, 0.0, math.radians(5.0), 0.0, 0.0])


def test_a_quintic_move_over_one_period_is_refused_by_the_difference_check(rig):
    # The defect: 25 mm of heave in 1 ms. Sampled at 1 kHz it has samples at 0 and 1 ms only,
    # where the quintic's rate and acceleration are exactly zero: the analytic values see
    # nothing. The commanded lengths jump by the whole leg travel in one period.
    traj = sample(rig, MoveProfile(np.zeros(6), HEAVE_25MM, 0.001))
    assert len(traj) == 2 and not traj.yd_d.any() and not traj.ydd_d.any()
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    err = info.value
    travel = abs(traj.y_d[1, 0] - traj.y_d[0, 0])
    assert travel > 0.02  # a leg travels about 20.6 mm of the 25 mm heave
    assert (err.index, err.time_s, err.kind, err.what) == (1, 0.001, "speed", "leg 1")
    assert err.value == pytest.approx(travel / 0.001, rel=1e-12)  # ~20.6 m/s
    assert err.limit == "0.150 m/s"
    assert str(err) == (
        f"profile refused at t = 0.001 s: the command moves leg 1 {travel * 1e3:.1f} mm in one "
        f"period (t = 0.000 s to 0.001 s): a mean speed of {travel / 0.001:.3f} m/s, above the "
        "limit 0.150 m/s")
    # every leg is named, and the acceleration from the hold into that jump too
    assert len(err.details) == 12
    assert sum("m/s^2, above the limit 3.00 m/s^2" in d for d in err.details) == 6
    assert "held before the profile" in err.details[6]


def test_a_short_move_within_the_speed_limit_is_refused_for_its_acceleration(motion_bed):
    # 0.05 mm of heave over two periods: the commanded lengths move ~0.02 mm a period
    # (0.02 m/s, within the speed limit), and the analytic values at the three samples are
    # within both limits (S'' is zero at 0, 1/2 and 1). But the leg goes from rest (the hold
    # before the move) to 0.02 m/s in a period: ~20 m/s^2, against 3 m/s^2.
    rig = motion_bed
    traj = sample(rig, MoveProfile(np.zeros(6), [0, 0, 5e-5, 0, 0, 0], 0.002))
    assert len(traj) == 3
    assert np.abs(traj.yd_d).max() < rig.workspace.max_leg_speed_m_s
    # (at mid-move only the velocity-squared term J_dot q_dot: 5e-4 m/s^2)
    assert np.abs(traj.ydd_d).max() < 1e-3
    assert np.abs(np.diff(traj.y_d, axis=0)).max() / 0.001 < rig.workspace.max_leg_speed_m_s
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    err = info.value
    v1 = (traj.y_d[1, 0] - traj.y_d[0, 0]) / 0.001
    assert (err.index, err.kind, err.what) == (1, "acceleration", "leg 1")
    # the second divided difference centred on sample 0, with the hold a period before it:
    # 2 (v1 - 0) / (h + h) = v1 / h
    assert err.value == pytest.approx(v1 / 0.001, rel=1e-9) and err.value > 10.0
    assert "from 0.000 m/s (held before the profile) to " in str(err)
    assert "m/s^2, above the limit 3.00 m/s^2" in str(err)


def test_a_jump_from_where_the_loop_holds_is_refused(motion_bed):
    rig = motion_bed
    traj = sample(rig, MoveProfile(np.zeros(6), HEAVE_25MM, 1.0))
    assert check_trajectory(rig, traj) is None  # held where it starts (the default)
    assert check_trajectory(rig, traj, held_y=traj.y_d[0]) is None
    held = traj.y_d[0].copy()
    held[4] -= 0.001  # the loop holds leg 5 1 mm short of where the profile starts
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj, held_y=held)
    err = info.value
    assert (err.index, err.kind, err.what) == (0, "speed", "leg 5")
    assert err.value == pytest.approx(1.0, rel=1e-9)  # 1 mm in 1 ms
    assert "from where the loop holds to t = 0.000 s" in str(err)


def test_a_profile_that_does_not_start_at_rest_is_refused(motion_bed):
    # A bare sine starts at 0 with its full rate: the loop, holding before it, would command a
    # velocity step (an unbounded acceleration). Its analytic values are within the limits.
    rig = motion_bed
    sine = SineProfile({"heave": (0.005, 1.0, 0.0)}, 3.0)
    traj = sample(rig, sine)
    assert np.abs(traj.yd_d).max() < rig.workspace.max_leg_speed_m_s
    assert np.abs(traj.ydd_d).max() < rig.workspace.max_leg_accel_m_s2
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, traj)
    assert (info.value.index, info.value.kind) == (1, "acceleration")
    assert "held before the profile" in str(info.value)
    assert check_trajectory(rig, sample(rig, Ramped(sine, 1.0))) is None  # ramped, it passes


class HeldTo(Profile):
    """``profile`` (held at its end) over ``duration_s``: a whole number of periods, so that
    every coarse sample time is also a dense one."""

    def __init__(self, profile, duration_s):
        self.profile = profile
        self._duration_s = duration_s

    def _evaluate(self, t):
        return self.profile.evaluate(t)


def interval_maxima(dense, factor, n):
    """Per coarse interval k (coarse samples k to k + 1) the largest |dense| over it, ends
    included; the dense sampling is ``factor`` times the coarse one."""
    a = np.abs(dense)
    return np.stack([a[factor * k:factor * (k + 1) + 1].max(axis=0) for k in range(n - 1)])


@pytest.mark.parametrize("case", ["heave-25mm", "roll-5deg", "paper-angular"])
def test_commanded_differences_are_bounded_by_the_continuous_profile(motion_bed, case):
    """The difference check's derivation: a mean speed over a period is at most the largest
    speed over that period, and a second divided difference at most the largest acceleration
    over its two periods (it is their hat-weighted mean), the holds either side included. So a
    profile within the limits everywhere is never refused by it: the limits need no allowance
    for the discretisation, only for rounding."""
    rig = motion_bed
    if case == "paper-angular":
        profile = Ramped(SineProfile.paper_angular(6.0), 2.0)
    else:
        b = HEAVE_25MM if case == "heave-25mm" else ROLL_5DEG
        profile = MoveProfile(np.zeros(6), b, quintic_min_duration_s(rig, np.zeros(6), b))
    rate, factor = rig.loop.rate_hz, 20
    n = len(sample_times(profile.duration_s, rate))
    held = HeldTo(profile, (n - 1) / rate)
    coarse = sample(rig, held, rate)
    dense = sample(rig, held, rate * factor)
    np.testing.assert_array_equal(coarse.y_d, sample(rig, profile, rate).y_d)
    np.testing.assert_array_equal(dense.t_s[::factor], coarse.t_s)
    h = 1.0 / rate
    v = np.diff(coarse.y_d, axis=0) / h
    # The dense sampling (h_d = 50 us) sees each interval's largest speed to within
    # max|y'''| h_d^2 / 8 and its largest acceleration to within max|y''''| h_d^2 / 8: for the
    # 25 mm heave at its 0.26 s minimum (the sharpest here) |y'''| <= 60 dy / T^3 = 71 m/s^3 and
    # |y''''| <= 360 dy / T^4 = 1630 m/s^4, so 2.2e-8 m/s and 5.1e-7 m/s^2; rounding adds
    # 2 delta / h (1.4e-11 m/s) and 4 delta / h^2 (2.7e-8 m/s^2). 1e-7 m/s and 2e-6 m/s^2
    # cover them with a margin of three or more.
    assert (np.abs(v) <= interval_maxima(dense.yd_d, factor, n) + 1e-7).all()
    vp = np.vstack([np.zeros(6), v, np.zeros(6)])  # the holds: at rest before and after
    acc = (vp[1:] - vp[:-1]) / h  # centred on each coarse sample
    per_interval = interval_maxima(dense.ydd_d, factor, n)
    zero = np.zeros((1, 6))  # the holds' acceleration
    window = np.maximum(np.vstack([zero, per_interval]), np.vstack([per_interval, zero]))
    assert (np.abs(acc) <= window + 2e-6).all()
    # and the check passes them (the quintics at their minimum peak 1-2 % below the limits)
    assert check_trajectory(rig, coarse) is None


def test_the_built_in_paper_profiles_still_pass_at_the_loop_rate(motion_bed, prototype):
    # No false refusals: the paper's angular scenario as stewartctl sim and run build it (and
    # the prototype's own).
    for rig, name in ((motion_bed, "paper-angular"), (motion_bed, "paper-translational"),
                      (prototype, "prototype-angular")):
        profile = load_scenario(name).build_profile(rig.trajectory.ramp_s)
        traj = sample(rig, profile, rig.loop.rate_hz)
        assert check_trajectory(rig, traj) is None, name


def test_the_rounding_allowance_covers_the_leg_lengths_rounding(rig):
    # LEG_ROUNDING_ULPS bounds |fl(y) - y| / (eps max|y|): the float64 leg lengths against the
    # same formula in long double (80-bit on x86: the comparison's own error is 2^-11 of
    # float64's). A quarter of the allowance is asserted, so the margin is at least four.
    from stewartd.rig.geometry import rotation_entries

    poses = sample_reachable(rig, 2000, seed=11)
    y = kin.inverse_many(rig, poses)
    if np.finfo(np.longdouble).eps >= EPS:
        pytest.skip("long double is double here: no reference to compare with")
    P = poses.astype(np.longdouble)
    c, sn = np.cos(P[:, 3:]), np.sin(P[:, 3:])
    R = np.stack(rotation_entries(c[:, 0], sn[:, 0], c[:, 1], sn[:, 1], c[:, 2], sn[:, 2]),
                 axis=-1).reshape(len(P), 3, 3)
    solver = solver_of(rig)
    legs = (R @ solver.platform_m.astype(np.longdouble)
            + solver._offset.astype(np.longdouble) + P[:, :3, None])
    exact = np.sqrt((legs * legs).sum(axis=1))
    assert float(np.abs(y - exact).max()) <= 0.25 * LEG_ROUNDING_ULPS * EPS * float(y.max())


# -- the shortest quintic move -----------------------------------------------------------------


def test_quintic_peak_constants_by_hand_and_numerically():
    # The quintic with S(0) = 0, S(1) = 1 and S' = S'' = 0 at both ends, solved for numerically
    # (not taken from smoothstep), and its peak rate and acceleration per unit travel.
    basis = [np.polynomial.Polynomial(np.eye(6)[j]) for j in range(6)]
    ends = ((0, 0, 0.0), (1, 0, 1.0), (0, 1, 0.0), (1, 1, 0.0), (0, 2, 0.0), (1, 2, 0.0))
    rows = [[p.deriv(order)(x) if order else p(x) for p in basis] for x, order, _ in ends]
    S = np.polynomial.Polynomial(np.linalg.solve(np.array(rows), [e[2] for e in ends]))
    np.testing.assert_allclose(S.coef, [0, 0, 0, 10, -15, 6], atol=1e-12)
    x = np.linspace(0.0, 1.0, 2_000_001)
    # On a grid of h = 5e-7 the maximum of a peak f is within max|f''| h^2 / 8 of the true one
    # (|S'''| <= 60, |S''''| <= 360: below 2e-11); 1e-10 relative covers it.
    assert np.abs(S.deriv(1)(x)).max() == pytest.approx(QUINTIC_PEAK_RATE, rel=1e-10)
    assert np.abs(S.deriv(2)(x)).max() == pytest.approx(QUINTIC_PEAK_ACCEL, rel=1e-10)
    # By hand: S'(1/2) = 30 (1/4)(1/4) = 15/8; S''' = 60 (1 - 6 s + 6 s^2) = 0 at
    # 1/2 -+ sqrt(3)/6, where s (1 - s) = 1/6 and |1 - 2 s| = 1/sqrt(3): |S''| = 10 / sqrt(3).
    assert QUINTIC_PEAK_RATE == 15 / 8
    assert QUINTIC_PEAK_ACCEL == pytest.approx(5.773502691896258, rel=1e-15)
    r = math.sqrt(3) / 6
    assert S.deriv(3)(0.5 - r) == pytest.approx(0, abs=1e-10)
    assert S.deriv(2)(0.5 - r) == pytest.approx(10 / math.sqrt(3), rel=1e-12)
    assert S.deriv(1)(0.5) == pytest.approx(15 / 8, rel=1e-12)
    # smoothstep is that quintic
    value, d1, d2 = smoothstep(x[::1000])
    np.testing.assert_allclose(value, S(x[::1000]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(d1, S.deriv(1)(x[::1000]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(d2, S.deriv(2)(x[::1000]), rtol=0, atol=1e-11)


def test_quintic_minimum_is_the_closed_form_for_a_nearly_straight_leg_path(rig):
    # 1 mm of heave: the leg path is straight to O(travel / leg length), so the peaks are the
    # closed form 15/8 dy and 10/sqrt(3) dy (measured within 2e-4 of them on both rigs;
    # 1e-3 allowed).
    ws = rig.workspace
    a, b = np.zeros(6), np.array([0, 0, 0.001, 0, 0, 0])
    dy = np.abs(kin.inverse(rig, b) - kin.inverse(rig, a))
    limits = quintic_move_limits(rig, a, b)
    np.testing.assert_allclose(limits.peak_rate_m, QUINTIC_PEAK_RATE * dy, rtol=1e-3)
    np.testing.assert_allclose(limits.peak_accel_m, QUINTIC_PEAK_ACCEL * dy, rtol=1e-3)
    np.testing.assert_allclose(limits.travel_m, dy, rtol=1e-9)
    closed = max(QUINTIC_PEAK_RATE * dy.max() / ws.max_leg_speed_m_s,
                 math.sqrt(QUINTIC_PEAK_ACCEL * dy.max() / ws.max_leg_accel_m_s2))
    assert quintic_min_duration_s(rig, a, b) == pytest.approx(QUINTIC_SAFETY * closed, rel=1e-3)
    assert limits.limited_by == "acceleration"  # 1 mm: ~40 ms, set by the acceleration
    # 25 mm of heave is set by the speed (~0.26 s); all six legs tie, the first is named
    big = quintic_move_limits(rig, a, HEAVE_25MM)
    dy = np.abs(kin.inverse(rig, HEAVE_25MM) - kin.inverse(rig, a))
    assert big.limited_by == "speed" and big.leg == 1
    assert big.duration_s == pytest.approx(
        QUINTIC_SAFETY * QUINTIC_PEAK_RATE * dy.max() / ws.max_leg_speed_m_s, rel=1e-3)


@pytest.mark.parametrize("b", [HEAVE_25MM, ROLL_5DEG, np.array([0.01, 0, 0, 0, 0, 0]),
                               np.array([0, 0, 0, 0, 0, math.radians(1)])],
                         ids=["heave-25mm", "roll-5deg", "surge-10mm", "yaw-1deg"])
def test_quintic_minimum_is_tight(rig, b):
    # At the exact duration (before the safety factor) the binding leg's continuous peak meets
    # its limit: sampled at 20 kHz the peak is the limit to within the 401-point grid's
    # underestimate (< 5e-5, see quintic_move_limits; measured 1e-5) and the 20 kHz
    # sampling's (< 1e-6); 1e-4 allowed. Neither conservative nor optimistic.
    ws = rig.workspace
    limits = quintic_move_limits(rig, np.zeros(6), b)
    T = float(limits.exact_s.max())
    traj = sample(rig, MoveProfile(np.zeros(6), b, T), rate_hz=20_000)
    ratio = max(np.abs(traj.yd_d).max() / ws.max_leg_speed_m_s,
                np.abs(traj.ydd_d).max() / ws.max_leg_accel_m_s2)
    assert ratio == pytest.approx(1.0, abs=1e-4)
    assert limits.duration_s == pytest.approx(QUINTIC_SAFETY * T, rel=1e-15)


def test_quintic_minimum_has_a_floor_of_ten_periods(rig):
    floor = MIN_MOVE_PERIODS / rig.loop.rate_hz
    assert quintic_min_duration_s(rig, np.zeros(6), np.zeros(6)) == floor
    tiny = quintic_move_limits(rig, np.zeros(6), [0, 0, 1e-6, 0, 0, 0])
    assert tiny.duration_s == floor and tiny.limited_by == "periods"
    with pytest.raises(TrajectoryError, match="finite"):
        quintic_min_duration_s(rig, np.zeros(6), [0, 0, float("nan"), 0, 0, 0])
    with pytest.raises(TrajectoryError, match="six"):
        quintic_min_duration_s(rig, np.zeros(6), [0, 0, 0.01])


_REACHABLE: dict = {}


def reachable(rig):
    """64 reachable poses (the legs inside the stroke less the workspace margin), per rig."""
    key = id(rig)  # (the rig is kept with its poses: the id is not reused)
    if key not in _REACHABLE:
        _REACHABLE[key] = (rig, sample_reachable(rig, 64, seed=5,
                                                 margin_m=rig.workspace.leg_margin_m))
    return _REACHABLE[key][1]


@settings(max_examples=25, deadline=None, derandomize=True)
@given(i=st.integers(0, 63), offset=st.integers(1, 63), scale=st.floats(0.02, 0.3))
def test_moves_at_their_minimum_pass_and_at_half_of_it_are_refused(rig, i, offset, scale):
    """Reachable pairs of poses, scaled towards neutral so that the straight line between them
    stays in the workspace: a MoveProfile of 1.01 times the minimum passes check_trajectory at
    the loop rate, and one of half the minimum is refused (its binding leg would go about
    twice as fast, or four times as hard, as its limit)."""
    poses = reachable(rig)
    a, b = scale * poses[i], scale * poses[(i + offset) % 64]  # two different poses
    line = a + np.linspace(0.0, 1.0, 101)[:, None] * (b - a)
    assume(check_poses(rig, line, rig.workspace.leg_margin_m).ok.all())
    limits = quintic_move_limits(rig, a, b)
    assume(limits.limited_by != "periods")  # (a move so small that only the floor binds)
    T = limits.duration_s
    assert check_trajectory(rig, sample(rig, MoveProfile(a, b, 1.01 * T))) is None
    with pytest.raises(TrajectoryRefused) as info:
        check_trajectory(rig, sample(rig, MoveProfile(a, b, 0.5 * T)))
    assert info.value.kind in ("speed", "acceleration")


@settings(max_examples=40, deadline=None)
@given(st.floats(2.0, 30.0), st.floats(0.05, 0.5))
def test_cruise_step_rises_cruises_and_stops_smoothly(duration, ramp_fraction):
    """S from 0 to 1, its rate and acceleration the derivatives of S (central differences),
    the cruising rate 1 / (T - ramp), continuous at the ramps' ends, at rest at both ends."""
    from stewartd.control.trajectory import cruise_step

    T, r = duration, ramp_fraction * duration
    t = np.linspace(0.0, T, 40001)
    s, v, a = cruise_step(t, T, r)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0, abs=1e-12) and np.all(np.diff(s) >= -1e-15)
    assert v[0] == 0.0 and v[-1] == pytest.approx(0.0, abs=1e-12) and a[0] == 0.0
    h = t[1] - t[0]
    # central differences: error h^2 |f'''| / 6; the rate's second derivative is at most
    # vc (pi/r)^2 / 2 and the acceleration's pi/r times that; a factor 10 of margin
    vc = 1.0 / (T - r)
    tol = h * h * vc * (np.pi / r) ** 2 / 12 * 10 + 1e-12
    np.testing.assert_allclose((s[2:] - s[:-2]) / (2 * h), v[1:-1], atol=tol)
    # the acceleration jumps from 0 only at the ramps' ends (jerk is finite): one step there
    np.testing.assert_allclose((v[2:] - v[:-2]) / (2 * h), a[1:-1], atol=vc * (np.pi / r) ** 2 * h + 1e-12)
    assert v.max() == pytest.approx(vc, rel=1e-12)
    mid = (t > r) & (t < T - r)
    assert np.all(v[mid] == vc) and np.all(a[mid] == 0.0)
    assert np.abs(np.diff(v)).max() < 1.01 * vc * np.pi / (2 * r) * h  # no step in the rate


# ---------------------------------------------------------------------------------------------
# JumpProfile: a host's jump between samples


def test_jump_profile_hand_calculations():
    """v 0.15 m/s, a 3 m/s^2: 14.4 mm from rest is a trapezoid (D/v + v/a = 0.146 s); 4 mm is a
    triangle (2 sqrt(D/a) = 73.0 ms, peak sqrt(a D) = 0.110 m/s); from 0.15 m/s, 14.4 mm takes
    D/v + v/(2a) = 0.121 s; from 0.15 m/s, 2 mm cannot stop at 3 m/s^2 (3.75 mm needed): it
    stops at v^2/(2D) = 5.625 m/s^2 in 2D/v = 26.7 ms."""
    trap = JumpProfile(0.0144, 0.0, 0.15, 3.0)
    assert trap.duration_s == pytest.approx(0.0144 / 0.15 + 0.15 / 3.0, rel=1e-12)
    tri = JumpProfile(0.004, 0.0, 0.15, 3.0)
    assert tri.duration_s == pytest.approx(2 * math.sqrt(0.004 / 3.0), rel=1e-12)
    assert tri.vp == pytest.approx(math.sqrt(3.0 * 0.004), rel=1e-12)
    moving = JumpProfile(0.0144, 0.15, 0.15, 3.0)
    assert moving.duration_s == pytest.approx(0.0144 / 0.15 + 0.15 / 6.0, rel=1e-12)
    fast = JumpProfile(0.002, 0.15, 0.15, 3.0)
    assert fast.a3 == pytest.approx(0.15**2 / 0.004, rel=1e-12)
    assert fast.duration_s == pytest.approx(2 * 0.002 / 0.15, rel=1e-12)
    with pytest.raises(ValueError, match="positive distance"):
        JumpProfile(0.0, 0.0, 0.15, 3.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-4, 0.4), st.floats(0.0, 0.15))
def test_jump_profile_ends_at_rest_on_the_target_within_its_limits(distance, v0):
    """From 0 to 1 of the line, the speed its derivative, the acceleration the speed's, at most
    v_max (and a_max unless the start is too fast to stop), at rest at the end."""
    v, a = 0.15, 3.0
    jp = JumpProfile(distance, v0, v, a)
    t = np.linspace(0.0, jp.duration_s, 2001)
    f, r, acc = np.array([jp.at(x) for x in t]).T
    assert f[0] == 0.0 and f[-1] == 1.0 and r[-1] == 0.0
    assert r[0] * distance == pytest.approx(v0, abs=1e-12)
    assert np.all(np.diff(f) >= -1e-12)  # never back along the line
    assert r.max() * distance <= v * (1 + 1e-12)
    limit = a if v0 * v0 <= 2 * a * distance * (1 + 1e-9) else jp.a3
    assert np.abs(acc).max() * distance <= limit * (1 + 1e-9)
    # the fraction is the integral of the rate, the rate the integral of the acceleration
    # (trapezoidal rule on 2000 steps: its error is of the order of a dt^2 / distance)
    dt = t[1] - t[0]
    tol = 2 * limit * dt * dt / distance + 1e-9
    np.testing.assert_allclose(np.cumsum((r[1:] + r[:-1]) / 2 * dt), f[1:], atol=tol * 2001)
    np.testing.assert_allclose(np.cumsum((acc[1:] + acc[:-1]) / 2 * dt) + r[0], r[1:],
                               atol=limit / distance * dt * 4)
