"""Controller design: the nominal model and the uncertainty bounds of docs/paper-notes.md,
sections 5-7.

The bounds are **sampled**, not proved: over a set of poses (the whole reachable workspace, or
the poses a given trajectory visits) and the corners of the uncertainty set Sigma (every
combination of the mass-scale end, the inertia-scale end and the centre-of-mass box corner), with the
velocity-dependent parts sampled over random unit leg-velocity directions. Each bound is the
largest value met, so it holds at every sample and is an estimate of the supremum elsewhere.

Law 1 (eq. 21-23), with ``e_dot`` the leg-velocity error and ``|.|`` the 2-norm:

    h = M1_bar phi,  phi = -y_ddot_d - M1^-1 (C1 y_dot + G1),  y_dot = e_dot + y_dot_d
    |h| <= |M1_bar| (a_max + g_max + kappa (|e_dot| + v_max)^2) =: rho(e, e_dot)
    rho_bar = rho / (1 - lambda_E),  lambda_E = max |M1_bar M1^-1 - I|   (Assumption 2)

where ``g_max = max |M1^-1 G1|`` and ``kappa = max |M1^-1 C1(q, J^-1 n) n|`` over unit leg
velocities n (C1 is linear in the velocity, so ``C1 y_dot`` is quadratic in ``|y_dot|``);
``v_max`` and ``a_max`` bound ``|y_dot_d|`` and ``|y_ddot_d|``. The leg speed itself can never
exceed what the valves pass: ``|y_dot| <= v_phys = sqrt(6) v_free`` with ``v_free`` the free
extension speed of one leg (rated flow, areas, supply). The bound ``|e_dot| + v_max`` is capped
there: a tighter bound that is still valid everywhere, and one that keeps rho from growing
without limit with a noisy velocity estimate (uncapped, rho's growth with |e_dot| feeds the
platform's 15 Hz yaw mode into a limit cycle).

Law 2 (eq. 46-47):

    phi1 = -M1 (y_ddot_d - S1 e_dot) - C1 (y_dot_d - S1 e) - G1
    |phi1| <= sigma_hi (a_max + s1 |e_dot|) + kappa1 (|e_dot| + v_max)(v_max + s1 |e|) + g1_max
           =: rho1(e, e_dot)

with ``kappa1 = max |C1(q, J^-1 n) m|`` over unit n, m, and ``g1_max = max |G1|``.
Certificates: ``eta = lambda_min(Q)/2 - lambda_E |P B_bar K|``, ``R_z = sqrt(eps / 4 / eta)``;
``eta1 = min(S1 Kp1, Kv1)``, ``R_z1 = sqrt(eps1 / 4 / eta1)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import solve_continuous_lyapunov

from stewartd.rig.bounds import m1_bounds
from stewartd.rig.dynamics import (
    BodyParameters,
    gravity_many,
    linkspace,
    linkspace_inertia_many,
    nominal_body,
)
from stewartd.rig.kinematics import solver_of
from stewartd.rig.workspace import sample_boundary, sample_reachable

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


@dataclass(frozen=True)
class Design:  # noqa: PLR0902 - plain data
    """Everything the robust laws need at run time, computed once."""

    M1_bar: np.ndarray  # (6, 6) M1 at neutral, nominal payload
    M1_bar_inv: np.ndarray
    K: np.ndarray  # (6, 12) [Kp, Kv]
    P: np.ndarray  # (12, 12) Lyapunov solution
    PB: np.ndarray  # (12, 6) P B_bar
    lambda_E: float
    g_max: float
    kappa: float
    g1_max: float
    kappa1: float
    v_max: float
    a_max: float
    sigma_lo: float
    sigma_hi: float
    eta: float
    R_z: float
    eta1: float
    R_z1: float
    poses_sampled: int
    region: str
    s1: float
    eps: float
    eps1: float
    v_phys: float  # bound of |y_dot| from the valves' flow capacity (m/s, all six legs)

    @property
    def assumption2(self) -> bool:
        return self.lambda_E < 1.0

    @property
    def assumption3(self) -> bool:
        return 0.0 < self.sigma_lo <= self.sigma_hi and math.isfinite(self.sigma_hi)

    @cached_property
    def M1_bar_norm(self) -> float:
        return float(np.linalg.norm(self.M1_bar, 2))

    def leg_speed_bound(self, e_dot_norm: float) -> float:
        """Bound of |y_dot|: |e_dot| + |y_dot_d|, and never more than the valves can pass."""
        return min(e_dot_norm + self.v_max, self.v_phys)

    def rho(self, e_dot_norm: float) -> float:
        return self.M1_bar_norm * (self.a_max + self.g_max
                                   + self.kappa * self.leg_speed_bound(e_dot_norm) ** 2)

    def rho_bar(self, e_dot_norm: float) -> float:
        if not self.assumption2:
            return math.inf
        return self.rho(e_dot_norm) / (1.0 - self.lambda_E)

    def rho1(self, e_norm: float, e_dot_norm: float) -> float:
        e_dot_norm = min(e_dot_norm, self.v_phys + self.v_max)  # |e_dot| <= |y_dot| + |y_dot_d|
        return (self.sigma_hi * (self.a_max + self.s1 * e_dot_norm)
                + self.kappa1 * self.leg_speed_bound(e_dot_norm) * (self.v_max + self.s1 * e_norm)
                + self.g1_max)

    def summary(self) -> dict:
        return {
            "region": self.region, "poses_sampled": self.poses_sampled,
            "lambda_E": self.lambda_E, "assumption_2": self.assumption2,
            "sigma_lo_kg": self.sigma_lo, "sigma_hi_kg": self.sigma_hi,
            "assumption_3": self.assumption3,
            "v_max_m_s": self.v_max, "a_max_m_s2": self.a_max,
            "rho_at_zero_error_n": self.rho(0.0), "rho_bar_at_zero_error_n": self.rho_bar(0.0),
            "rho1_at_zero_error_n": self.rho1(0.0, 0.0),
            "g_max_m_s2": self.g_max, "kappa_per_m": self.kappa,
            "g1_max_n": self.g1_max, "kappa1_kg_per_m": self.kappa1,
            "eta": self.eta, "R_z": self.R_z, "eta1": self.eta1, "R_z1": self.R_z1,
            "eps": self.eps, "eps1": self.eps1, "s1_per_s": self.s1,
            "leg_speed_bound_m_s": self.v_phys,
        }


def uncertainty_corners(rig: RigConfig) -> list[BodyParameters]:
    """Every corner of the uncertainty box: mass end x inertia end x centre-of-mass corner
    (mass and inertia vary independently, so the mixed corners count: lambda_E is largest at
    one of them when the centre of mass is fixed)."""
    import itertools

    nominal = BodyParameters.nominal(rig)
    u = rig.uncertainty
    coms = itertools.product(*(sorted(set(r)) for r in (u.com_offset_x_m, u.com_offset_y_m,
                                                         u.com_offset_z_m)))
    return [nominal.scaled(m, i, c) for c in coms for m in sorted(set(u.mass_scale))
            for i in sorted(set(u.inertia_scale))]


def nominal_M1(rig: RigConfig) -> np.ndarray:
    return linkspace_inertia_many(rig, np.zeros((1, 6)), nominal_body(rig))[0]


def _region_poses(rig, poses, samples, seed):
    if poses is None:
        P = np.concatenate([sample_reachable(rig, samples, seed),
                            sample_boundary(rig, samples // 2, seed + 1, lattice=False)])
        return P, "reachable workspace"
    poses = np.asarray(poses, dtype=float)
    if len(poses) > samples:
        idx = np.linspace(0, len(poses) - 1, samples).astype(int)
        poses = poses[idx]
    return poses, f"{len(poses)} poses of the trajectory"


def compute_design(rig: RigConfig, poses=None, v_max: float | None = None,
                   a_max: float | None = None, samples: int = 1500, seed: int = 0,
                   velocity_samples: int = 600) -> Design:
    """Nominal model, Lyapunov solution and sampled bounds. ``poses`` restricts the region to
    those poses (e.g. a trajectory's); ``v_max``/``a_max`` bound ``|y_dot_d|``, ``|y_ddot_d|``
    (default: the configured per-leg limits on all six legs at once)."""
    ctl = rig.controller
    if v_max is None:
        v_max = math.sqrt(6) * rig.workspace.max_leg_speed_m_s
    if a_max is None:
        a_max = math.sqrt(6) * rig.workspace.max_leg_accel_m_s2
    P_region, region = _region_poses(rig, poses, samples, seed)
    M1_bar = nominal_M1(rig)
    M1_bar_inv = np.linalg.inv(M1_bar)
    J = solver_of(rig).jacobian_many(P_region)
    J_inv = np.linalg.inv(J)
    bodies = uncertainty_corners(rig)
    lam, g_max, g1_max = 0.0, 0.0, 0.0
    sig_lo, sig_hi = math.inf, 0.0
    for b in bodies:
        M1 = linkspace_inertia_many(rig, P_region, b, J_inv)
        M1_inv = np.linalg.inv(M1)
        E = M1_bar @ M1_inv - np.eye(6)
        lam = max(lam, float(np.linalg.norm(E, 2, axis=(1, 2)).max()))
        ev = np.linalg.eigvalsh(M1)
        sig_lo, sig_hi = min(sig_lo, float(ev[:, 0].min())), max(sig_hi, float(ev[:, -1].max()))
        G = gravity_many(P_region, b)
        G1 = np.einsum("nji,nj->ni", J_inv, G)  # J^-T G
        g1_max = max(g1_max, float(np.linalg.norm(G1, axis=1).max()))
        g_max = max(g_max, float(np.linalg.norm(np.einsum("nij,nj->ni", M1_inv, G1), axis=1).max()))
    # velocity-dependent terms: sampled over poses, bodies and unit leg-velocity directions
    rng = np.random.default_rng(seed)
    kappa, kappa1 = 0.0, 0.0
    pick = rng.integers(0, len(P_region), velocity_samples)
    for k, p in enumerate(pick):
        b = bodies[k % len(bodies)]
        n = rng.normal(size=6)
        n /= np.linalg.norm(n)
        q = P_region[p]
        qd = J_inv[p] @ n
        L = linkspace(rig, q, qd, b)
        c1n = L.C1 @ n
        kappa = max(kappa, float(np.linalg.norm(np.linalg.solve(L.M1, c1n))))
        kappa1 = max(kappa1, float(np.linalg.norm(L.C1, 2)))
    if poses is None:
        # Assumption 3 over the whole workspace: the sharper search of stewartd.rig.bounds
        mb = m1_bounds(rig)
        sig_lo, sig_hi = min(sig_lo, mb.sigma_lo), max(sig_hi, mb.sigma_hi)
    Kp = ctl.kp_n_m * np.eye(6)
    Kv = ctl.kv_n_s_m * np.eye(6)
    K = np.hstack([Kp, Kv])
    A = np.zeros((12, 12))
    A[:6, 6:] = np.eye(6)
    B_bar = np.vstack([np.zeros((6, 6)), M1_bar_inv])
    A_bar = A - B_bar @ K
    Q = np.diag([ctl.q_lyap_position] * 6 + [ctl.q_lyap_velocity] * 6)
    P = solve_continuous_lyapunov(A_bar.T, -Q)
    P = 0.5 * (P + P.T)
    PB = P @ B_bar
    eta = 0.5 * float(np.linalg.eigvalsh(Q)[0]) - lam * float(np.linalg.norm(PB @ K, 2))
    R_z = math.sqrt(ctl.eps / 4 / eta) if eta > 0 else math.inf
    eta1 = min(ctl.s1_per_s * ctl.kp_n_m, ctl.kv_n_s_m)
    R_z1 = math.sqrt(ctl.eps1 / 4 / eta1)
    h = rig.hydraulics
    cubes = h.piston_area_m2**3 + h.annulus_area_m2**3
    v_free = h.valve_flow_coefficient_m3_s_pa05 * math.sqrt(h.piston_area_m2 * h.supply_pa / cubes)
    return Design(M1_bar, M1_bar_inv, K, P, PB, lam, g_max, kappa, g1_max, kappa1, float(v_max),
                  float(a_max), sig_lo, sig_hi, eta, R_z, eta1, R_z1, len(P_region), region,
                  ctl.s1_per_s, ctl.eps, ctl.eps1, math.sqrt(6) * v_free)



def design_for(rig: RigConfig, traj) -> Design:
    """Bounds for the region a trajectory (:class:`~stewartd.control.trajectory.LegTrajectory`) visits:
    its poses, and the largest |y_dot_d| and |y_ddot_d| it asks for (the paper's rho depends on
    them; the whole workspace violates Assumption 2 on the reference rigs). ``stewartctl sim``
    and the daemon's ``run`` design with this, so both follow a profile with the same gains."""
    v_max = float(np.linalg.norm(traj.yd_d, axis=1).max())
    a_max = float(np.linalg.norm(traj.ydd_d, axis=1).max())
    return compute_design(rig, poses=traj.pose, v_max=v_max, a_max=a_max, samples=400)
