"""Inverse and forward kinematics and the Jacobian (docs/paper-notes.md sections 1 and 2).

Pose ``q = [u, v, w, alpha, beta, gamma]`` relative to neutral, in m and rad. With
``R = Rx Ry Rz`` and ``D = [u, v, w + z0]``:

.. math::

    l_i = R P_i + D - B_i, \\qquad y_i = \\lVert l_i \\rVert, \\qquad n_i = l_i / y_i

    J_i = n_i^T [\\, I_3 \\mid \\partial_\\alpha R\\, P_i \\mid \\partial_\\beta R\\, P_i
          \\mid \\partial_\\gamma R\\, P_i \\,], \\qquad \\dot y = J(q)\\, \\dot q

``q_dot`` holds Euler-angle rates. Forward kinematics solves ``y(q) = y_measured`` by
Newton-Raphson, warm-started; it reports its iteration count and residual and never returns a
pose it did not converge to.

The module functions take a :class:`~stewartd.rig.config.RigConfig` and use its cached
:class:`KinematicsSolver` (:func:`solver_of`). Functions ending in ``_many`` take poses of shape
(N, 6) and are vectorised; the single-pose functions share their formulas
(:mod:`stewartd.rig.geometry`) and are tuned for one call per control cycle.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv

from stewartd.errors import ForwardKinematicsError, SingularPoseError
from stewartd.rig.geometry import (
    rotation_derivative_entries,
    rotation_entries,
    rotation_hessian_entries,
)

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

# Newton steps are capped to keep a far guess from jumping to another assembly mode of the
# platform (m for translation, rad for rotation; larger steps are scaled down, not refused).
_MAX_STEP = np.array([0.1, 0.1, 0.1, 0.2, 0.2, 0.2])
_INF = math.inf
_dot = np.dot  # for the small products of the hot path: less overhead than matmul
#: a chord step must cut the residual |r| at least this much (squared here), or J0^-1 retires
#: (a weaker cut means J has moved on: a Newton step, which refreshes J0^-1, is cheaper than
#: several chord steps, as measured on a quantised paper-angular-like path)
_CHORD_CONTRACTION_SQ = 0.001**2
_ONES3 = np.ones(3)
_ONES3.flags.writeable = False


@dataclass(frozen=True, slots=True)
class ForwardResult:
    """Outcome of one forward-kinematics solve.

    ``residual_m`` is the 2-norm of the leg-length mismatch ``|y(pose) - y_measured|`` at ``pose``
    (so no leg is off by more);
    ``iterations`` counts Newton updates. ``converged`` is True when the residual is within the
    configured tolerance; otherwise ``pose`` is the last iterate and must not be used as a
    measurement.
    """

    pose: np.ndarray
    iterations: int
    residual_m: float
    converged: bool
    reason: str = ""


class KinematicsSolver:
    """Kinematics of one rig, with the joint data laid out for speed.

    Build it once per rig (``solver_of(rig)`` does); it holds no per-call state except the result of
    the last forward solve (``last``), which the control loop's monitoring reads, and that
    solve's final evaluation, which the next warm-started solve starts from (it changes no
    answer, see :meth:`solve_forward`).
    """

    def __init__(self, rig: RigConfig):
        base, plat = rig.joints_m
        self.base_m = np.ascontiguousarray(base, dtype=float)  # (3, 6)
        self.platform_m = np.ascontiguousarray(plat, dtype=float)  # (3, 6)
        self.neutral_height_m = float(rig.neutral_height_m)
        self.tolerance_m = float(rig.kinematics.fk_tolerance_m)
        self.max_iterations = int(rig.kinematics.fk_max_iterations)
        self._offset = -self.base_m.copy()
        self._offset[2] += self.neutral_height_m  # l = R P + [u, v, w]^T + (z0 e_z - B)
        self.neutral_pose = np.zeros(6)
        self.neutral_pose.flags.writeable = False
        self.last: ForwardResult | None = None
        # Forward kinematics' fast path. With M = [R | D | I] (3, 7) and Pbig = [P; 1; offset]
        # (7, 6), the leg vectors are l = M @ Pbig, and the outer products l_ji P_mi that J
        # needs are X = M @ Qc with the constant Qc[c, 6 m + i] = Pbig[c, i] P[m, i] (7, 18).
        self._fk_points = np.ascontiguousarray(
            np.vstack([self.platform_m, np.ones((1, 6)), self._offset]))  # Pbig (7, 6)
        self._fk_outer = np.ascontiguousarray(
            (self._fk_points[:, None, :] * self.platform_m[None, :, :]).reshape(7, 18))  # Qc
        # the last solve's final iterate (a list) and its evaluation (see _fk_legs)
        self._memo: tuple[list[float], tuple[Any, ...]] | None = None
        # the chord's inverse Jacobian (from the last Newton step) and the Newton right-hand
        # side [r | I]
        self._chord: np.ndarray | None = None
        self._rhs = np.asfortranarray(np.hstack([np.zeros((6, 1)), np.eye(6)]))
        # the compiled solve (stewartd.rig.compiled) once use_compiled() has loaded it
        self._compiled: Callable[[np.ndarray, np.ndarray], ForwardResult] | None = None

    @property
    def compiled(self) -> bool:
        """True when :meth:`solve_forward` runs compiled (:meth:`use_compiled`)."""
        return self._compiled is not None

    def use_compiled(self, enable: bool = True) -> bool:
        """Solve the forward kinematics with the compiled kernel of :mod:`stewartd.rig.compiled`
        (numba: the ``fast`` extra). Loads (or compiles, the first time on a machine) the kernel
        and runs it once, so that the first cycle does not. Returns whether it is in use: False
        when numba is not installed or ``enable`` is False (the numpy solve, the reference)."""
        if not enable:
            self._compiled = None
            return False
        try:
            from stewartd.rig import compiled
        except ImportError:
            self._compiled = None
            return False
        kernel = compiled.fk_solve
        P = np.ascontiguousarray(self.platform_m)
        offset = np.ascontiguousarray(self._offset)
        max_step = np.ascontiguousarray(_MAX_STEP)
        tol2 = self.tolerance_m**2
        max_it = self.max_iterations
        reasons = {compiled.CONVERGED: "", compiled.SINGULAR: "the Jacobian is singular at the iterate",
                   compiled.NO_REDUCTION: "no step reduces the residual",
                   compiled.NOT_FINITE: "the residual is not finite"}
        no_convergence = compiled.NO_CONVERGENCE
        sqrt = math.sqrt
        empty = np.empty
        # the kernel's arguments, always of one type (a read-only or strided array would be
        # another numba signature: a compilation inside a cycle)
        t_buf = np.empty(6)
        g_buf = np.empty(6)

        def solve(target: np.ndarray, guess: np.ndarray) -> ForwardResult:
            q = empty(6)
            t_buf[:] = target
            g_buf[:] = guess
            it, rr, code = kernel(P, offset, t_buf, g_buf, tol2, max_it, max_step, q)
            reason = (f"no convergence in {it} iterations" if code == no_convergence
                      else reasons[code])
            return ForwardResult(q, it, sqrt(rr) if rr == rr else _INF, code == 0, reason)

        solve(self.inverse(self.neutral_pose), self.neutral_pose)  # load it now, not in a cycle
        self._compiled = solve
        return True

    # -- single pose -----------------------------------------------------------------------

    @staticmethod
    def _trig(pose: np.ndarray) -> tuple[float, float, float, float, float, float]:
        _, _, _, a, b, g = pose.tolist()
        return math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)

    def _legs_from(self, pose: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Leg vectors l (3, 6) and lengths y (6,) from W, whose first three rows are R P."""
        l = W[:3] + self._offset
        l += pose[:3, None]
        return l, np.sqrt((l * l).sum(axis=0))

    def inverse(self, pose: np.ndarray) -> np.ndarray:
        """Leg lengths y (6,) in m at ``pose`` (an ndarray of shape (6,))."""
        R = np.array(rotation_entries(*self._trig(pose))).reshape(3, 3)
        return self._legs_from(pose, R @ self.platform_m)[1]

    def _legs_with_derivatives(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Leg lengths y (6,), unit leg vectors n (3, 6), and W (12, 6) whose rows 3-11 are
        dR/dtheta_k P: everything J needs, without forming J."""
        trig = self._trig(pose)
        rot = np.array(rotation_entries(*trig) + rotation_derivative_entries(*trig)).reshape(12, 3)
        W = rot @ self.platform_m  # rows 0-2: R P; 3-5: dR/da P; 6-8: dR/db P; 9-11: dR/dg P
        l, y = self._legs_from(pose, W)
        return y, l / y, W

    @staticmethod
    def _jacobian_from(n: np.ndarray, W: np.ndarray) -> np.ndarray:
        JT = np.empty((6, 6))
        JT[:3] = n
        JT[3:] = (W[3:12].reshape(3, 3, 6) * n).sum(axis=1)
        return JT.T

    def legs_and_jacobian(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Leg lengths y (6,), unit leg vectors n (3, 6) and the Jacobian J (6, 6) at ``pose``."""
        y, n, W = self._legs_with_derivatives(pose)
        return y, n, self._jacobian_from(n, W)

    def jacobian(self, pose: np.ndarray) -> np.ndarray:
        """J (6, 6): ``y_dot = J @ q_dot`` with Euler-angle rates in q_dot."""
        return self.legs_and_jacobian(pose)[2]

    def jacobian_and_derivative(self, pose: np.ndarray, pose_rate: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Leg lengths y (6,), J (6, 6) and its time derivative J_dot (6, 6) along ``pose_rate``.

        With ``l_dot_i = D_dot + R_dot P_i`` and ``n_dot = (I - n n^T) l_dot / y``:
        ``J_dot_i = [n_dot_i^T | n_dot_i^T dR_k P_i + n_i^T Hdot_k P_i]``, where
        ``Hdot_k = d/dt(dR/dtheta_k) = sum_m H_km theta_dot_m``.
        """
        trig = self._trig(pose)
        rot = np.array(rotation_entries(*trig) + rotation_derivative_entries(*trig)
                       + rotation_hessian_entries(*trig)).reshape(30, 3)
        W = rot @ self.platform_m  # rows 0-2: R P; 3-11: dR_k P; 12-29: H_km P (aa ab ag bb bg gg)
        l, y = self._legs_from(pose, W)
        n = l / y
        a, b, g = pose_rate[3:].tolist()
        weights = np.array([[a, b, g, 0.0, 0.0, 0.0],
                            [0.0, a, 0.0, b, g, 0.0],
                            [0.0, 0.0, a, 0.0, b, g]])
        dW1 = (weights @ W[12:30].reshape(6, 18)).reshape(3, 3, 6)  # Hdot_k P
        W1 = W[3:12].reshape(3, 3, 6)  # dR_k P
        l_dot = (pose_rate[3:] @ W[3:12].reshape(3, 18)).reshape(3, 6)
        l_dot += pose_rate[:3, None]
        n_dot = (l_dot - n * (n * l_dot).sum(axis=0)) / y
        JdT = np.empty((6, 6))
        JdT[:3] = n_dot
        JdT[3:] = (W1 * n_dot + dW1 * n).sum(axis=1)
        return y, self._jacobian_from(n, W), JdT.T

    def _fk_legs(self, q: list[float]) -> tuple[tuple[Any, ...], np.ndarray, np.ndarray, np.ndarray]:
        """At pose ``q`` (a list): the trig of the angles, M = [R | D | I] (3, 7), a (6, 6)
        buffer whose rows 0-2 hold the leg vectors l = M @ Pbig (rows 3-5 are for
        :meth:`_fk_jacobian_t`), and the leg lengths y (6,)."""
        u, v, w, a, b, g = q
        trig = (math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g))
        r = rotation_entries(*trig)
        M = np.array([r[0], r[1], r[2], u, 1.0, 0.0, 0.0,
                      r[3], r[4], r[5], v, 0.0, 1.0, 0.0,
                      r[6], r[7], r[8], w, 0.0, 0.0, 1.0]).reshape(3, 7)
        buf = np.empty((6, 6))
        l = _dot(M, self._fk_points, out=buf[:3])
        return trig, M, buf, np.sqrt(_dot(_ONES3, l * l))

    def _fk_jacobian_t(self, trig: tuple[Any, ...], M: np.ndarray, buf: np.ndarray, y: np.ndarray) -> np.ndarray:
        """J^T (6, 6) at the pose of :meth:`_fk_legs`. Row k of the rotational part is
        ``n_i . (dR_k P_i) = (1 / y_i) sum_jm dR_k[j, m] l_ji P_mi``: the (3, 9) derivative
        entries times the outer products X = M @ Qc (rows 3 j + m); then every row is divided
        by y (the same J as :meth:`jacobian`, to rounding)."""
        X = _dot(M, self._fk_outer)  # (3, 18) = [j, (m, i)]
        _dot(np.array(rotation_derivative_entries(*trig)).reshape(3, 9), X.reshape(9, 6),
             out=buf[3:])
        return buf / y

    def solve_forward(self, lengths, guess=None) -> ForwardResult:
        """Newton-Raphson on ``f(q) = y(q) - lengths = 0`` from ``guess`` (default: neutral).

        Each iteration solves ``J dq = f`` at the current iterate. A step that does not reduce
        ``|f|`` is halved (up to 12 times), and steps are capped (``_MAX_STEP``), so that a poor
        guess does not run off to another assembly mode of the platform. From a warm start one
        control period away, two iterations reach 1e-13 m.

        Stops when ``|f|_2 <= fk_tolerance_m`` (so every leg is within it), after
        ``fk_max_iterations`` updates, or when J is singular. Never raises for a failed solve:
        the result says so and carries the last iterate.

        Cost (the monitoring FK of every control cycle, warm-started from the last pose): the
        solver keeps its evaluation (leg vectors and lengths) of the last solve's final
        iterate, so a guess equal to that pose (the loop's warm start) needs no evaluation, and
        when the lengths have not changed either (the quantised LVDTs often do not: about 40 %
        of the cycles on paper-angular) the solve is one residual; J is formed only where
        another step is needed, never at the final iterate; the linear solve is LAPACK's dgesv
        called directly (numpy's ``linalg.solve`` is the same routine behind 3 us of checks).
        A warm start from that iterate takes *chord* steps first (``q -= J0^-1 r``, J0^-1 from
        the last Newton step, which solves for it with its step in one factorisation): one
        evaluation and one 6x6 product a step instead of J, a factorisation and an evaluation;
        a step that does not cut ``|r|`` a thousandfold retires J0^-1 and Newton takes over. The answer
        is the same to the tolerance (the iterates differ: a cold solve of the same lengths
        lands within ``fk_tolerance_m`` of it).
        """
        target = np.asarray(lengths, dtype=float)
        t_l = target.tolist() if target.shape == (6,) else None
        # six finite positive numbers; the sum is NaN when any entry is
        if t_l is None or not (min(t_l) > 0.0 and max(t_l) < _INF and sum(t_l) == sum(t_l)):
            result = ForwardResult(np.full(6, np.nan), 0, math.inf, False,
                                   f"leg lengths must be six finite positive numbers, got {target!r}")
            self.last = result
            return result
        q = self.neutral_pose if guess is None else np.asarray(guess, dtype=float)
        q_l = q.tolist() if q.shape == (6,) else None
        memo = self._memo
        memo_hit = memo is not None and memo[0] == q_l  # a pose in the memo is finite
        if not memo_hit and (q_l is None or not (max(q_l) < _INF and min(q_l) > -_INF
                                                 and sum(q_l) == sum(q_l))):
            q = self.neutral_pose  # a useless guess: start from neutral (q is never modified)
            q_l = [0.0] * 6
        if self._compiled is not None:  # the same iteration, compiled (use_compiled)
            result = self.last = self._compiled(target, q)
            return result
        if memo_hit:
            assert memo is not None  # memo_hit says so
            trig, M, buf, y = memo[1]  # y(q) from the last solve's final iterate
        else:
            assert q_l is not None  # a useless guess was replaced above
            trig, M, buf, y = self._fk_legs(q_l)
        tol2 = self.tolerance_m**2
        r = y - target
        rr = float(r @ r)
        it = 0
        reason = ""
        # Chord steps first, from the last solve's final iterate: q -= J0^-1 r with the
        # inverse Jacobian kept from a recent Newton step (J changes little over a control
        # period), one evaluation a step and no J, no factorisation. A step that does not cut
        # |r| by _CHORD_CONTRACTION_SQ's root retires J0^-1; Newton goes on from the best iterate.
        jinv = self._chord if memo_hit else None
        while rr > tol2 and jinv is not None and it < self.max_iterations:
            dq = _dot(jinv, r)
            q_new = q - dq
            trig_new, M_new, buf_new, y_new = self._fk_legs(q_new.tolist())
            r_new = y_new - target
            rr_new = float(r_new @ r_new)
            good = rr_new <= tol2 or rr_new < _CHORD_CONTRACTION_SQ * rr
            if not good:
                jinv = self._chord = None
                if not rr_new < rr:  # also NaN: not taken
                    break
            q, r, rr, trig, M, buf, y = q_new, r_new, rr_new, trig_new, M_new, buf_new, y_new
            it += 1
        while rr > tol2:
            if it >= self.max_iterations:
                reason = f"no convergence in {it} iterations"
                break
            # J dq = r and J X = I in one factorisation: X is the chord's next J0^-1
            rhs = self._rhs
            rhs[:, 0] = r
            lu_piv_dq_info = _dgesv(self._fk_jacobian_t(trig, M, buf, y).T, rhs)
            if lu_piv_dq_info[3] != 0:
                reason = "the Jacobian is singular at the iterate"
                break
            sol = lu_piv_dq_info[2]
            self._chord = np.ascontiguousarray(sol[:, 1:])
            dq = sol[:, 0].copy()
            if rr > 1e-6:  # only a residual above 1 mm can ask for a step near the cap
                worst = float(np.max(np.abs(dq) / _MAX_STEP))
                if worst > 1.0:
                    dq /= worst
            q_new = q - dq
            trig_new, M_new, buf_new, y_new = self._fk_legs(q_new.tolist())
            r_new = y_new - target
            rr_new = float(r_new @ r_new)
            halvings = 0
            while not rr_new < rr and halvings < 12:  # also catches NaN
                dq *= 0.5
                halvings += 1
                q_new = q - dq
                trig_new, M_new, buf_new, y_new = self._fk_legs(q_new.tolist())
                r_new = y_new - target
                rr_new = float(r_new @ r_new)
            if not rr_new < rr:
                reason = "no step reduces the residual"
                break
            q, r, rr, trig, M, buf, y = q_new, r_new, rr_new, trig_new, M_new, buf_new, y_new
            it += 1
        if it == 0:
            q = q.copy()  # never hand back the caller's guess or the shared neutral pose
        converged = rr <= tol2
        if not converged and not reason:
            reason = "the residual is not finite"
        result = ForwardResult(q, it, math.sqrt(rr) if rr == rr else math.inf, converged, reason)
        self.last = result
        # the evaluation at q: M, l (buf[:3]) and y are never modified after this (buf[3:] is
        # rewritten, to the same values, if J is formed at q)
        self._memo = (q.tolist(), (trig, M, buf, y))
        return result

    # -- many poses --------------------------------------------------------------------------

    def _rot_many(self, poses: np.ndarray, order: int) -> np.ndarray:
        a, b, g = poses[:, 3], poses[:, 4], poses[:, 5]
        trig = (np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(g), np.sin(g))
        entries = rotation_entries(*trig)
        if order >= 1:
            entries += rotation_derivative_entries(*trig)
        return np.stack(entries, axis=-1).reshape(len(poses), -1, 3)

    def legs_many(self, poses) -> tuple[np.ndarray, np.ndarray]:
        """Leg lengths (N, 6) and unit leg vectors (N, 3, 6) for poses (N, 6)."""
        poses = _as_poses(poses)
        W = self._rot_many(poses, 0) @ self.platform_m
        l = W + self._offset + poses[:, :3, None]
        y = np.sqrt(np.einsum("nji,nji->ni", l, l))
        return y, l / y[:, None, :]

    def jacobian_many(self, poses) -> np.ndarray:
        """Jacobians (N, 6, 6) for poses (N, 6)."""
        poses = _as_poses(poses)
        W = self._rot_many(poses, 1) @ self.platform_m  # (N, 12, 6)
        l = W[:, :3] + self._offset + poses[:, :3, None]
        n = l / np.sqrt(np.einsum("nji,nji->ni", l, l))[:, None, :]
        J = np.empty((len(poses), 6, 6))
        J[:, :, :3] = np.swapaxes(n, 1, 2)
        J[:, :, 3:] = np.einsum("nkji,nji->nik", W[:, 3:].reshape(-1, 3, 3, 6), n)
        return J


def _as_poses(poses) -> np.ndarray:
    arr = np.asarray(poses, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"poses must have shape (N, 6), got {arr.shape}")
    return arr


def _as_pose(pose) -> np.ndarray:
    arr = np.asarray(pose, dtype=float)
    if arr.shape != (6,):
        raise ValueError(f"a pose is six numbers [u, v, w, alpha, beta, gamma], got shape {arr.shape}")
    return arr


def solver_of(rig: RigConfig) -> KinematicsSolver:
    """The rig's :class:`KinematicsSolver` (preallocated, reused): built on the first call and
    kept on the rig (``RigConfig.derived``), so that every caller shares one."""
    return rig.derived("solver", KinematicsSolver)


# -- module API (names used by the acceptance harness) -------------------------------------


def inverse(rig: RigConfig, pose) -> np.ndarray:
    """Inverse kinematics: the six leg lengths (m) at ``pose``."""
    return solver_of(rig).inverse(_as_pose(pose))


def jacobian(rig: RigConfig, pose) -> np.ndarray:
    """The analytic Jacobian J (6, 6) of docs/paper-notes.md section 2 at ``pose``."""
    return solver_of(rig).jacobian(_as_pose(pose))


def jacobian_derivative(rig: RigConfig, pose, pose_rate) -> np.ndarray:
    """dJ/dt (6, 6) at ``pose`` moving at ``pose_rate`` (Euler-angle rates)."""
    return solver_of(rig).jacobian_and_derivative(_as_pose(pose), _as_pose(pose_rate))[2]


def solve_forward(rig: RigConfig, lengths, guess=None) -> ForwardResult:
    """Forward kinematics with its status; never raises for a failed solve."""
    return solver_of(rig).solve_forward(lengths, guess)


def forward(rig: RigConfig, lengths, guess=None) -> np.ndarray:
    """Forward kinematics: the pose whose leg lengths are ``lengths``, by Newton-Raphson from
    ``guess`` (default: the neutral pose). Raises :class:`ForwardKinematicsError` when the solve
    does not converge to the configured tolerance; the error carries iterations and residual."""
    result = solver_of(rig).solve_forward(lengths, guess)
    if not result.converged:
        raise ForwardKinematicsError(
            f"forward kinematics failed: {result.reason}", result.iterations, result.residual_m,
            result.pose)
    return result.pose


def inverse_many(rig: RigConfig, poses) -> np.ndarray:
    """Leg lengths (N, 6) for poses (N, 6)."""
    return solver_of(rig).legs_many(poses)[0]


def jacobian_many(rig: RigConfig, poses) -> np.ndarray:
    """Jacobians (N, 6, 6) for poses (N, 6)."""
    return solver_of(rig).jacobian_many(poses)


def inverse_jacobian(J: np.ndarray) -> np.ndarray:
    """J^-1, refusing a singular J with :class:`SingularPoseError`."""
    try:
        Jinv = np.linalg.inv(J)
    except np.linalg.LinAlgError:
        raise SingularPoseError("the Jacobian is singular at this pose") from None
    if not math.isfinite(Jinv.sum()):
        raise SingularPoseError("the Jacobian is singular at this pose")
    return Jinv
