"""Workspace checks: is a pose reachable, and if not, which limit it breaks and by how much.

A pose is accepted when every leg length lies inside the stroke less a margin
(``[min_length_m + margin, max_length_m - margin]``), every axis lies inside its single-axis
limit, and the Jacobian's condition number (2-norm; a singularity measure) stays below
``workspace.max_condition_number``. Single-axis limits alone are never enough: most
combinations of several axes near their limits need more than the stroke (docs/rigs.md), so the leg
check is the one that matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from stewartd.rig.kinematics import _as_pose, _as_poses, solver_of

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

AXES = ("surge", "sway", "heave", "roll", "pitch", "yaw")
_ANGULAR = (False, False, False, True, True, True)


@dataclass(frozen=True, slots=True)
class Violation:
    """One broken limit. ``kind`` is ``leg_min``, ``leg_max``, ``axis`` or ``singular``;
    ``index`` is the leg (1-6) or the axis (0-5), and -1 for ``singular``. ``value``, ``limit``
    and ``excess`` are SI (m, rad; the condition number for ``singular``)."""

    kind: str
    index: int
    value: float
    limit: float
    excess: float

    def describe(self) -> str:
        if self.kind in ("leg_min", "leg_max"):
            side = "below" if self.kind == "leg_min" else "above"
            return (f"leg {self.index} length {self.value:.4f} m is {side} its limit "
                    f"{self.limit:.4f} m by {self.excess * 1e3:.1f} mm")
        if self.kind == "axis":
            name = AXES[self.index]
            if _ANGULAR[self.index]:
                return (f"{name} {math.degrees(self.value):.2f} deg is beyond its limit "
                        f"+/-{math.degrees(self.limit):.2f} deg by {math.degrees(self.excess):.2f} deg")
            return (f"{name} {self.value * 1e3:.1f} mm is beyond its limit "
                    f"+/-{self.limit * 1e3:.1f} mm by {self.excess * 1e3:.1f} mm")
        return (f"condition number of J {self.value:.3g} is above the limit {self.limit:g} "
                f"(near a singular pose)")

    __str__ = describe


@dataclass(frozen=True)
class PoseCheck:
    """Result of :func:`check_pose`. True when the pose is inside the workspace."""

    ok: bool
    violations: tuple[Violation, ...]
    leg_lengths_m: np.ndarray
    condition_number: float

    def __bool__(self) -> bool:
        return self.ok

    def describe(self) -> str:
        if self.ok:
            return "inside the workspace"
        return "; ".join(v.describe() for v in self.violations)


@dataclass(frozen=True)
class WorkspaceReport:
    """Result of :func:`check_poses` for N poses. Excesses are zero where a limit holds."""

    ok: np.ndarray  # (N,) bool
    poses: np.ndarray  # (N, 6) the poses checked
    leg_lengths_m: np.ndarray  # (N, 6)
    leg_below_m: np.ndarray  # (N, 6) how far below the lower leg limit
    leg_above_m: np.ndarray  # (N, 6) how far above the upper leg limit
    axis_excess: np.ndarray  # (N, 6) how far beyond the axis limit (m or rad)
    condition_number: np.ndarray  # (N,)
    leg_limits_m: tuple[float, float]
    axis_limits: np.ndarray  # (6,)
    max_condition_number: float

    @property
    def all_ok(self) -> bool:
        return bool(self.ok.all())

    def first_failure(self) -> int | None:
        """Index of the first pose that leaves the workspace, or None."""
        bad = np.flatnonzero(~self.ok)
        return int(bad[0]) if len(bad) else None

    def violations(self, k: int) -> tuple[Violation, ...]:
        """The limits that pose ``k`` breaks, legs first."""
        lo, hi = self.leg_limits_m
        out = []
        for i in range(6):
            if self.leg_below_m[k, i] > 0:
                out.append(Violation("leg_min", i + 1, float(self.leg_lengths_m[k, i]), lo,
                                     float(self.leg_below_m[k, i])))
            if self.leg_above_m[k, i] > 0:
                out.append(Violation("leg_max", i + 1, float(self.leg_lengths_m[k, i]), hi,
                                     float(self.leg_above_m[k, i])))
        for a in range(6):
            if self.axis_excess[k, a] > 0:
                out.append(Violation("axis", a, float(self.poses[k, a]),
                                     float(self.axis_limits[a]), float(self.axis_excess[k, a])))
        if not self.condition_number[k] <= self.max_condition_number:
            out.append(Violation("singular", -1, float(self.condition_number[k]),
                                 self.max_condition_number,
                                 float(self.condition_number[k] - self.max_condition_number)))
        return tuple(out)


def _leg_limits(rig: RigConfig, margin_m: float | None) -> tuple[float, float]:
    margin = rig.workspace.leg_margin_m if margin_m is None else float(margin_m)
    return rig.legs.min_length_m + margin, rig.legs.max_length_m - margin


def check_poses(rig: RigConfig, poses: npt.ArrayLike, margin_m: float | None = None) -> WorkspaceReport:
    """Check N poses (N, 6) at once. ``margin_m`` defaults to ``workspace.leg_margin_m``;
    pass 0 for the bare stroke."""
    poses = _as_poses(poses)
    lo, hi = _leg_limits(rig, margin_m)
    solver = solver_of(rig)
    finite = np.isfinite(poses).all(axis=1)
    y, _ = solver.legs_many(poses)
    cond = np.full(len(poses), np.inf)
    if finite.any():  # SVD fails outright on a NaN row: judge only finite poses by it
        with np.errstate(divide="ignore", invalid="ignore"):
            sv = np.linalg.svd(solver.jacobian_many(poses[finite]), compute_uv=False)
            cond[finite] = sv[:, 0] / sv[:, -1]
    cond = np.where(np.isfinite(cond), cond, np.inf)
    limits = rig.pose_limits.as_array()
    below = np.maximum(lo - y, 0.0)
    above = np.maximum(y - hi, 0.0)
    axis_excess = np.maximum(np.abs(poses) - limits, 0.0)
    finite &= np.isfinite(y).all(axis=1)
    ok = (finite & (below == 0).all(axis=1) & (above == 0).all(axis=1)
          & (axis_excess == 0).all(axis=1) & (cond <= rig.workspace.max_condition_number))
    return WorkspaceReport(ok, poses, y, below, above, axis_excess, cond, (lo, hi), limits,
                           rig.workspace.max_condition_number)


def pose_accepted(rig: RigConfig, pose: np.ndarray) -> np.ndarray | None:
    """The accept path of :func:`check_pose` for one pose, at a streamed setpoint's rate: the
    leg lengths (6,) when the pose passes every check ``check_pose`` makes (finite, legs within
    the stroke less ``workspace.leg_margin_m``, axes within their limits, the Jacobian's
    condition number at most ``workspace.max_condition_number``), else None; then
    ``check_pose`` says why. The same tests on the single-pose solver (one IK with J, one 6x6
    SVD: an order of magnitude cheaper than the batched path, docs/benchmarks.md); tested to
    agree with it."""
    if not (pose.shape == (6,) and np.isfinite(pose).all()):
        return None
    limits = rig.pose_limits.as_array()
    if (np.abs(pose) > limits).any():
        return None
    y, _, J = solver_of(rig).legs_and_jacobian(pose)
    lo, hi = _leg_limits(rig, None)
    if not (np.isfinite(y).all() and y.min() >= lo and y.max() <= hi):
        return None
    sv = np.linalg.svd(J, compute_uv=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = sv[0] / sv[-1]
    if not (np.isfinite(cond) and cond <= rig.workspace.max_condition_number):
        return None
    return y


def pose_refusal(rig: RigConfig, pose: np.ndarray) -> str:
    """Why :func:`pose_accepted` refused ``pose``, in :func:`check_pose`'s words, on the
    single-pose solver: the axes beyond their limits, else the legs beyond the stroke less the
    margin, else the condition number (the first group that fails; ``check_pose`` lists every
    violation). Some 40 us, so that a streamed setpoint's refusal costs what its check costs
    (the batched ``check_pose`` takes 300-500 us); tested to name the same violations."""
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (6,) or not np.isfinite(pose).all():
        return f"a pose is six finite numbers, got {pose.tolist()}"
    limits = rig.pose_limits.as_array()
    over = np.abs(pose) - limits
    found = [Violation("axis", i, float(pose[i]), float(limits[i]), float(over[i]))
             for i in range(6) if over[i] > 0]
    if not found:
        y, _, J = solver_of(rig).legs_and_jacobian(pose)
        lo, hi = _leg_limits(rig, None)
        for i in range(6):
            if not np.isfinite(y[i]):
                return f"leg {i + 1} has no length at this pose"
            if y[i] < lo:
                found.append(Violation("leg_min", i + 1, float(y[i]), lo, float(lo - y[i])))
            elif y[i] > hi:
                found.append(Violation("leg_max", i + 1, float(y[i]), hi, float(y[i] - hi)))
        if not found:
            sv = np.linalg.svd(J, compute_uv=False)
            with np.errstate(divide="ignore", invalid="ignore"):
                cond = float(sv[0] / sv[-1])
            limit = rig.workspace.max_condition_number
            if not (np.isfinite(cond) and cond <= limit):
                found.append(Violation("singular", -1, cond, limit, cond - limit))
    if not found:
        return "inside the workspace"
    return "; ".join(v.describe() for v in found)


def check_pose(rig: RigConfig, pose: npt.ArrayLike, margin_m: float | None = None) -> PoseCheck:
    """Check one pose: which limits it breaks (legs with margin, axes, singularity) and by how
    much. A non-finite pose is refused outright."""
    pose = _as_pose(pose)
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"a pose must be finite, got {pose.tolist()}")
    report = check_poses(rig, pose[None, :], margin_m)
    return PoseCheck(bool(report.ok[0]), report.violations(0), report.leg_lengths_m[0],
                     float(report.condition_number[0]))


def sample_reachable(rig: RigConfig, count: int, seed: int = 0, margin_m: float = 0.0,
                     include_extremes: bool = True) -> np.ndarray:
    """``count`` reachable poses (count, 6): uniform in the box of pose limits, kept where
    :func:`check_poses` accepts them (bare stroke by default). With ``include_extremes``, the
    neutral pose and the reachable single-axis extremes come first (an extreme the stroke cannot
    reach is pulled in until it fits)."""
    rng = np.random.default_rng(seed)
    limits = rig.pose_limits.as_array()
    kept: list[np.ndarray] = []
    if include_extremes:
        extremes = [np.zeros(6)]
        for a in range(6):
            for sign in (1.0, -1.0):
                for frac in (1.0, 0.9, 0.75, 0.5, 0.25):
                    q = np.zeros(6)
                    q[a] = sign * frac * limits[a]
                    if check_poses(rig, q[None], margin_m).ok[0]:
                        extremes.append(q)
                        break
        kept.append(np.array(extremes))
    have = sum(len(k) for k in kept)
    tries = 0
    while have < count:
        tries += 1
        if tries > 200:
            raise RuntimeError("cannot find reachable poses: check the limits and the stroke")
        batch = rng.uniform(-limits, limits, size=(max(4 * (count - have), 256), 6))
        good = batch[check_poses(rig, batch, margin_m).ok]
        kept.append(good)
        have += len(good)
    return np.concatenate(kept)[:count]


def sample_boundary(rig: RigConfig, count: int, seed: int = 0, margin_m: float = 0.0,
                    iterations: int = 30, lattice: bool = True) -> np.ndarray:
    """Poses on the boundary of the reachable workspace: along rays from neutral, the farthest
    pose that :func:`check_poses` accepts, found by bisection to ``2**-iterations`` of the ray.
    ``count`` rays have random directions (uniform, scaled to the pose-limit box); with
    ``lattice``, the 728 rays towards the corners, edges and faces of the box (each axis at
    -1, 0 or +1 of its limit) come first."""
    rng = np.random.default_rng(seed)
    limits = rig.pose_limits.as_array()
    d = rng.normal(size=(count, 6))
    d /= np.abs(d).max(axis=1, keepdims=True)
    if lattice:
        grid = np.array(np.meshgrid(*[[-1.0, 0.0, 1.0]] * 6, indexing="ij")).reshape(6, -1).T
        d = np.concatenate([grid[np.abs(grid).sum(axis=1) > 0], d])
    d *= limits
    count = len(d)
    lo, hi = np.zeros(count), np.ones(count)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        ok = check_poses(rig, d * mid[:, None], margin_m).ok
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    return d * lo[:, None]
