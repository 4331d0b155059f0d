"""Rotation matrices and their derivatives, and neutral-pose geometry (docs/paper-notes.md,
section 1).

Everything here is pure arithmetic on numbers or numpy arrays: no rig, no I/O. The rotation
functions take the cosines and sines of the Euler angles, as Python floats (one pose) or numpy
arrays of one shape (many poses at once), and return a flat list of matrix entries, row-major,
that the caller stacks. One formula serves both cases, so the single-pose fast path and the
batched workspace checks cannot disagree.

Convention: ``R = Rx(alpha) @ Ry(beta) @ Rz(gamma)``, z up, angles in rad.
Derivatives: ``dR/dalpha = S(ex) R``, ``dR/dbeta = Rx S(ey) Ry Rz``, ``dR/dgamma = Rx Ry S(ez) Rz``
(the Appendix's J2 columns); second derivatives ``H_jk = d2R / dtheta_j dtheta_k`` for J_dot.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def rotation_entries(ca, sa, cb, sb, cg, sg) -> list[Any]:
    """The 9 entries of R, row-major."""
    return [
        cb * cg, -cb * sg, sb,
        ca * sg + sa * sb * cg, ca * cg - sa * sb * sg, -sa * cb,
        sa * sg - ca * sb * cg, sa * cg + ca * sb * sg, ca * cb,
    ]


def rotation_derivative_entries(ca, sa, cb, sb, cg, sg) -> list[Any]:
    """The 27 entries of dR/dalpha, dR/dbeta, dR/dgamma (three 3x3 matrices, row-major)."""
    z = 0.0 * ca
    return [
        # dR/dalpha = S(ex) R: rows [0, -R_2, R_1]
        z, z, z,
        -sa * sg + ca * sb * cg, -sa * cg - ca * sb * sg, -ca * cb,
        ca * sg + sa * sb * cg, ca * cg - sa * sb * sg, -sa * cb,
        # dR/dbeta = Rx Ry' Rz
        -sb * cg, sb * sg, cb,
        sa * cb * cg, -sa * cb * sg, sa * sb,
        -ca * cb * cg, ca * cb * sg, -ca * sb,
        # dR/dgamma = Rx Ry Rz'
        -cb * sg, -cb * cg, z,
        ca * cg - sa * sb * sg, -ca * sg - sa * sb * cg, z,
        sa * cg + ca * sb * sg, -sa * sg + ca * sb * cg, z,
    ]


def rotation_hessian_entries(ca, sa, cb, sb, cg, sg) -> list[Any]:
    """The 54 entries of the six distinct second derivatives of R, in the order
    (aa, ab, ag, bb, bg, gg), each 3x3 row-major.

    The mixed terms with alpha are ``S(ex) dR/d*`` (rows ``[0, -M_2, M_1]``), since
    ``dRx/dalpha = S(ex) Rx``; the others differentiate Ry and Rz twice.
    """
    z = 0.0 * ca
    sasb, casb, sacb, cacb = sa * sb, ca * sb, sa * cb, ca * cb
    return [
        # aa = S(ex)^2 R: rows [0, -R_1, -R_2]
        z, z, z,
        -ca * sg - sasb * cg, -ca * cg + sasb * sg, sacb,
        -sa * sg + casb * cg, -sa * cg - casb * sg, -cacb,
        # ab = S(ex) dR/db
        z, z, z,
        cacb * cg, -cacb * sg, casb,
        sacb * cg, -sacb * sg, sasb,
        # ag = S(ex) dR/dg
        z, z, z,
        -sa * cg - casb * sg, sa * sg - casb * cg, z,
        ca * cg - sasb * sg, -ca * sg - sasb * cg, z,
        # bb = Rx Ry'' Rz
        -cb * cg, cb * sg, -sb,
        -sasb * cg, sasb * sg, sacb,
        casb * cg, -casb * sg, -cacb,
        # bg = Rx Ry' Rz'
        sb * sg, sb * cg, z,
        -sacb * sg, -sacb * cg, z,
        cacb * sg, cacb * cg, z,
        # gg = Rx Ry Rz''
        -cb * cg, cb * sg, z,
        -ca * sg - sasb * cg, -ca * cg + sasb * sg, z,
        -sa * sg + casb * cg, -sa * cg - casb * sg, z,
    ]


def skew(v) -> np.ndarray:
    """S(v), so that S(v) @ w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def neutral_heights_m(base_m: np.ndarray, platform_m: np.ndarray, neutral_length_m: float) -> np.ndarray:
    """For each leg, the platform height z0 at which it has ``neutral_length_m`` with the
    platform level and centred. NaN where the leg cannot reach (too short for the horizontal gap).
    """
    horizontal2 = np.sum((platform_m[:2] - base_m[:2]) ** 2, axis=0)
    with np.errstate(invalid="ignore"):
        vertical = np.sqrt(neutral_length_m**2 - horizontal2)
    return base_m[2] - platform_m[2] + vertical
