"""Kinematics against hand calculations, finite differences and the FK(IK(q)) = q invariant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.errors import ForwardKinematicsError
from stewartd.rig import kinematics as kin
from stewartd.rig.kinematics import solver_of
from stewartd.rig.workspace import check_poses, sample_boundary, sample_reachable

# Central differences with h = 1e-6 on lengths of about 1 m: truncation ~h^2 = 1e-12, rounding
# ~eps * y / h = 3e-10, so 1e-8 leaves a margin of 30 over the worst rounding.
FD_STEP = 1e-6
FD_ATOL = 1e-8


def hand_neutral_height(R_b, R_p, d_b, d_p, L0):
    """z0 for leg 1 from docs/rigs.md's table, worked by hand: base joint at -tb, platform joint at
    -60 deg + tp; z0 = sqrt(L0^2 - horizontal^2)."""
    tb = math.asin(d_b / 2 / R_b)
    tp = math.asin(d_p / 2 / R_p)
    bx, by = R_b * math.cos(-tb), R_b * math.sin(-tb)
    a = math.radians(-60) + tp
    px, py = R_p * math.cos(a), R_p * math.sin(a)
    return math.sqrt(L0**2 - (px - bx) ** 2 - (py - by) ** 2)


def test_neutral_height_matches_hand_calculation(motion_bed, prototype):
    # docs/rigs.md: about 1.2304 m (motion bed) and 0.6524 m (prototype).
    assert motion_bed.neutral_height_m == pytest.approx(
        hand_neutral_height(1.2, 1.08, 0.32, 0.32, 1.5), abs=1e-12)
    assert prototype.neutral_height_m == pytest.approx(
        hand_neutral_height(0.6, 0.48, 0.1, 0.1, 0.8), abs=1e-12)
    assert motion_bed.neutral_height_m == pytest.approx(1.2304, abs=5e-5)
    assert prototype.neutral_height_m == pytest.approx(0.6524, abs=5e-5)


def test_ik_at_neutral_gives_neutral_length(rig):
    lengths = kin.inverse(rig, np.zeros(6))
    np.testing.assert_allclose(lengths, rig.legs.neutral_length_m, atol=1e-12)


def test_joint_layout_follows_rigs_table(motion_bed):
    # Leg 1: base joint at -tb, platform joint at -60 + tp (docs/rigs.md);
    # leg 4: 120 + tb, 180 - tp.
    base, plat = motion_bed.joints_m
    tb = math.degrees(math.asin(0.16 / 1.2))
    tp = math.degrees(math.asin(0.16 / 1.08))
    angle = lambda p, i: math.degrees(math.atan2(p[1, i], p[0, i]))  # noqa: E731
    assert angle(base, 0) == pytest.approx(-tb, abs=1e-9)
    assert angle(plat, 0) == pytest.approx(-60 + tp, abs=1e-9)
    assert angle(base, 3) == pytest.approx(120 + tb, abs=1e-9)
    assert angle(plat, 3) == pytest.approx(180 - tp, abs=1e-9)


def test_pure_heave_leg_length_by_hand(motion_bed):
    # Pure heave w: every leg has length sqrt(h^2 + (z0 + w)^2), h the horizontal joint gap.
    z0 = motion_bed.neutral_height_m
    h2 = 1.5**2 - z0**2
    for w in (-0.2, 0.1, 0.3):
        expected = math.sqrt(h2 + (z0 + w) ** 2)
        np.testing.assert_allclose(kin.inverse(motion_bed, [0, 0, w, 0, 0, 0]), expected,
                                   atol=1e-12)


def reachable_pose(rig, fractions):
    """Map six numbers in [-1, 1] to a pose in the limit box (may be unreachable)."""
    return np.asarray(fractions) * rig.pose_limits.as_array()


fractions6 = st.lists(st.floats(-1, 1), min_size=6, max_size=6)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(fractions=fractions6, rate=st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_jacobian_and_derivative_match_finite_differences(motion_bed, fractions, rate):
    q = reachable_pose(motion_bed, fractions) * 0.6
    J = kin.jacobian(motion_bed, q)
    J_fd = np.empty((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = FD_STEP
        J_fd[:, k] = (kin.inverse(motion_bed, q + e) - kin.inverse(motion_bed, q - e)) / (2 * FD_STEP)
    np.testing.assert_allclose(J, J_fd, atol=FD_ATOL)
    qd = np.asarray(rate)
    Jd = kin.jacobian_derivative(motion_bed, q, qd)
    Jd_fd = (kin.jacobian(motion_bed, q + FD_STEP * qd) - kin.jacobian(motion_bed, q - FD_STEP * qd)) / (2 * FD_STEP)
    np.testing.assert_allclose(Jd, Jd_fd, atol=FD_ATOL)


def test_jacobian_maps_pose_rates_to_leg_rates(prototype):
    # y(q + t qd) - y(q - t qd) ~ 2 t J qd: the defining property, on the other rig.
    q = np.array([0.03, -0.02, 0.05, 0.1, -0.08, 0.15])
    qd = np.array([0.2, -0.1, 0.05, 0.3, 0.2, -0.4])
    t = 1e-6
    dy = (kin.inverse(prototype, q + t * qd) - kin.inverse(prototype, q - t * qd)) / (2 * t)
    np.testing.assert_allclose(kin.jacobian(prototype, q) @ qd, dy, atol=FD_ATOL)


def test_batched_functions_match_single(rig):
    poses = sample_reachable(rig, 50, seed=7)
    y_many = kin.inverse_many(rig, poses)
    J_many = kin.jacobian_many(rig, poses)
    for k, q in enumerate(poses):
        # Same formulas, different summation order: agreement to rounding.
        np.testing.assert_allclose(y_many[k], kin.inverse(rig, q), rtol=0, atol=1e-14)
        np.testing.assert_allclose(J_many[k], kin.jacobian(rig, q), rtol=0, atol=1e-13)


# FK(IK(q)) = q: the tolerance 1e-9 is the issue's; the solver's 1e-11 m residual on legs of
# about 1 m with a condition number below 50 keeps the pose error two orders below it.
FK_ATOL = 1e-9


def test_fk_of_ik_over_thousands_of_reachable_poses(rig):
    poses = np.concatenate([sample_reachable(rig, 1500, seed=11),
                            sample_boundary(rig, 1500, seed=12)])
    lengths = kin.inverse_many(rig, poses)
    worst = 0.0
    for q, y in zip(poses, lengths):
        result = kin.solve_forward(rig, y)
        assert result.converged, (q, result)
        worst = max(worst, float(np.max(np.abs(result.pose - q))))
    assert worst < FK_ATOL


@settings(max_examples=500, deadline=None, derandomize=True)
@given(fractions=fractions6, push=st.floats(0.9, 1.0))
def test_fk_of_ik_property_near_stroke_limits(motion_bed, fractions, push):
    direction = reachable_pose(motion_bed, fractions)
    if not np.any(direction):
        direction[2] = 0.1
    # Walk out along the ray to the last reachable pose, then back off by `push`: poses from the
    # interior up to the stroke ends.
    scales = np.linspace(0, 1, 201)[1:]
    ok = check_poses(motion_bed, scales[:, None] * direction, margin_m=0.0).ok
    reach = scales[ok][-1] if ok[0] else scales[0] * 0.5
    q = direction * reach * push
    q_fk = kin.forward(motion_bed, kin.inverse(motion_bed, q))
    np.testing.assert_allclose(q_fk, q, rtol=0, atol=FK_ATOL)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(fractions=fractions6, error=st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_fk_from_wrong_but_close_guess_converges_back(prototype, fractions, error):
    q = reachable_pose(prototype, fractions) * 0.5
    if not check_poses(prototype, q[None], 0.0).ok[0]:
        q = q * 0.3
    guess = q + np.asarray(error) * np.array([0.02, 0.02, 0.02, 0.05, 0.05, 0.05])
    np.testing.assert_allclose(kin.forward(prototype, kin.inverse(prototype, q), guess), q,
                               rtol=0, atol=FK_ATOL)


def test_warm_fk_one_control_period_needs_few_iterations(motion_bed):
    # A fast motion (0.1 m/s, 0.5 rad/s on every axis) sampled at 1 kHz.
    rate = np.array([0.1, -0.1, 0.1, 0.5, -0.5, 0.5])
    q_prev = np.array([0.05, -0.03, 0.1, 0.1, -0.05, 0.2])
    q_now = q_prev + rate * 1e-3
    result = kin.solve_forward(motion_bed, kin.inverse(motion_bed, q_now), q_prev)
    assert result.converged
    assert result.iterations <= 3
    assert result.residual_m <= motion_bed.kinematics.fk_tolerance_m
    np.testing.assert_allclose(result.pose, q_now, atol=FK_ATOL)
    assert solver_of(motion_bed).last is result  # available to monitoring


def test_fk_failure_raises_with_iterations_and_residual(motion_bed):
    # Legs of 0.5 m cannot span the 0.86 m horizontal gap between the joints: no pose exists.
    with pytest.raises(ForwardKinematicsError) as info:
        kin.forward(motion_bed, np.full(6, 0.5))
    assert info.value.residual_m > 0.1
    assert info.value.iterations >= 1
    result = kin.solve_forward(motion_bed, np.full(6, 0.5))
    assert not result.converged and result.reason


@pytest.mark.parametrize("bad", [np.full(6, np.nan), np.array([1.5] * 5 + [np.inf]),
                                 np.array([1.5] * 5 + [-1.0]), np.ones(5)],
                         ids=["nan", "inf", "negative", "five-legs"])
def test_fk_refuses_invalid_lengths(motion_bed, bad):
    result = kin.solve_forward(motion_bed, bad)
    assert not result.converged
    assert "six finite positive" in result.reason
    with pytest.raises(ForwardKinematicsError):
        kin.forward(motion_bed, bad)


def test_fk_iteration_cap_is_respected(motion_bed):
    from stewartd.rig.loader import parse_rig

    data = motion_bed.model_dump()
    data["kinematics"]["fk_max_iterations"] = 1
    capped = parse_rig(data, "capped")
    q = np.array([0.2, -0.1, 0.15, 0.2, 0.1, -0.2])
    result = kin.solve_forward(capped, kin.inverse(capped, q))  # from neutral: needs more than 1
    assert not result.converged
    assert result.iterations == 1
    assert "1 iterations" in result.reason


def test_fk_does_not_alias_guess(motion_bed):
    guess = np.zeros(6)
    result = kin.solve_forward(motion_bed, kin.inverse(motion_bed, guess), guess)
    assert result.iterations == 0 and result.converged
    result.pose[0] = 1.0
    assert guess[0] == 0.0
    assert solver_of(motion_bed).neutral_pose[0] == 0.0


def test_pose_shape_is_checked(motion_bed):
    with pytest.raises(ValueError, match="six numbers"):
        kin.inverse(motion_bed, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        kin.inverse_many(motion_bed, np.zeros(6))


def test_fk_fast_path_legs_and_jacobian_match_inverse_and_jacobian(rig):
    # solve_forward's own evaluation (one product for the legs, one for J's outer products)
    # against the single-pose IK and J: the same quantities to rounding.
    solver = solver_of(rig)
    for q in sample_reachable(rig, 50, seed=5):
        trig, M, buf, y = solver._fk_legs(q.tolist())
        np.testing.assert_allclose(y, kin.inverse(rig, q), rtol=0, atol=1e-14)
        J = solver._fk_jacobian_t(trig, M, buf, y).T
        np.testing.assert_allclose(J, kin.jacobian(rig, q), rtol=0, atol=1e-13)


def test_warm_fk_reuses_the_last_evaluation_without_changing_any_answer(motion_bed):
    # The loop's pattern: each solve warm-started from the last pose; the lengths quantised, so
    # often unchanged. A solver that keeps its last evaluation (and takes chord steps from it)
    # must give what a fresh solver gives for the same lengths and guess, to the tolerance.
    from stewartd.rig.kinematics import KinematicsSolver

    warm = KinematicsSolver(motion_bed)
    step = 0.195e-3  # one LVDT step
    t = np.arange(300) * 1e-3
    poses = np.outer(np.sin(2 * np.pi * 0.5 * t), [0.02, -0.01, 0.03, 0.05, 0.04, -0.06])
    poses = np.repeat(poses, 2, axis=0)  # every sample twice: the lengths do not change
    guess = np.zeros(6)
    iterations = set()
    for q in poses:
        y = np.round(kin.inverse(motion_bed, q) / step) * step
        fresh = KinematicsSolver(motion_bed).solve_forward(y, guess)
        got = warm.solve_forward(y, guess)
        assert got.converged and fresh.converged
        # the same answer to the tolerance (a warm solve takes chord steps, a cold one Newton's):
        # lengths within 1e-11 m give poses within a few 1e-11 (J is well conditioned here)
        np.testing.assert_allclose(got.pose, fresh.pose, rtol=0, atol=1e-10)
        assert got.residual_m <= motion_bed.kinematics.fk_tolerance_m and got.reason == ""
        assert got.pose is not guess
        iterations.add(got.iterations)
        guess = got.pose
    assert 0 in iterations and max(iterations) >= 1  # unchanged lengths and new ones
    assert warm._chord is not None  # (the chord was in use)
    # a caller that changes the pose it was given gets an answer for the changed guess
    guess[0] += 1e-3
    got = warm.solve_forward(y, guess)
    fresh = KinematicsSolver(motion_bed).solve_forward(y, guess)
    np.testing.assert_array_equal(got.pose, fresh.pose)
    assert got.iterations == fresh.iterations > 0
