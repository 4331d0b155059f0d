"""Controllers (stewartd.control.controllers) against the control laws worked by hand
(docs/paper-notes.md sections 6-8): PD, the boundary-layer switching term, robust law 1
(quadratic Lyapunov) and robust law 2 (geometric), the force-to-volts mapping with clipping and
the counters, and the registry.

The robust laws use a cheap design at the neutral pose only (one pose, few velocity samples):
the tests check the law given a design, not the quality of the bounds (test_design.py does).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from stewartd.control.controllers import CONTROLLERS, controller_class, make_controller
from stewartd.control.controllers.base import Controller, boundary_layer
from stewartd.control.controllers.pd import PDController
from stewartd.control.controllers.robust_geometric import RobustGeometricController
from stewartd.control.controllers.robust_lyapunov import RobustLyapunovController
from stewartd.control.design import compute_design

# Hand-computed forces are the same products and sums in a different order: a few ulps.
RTOL = 1e-12


def vec6(lo: float, hi: float):
    return arrays(np.float64, 6, elements=st.floats(lo, hi, allow_nan=False, allow_infinity=False))


@pytest.fixture(scope="module")
def design(motion_bed):
    """Cheap design: neutral pose only (lambda_E < 1 there, so law 1 can be built)."""
    return compute_design(motion_bed, poses=np.zeros((1, 6)), v_max=0.1, a_max=0.5, samples=5,
                          velocity_samples=20)


def hand_boundary_layer(mu, eps, rho):
    """docs/paper-notes.md sections 6-7: -(mu/|mu|) rho outside the layer |mu| <= eps,
    -(mu/eps) rho in."""
    n = math.sqrt(sum(float(m) ** 2 for m in mu))
    if n > eps:
        return -np.asarray(mu) / n * rho
    return -np.asarray(mu) / eps * rho


def clip_volts(rig, u):
    lo, hi = rig.io.da_range_v
    return np.clip(u / rig.force_scale_n_per_v, lo, hi)


# ---------------------------------------------------------------------------------------------
# Force to volts, clipping, counters (base class, through PD)


def test_force_scale_is_supply_times_piston_area_over_full_scale(rig):
    ctl = PDController(rig)
    hand = rig.hydraulics.supply_pa * rig.hydraulics.piston_area_m2 / 10.0  # DA full scale 10 V
    assert rig.io.da_range_v == (-10.0, 10.0)
    assert ctl.force_scale_n_per_v == pytest.approx(hand, rel=1e-15)  # one product, one quotient
    assert ctl.dt_s == 1.0 / rig.loop.rate_hz


@settings(max_examples=150, deadline=None, derandomize=True)
@given(e=vec6(-0.05, 0.05), ed=vec6(-0.5, 0.5), y_d=vec6(1.2, 1.8), yd_d=vec6(-0.15, 0.15),
       ydd_d=vec6(-3.0, 3.0))
def test_pd_output_is_minus_kp_e_minus_kv_edot_over_force_scale(rig, e, ed, y_d, yd_d, ydd_d):
    ctl = PDController(rig)
    y, y_dot = y_d + e, yd_d + ed
    volts = ctl.update(y, y_dot, y_d, yd_d, ydd_d).copy()
    e_, ed_ = y - y_d, y_dot - yd_d
    u = -(rig.controller.kp_n_m * e_ + rig.controller.kv_n_s_m * ed_)
    np.testing.assert_allclose(ctl.force_n, u, rtol=RTOL, atol=1e-9)  # N, ulps of ~1e5 N
    unclipped = u / rig.force_scale_n_per_v
    lo, hi = rig.io.da_range_v
    np.testing.assert_allclose(volts, np.clip(unclipped, lo, hi), rtol=RTOL, atol=1e-12)
    assert lo <= volts.min() and volts.max() <= hi
    # both sides of the rails occur in this range (Kp 0.05 m = 75 kN = 15 V): count is exact
    saturated = bool(np.abs(unclipped).max() > hi)
    assert ctl.saturated_cycles == int(saturated)
    assert ctl.cycles == 1 and ctl.nonfinite_cycles == 0
    assert ctl.saturated_fraction == float(saturated)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(errors=st.lists(st.floats(-0.06, 0.06), min_size=1, max_size=25))
def test_saturated_cycles_counts_only_saturated_cycles(motion_bed, errors):
    """Leg 1 error per cycle; on the motion bed the rail is at |e| = 10 V * scale / Kp = 32 mm,
    so both saturated and unsaturated cycles occur."""
    rig = motion_bed
    ctl = PDController(rig)
    y_d = np.full(6, 1.5)
    zero = np.zeros(6)
    expected = 0
    for e1 in errors:
        y = y_d.copy()
        y[0] += e1
        v_hand = -rig.controller.kp_n_m * (y[0] - y_d[0]) / rig.force_scale_n_per_v
        expected += abs(v_hand) > rig.io.da_range_v[1]
        volts = ctl.update(y, zero, y_d, zero, zero)
        assert volts[0] == pytest.approx(float(np.clip(v_hand, -10.0, 10.0)), rel=RTOL, abs=1e-12)
    assert ctl.cycles == len(errors)
    assert ctl.saturated_cycles == expected
    assert ctl.saturated_fraction == pytest.approx(expected / len(errors), rel=1e-15)


def test_saturation_on_both_rails_and_not_below(motion_bed):
    ctl = PDController(motion_bed)
    y_d, zero = np.full(6, 1.5), np.zeros(6)
    ctl.update(y_d + 0.001, zero, y_d, zero, zero)  # 1 mm: 1.5 kN, 0.31 V
    assert ctl.saturated_cycles == 0
    out = ctl.update(y_d + 0.1, zero, y_d, zero, zero).copy()  # extends too far: -30.9 V
    np.testing.assert_array_equal(out, np.full(6, -10.0))
    assert ctl.saturated_cycles == 1
    out = ctl.update(y_d - 0.1, zero, y_d, zero, zero).copy()
    np.testing.assert_array_equal(out, np.full(6, 10.0))
    assert ctl.saturated_cycles == 2
    np.testing.assert_allclose(ctl.force_n, np.full(6, 0.1 * motion_bed.controller.kp_n_m),
                               rtol=1e-12)  # the unclipped force is kept: y_d - 0.1 rounds (ulps)
    assert ctl.cycles == 3


# inf - inf and 0 * inf in the laws warn on the way to the NaN the base class then refuses
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@pytest.mark.parametrize("name", sorted(CONTROLLERS))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["y", "y_dot", "y_d", "y_dot_d"])
def test_nonfinite_input_gives_zero_volts_and_is_counted(motion_bed, design, name, bad, where):
    ctl = make_controller(name, motion_bed, design)
    args = {"y": np.full(6, 1.51), "y_dot": np.full(6, 0.01), "y_d": np.full(6, 1.5),
            "y_dot_d": np.zeros(6), "y_ddot_d": np.zeros(6)}
    good = ctl.update(**args).copy()
    assert np.abs(good).max() > 0.1  # 10 mm of error: a real command to null
    args[where] = args[where].copy()
    args[where][2] = bad
    out = ctl.update(**args)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out, np.zeros(6))
    np.testing.assert_array_equal(ctl.force_n, np.zeros(6))
    assert ctl.nonfinite_cycles == 1 and ctl.cycles == 2 and ctl.saturated_cycles == 0
    args[where][2] = 1.51 if where == "y" else (0.01 if where == "y_dot" else
                                                 (1.5 if where == "y_d" else 0.0))
    again = ctl.update(**args)  # the next finite cycle is normal again
    np.testing.assert_allclose(again, good, rtol=RTOL, atol=1e-12)
    assert ctl.nonfinite_cycles == 1


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_zero_error_and_zero_desired_motion_gives_zero_force(motion_bed, design, name):
    """PD trivially; the robust terms vanish too (mu = 0 inside the layer)."""
    ctl = make_controller(name, motion_bed, design)
    y = np.full(6, motion_bed.legs.neutral_length_m)
    zero = np.zeros(6)
    out = ctl.update(y, zero, y, zero, zero)
    np.testing.assert_array_equal(ctl.force_n, zero)
    np.testing.assert_array_equal(out, zero)
    assert ctl.saturated_cycles == 0 and ctl.nonfinite_cycles == 0


# ---------------------------------------------------------------------------------------------
# Boundary layer


@settings(max_examples=200, deadline=None, derandomize=True)
@given(mu=vec6(-1e3, 1e3), eps=st.floats(1e-3, 1e3), rho=st.floats(1e-3, 1e6))
def test_boundary_layer_by_hand(mu, eps, rho):
    p = boundary_layer(mu, eps, rho)
    n = float(np.linalg.norm(mu))
    np.testing.assert_allclose(p, hand_boundary_layer(mu, eps, rho), rtol=RTOL, atol=1e-300)
    if n > eps:
        assert float(np.linalg.norm(p)) == pytest.approx(rho, rel=1e-12)  # unit vector: ulps
        # along -mu: p = -(rho/|mu|) mu, cosine -1
        assert float(p @ mu) == pytest.approx(-rho * n, rel=1e-12)
    else:
        np.testing.assert_allclose(p, -(rho / eps) * mu, rtol=RTOL, atol=1e-300)
        assert float(np.linalg.norm(p)) <= rho * (1 + 1e-12)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(direction=vec6(-1.0, 1.0).filter(lambda d: np.linalg.norm(d) > 1e-3),
       eps=st.floats(1e-3, 1e3), rho=st.floats(1e-3, 1e6))
def test_boundary_layer_is_continuous_at_the_layer_edge(direction, eps, rho):
    unit = direction / np.linalg.norm(direction)
    inside = boundary_layer(unit * eps * (1 - 1e-9), eps, rho)
    outside = boundary_layer(unit * eps * (1 + 1e-9), eps, rho)
    # both tend to -unit rho: the jump across the edge is of the order of the 1e-9 step
    np.testing.assert_allclose(inside, -unit * rho, rtol=0, atol=2e-9 * rho)
    np.testing.assert_allclose(outside, -unit * rho, rtol=0, atol=2e-9 * rho)


def test_boundary_layer_outside_has_magnitude_rho_inside_is_linear():
    mu = np.array([3.0, 4.0, 0.0, 0.0, 0.0, 0.0])  # |mu| = 5
    np.testing.assert_allclose(boundary_layer(mu, 1.0, 10.0),
                               [-6.0, -8.0, 0, 0, 0, 0], rtol=1e-15)  # exact fractions
    np.testing.assert_allclose(boundary_layer(mu, 50.0, 10.0),
                               [-0.6, -0.8, 0, 0, 0, 0], rtol=1e-15)
    np.testing.assert_array_equal(boundary_layer(np.zeros(6), 1.0, 10.0), np.zeros(6))


# ---------------------------------------------------------------------------------------------
# Robust law 2 (geometric) by hand


def geometric_by_hand(rig, design, e, ed):
    c = rig.controller
    rho1 = design.rho1(float(np.linalg.norm(e)), float(np.linalg.norm(ed)))
    mu1 = (ed + c.s1_per_s * e) * rho1
    p1 = hand_boundary_layer(mu1, c.eps1, rho1)
    return -c.kp_n_m * e - c.kv_n_s_m * ed + p1, mu1, rho1


@settings(max_examples=150, deadline=None, derandomize=True)
@given(e=vec6(-0.05, 0.05), ed=vec6(-12.0, 12.0), y_d=vec6(1.2, 1.8), yd_d=vec6(-0.1, 0.1),
       ydd_d=vec6(-0.5, 0.5))
def test_robust_geometric_by_hand(motion_bed, design, e, ed, y_d, yd_d, ydd_d):
    ctl = RobustGeometricController(motion_bed, design)
    y, y_dot = y_d + e, yd_d + ed
    volts = ctl.update(y, y_dot, y_d, yd_d, ydd_d).copy()
    u, _, _ = geometric_by_hand(motion_bed, design, y - y_d, y_dot - yd_d)
    # |u| up to ~1e6 N from terms of similar size: 1e-9 relative to the largest term
    np.testing.assert_allclose(ctl.force_n, u, rtol=1e-10, atol=1e-9 * np.abs(u).max())
    np.testing.assert_allclose(volts, clip_volts(motion_bed, u), rtol=1e-10, atol=1e-9)


E0 = np.array([0.01, -0.02, 0.005, 0.0, 0.01, -0.01])  # m: a direction of the position error
ED0 = np.array([0.1, 0.05, -0.05, 0.02, -0.1, 0.03])  # m/s


def error_in_branch(mu_norm, eps, outside):
    """(e, e_dot) along (E0, ED0), scaled by powers of 2 until |mu| is clearly outside the
    boundary layer (> 2 eps) or clearly inside (< eps / 2): whatever the configured eps."""
    y_d = np.full(6, 1.5)
    for k in range(80):
        scale = 2.0 ** (k if outside else -k)
        e = (y_d + scale * E0) - y_d  # as the controller will form it
        ed = scale * ED0
        n = mu_norm(e, ed)
        if (n > 2 * eps) if outside else (n < eps / 2):
            return e, ed
    raise AssertionError("no error of this direction reaches the branch")


@pytest.mark.parametrize("outside", [False, True])
def test_robust_geometric_both_branches(motion_bed, design, outside):
    c = motion_bed.controller
    e, ed = error_in_branch(lambda e, ed: np.linalg.norm(geometric_by_hand(motion_bed, design,
                                                                          e, ed)[1]),
                            c.eps1, outside)
    ctl = RobustGeometricController(motion_bed, design)
    y_d, zero = np.full(6, 1.5), np.zeros(6)
    ctl.update(y_d + e, ed, y_d, zero, zero)
    u, mu1, rho1 = geometric_by_hand(motion_bed, design, e, ed)
    p1 = ctl.force_n - (-c.kp_n_m * e - c.kv_n_s_m * ed)
    # p1 recovered as a difference of forces: 1e-9 relative to the largest term
    tol = 1e-9 * max(np.abs(ctl.force_n).max(), c.kv_n_s_m * np.abs(ed).max(), rho1)
    if outside:
        assert float(np.linalg.norm(p1)) == pytest.approx(rho1, abs=tol)
        assert float(p1 @ mu1) < 0  # against mu1
    else:
        np.testing.assert_allclose(p1, -(mu1 / c.eps1) * rho1, atol=tol)
        assert float(np.linalg.norm(p1)) < rho1 / 2
    np.testing.assert_allclose(ctl.force_n, u, rtol=1e-10, atol=tol)


# ---------------------------------------------------------------------------------------------
# Robust law 1 (quadratic Lyapunov) by hand


def lyapunov_by_hand(rig, design, e, ed):
    c = rig.controller
    z = np.concatenate([e, ed])
    B_bar = np.vstack([np.zeros((6, 6)), np.linalg.inv(design.M1_bar)])
    rho_bar = design.rho_bar(float(np.linalg.norm(ed)))
    mu = (B_bar.T @ design.P @ z) * rho_bar
    p = hand_boundary_layer(mu, c.eps, rho_bar)
    Kz = c.kp_n_m * e + c.kv_n_s_m * ed
    return -Kz + p, mu, rho_bar


@settings(max_examples=150, deadline=None, derandomize=True)
@given(e=vec6(-0.5, 0.5), ed=vec6(-2.0, 2.0), y_d=vec6(1.2, 1.8), yd_d=vec6(-0.1, 0.1),
       ydd_d=vec6(-0.5, 0.5))
def test_robust_lyapunov_by_hand(motion_bed, design, e, ed, y_d, yd_d, ydd_d):
    ctl = RobustLyapunovController(motion_bed, design)
    y, y_dot = y_d + e, yd_d + ed
    volts = ctl.update(y, y_dot, y_d, yd_d, ydd_d).copy()
    u, _, _ = lyapunov_by_hand(motion_bed, design, y - y_d, y_dot - yd_d)
    # B_bar^T P is formed here from P and inv(M1_bar), in the design as P @ B_bar: ~1e-12
    # relative on p; u sums terms of up to 1e6 N
    np.testing.assert_allclose(ctl.force_n, u, rtol=1e-9, atol=1e-9 * np.abs(u).max())
    np.testing.assert_allclose(volts, clip_volts(motion_bed, u), rtol=1e-9, atol=1e-9)


def test_robust_lyapunov_uses_the_design_P_B_bar(motion_bed, design):
    B_bar = np.vstack([np.zeros((6, 6)), np.linalg.inv(design.M1_bar)])
    # (12, 6) products of entries ~1e-1 and ~1e-3: absolute rounding ~1e-17
    np.testing.assert_allclose(design.PB, design.P @ B_bar, rtol=1e-9,
                               atol=1e-12 * np.abs(design.PB).max())
    c = motion_bed.controller
    np.testing.assert_array_equal(design.K, np.hstack([c.kp_n_m * np.eye(6),
                                                       c.kv_n_s_m * np.eye(6)]))


@pytest.mark.parametrize("outside", [False, True])
def test_robust_lyapunov_both_branches(motion_bed, design, outside):
    c = motion_bed.controller
    e, ed = error_in_branch(lambda e, ed: np.linalg.norm(lyapunov_by_hand(motion_bed, design,
                                                                         e, ed)[1]),
                            c.eps, outside)
    ctl = RobustLyapunovController(motion_bed, design)
    y_d, zero = np.full(6, 1.5), np.zeros(6)
    ctl.update(y_d + e, ed, y_d, zero, zero)
    u, mu, rho_bar = lyapunov_by_hand(motion_bed, design, e, ed)
    p = ctl.force_n + (c.kp_n_m * e + c.kv_n_s_m * ed)
    tol = 1e-9 * max(c.kp_n_m * np.abs(e).max(), c.kv_n_s_m * np.abs(ed).max(), rho_bar)
    if outside:
        assert float(np.linalg.norm(p)) == pytest.approx(rho_bar, abs=tol)
        assert float(p @ mu) < 0  # against mu
    else:
        np.testing.assert_allclose(p, -(mu / c.eps) * rho_bar, atol=tol)
        assert float(np.linalg.norm(p)) < rho_bar / 2
    np.testing.assert_allclose(ctl.force_n, u, rtol=1e-9, atol=tol)


# ---------------------------------------------------------------------------------------------
# Building: designs, assumption 2, registry


@pytest.mark.parametrize("name", ["robust-lyapunov", "robust-geometric"])
def test_robust_laws_refuse_to_build_without_a_design(motion_bed, name):
    with pytest.raises(ValueError, match="needs a design"):
        make_controller(name, motion_bed)
    with pytest.raises(ValueError, match="needs a design"):
        controller_class(name)(motion_bed, None)


@pytest.mark.parametrize("lam", [1.0, 1.2])
def test_robust_lyapunov_refuses_a_design_without_assumption_2(motion_bed, design, lam):
    bad = dataclasses.replace(design, lambda_E=lam)
    assert not bad.assumption2
    with pytest.raises(ValueError, match=r"Assumption 2.*lambda_E = " + f"{lam:.3f}"):
        RobustLyapunovController(motion_bed, bad)
    # law 2 does not need Assumption 2: it builds on the same design
    assert isinstance(make_controller("robust-geometric", motion_bed, bad),
                      RobustGeometricController)


def test_make_controller_unknown_name_lists_the_known_ones(motion_bed):
    with pytest.raises(ValueError) as info:
        make_controller("pid", motion_bed)
    msg = str(info.value)
    assert "'pid'" in msg
    for name in ("pd", "robust-lyapunov", "robust-geometric"):
        assert name in msg
    with pytest.raises(ValueError, match="unknown controller"):
        controller_class("")


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_registry_names_match_classes(motion_bed, design, name):
    ctl = make_controller(name, motion_bed, design)
    assert isinstance(ctl, Controller)
    assert ctl.name == name
    assert type(ctl) is controller_class(name)
    assert ctl.needs_design is (name != "pd")
    assert set(CONTROLLERS) == {"pd", "robust-lyapunov", "robust-geometric", "hydraulic-aware"}
