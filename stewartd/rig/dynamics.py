"""Rigid-body dynamics of the platform in workspace and linkspace (docs/paper-notes.md,
sections 3 and 4).

Workspace: ``M(q) q_ddot + C(q, q_dot) q_dot + G(q) = J(q)^T u``, legs' inertia neglected, u the
leg forces (N, positive extends). The body has mass m, principal inertia ``Ic = diag(Ix, Iy, Iz)``
about its centre of mass, and its centre of mass at ``c`` in the platform frame (zero for the
nominal payload, inside the uncertainty box otherwise).

With ``omega = Q(beta, gamma) theta_dot`` the body angular velocity,
``Q = [[cb cg, sg, 0], [-cb sg, cg, 0], [sb, 0, 1]]``, and the centre-of-mass velocity
``v_c = D_dot - A theta_dot`` where ``A = R S(c) Q``:

.. math::

    M = \\begin{bmatrix} m I & -m A \\\\ -m A^T & m A^T A + Q^T I_c Q \\end{bmatrix}, \\quad
    C = \\begin{bmatrix} 0 & -m \\dot A \\\\ 0 & m A^T \\dot A + Q^T I_c \\dot Q
        - Q^T S(I_c \\omega) Q \\end{bmatrix}, \\quad
    G = m g \\begin{bmatrix} e_z \\\\ -A^T e_z \\end{bmatrix}

with ``A_dot = R (S(omega) S(c) Q + S(c) Q_dot)``. This is the Lagrangian of the rigid body
projected through ``v_c = Jc q_dot`` and ``omega = Jw q_dot``:
``M = m Jc^T Jc + Jw^T Ic Jw`` and ``C = m Jc^T Jc_dot + Jw^T Ic Jw_dot - Jw^T S(Ic omega) Jw``,
so ``M_dot - 2C`` is skew-symmetric by construction (each term pairs with its transpose). For
``c = 0`` it is the docs/paper-notes.md form ``C_rot = Q^T Ib Q_dot - Q^T S(Ib Q theta_dot) Q``.

Linkspace (eq. 6-9 as corrected): ``M1 y_ddot + C1 y_dot + G1 = u`` with

.. math::

    M_1 = J^{-T} M J^{-1}, \\quad C_1 = J^{-T} (C - M J^{-1} \\dot J) J^{-1}, \\quad
    G_1 = J^{-T} G
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from stewartd.rig.geometry import rotation_entries, skew
from stewartd.rig.kinematics import _as_pose, inverse_jacobian, solver_of

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


def vec3(values: Iterable[float]) -> tuple[float, float, float]:
    """Three floats (an inertia diagonal, a centre of mass) as a 3-tuple."""
    x, y, z = map(float, values)
    return x, y, z


@dataclass(frozen=True)
class BodyParameters:
    """Mass properties of the moving body: one point of the uncertainty set Sigma."""

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]  # principal, about the centre of mass
    com_offset_m: tuple[float, float, float]  # centre of mass in the platform frame
    gravity_m_s2: float

    @classmethod
    def nominal(cls, rig: RigConfig) -> BodyParameters:
        """The configured payload (sigma_bar, the controller's nominal model)."""
        p = rig.payload
        return cls(float(p.mass_kg), vec3(p.inertia_kg_m2), vec3(p.com_offset_m),
                   float(p.gravity_m_s2))

    def scaled(self, mass_scale: float = 1.0, inertia_scale: float = 1.0,
               com_offset_m=None) -> BodyParameters:
        """A point of the uncertainty set: scaled mass and inertia, optionally another CoM."""
        return replace(
            self,
            mass_kg=self.mass_kg * mass_scale,
            inertia_kg_m2=vec3(i * inertia_scale for i in self.inertia_kg_m2),
            com_offset_m=self.com_offset_m if com_offset_m is None else vec3(com_offset_m),
        )


def nominal_body(rig: RigConfig) -> BodyParameters:
    """The nominal payload as :class:`BodyParameters` (sigma_bar): built on the first call and
    kept on the rig (``RigConfig.derived``)."""
    return rig.derived("nominal_body", BodyParameters.nominal)


def _body(rig: RigConfig, body: BodyParameters | None) -> BodyParameters:
    return nominal_body(rig) if body is None else body


def _q_matrices(beta: float, gamma: float, beta_dot: float, gamma_dot: float):
    """Q (Euler rates to body angular velocity) and its time derivative, as numpy arrays."""
    cb, sb, cg, sg = math.cos(beta), math.sin(beta), math.cos(gamma), math.sin(gamma)
    Q = np.array([[cb * cg, sg, 0.0], [-cb * sg, cg, 0.0], [sb, 0.0, 1.0]])
    Qd = np.array([[-sb * cg * beta_dot - cb * sg * gamma_dot, cg * gamma_dot, 0.0],
                   [sb * sg * beta_dot - cb * cg * gamma_dot, -sg * gamma_dot, 0.0],
                   [cb * beta_dot, 0.0, 0.0]])
    return Q, Qd


def workspace_terms(rig: RigConfig, pose, pose_rate, body: BodyParameters | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M (6, 6), C (6, 6) and G (6,) at ``pose`` moving at ``pose_rate``, computed together."""
    return _workspace_terms(_as_pose(pose), _as_pose(pose_rate), _body(rig, body))


def _workspace_terms(pose: np.ndarray, rate: np.ndarray, body: BodyParameters):
    """The module docstring's M, C, G. The terms of a centred body (c = 0) are written out in
    scalars, using the zeros of Q and Q_dot (this is the per-cycle path); an offset centre of
    mass adds its coupling terms with 3x3 matrix products."""
    _, _, _, alpha, beta, gamma = pose.tolist()
    ad, bd, gd = rate[3:].tolist()
    m = body.mass_kg
    ix, iy, iz = body.inertia_kg_m2
    cb, sb, cg, sg = math.cos(beta), math.sin(beta), math.cos(gamma), math.sin(gamma)
    # Q = [[q00, q01, 0], [q10, q11, 0], [q20, 0, 1]], Q_dot = [[d00, d01, 0], [d10, d11, 0], [d20, 0, 0]]
    q00, q01, q10, q11, q20 = cb * cg, sg, -cb * sg, cg, sb
    d00 = -sb * cg * bd - cb * sg * gd
    d01 = cg * gd
    d10 = sb * sg * bd - cb * cg * gd
    d11 = -sg * gd
    d20 = cb * bd
    # omega = Q theta_dot, h = Ic omega
    h0 = ix * (q00 * ad + q01 * bd)
    h1 = iy * (q10 * ad + q11 * bd)
    h2 = iz * (q20 * ad + gd)
    # X = Ic Q_dot - S(h) Q
    x00 = ix * d00 + h2 * q10 - h1 * q20
    x01 = ix * d01 + h2 * q11
    x02 = -h1
    x10 = iy * d10 - h2 * q00 + h0 * q20
    x11 = iy * d11 - h2 * q01
    x12 = h0
    x20 = iz * d20 + h1 * q00 - h0 * q10
    x21 = h1 * q01 - h0 * q11
    # C_rot = Q^T X (row 2 of X has a zero last entry)
    c00 = q00 * x00 + q10 * x10 + q20 * x20
    c01 = q00 * x01 + q10 * x11 + q20 * x21
    c02 = q00 * x02 + q10 * x12
    c10 = q01 * x00 + q11 * x10
    c11 = q01 * x01 + q11 * x11
    c12 = q01 * x02 + q11 * x12
    # M_rot = Q^T Ic Q (the Appendix's M)
    m33 = ix * q00 * q00 + iy * q10 * q10 + iz * q20 * q20
    m34 = ix * q00 * q01 + iy * q10 * q11
    m35 = iz * q20
    m44 = ix * q01 * q01 + iy * q11 * q11
    M = np.array([m, 0.0, 0.0, 0.0, 0.0, 0.0,
                  0.0, m, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0, m, 0.0, 0.0, 0.0,
                  0.0, 0.0, 0.0, m33, m34, m35,
                  0.0, 0.0, 0.0, m34, m44, 0.0,
                  0.0, 0.0, 0.0, m35, 0.0, iz]).reshape(6, 6)
    C = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                  0.0, 0.0, 0.0, c00, c01, c02,
                  0.0, 0.0, 0.0, c10, c11, c12,
                  0.0, 0.0, 0.0, x20, x21, 0.0]).reshape(6, 6)
    mg = m * body.gravity_m_s2
    c = body.com_offset_m
    if not (c[0] or c[1] or c[2]):
        return M, C, np.array([0.0, 0.0, mg, 0.0, 0.0, 0.0])
    Q = np.array([[q00, q01, 0.0], [q10, q11, 0.0], [q20, 0.0, 1.0]])
    Qd = np.array([[d00, d01, 0.0], [d10, d11, 0.0], [d20, 0.0, 0.0]])
    omega = Q @ rate[3:]
    R = np.array(rotation_entries(math.cos(alpha), math.sin(alpha), cb, sb, cg, sg)).reshape(3, 3)
    Sc = skew(c)
    ScQ = Sc @ Q
    A = R @ ScQ
    Ad = R @ (skew(omega) @ ScQ + Sc @ Qd)
    M[:3, 3:] = -m * A
    M[3:, :3] = -m * A.T
    M[3:, 3:] += m * (ScQ.T @ ScQ)  # A^T A = Q^T S(c)^T S(c) Q
    C[:3, 3:] = -m * Ad
    C[3:, 3:] += m * (A.T @ Ad)
    G = np.zeros(6)
    G[2] = mg
    G[3:] = -mg * A[2]  # -m g A^T e_z
    return M, C, G


def mass_matrix(rig: RigConfig, pose, body: BodyParameters | None = None) -> np.ndarray:
    """Workspace inertia matrix M(q) (6, 6), symmetric positive definite."""
    return workspace_terms(rig, pose, np.zeros(6), body)[0]


def coriolis(rig: RigConfig, pose, pose_rate, body: BodyParameters | None = None) -> np.ndarray:
    """Workspace Coriolis and centrifugal matrix C(q, q_dot) (6, 6), with M_dot - 2C skew."""
    return workspace_terms(rig, pose, pose_rate, body)[1]


def gravity(rig: RigConfig, pose, body: BodyParameters | None = None) -> np.ndarray:
    """Workspace gravity vector G(q) (6,), on the left-hand side with z up."""
    return workspace_terms(rig, pose, np.zeros(6), body)[2]


@dataclass(frozen=True, slots=True)
class LinkspaceTerms:
    """Linkspace dynamics at one state: ``M1 y_ddot + C1 y_dot + G1 = u`` (eq. 6-9)."""

    M1: np.ndarray
    C1: np.ndarray
    G1: np.ndarray
    J: np.ndarray
    J_inv: np.ndarray
    J_dot: np.ndarray
    leg_lengths_m: np.ndarray


def linkspace(rig: RigConfig, pose, pose_rate, body: BodyParameters | None = None
              ) -> LinkspaceTerms:
    """M1, C1, G1 at ``pose`` moving at ``pose_rate`` (workspace rates; ``y_dot = J q_dot``).

    Raises :class:`~stewartd.errors.SingularPoseError` where J cannot be inverted.
    """
    pose = _as_pose(pose)
    rate = _as_pose(pose_rate)
    y, J, Jd = solver_of(rig).jacobian_and_derivative(pose, rate)
    M, C, G = _workspace_terms(pose, rate, _body(rig, body))
    Ji = inverse_jacobian(J)
    JiT = Ji.T
    MJi = M @ Ji
    M1 = JiT @ MJi
    C1 = JiT @ ((C - MJi @ Jd) @ Ji)
    G1 = JiT @ G
    return LinkspaceTerms(M1, C1, G1, J, Ji, Jd, y)


# -- many poses (for bounds over the workspace) ----------------------------------------------


def _offset_frames_many(poses: np.ndarray, body: BodyParameters):
    """Q (N, 3, 3) and, for an offset centre of mass, S(c) Q and A = R S(c) Q (else None)."""
    n = len(poses)
    a, b, g = poses[:, 3], poses[:, 4], poses[:, 5]
    cb, sb, cg, sg = np.cos(b), np.sin(b), np.cos(g), np.sin(g)
    zero, one = np.zeros(n), np.ones(n)
    Q = np.stack([cb * cg, sg, zero, -cb * sg, cg, zero, sb, zero, one], axis=-1).reshape(n, 3, 3)
    c = body.com_offset_m
    if not (c[0] or c[1] or c[2]):
        return Q, None, None
    R = np.stack(rotation_entries(np.cos(a), np.sin(a), cb, sb, cg, sg), axis=-1).reshape(n, 3, 3)
    ScQ = skew(c) @ Q
    return Q, ScQ, R @ ScQ


def mass_matrix_many(poses: np.ndarray, body: BodyParameters) -> np.ndarray:
    """M (N, 6, 6) for poses (N, 6): the batched form of :func:`mass_matrix`."""
    poses = np.asarray(poses, dtype=float)
    Q, ScQ, A = _offset_frames_many(poses, body)
    m = body.mass_kg
    M = np.zeros((len(poses), 6, 6))
    M[:, 0, 0] = M[:, 1, 1] = M[:, 2, 2] = m
    M[:, 3:, 3:] = np.swapaxes(Q, 1, 2) @ np.diag(body.inertia_kg_m2) @ Q
    if A is not None:
        M[:, :3, 3:] = -m * A
        M[:, 3:, :3] = -m * np.swapaxes(A, 1, 2)
        M[:, 3:, 3:] += m * (np.swapaxes(ScQ, 1, 2) @ ScQ)
    return M


def gravity_many(poses: np.ndarray, body: BodyParameters) -> np.ndarray:
    """G (N, 6) for poses (N, 6): the batched form of :func:`gravity`, m g [e_z; -A^T e_z]."""
    poses = np.asarray(poses, dtype=float)
    _, _, A = _offset_frames_many(poses, body)
    mg = body.mass_kg * body.gravity_m_s2
    G = np.zeros((len(poses), 6))
    G[:, 2] = mg
    if A is not None:
        G[:, 3:] = -mg * A[:, 2, :]
    return G


def linkspace_inertia_many(rig: RigConfig, poses: np.ndarray, body: BodyParameters,
                           J_inv: np.ndarray | None = None) -> np.ndarray:
    """M1 = J^-T M J^-1 (N, 6, 6) for poses (N, 6); pass ``J_inv`` to reuse inverses."""
    if J_inv is None:
        J_inv = np.linalg.inv(solver_of(rig).jacobian_many(poses))
    return np.swapaxes(J_inv, 1, 2) @ mass_matrix_many(poses, body) @ J_inv
