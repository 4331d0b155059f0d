"""Bounds over the workspace and the uncertainty set (the paper's Assumptions 1-3).

:func:`m1_bounds` gives ``sigma_lo`` and ``sigma_hi`` with
``sigma_lo I <= M1(q, sigma) <= sigma_hi I`` (Assumption 3, eq. 40) over the reachable workspace
and the uncertainty set Sigma of the configuration.

Method (sampled, then sharpened; not a proof):

* Workspace: the neutral pose, the reachable single-axis extremes, ``workspace.bound_samples``
  random reachable poses (uniform in the pose-limit box, kept where the bare stroke and the
  condition limit allow) and as many poses on the workspace boundary (the reachable end of
  random rays from neutral), seeded by ``workspace.bound_seed``. The extremes of M1 lie on the
  boundary, mostly where several legs sit at their stroke ends.
* Uncertainty: ``x^T M x = m |Jc(c) x|^2 + x^T Jw^T Ic Jw x`` is non-decreasing in m and in each
  principal inertia, and convex in the centre of mass c. So at every pose the largest eigenvalue
  over Sigma is reached at the top mass and inertia and at a corner of the CoM box (all 8 corners
  are evaluated: exact over Sigma), while the smallest eigenvalue is reached at the bottom mass
  and inertia but possibly inside the CoM box (a 3x3x3 grid of the box is evaluated).
* Sharpening: from the most extreme sample of each orthant of pose space (all 64 orthants
  for the upper bound, whose landscape has many local maxima at corners of the workspace; 10 for
  the lower), a local optimisation (SLSQP over
  the pose, and the CoM for the lower bound) within the pose limits and the stroke pushes each
  bound further. Measured on the reference rigs over seeds 0-4: sigma_lo agrees to 0.01 kg,
  sigma_hi spreads by about 1 % (motion bed 7281-7357 kg, prototype 5680-5720 kg); a single
  search 25 times larger (100 000 boundary poses, 300 starts) found no higher sigma_hi.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from stewartd.rig.dynamics import BodyParameters, linkspace_inertia_many, nominal_body, vec3
from stewartd.rig.kinematics import solver_of
from stewartd.rig.workspace import check_poses, sample_boundary, sample_reachable

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


@dataclass(frozen=True)
class InertiaBounds:
    """Bounds of the linkspace inertia M1 (kg), with where they were found."""

    sigma_lo: float
    sigma_hi: float
    pose_lo: np.ndarray
    pose_hi: np.ndarray
    body_lo: BodyParameters
    body_hi: BodyParameters
    poses_sampled: int
    nominal_neutral: tuple[float, float]  # eigenvalue range of M1_bar = M1(0, sigma_bar)
    method: str = "sampled workspace, Sigma corners (max) and CoM grid (min), SLSQP sharpening"


def _corner_bodies(rig: RigConfig, top: bool, grid: int) -> list[BodyParameters]:
    nominal = BodyParameters.nominal(rig)
    unc = rig.uncertainty
    scale_m = unc.mass_scale[1 if top else 0]
    scale_i = unc.inertia_scale[1 if top else 0]
    ranges = (unc.com_offset_x_m, unc.com_offset_y_m, unc.com_offset_z_m)
    axes = [np.linspace(lo, hi, grid) if hi > lo else np.array([lo]) for lo, hi in ranges]
    return [nominal.scaled(scale_m, scale_i, c) for c in itertools.product(*axes)]


def _eig_extreme(rig: RigConfig, pose: np.ndarray, body: BodyParameters, top: bool) -> float:
    M1 = linkspace_inertia_many(rig, pose[None, :], body)[0]
    ev = np.linalg.eigvalsh(M1)
    return float(ev[-1] if top else ev[0])


def _sharpen(rig: RigConfig, pose: np.ndarray, body: BodyParameters, top: bool
             ) -> tuple[float, np.ndarray, BodyParameters]:
    """Local optimisation of the extreme eigenvalue from a sampled start (SLSQP)."""
    from scipy.optimize import minimize

    solver = solver_of(rig)
    lo_len, hi_len = rig.legs.min_length_m, rig.legs.max_length_m
    limits = rig.pose_limits.as_array()
    unc = rig.uncertainty
    com_ranges = [unc.com_offset_x_m, unc.com_offset_y_m, unc.com_offset_z_m]
    free_com = not top  # the upper bound is already exact over the CoM box (corners)
    x0 = np.concatenate([pose, body.com_offset_m]) if free_com else pose.copy()
    sign = -1.0 if top else 1.0

    def split(x):
        if free_com:
            return x[:6], BodyParameters(body.mass_kg, body.inertia_kg_m2, tuple(x[6:]),
                                         body.gravity_m_s2)
        return x, body

    def objective(x):
        q, b = split(x)
        return sign * _eig_extreme(rig, q, b, top)

    inset = 1e-4  # m: SLSQP may end a hair outside its constraints; aim just inside the stroke

    def legs_inside(x):
        y = solver.inverse(np.ascontiguousarray(x[:6]))
        return np.concatenate([y - lo_len - inset, hi_len - inset - y])

    bounds = [(-l, l) for l in limits] + (com_ranges if free_com else [])
    res = minimize(objective, x0, method="SLSQP", bounds=bounds,
                   constraints=[{"type": "ineq", "fun": legs_inside}],
                   options={"maxiter": 60, "ftol": 1e-9})
    # SLSQP often stops on a non-smooth point (eigenvalues cross) without "success": any end
    # point that is reachable and better than the start is still a valid witness of the bound.
    q, b = split(np.clip(res.x, [lo for lo, _ in bounds], [hi for _, hi in bounds]))
    if not _reachable(rig, q) or objective(np.concatenate([q, b.com_offset_m]) if free_com else q) > objective(x0):
        q, b = split(x0)
    b = BodyParameters(b.mass_kg, b.inertia_kg_m2, vec3(b.com_offset_m),
                       b.gravity_m_s2)
    return _eig_extreme(rig, q, b, top), np.array(q, dtype=float), b


def _reachable(rig: RigConfig, q: np.ndarray) -> bool:
    return bool(check_poses(rig, q[None], 0.0).ok[0])


def m1_bounds(rig: RigConfig, samples: int | None = None, seed: int | None = None,
              sharpen: bool = True) -> InertiaBounds:
    """sigma_lo and sigma_hi of Assumption 3 for the configured workspace and uncertainty set."""
    samples = rig.workspace.bound_samples if samples is None else samples
    seed = rig.workspace.bound_seed if seed is None else seed
    poses = np.concatenate([sample_reachable(rig, samples, seed),
                            sample_boundary(rig, samples, seed + 1)])
    J_inv = np.linalg.inv(solver_of(rig).jacobian_many(poses))
    best = {}
    for top, bodies in ((True, _corner_bodies(rig, True, 2)), (False, _corner_bodies(rig, False, 3))):
        per_body = []
        for body in bodies:
            ev = np.linalg.eigvalsh(linkspace_inertia_many(rig, poses, body, J_inv))
            per_body.append(ev[:, -1] if top else ev[:, 0])
        vals = np.array(per_body)  # (bodies, poses)
        best_body = vals.argmax(axis=0) if top else vals.argmin(axis=0)
        per_pose = vals[best_body, np.arange(len(poses))]
        order = np.argsort(per_pose)
        if top:
            order = order[::-1]
        # Starts for the sharpening: the best sample of each orthant of pose space (the signs of
        # the six axes), best orthants first, so that the local searches spread over the corners
        # of the workspace instead of crowding into one basin.
        orthant = (poses[order] > 0) @ (1 << np.arange(6))
        _, first = np.unique(orthant, return_index=True)
        starts = order[np.sort(first)][:64 if top else 10]
        candidates = [(float(per_pose[p]), poses[p].copy(), bodies[best_body[p]]) for p in starts]
        if sharpen:
            candidates += [_sharpen(rig, pose, body, top) for _, pose, body in candidates]
        pick = max if top else min
        best[top] = pick(candidates, key=lambda c: c[0])
    ev0 = np.linalg.eigvalsh(linkspace_inertia_many(rig, np.zeros((1, 6)), nominal_body(rig))[0])
    hi, lo = best[True], best[False]
    return InertiaBounds(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2], len(poses),
                         (float(ev0[0]), float(ev0[-1])))
