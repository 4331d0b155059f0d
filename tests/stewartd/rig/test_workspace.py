"""Workspace checks: which limit a pose breaks, and by how much, against hand calculations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stewartd.rig.kinematics import solver_of
from stewartd.rig.loader import parse_rig
from stewartd.rig.workspace import check_pose, check_poses, sample_boundary, sample_reachable


def heave_length(rig, w):
    # Pure heave: every leg has length sqrt(h^2 + (z0 + w)^2), h the joints' horizontal gap.
    z0 = rig.neutral_height_m
    L0 = rig.legs.neutral_length_m
    return math.sqrt(L0**2 - z0**2 + (z0 + w) ** 2)


def test_neutral_is_inside(rig):
    check = check_pose(rig, np.zeros(6))
    assert check.ok and bool(check) and check.violations == ()
    assert check.condition_number < rig.workspace.max_condition_number


def test_heave_beyond_stroke_names_every_leg_and_the_excess(motion_bed):
    # By hand: pure heave reaches the bare stroke end (1.9 m) at w = 0.465 m, and the 20 mm
    # margin (1.88 m) at w = 0.443 m. At w = 0.45 m the legs are past the margin but inside the
    # stroke, and the heave is 130 mm past its 320 mm axis limit.
    w = 0.45
    y = heave_length(motion_bed, w)
    upper = motion_bed.legs.max_length_m - motion_bed.workspace.leg_margin_m
    assert upper < y < motion_bed.legs.max_length_m
    check = check_pose(motion_bed, [0, 0, w, 0, 0, 0])
    assert not check.ok
    legs = [v for v in check.violations if v.kind == "leg_max"]
    assert sorted(v.index for v in legs) == [1, 2, 3, 4, 5, 6]
    for v in legs:
        assert v.excess == pytest.approx(y - upper, abs=1e-12)
        assert v.limit == pytest.approx(upper)
    axis = [v for v in check.violations if v.kind == "axis"]
    assert [(v.index, round(v.excess, 12)) for v in axis] == [(2, 0.13)]
    assert f"leg 1 length {y:.4f} m is above its limit 1.8800 m by {(y - upper) * 1e3:.1f} mm" in check.describe()
    assert "heave 450.0 mm is beyond its limit +/-320.0 mm by 130.0 mm" in check.describe()
    # With no margin only the axis limit is broken.
    bare = check_pose(motion_bed, [0, 0, w, 0, 0, 0], margin_m=0.0)
    assert [v.kind for v in bare.violations] == ["axis"]


def test_retraction_breaks_the_lower_limit(prototype):
    w = -0.15
    y = heave_length(prototype, w)
    lower = prototype.legs.min_length_m + prototype.workspace.leg_margin_m
    check = check_pose(prototype, [0, 0, w, 0, 0, 0])
    assert (y < lower) == (not check.ok)
    if not check.ok:
        assert all(v.kind == "leg_min" for v in check.violations)
        assert check.violations[0].excess == pytest.approx(lower - y, abs=1e-12)


def test_axis_limit_reported_in_degrees(motion_bed):
    check = check_pose(motion_bed, [0, 0, 0, 0, 0, math.radians(-27.0)])
    axis = [v for v in check.violations if v.kind == "axis"]
    assert len(axis) == 1 and axis[0].index == 5
    assert axis[0].excess == pytest.approx(math.radians(2.0), abs=1e-12)
    assert "yaw -27.00 deg is beyond its limit +/-25.00 deg by 2.00 deg" in check.describe()


def test_condition_number_limit(motion_bed):
    data = motion_bed.model_dump()
    data["workspace"]["max_condition_number"] = 2.5  # neutral is 2.14: loads; 0.3 m up is 2.63
    strict = parse_rig(data, "strict")
    q = [0.0, 0.0, 0.3, 0.0, 0.0, 0.0]
    check = check_pose(strict, q)
    sing = [v for v in check.violations if v.kind == "singular"]
    assert sing and sing[0].value == pytest.approx(check.condition_number)
    assert check.condition_number > 2.5
    assert np.linalg.cond(solver_of(strict).jacobian(np.asarray(q))) == pytest.approx(check.condition_number)


def test_many_poses_first_failure_and_agreement_with_single(motion_bed):
    poses = np.zeros((5, 6))
    poses[3, 2] = 0.35  # beyond the heave limit and the stroke
    poses[4, 3] = 0.1
    report = check_poses(motion_bed, poses)
    assert report.first_failure() == 3
    assert not report.all_ok
    assert report.violations(3) == check_pose(motion_bed, poses[3]).violations
    assert report.ok.tolist() == [True, True, True, False, True]


def test_nan_pose_is_refused(motion_bed):
    with pytest.raises(ValueError, match="finite"):
        check_pose(motion_bed, [0, 0, float("nan"), 0, 0, 0])
    assert not check_poses(motion_bed, np.array([[0, 0, np.nan, 0, 0, 0]])).ok[0]


def test_most_of_the_pose_box_needs_more_than_the_stroke(motion_bed):
    # docs/rigs.md: about 80 % of random poses inside the 6-D box need more than the stroke.
    limits = motion_bed.pose_limits.as_array()
    poses = np.random.default_rng(0).uniform(-limits, limits, size=(20000, 6))
    outside = 1 - check_poses(motion_bed, poses, margin_m=0.0).ok.mean()
    assert 0.7 < outside < 0.9


def test_samplers_return_reachable_poses(rig):
    inside = sample_reachable(rig, 300, seed=1)
    edge = sample_boundary(rig, 300, seed=2)
    assert check_poses(rig, inside, 0.0).all_ok
    assert check_poses(rig, edge, 0.0).all_ok
    # Boundary poses: 1 % further along the ray leaves the workspace (bisection to 2^-30).
    assert not check_poses(rig, edge[np.abs(edge).sum(axis=1) > 0] * 1.01, 0.0).ok.any()


def test_the_fast_accept_path_agrees_with_check_pose(rig):
    """pose_accepted (a streamed setpoint's check) against check_pose on poses inside, at and
    beyond every limit: the same verdict and the same leg lengths. Poses within 1e-9 of a
    boundary may round either way between the batched and the single-pose solver: none is
    drawn there (the draws are continuous; the boundary rays stop 1 % short or long)."""
    from stewartd.rig.workspace import pose_accepted

    rng = np.random.default_rng(11)
    limits = rig.pose_limits.as_array()
    poses = [rng.uniform(-s, s, 6) * limits for s in (0.3, 0.6, 1.3) for _ in range(100)]
    edge = sample_boundary(rig, 40, seed=2, lattice=False)
    poses += [0.99 * q for q in edge] + [1.01 * q for q in edge]
    poses += [np.array([0, 0, 0, 0, 0, math.nan]), np.zeros(6)]
    verdicts = {True: 0, False: 0}
    for q in poses:
        q = np.asarray(q, dtype=float)
        fast = pose_accepted(rig, q)
        if not np.isfinite(q).all():
            assert fast is None
            continue
        slow = check_pose(rig, q)
        assert (fast is not None) == slow.ok, (q, slow.violations)
        verdicts[slow.ok] += 1
        if fast is not None:
            np.testing.assert_allclose(fast, slow.leg_lengths_m, atol=1e-12)
    assert verdicts[True] > 20 and verdicts[False] > 20  # both sides were exercised
