"""Controller design (stewartd.control.design) against docs/paper-notes.md sections 5-7, worked
by hand.

Most designs here are over the neutral pose only (``poses=np.zeros((1, 6))``): there the
linkspace inertia has closed forms for simple uncertainty sets. One design samples the whole
reachable workspace of the motion bed, to record that Assumption 2 fails there.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.control.design import compute_design, nominal_M1
from stewartd.rig.dynamics import linkspace, nominal_body
from stewartd.rig.loader import load_rig

CONFIG = Path(__file__).resolve().parents[3] / "config"
COM_FIXED = [f"uncertainty.com_offset_{a}_m=[0.0, 0.0]" for a in "xyz"]
SINGLE_POINT = ["uncertainty.mass_scale=[1.0, 1.0]", "uncertainty.inertia_scale=[1.0, 1.0]",
                *COM_FIXED]
NEUTRAL = np.zeros((1, 6))


def rig_with(rig, overrides):
    return load_rig(CONFIG / f"{rig.rig.name}.toml", overrides=overrides)


def neutral_design(rig, **kw):
    """The cheap design: neutral pose, few velocity samples."""
    return compute_design(rig, poses=NEUTRAL, v_max=kw.pop("v_max", 0.1),
                          a_max=kw.pop("a_max", 0.5), samples=5, velocity_samples=20, **kw)


def M1_at_neutral(rig, body=None):
    """M1 from the single-state linkspace terms (not the batched path the design uses)."""
    return linkspace(rig, np.zeros(6), np.zeros(6), body).M1


def hand_neutral_geometry(rig):
    """Neutral height z0 and leg length L from the parametric joints, by hand (leg 1: base joint
    at cb0 - tb, platform joint at cp2 + tp, docs/rigs.md)."""
    g = rig.geometry
    tb = math.asin(g.base_pair_spacing_m / 2 / g.base_radius_m)
    tp = math.asin(g.platform_pair_spacing_m / 2 / g.platform_radius_m)
    ab = math.radians(g.base_pair_centres_deg[0]) - tb
    ap = math.radians(g.platform_pair_centres_deg[2]) + tp
    dx = g.platform_radius_m * math.cos(ap) - g.base_radius_m * math.cos(ab)
    dy = g.platform_radius_m * math.sin(ap) - g.base_radius_m * math.sin(ab)
    L = rig.legs.neutral_length_m
    return math.sqrt(L * L - dx * dx - dy * dy), L


@pytest.fixture(scope="module")
def single(motion_bed):
    return rig_with(motion_bed, SINGLE_POINT)


@pytest.fixture(scope="module")
def single_design(single):
    return neutral_design(single)


@pytest.fixture(scope="module")
def mass_inertia_rig(motion_bed):
    """Mass and inertia scales as configured (x0.75..x1.5), centre of mass fixed at 0."""
    return rig_with(motion_bed, COM_FIXED)


@pytest.fixture(scope="module")
def design(motion_bed):
    return neutral_design(motion_bed)


@pytest.fixture(scope="module")
def workspace_design(motion_bed):
    """Over the whole reachable workspace (sampled: 300 interior + 150 boundary poses)."""
    return compute_design(motion_bed, samples=300, velocity_samples=50)


# ---------------------------------------------------------------------------------------------
# The nominal model


def test_nominal_M1_is_M1_at_neutral_with_the_nominal_payload(rig):
    M1 = M1_at_neutral(rig)
    # two code paths (batched and single) for the same products: 1e-12 relative
    np.testing.assert_allclose(nominal_M1(rig), M1, rtol=1e-12, atol=1e-12 * np.abs(M1).max())
    d = neutral_design(rig)
    np.testing.assert_allclose(d.M1_bar, M1, rtol=1e-12, atol=1e-12 * np.abs(M1).max())
    np.testing.assert_allclose(d.M1_bar @ d.M1_bar_inv, np.eye(6), atol=1e-9)  # cond ~ 10


def test_overrides_give_the_single_point_set(single):
    u = single.uncertainty
    assert u.mass_scale == (1.0, 1.0) and u.inertia_scale == (1.0, 1.0)
    assert u.com_offset_x_m == u.com_offset_y_m == u.com_offset_z_m == (0.0, 0.0)


# ---------------------------------------------------------------------------------------------
# lambda_E (Assumption 2)


def test_single_point_set_at_neutral_has_lambda_E_zero(rig):
    """E = M1_bar M1^-1 - I, and M1 = M1_bar at neutral when Sigma is the nominal point."""
    d = neutral_design(rig_with(rig, SINGLE_POINT))
    assert d.lambda_E == pytest.approx(0.0, abs=1e-9)  # rounding of M1_bar inv(M1_bar)
    assert d.assumption2


def test_paired_scale_corners_give_lambda_E_one_third(mass_inertia_rig):
    """Mass and inertia scaled together by s scale M1 by s: E = (1/s - 1) I, |E| = |1/s - 1|,
    which is 1/3 at both s = 0.75 and s = 1.5."""
    rig = mass_inertia_rig
    M1_bar = M1_at_neutral(rig)
    for s in rig.uncertainty.mass_scale:
        M1 = M1_at_neutral(rig, nominal_body(rig).scaled(s, s))
        E = M1_bar @ np.linalg.inv(M1) - np.eye(6)
        np.testing.assert_allclose(E, (1 / s - 1) * np.eye(6), atol=1e-9)  # inversion rounding
        assert np.linalg.norm(E, 2) == pytest.approx(1 / 3, abs=1e-9)
    d = neutral_design(rig)
    # the paired corners are points of Sigma under any reading of the box: a lower bound
    assert d.lambda_E >= 1 / 3 - 1e-6


def test_lambda_E_is_the_max_over_all_corners_of_the_mass_inertia_box(mass_inertia_rig):
    rig = mass_inertia_rig
    u = rig.uncertainty
    M1_bar = M1_at_neutral(rig)
    corners = []
    for sm, si in itertools.product(u.mass_scale, u.inertia_scale):
        M1 = M1_at_neutral(rig, nominal_body(rig).scaled(sm, si))
        corners.append(float(np.linalg.norm(M1_bar @ np.linalg.inv(M1) - np.eye(6), 2)))
    # sanity of the hand values: the paired corners are 1/3, the mixed ones more (J^-T D J^T
    # with D = diag(-1/3 I, +1/3 I) is not normal)
    assert corners[0] == pytest.approx(1 / 3, abs=1e-9)
    assert corners[3] == pytest.approx(1 / 3, abs=1e-9)
    assert max(corners) > 1 / 3 + 0.05
    d = neutral_design(rig)
    assert d.lambda_E == pytest.approx(max(corners), rel=1e-9)  # the same norms, other path


def test_lambda_E_with_one_scale_fixed_is_the_max_over_its_two_ends(mass_inertia_rig):
    """With the inertia known (scale [1, 1]) the box has two corners, both sampled."""
    rig = rig_with(mass_inertia_rig, [*COM_FIXED, "uncertainty.inertia_scale=[1.0, 1.0]"])
    M1_bar = M1_at_neutral(rig)
    hand = max(float(np.linalg.norm(M1_bar @ np.linalg.inv(
        M1_at_neutral(rig, nominal_body(rig).scaled(sm, 1.0))) - np.eye(6), 2))
        for sm in rig.uncertainty.mass_scale)
    assert hand > 1 / 3  # mass alone: not a multiple of the identity
    assert neutral_design(rig).lambda_E == pytest.approx(hand, rel=1e-9)  # same norms


def test_assumption_2_fails_over_the_reachable_workspace_of_the_motion_bed(workspace_design):
    """The honest finding: over the reachable workspace (and Sigma) lambda_E > 1 on the motion
    bed, so law 1's certificate does not apply there. The sampled lambda_E is a maximum over
    points of the region, a lower bound of the true supremum: sampling more cannot undo it."""
    d = workspace_design
    assert d.region == "reachable workspace"
    assert d.poses_sampled == 450
    assert d.lambda_E > 1.0
    assert not d.assumption2
    assert d.rho_bar(0.0) == math.inf
    assert d.summary()["assumption_2"] is False
    assert math.isfinite(d.rho1(0.0, 0.0))  # law 2 needs no Assumption 2
    assert d.assumption3


# ---------------------------------------------------------------------------------------------
# Lyapunov solution and certificates


def test_P_solves_the_lyapunov_equation(rig):
    d = neutral_design(rig)
    c = rig.controller
    M1_bar = M1_at_neutral(rig)
    A = np.zeros((12, 12))
    A[:6, 6:] = np.eye(6)
    B_bar = np.vstack([np.zeros((6, 6)), np.linalg.inv(M1_bar)])
    K = np.hstack([c.kp_n_m * np.eye(6), c.kv_n_s_m * np.eye(6)])
    A_bar = A - B_bar @ K
    assert np.linalg.eigvals(A_bar).real.max() < 0  # Hurwitz: Kp, Kv positive definite
    Q = np.diag([c.q_lyap_position] * 6 + [c.q_lyap_velocity] * 6)
    residual = d.P @ A_bar + A_bar.T @ d.P + Q
    # a backward-stable solve: residual at rounding relative to the size of the products
    scale = np.linalg.norm(d.P, 2) * np.linalg.norm(A_bar, 2)
    assert np.abs(residual).max() <= 1e-9 * scale
    np.testing.assert_array_equal(d.P, d.P.T)
    assert np.linalg.eigvalsh(d.P).min() > 0  # P > 0 for Hurwitz A_bar and Q > 0
    np.testing.assert_allclose(d.PB, d.P @ B_bar, rtol=1e-9, atol=1e-12 * np.abs(d.PB).max())


def test_eta_and_R_z_by_hand(rig):
    for r in (rig, rig_with(rig, SINGLE_POINT)):
        d = neutral_design(r)
        c = r.controller
        K = np.hstack([c.kp_n_m * np.eye(6), c.kv_n_s_m * np.eye(6)])
        eta = 0.5 * min(c.q_lyap_position, c.q_lyap_velocity) - d.lambda_E * float(
            np.linalg.norm(d.PB @ K, 2))
        assert d.eta == pytest.approx(eta, rel=1e-9, abs=1e-15)  # same norm, rounding
        if eta > 0:
            assert d.R_z == pytest.approx(math.sqrt(c.eps / 4 / eta), rel=1e-9)
        else:
            assert d.R_z == math.inf
    # the single point set: lambda_E = 0, so eta is half the smallest weight of Q
    d = neutral_design(rig_with(rig, SINGLE_POINT))
    c = rig.controller
    assert d.eta == pytest.approx(0.5 * min(c.q_lyap_position, c.q_lyap_velocity), rel=1e-6)


@pytest.mark.parametrize("overrides", [[], ["controller.s1_per_s=0.01"]])
def test_eta1_and_R_z1_by_hand(rig, overrides):
    """eta1 = min(S1 Kp1, Kv1): Kv1 on the shipped gains, S1 Kp1 with a small S1."""
    r = rig_with(rig, overrides)
    d = neutral_design(r)
    c = r.controller
    eta1 = min(c.s1_per_s * c.kp_n_m, c.kv_n_s_m)
    assert d.eta1 == eta1
    if overrides:
        assert eta1 == c.s1_per_s * c.kp_n_m < c.kv_n_s_m
    assert d.R_z1 == pytest.approx(math.sqrt(c.eps1 / 4 / eta1), rel=1e-15)  # one sqrt
    assert (d.s1, d.eps, d.eps1) == (c.s1_per_s, c.eps, c.eps1)


# ---------------------------------------------------------------------------------------------
# Bounds rho, rho_bar, rho1 and their ingredients


def test_g1_max_and_g_max_at_neutral_for_the_nominal_payload_by_hand(motion_bed, single,
                                                                     single_design):
    """G = [0, 0, m g, 0, 0, 0]; at neutral every leg carries m g L / (6 z0) by symmetry, so
    |J^-T G| = sqrt(6) m g L / (6 z0) ~ sqrt(6) * 3985 N on the motion bed; and
    M1^-1 G1 = J M^-1 G = g J[:, 2], of norm g sqrt(6) z0 / L."""
    d = single_design
    p = single.payload
    mg = p.mass_kg * p.gravity_m_s2
    L1 = linkspace(single, np.zeros(6), np.zeros(6))
    G = np.array([0.0, 0.0, mg, 0.0, 0.0, 0.0])
    G1 = L1.J_inv.T @ G
    np.testing.assert_allclose(G1, L1.G1, rtol=1e-12)  # G1 = J^-T G: two paths
    assert d.g1_max == pytest.approx(float(np.linalg.norm(G1)), rel=1e-9)  # same norm
    z0, L = hand_neutral_geometry(single)
    assert z0 == pytest.approx(single.neutral_height_m, rel=1e-12)
    leg_force = mg * L / (6 * z0)
    np.testing.assert_allclose(G1, leg_force, rtol=1e-9)  # equal legs: exact by symmetry
    assert d.g1_max == pytest.approx(math.sqrt(6) * 3985.0, rel=0.01)  # the lead's hand figure
    assert d.g_max == pytest.approx(p.gravity_m_s2 * math.sqrt(6) * z0 / L, rel=1e-9)


def test_sigma_bounds_at_neutral_for_the_single_point_set(single, single_design):
    ev = np.linalg.eigvalsh(M1_at_neutral(single))
    assert single_design.sigma_lo == pytest.approx(ev[0], rel=1e-9)  # eigvalsh rounding
    assert single_design.sigma_hi == pytest.approx(ev[-1], rel=1e-9)
    assert single_design.assumption3


def test_rho_at_zero_error_by_hand(rig):
    d = neutral_design(rig)
    n = float(np.linalg.norm(M1_at_neutral(rig), 2))
    hand = n * (d.a_max + d.g_max + d.kappa * d.v_max**2)
    assert d.rho(0.0) == pytest.approx(hand, rel=1e-12)  # same arithmetic, another M1 path
    assert d.summary()["rho_at_zero_error_n"] == d.rho(0.0)
    assert d.kappa > 0 and d.g_max > 0


# Leg-velocity errors below the design's leg-speed cap: |e_dot| + v_max (0.1 here) under
# v_phys, the valves' free extension speed on all six legs (sqrt(6) x 0.176 = 0.43 m/s).
REACHABLE_E_DOT = st.floats(0.0, 0.3)


def hand_free_extension_speed(rig):
    """One leg extending unloaded, valve fully open: A v = k sqrt(p_s - p_A) in, a v = k sqrt(p_B)
    out, p_A A = p_B a; so v = k sqrt(A p_s / (A^3 + a^3)), with k the flow coefficient of one
    land (rated flow at half the rated drop)."""
    h = rig.hydraulics
    k = h.valve_rated_flow_m3_s / math.sqrt(h.valve_rated_drop_pa / 2)
    A, a = h.piston_area_m2, h.annulus_area_m2
    return k * math.sqrt(A * h.supply_pa / (A**3 + a**3))


def test_leg_speed_cap_is_the_free_extension_speed_of_six_legs(rig, design):
    v_free = hand_free_extension_speed(rig)
    assert v_free == pytest.approx(0.176, rel=5e-3)  # the config's "a valve fully open" note
    d = design if rig.rig.name == "motion-bed" else neutral_design(rig)
    assert d.v_phys == pytest.approx(math.sqrt(6) * v_free, rel=1e-12)  # same formula, reordered
    assert d.v_phys > d.v_max + 0.3  # the range REACHABLE_E_DOT is below the cap


@settings(max_examples=40, deadline=None, derandomize=True)
@given(extra=st.floats(0.0, 50.0), e=st.floats(0.0, 0.5))
def test_rho_and_rho1_stop_growing_at_the_leg_speed_cap(design, extra, e):
    d = design
    at_cap = d.v_phys - d.v_max  # |e_dot| where |e_dot| + v_max reaches v_phys
    n = float(np.linalg.norm(d.M1_bar, 2))
    hand = n * (d.a_max + d.g_max + d.kappa * d.v_phys**2)
    assert d.rho(at_cap + extra) == pytest.approx(hand, rel=1e-12)  # ulps
    # rho1: |e_dot| itself is capped at v_phys + v_max (|e_dot| <= |y_dot| + |y_dot_d|)
    cap1 = d.v_phys + d.v_max
    hand1 = (d.sigma_hi * (d.a_max + d.s1 * cap1) + d.kappa1 * d.v_phys * (d.v_max + d.s1 * e)
             + d.g1_max)
    assert d.rho1(e, cap1 + extra) == pytest.approx(hand1, rel=1e-12)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(a=REACHABLE_E_DOT, b=REACHABLE_E_DOT)
def test_rho_grows_with_e_dot_and_rho_bar_is_rho_over_one_minus_lambda_E(design, a, b):
    lo, hi = sorted((a, b))
    assert design.rho(hi) >= design.rho(lo)
    if hi - lo > 1e-6:  # below that the quadratic's growth can round away
        assert design.rho(hi) > design.rho(lo)
    assert design.assumption2
    for x in (lo, hi):
        # one division: ulps
        assert design.rho_bar(x) == pytest.approx(design.rho(x) / (1 - design.lambda_E),
                                                  rel=1e-14)
        assert design.rho_bar(x) > design.rho(x)
        n = float(np.linalg.norm(design.M1_bar, 2))
        assert design.rho(x) == pytest.approx(
            n * (design.a_max + design.g_max + design.kappa * (x + design.v_max) ** 2), rel=1e-12)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(e=st.floats(0.0, 0.5), ed=REACHABLE_E_DOT)
def test_rho1_by_hand(design, e, ed):
    d = design
    hand = (d.sigma_hi * (d.a_max + d.s1 * ed) + d.kappa1 * (ed + d.v_max) * (d.v_max + d.s1 * e)
            + d.g1_max)
    assert d.rho1(e, ed) == pytest.approx(hand, rel=1e-12)  # the docstring's eq. 46-47 bound


@settings(max_examples=60, deadline=None, derandomize=True)
@given(e=st.floats(0.0, 0.5), ed=st.floats(0.0, 5.0), de=st.floats(0.0, 0.5),
       ded=st.floats(0.0, 5.0))
def test_rho_and_rho1_never_decrease(design, e, ed, de, ded):
    d = design
    assert d.rho1(e + de, ed + ded) >= d.rho1(e, ed)
    assert d.rho1(e + de, ed) >= d.rho1(e, ed)
    assert d.rho(ed + ded) >= d.rho(ed)


def test_rho1_at_zero_error(rig):
    d = neutral_design(rig)
    hand = d.sigma_hi * d.a_max + d.kappa1 * d.v_max**2 + d.g1_max
    assert d.rho1(0.0, 0.0) == pytest.approx(hand, rel=1e-14)  # three terms: ulps
    assert d.summary()["rho1_at_zero_error_n"] == d.rho1(0.0, 0.0)
    assert d.sigma_hi > 0 and d.kappa1 > 0 and d.g1_max > 0


def test_default_speed_and_acceleration_bounds_are_all_six_legs_at_their_limits(rig):
    d = compute_design(rig, poses=NEUTRAL, samples=5, velocity_samples=20)
    assert d.v_max == pytest.approx(math.sqrt(6) * rig.workspace.max_leg_speed_m_s, rel=1e-15)
    assert d.a_max == pytest.approx(math.sqrt(6) * rig.workspace.max_leg_accel_m_s2, rel=1e-15)
    assert d.region == "1 poses of the trajectory" and d.poses_sampled == 1


def test_poses_are_thinned_to_the_sample_count(motion_bed):
    poses = np.zeros((50, 6))
    poses[:, 2] = np.linspace(-0.05, 0.05, 50)
    d = compute_design(motion_bed, poses=poses, v_max=0.1, a_max=0.5, samples=10,
                       velocity_samples=20)
    assert d.poses_sampled == 10
    assert d.region == "10 poses of the trajectory"


def test_bounds_scale_with_v_max_and_a_max(motion_bed):
    slow = neutral_design(motion_bed, v_max=0.1, a_max=0.5)
    fast = neutral_design(motion_bed, v_max=0.2, a_max=1.0)
    # same sampled kappa, g_max (same seed and poses): rho grows by |M1_bar| (da + kappa dv^2)
    assert fast.kappa == slow.kappa and fast.g_max == slow.g_max
    n = float(np.linalg.norm(slow.M1_bar, 2))
    grow = n * (0.5 + slow.kappa * (0.2**2 - 0.1**2))
    assert fast.rho(0.0) - slow.rho(0.0) == pytest.approx(grow, rel=1e-9)  # cancellation
