"""Assumption 3 bounds of the linkspace inertia M1."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.rig.bounds import m1_bounds
from stewartd.rig.dynamics import BodyParameters, linkspace
from stewartd.rig.workspace import check_poses


@pytest.fixture(scope="module")
def bed_bounds(motion_bed):
    return m1_bounds(motion_bed)


def test_bounds_bracket_the_nominal_neutral_inertia(bed_bounds):
    lo, hi = bed_bounds.nominal_neutral
    assert 0 < bed_bounds.sigma_lo < lo <= hi < bed_bounds.sigma_hi


def test_witnesses_are_reachable_and_attain_the_bounds(motion_bed, bed_bounds):
    for pose, body, value, pick in ((bed_bounds.pose_lo, bed_bounds.body_lo, bed_bounds.sigma_lo, 0),
                                    (bed_bounds.pose_hi, bed_bounds.body_hi, bed_bounds.sigma_hi, -1)):
        assert check_poses(motion_bed, pose[None], margin_m=0.0).ok[0]
        ev = np.linalg.eigvalsh(linkspace(motion_bed, pose, np.zeros(6), body).M1)
        assert ev[pick] == pytest.approx(value, rel=1e-9)
    unc = motion_bed.uncertainty
    assert bed_bounds.body_lo.mass_kg == pytest.approx(2000 * unc.mass_scale[0])
    assert bed_bounds.body_hi.mass_kg == pytest.approx(2000 * unc.mass_scale[1])


@settings(max_examples=300, deadline=None, derandomize=True)
@given(f=st.lists(st.floats(-1, 1), min_size=6, max_size=6),
       u=st.lists(st.floats(0, 1), min_size=5, max_size=5))
def test_random_reachable_states_lie_within_the_bounds(motion_bed, bed_bounds, f, u):
    q = np.asarray(f) * motion_bed.pose_limits.as_array()
    if not check_poses(motion_bed, q[None], 0.0).ok[0]:
        q = q * 0.4
        if not check_poses(motion_bed, q[None], 0.0).ok[0]:
            return
    unc = motion_bed.uncertainty
    lerp = lambda r, t: r[0] + (r[1] - r[0]) * t  # noqa: E731
    body = BodyParameters.nominal(motion_bed).scaled(
        lerp(unc.mass_scale, u[0]), lerp(unc.inertia_scale, u[1]),
        (lerp(unc.com_offset_x_m, u[2]), lerp(unc.com_offset_y_m, u[3]), lerp(unc.com_offset_z_m, u[4])))
    ev = np.linalg.eigvalsh(linkspace(motion_bed, q, np.zeros(6), body).M1)
    assert bed_bounds.sigma_lo <= ev[0] and ev[-1] <= bed_bounds.sigma_hi


def test_bounds_are_reproducible_for_a_seed(prototype):
    a = m1_bounds(prototype, samples=500, seed=3, sharpen=False)
    b = m1_bounds(prototype, samples=500, seed=3, sharpen=False)
    assert (a.sigma_lo, a.sigma_hi) == (b.sigma_lo, b.sigma_hi)
    sharp = m1_bounds(prototype, samples=500, seed=3)
    # Sharpening only ever widens the bracket (each start is a candidate itself).
    assert sharp.sigma_lo <= a.sigma_lo and sharp.sigma_hi >= a.sigma_hi
