"""Dynamics against invariants (symmetry, M_dot - 2C skew), Newton-Euler, the Lagrangian by
finite differences, and static equilibrium worked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stewartd.rig import dynamics as dyn
from stewartd.rig import kinematics as kin
from stewartd.rig.dynamics import BodyParameters, nominal_body

H = 1e-6  # central-difference step (m, rad)


def body_in_sigma(rig, u):
    """A point of the uncertainty set from five numbers in [0, 1]."""
    unc = rig.uncertainty
    lerp = lambda r, t: r[0] + (r[1] - r[0]) * t  # noqa: E731
    return BodyParameters.nominal(rig).scaled(
        lerp(unc.mass_scale, u[0]), lerp(unc.inertia_scale, u[1]),
        (lerp(unc.com_offset_x_m, u[2]), lerp(unc.com_offset_y_m, u[3]),
         lerp(unc.com_offset_z_m, u[4])))


unit5 = st.lists(st.floats(0, 1), min_size=5, max_size=5)
unit6 = st.lists(st.floats(-1, 1), min_size=6, max_size=6)


def pose_from(rig, f, scale=0.5):
    return np.asarray(f) * rig.pose_limits.as_array() * scale


def rate_from(f):
    return np.asarray(f) * np.array([0.3, 0.3, 0.3, 0.5, 0.5, 0.5])


def M_dot_fd(rig, q, qd, body):
    return (dyn.mass_matrix(rig, q + H * qd, body) - dyn.mass_matrix(rig, q - H * qd, body)) / (2 * H)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(fp=unit6, fr=unit6, u=unit5)
def test_mass_matrix_symmetric_positive_definite(motion_bed, fp, fr, u):
    body = body_in_sigma(motion_bed, u)
    M = dyn.mass_matrix(motion_bed, pose_from(motion_bed, fp), body)
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0


@settings(max_examples=150, deadline=None, derandomize=True)
@given(fp=unit6, fr=unit6, u=unit5)
def test_workspace_M_dot_minus_2C_is_skew(motion_bed, fp, fr, u):
    body = body_in_sigma(motion_bed, u)
    q, qd = pose_from(motion_bed, fp), rate_from(fr)
    N = M_dot_fd(motion_bed, q, qd, body) - 2 * dyn.coriolis(motion_bed, q, qd, body)
    # Finite-difference error ~1e-6 relative to entries of M (~1e3 kg m^2): 1e-7 relative.
    scale = np.abs(dyn.mass_matrix(motion_bed, q, body)).max()
    np.testing.assert_allclose(N + N.T, 0, atol=1e-7 * scale)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(fp=unit6, fr=unit6)
def test_C_qdot_equals_newton_euler_terms_for_centred_body(prototype, fp, fr):
    # docs/paper-notes.md section 3: C q_dot = [0, Q^T (Ib Q_dot theta_dot + omega x Ib omega)].
    q, qd = pose_from(prototype, fp), rate_from(fr)
    b, g = q[4], q[5]
    bd, gd = qd[4], qd[5]
    Q = np.array([[math.cos(b) * math.cos(g), math.sin(g), 0],
                  [-math.cos(b) * math.sin(g), math.cos(g), 0],
                  [math.sin(b), 0, 1]])
    Qd = np.array([[-math.sin(b) * math.cos(g) * bd - math.cos(b) * math.sin(g) * gd, math.cos(g) * gd, 0],
                   [math.sin(b) * math.sin(g) * bd - math.cos(b) * math.cos(g) * gd, -math.sin(g) * gd, 0],
                   [math.cos(b) * bd, 0, 0]])
    Ib = np.diag(prototype.payload.inertia_kg_m2)
    w = Q @ qd[3:]
    expected = np.concatenate([np.zeros(3), Q.T @ (Ib @ Qd @ qd[3:] + np.cross(w, Ib @ w))])
    np.testing.assert_allclose(dyn.coriolis(prototype, q, qd) @ qd, expected, atol=1e-9)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(fp=unit6, fr=unit6, u=unit5)
def test_C_qdot_equals_lagrangian_terms_with_offset_com(motion_bed, fp, fr, u):
    # Lagrange with T = 1/2 qd^T M(q) qd: C qd = M_dot qd - 1/2 grad_q (qd^T M qd), computed from
    # M alone by finite differences: independent of how C was derived.
    body = body_in_sigma(motion_bed, u)
    q, qd = pose_from(motion_bed, fp), rate_from(fr)
    grad = np.empty(6)
    for k in range(6):
        e = np.zeros(6)
        e[k] = H
        grad[k] = (qd @ dyn.mass_matrix(motion_bed, q + e, body) @ qd
                   - qd @ dyn.mass_matrix(motion_bed, q - e, body) @ qd) / (2 * H)
    expected = M_dot_fd(motion_bed, q, qd, body) @ qd - 0.5 * grad
    # Entries of C qd are up to ~1e3 N; FD of M (entries ~1e4) with h = 1e-6 gives ~1e-6.
    np.testing.assert_allclose(dyn.coriolis(motion_bed, q, qd, body) @ qd, expected, atol=1e-5)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(fp=unit6, u=unit5)
def test_gravity_is_gradient_of_potential(motion_bed, fp, u):
    # V = m g z_c, z_c = w + z0 + (R c)_z; G = dV/dq (left-hand side, z up).
    body = body_in_sigma(motion_bed, u)
    q = pose_from(motion_bed, fp)
    c = np.array(body.com_offset_m)

    def V(qq):
        R = (np.array([[1, 0, 0], [0, math.cos(qq[3]), -math.sin(qq[3])], [0, math.sin(qq[3]), math.cos(qq[3])]])
             @ np.array([[math.cos(qq[4]), 0, math.sin(qq[4])], [0, 1, 0], [-math.sin(qq[4]), 0, math.cos(qq[4])]])
             @ np.array([[math.cos(qq[5]), -math.sin(qq[5]), 0], [math.sin(qq[5]), math.cos(qq[5]), 0], [0, 0, 1]]))
        return body.mass_kg * body.gravity_m_s2 * (qq[2] + (R @ c)[2])

    grad = np.array([(V(q + H * e) - V(q - H * e)) / (2 * H) for e in np.eye(6)])
    np.testing.assert_allclose(dyn.gravity(motion_bed, q, body), grad, atol=1e-4)


def test_mass_matrix_matches_appendix_entries(motion_bed):
    # Paper Appendix: M_44 = Ix cb^2 cg^2 + Iy cb^2 sg^2 + Iz sb^2, M_45 = (Ix - Iy) cb cg sg,
    # M_46 = Iz sb, M_55 = Ix sg^2 + Iy cg^2, M_66 = Iz (rows/columns 4-6 are the angles).
    ix, iy, iz = 1500.0, 2500.0, 4000.0
    body = BodyParameters(2000.0, (ix, iy, iz), (0.0, 0.0, 0.0), 9.80665)
    b, g = 0.3, -0.4
    M = dyn.mass_matrix(motion_bed, [0.1, 0, 0, 0.2, b, g], body)
    cb, sb, cg, sg = math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    assert M[3, 3] == pytest.approx(ix * cb**2 * cg**2 + iy * cb**2 * sg**2 + iz * sb**2, rel=1e-14)
    assert M[3, 4] == pytest.approx((ix - iy) * cb * cg * sg, rel=1e-14)
    assert M[3, 5] == pytest.approx(iz * sb, rel=1e-14)
    assert M[4, 4] == pytest.approx(ix * sg**2 + iy * cg**2, rel=1e-14)
    assert M[5, 5] == iz and M[4, 5] == 0
    np.testing.assert_array_equal(M[:3, :3], 2000.0 * np.eye(3))
    np.testing.assert_array_equal(M[:3, 3:], 0)


def test_offset_com_parallel_axis_at_neutral(motion_bed):
    # At neutral Q = I, R = I: the rotational block is the inertia about the platform origin,
    # Ic + m (|c|^2 I - c c^T) (parallel-axis theorem), and the coupling is -m S(c).
    c = np.array([0.1, -0.05, 0.2])
    body = BodyParameters(2000.0, (2000.0, 2000.0, 4000.0), tuple(c), 9.80665)
    M = dyn.mass_matrix(motion_bed, np.zeros(6), body)
    I_o = np.diag([2000.0, 2000.0, 4000.0]) + 2000.0 * (c @ c * np.eye(3) - np.outer(c, c))
    np.testing.assert_allclose(M[3:, 3:], I_o, rtol=1e-14)
    Sc = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    np.testing.assert_allclose(M[:3, 3:], -2000.0 * Sc, rtol=1e-14)
    # Gravity torque at neutral: r_c x (0, 0, -m g) as a generalized force on the left-hand side.
    G = dyn.gravity(motion_bed, np.zeros(6), body)
    np.testing.assert_allclose(G[3:], -np.cross(c, [0, 0, -2000.0 * 9.80665]), atol=1e-9)


def test_static_equilibrium_about_4kN_per_leg(motion_bed):
    # Hand calculation: by symmetry u_i = m g / (6 n_z) with n_z = z0 / L0:
    # 2000 * 9.80665 * 1.5 / (6 * 1.23038) = 3985 N, "about 4.0 kN" in docs/rigs.md.
    z0 = motion_bed.neutral_height_m
    hand = 2000 * 9.80665 * 1.5 / (6 * z0)
    J = kin.jacobian(motion_bed, np.zeros(6))
    u = np.linalg.solve(J.T, dyn.gravity(motion_bed, np.zeros(6)))
    np.testing.assert_allclose(u, hand, rtol=1e-12)
    assert 3900 < hand < 4100


@settings(max_examples=100, deadline=None, derandomize=True)
@given(fp=unit6, fr=unit6, fa=unit6, u=unit5)
def test_linkspace_equation_matches_workspace(motion_bed, fp, fr, fa, u):
    # Same motion in both spaces: u = J^-T (M qdd + C qd + G) must equal M1 ydd + C1 yd + G1
    # with yd = J qd and ydd = J qdd + J_dot qd.
    body = body_in_sigma(motion_bed, u)
    q, qd, qdd = pose_from(motion_bed, fp), rate_from(fr), rate_from(fa) * 4
    M, C, G = dyn.workspace_terms(motion_bed, q, qd, body)
    J = kin.jacobian(motion_bed, q)
    u_ws = np.linalg.solve(J.T, M @ qdd + C @ qd + G)
    L = dyn.linkspace(motion_bed, q, qd, body)
    yd = L.J @ qd
    ydd = L.J @ qdd + L.J_dot @ qd
    np.testing.assert_allclose(L.M1 @ ydd + L.C1 @ yd + L.G1, u_ws, rtol=1e-9, atol=1e-6)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(fp=unit6, fr=unit6, u=unit5)
def test_linkspace_M1_dot_minus_2C1_is_skew(prototype, fp, fr, u):
    body = body_in_sigma(prototype, u)
    q, qd = pose_from(prototype, fp), rate_from(fr)
    L = dyn.linkspace(prototype, q, qd, body)
    M1_dot = (dyn.linkspace(prototype, q + H * qd, qd, body).M1
              - dyn.linkspace(prototype, q - H * qd, qd, body).M1) / (2 * H)
    N = M1_dot - 2 * L.C1
    scale = np.abs(L.M1).max()
    np.testing.assert_allclose(N + N.T, 0, atol=1e-6 * scale)
    np.testing.assert_allclose(L.M1, L.M1.T, atol=1e-9 * scale)


def test_batched_mass_matrix_matches_single(rig):
    from stewartd.rig.workspace import sample_reachable

    poses = sample_reachable(rig, 30, seed=3)
    body = BodyParameters.nominal(rig).scaled(1.3, 0.8, (0.05, -0.1, 0.15))
    many = dyn.mass_matrix_many(poses, body)
    for k, q in enumerate(poses):
        np.testing.assert_allclose(many[k], dyn.mass_matrix(rig, q, body), rtol=1e-13, atol=1e-10)


def test_nominal_body_is_the_configured_payload(motion_bed):
    body = nominal_body(motion_bed)
    assert body.mass_kg == 2000.0 and body.inertia_kg_m2 == (2000.0, 2000.0, 4000.0)
    np.testing.assert_array_equal(dyn.mass_matrix(motion_bed, np.zeros(6)),
                                  dyn.mass_matrix(motion_bed, np.zeros(6), body))


def test_batched_gravity_matches_single(rig):
    from stewartd.rig.workspace import sample_reachable

    poses = sample_reachable(rig, 30, seed=4)
    for body in (BodyParameters.nominal(rig), BodyParameters.nominal(rig).scaled(1.2, 1.0, (0.05, -0.1, 0.15))):
        many = dyn.gravity_many(poses, body)
        for k, q in enumerate(poses):
            np.testing.assert_allclose(many[k], dyn.gravity(rig, q, body), rtol=1e-13, atol=1e-9)
