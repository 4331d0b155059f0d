"""Compiled forward kinematics for the control cycle (numba): the optional accelerator.

The control loop solves the forward kinematics of the measured leg lengths every cycle, for
the supervisor's angle limits and the telemetry. In numpy that is a few dozen calls of about a
microsecond each (``KinematicsSolver.solve_forward``); compiled, the same Newton iteration is
a few microseconds in all. The numpy solver stays the reference: this module is used only when
numba is installed (the ``fast`` extra, which ``sil`` and ``dev`` include) and the solver is
told to (:meth:`~stewartd.rig.kinematics.KinematicsSolver.use_compiled`, which
``stewartd.runtime.assembly.assemble`` calls), and the tests hold the two to the same answers.

The formulas are :mod:`stewartd.rig.geometry`'s, compiled as they are (one formula for every
path). The iteration is the numpy solver's Newton-Raphson: ``J dq = y(q) - lengths``, a step
scaled down to ``max_step`` while the residual is above 1 mm, halved up to 12 times until it
reduces the residual, and the same stopping rules (tolerance, iteration count, a singular J: an
exactly zero pivot, as LAPACK's dgesv reports, a step that reduces nothing). It takes no chord
steps: a compiled Newton step costs less than the chord's bookkeeping would save.

Importing this module imports numba; nothing in stewartd imports it unless asked for.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from stewartd.rig.geometry import rotation_derivative_entries, rotation_entries

#: outcome codes of :func:`fk_solve` (``KinematicsSolver`` turns them into its reasons)
CONVERGED, NO_CONVERGENCE, SINGULAR, NO_REDUCTION, NOT_FINITE = range(5)

_rot = njit(cache=True, inline="always")(rotation_entries)
_drot = njit(cache=True, inline="always")(rotation_derivative_entries)


@njit(cache=True, nogil=True)
def _legs(q, P, offset, legs, y):
    """Leg vectors (3, 6) and lengths y (6,) at pose q."""
    ca, sa = np.cos(q[3]), np.sin(q[3])
    cb, sb = np.cos(q[4]), np.sin(q[4])
    cg, sg = np.cos(q[5]), np.sin(q[5])
    r = _rot(ca, sa, cb, sb, cg, sg)
    for i in range(6):
        px, py, pz = P[0, i], P[1, i], P[2, i]
        s = 0.0
        for j in range(3):
            v = r[3 * j] * px + r[3 * j + 1] * py + r[3 * j + 2] * pz + q[j] + offset[j, i]
            legs[j, i] = v
            s += v * v
        y[i] = np.sqrt(s)


@njit(cache=True, nogil=True)
def _residual(y, target, res):
    rr = 0.0
    for i in range(6):
        d = y[i] - target[i]
        res[i] = d
        rr += d * d
    return rr


@njit(cache=True, nogil=True)
def _jacobian(q, P, legs, y, J):
    """J (6, 6) at q from the leg vectors of :func:`_legs`: row i is
    ``n_i^T [I | dR_a P_i | dR_b P_i | dR_g P_i]``."""
    ca, sa = np.cos(q[3]), np.sin(q[3])
    cb, sb = np.cos(q[4]), np.sin(q[4])
    cg, sg = np.cos(q[5]), np.sin(q[5])
    d = _drot(ca, sa, cb, sb, cg, sg)
    for i in range(6):
        inv = 1.0 / y[i]
        n0, n1, n2 = legs[0, i] * inv, legs[1, i] * inv, legs[2, i] * inv
        J[i, 0] = n0
        J[i, 1] = n1
        J[i, 2] = n2
        px, py, pz = P[0, i], P[1, i], P[2, i]
        for k in range(3):
            b = 9 * k
            w0 = d[b] * px + d[b + 1] * py + d[b + 2] * pz
            w1 = d[b + 3] * px + d[b + 4] * py + d[b + 5] * pz
            w2 = d[b + 6] * px + d[b + 7] * py + d[b + 8] * pz
            J[i, 3 + k] = n0 * w0 + n1 * w1 + n2 * w2


@njit(cache=True, nogil=True)
def _solve6(A, b, x):
    """x = A^-1 b by Gaussian elimination with partial pivoting (A and b are overwritten);
    False when a pivot is exactly zero (LAPACK dgesv's ``info > 0``)."""
    for c in range(6):
        p = c
        big = abs(A[c, c])
        for r in range(c + 1, 6):
            v = abs(A[r, c])
            if v > big:
                big = v
                p = r
        if big == 0.0:
            return False
        if p != c:
            for k in range(6):
                t = A[c, k]
                A[c, k] = A[p, k]
                A[p, k] = t
            t = b[c]
            b[c] = b[p]
            b[p] = t
        inv = 1.0 / A[c, c]
        for r in range(c + 1, 6):
            f = A[r, c] * inv
            if f != 0.0:
                for k in range(c + 1, 6):
                    A[r, k] -= f * A[c, k]
                b[r] -= f * b[c]
    for c in range(5, -1, -1):
        s = b[c]
        for k in range(c + 1, 6):
            s -= A[c, k] * x[k]
        x[c] = s / A[c, c]
    return True


@njit(cache=True, nogil=True)
def fk_solve(P, offset, target, guess, tol2, max_iterations, max_step, q):
    """Newton-Raphson on ``y(q) = target`` from ``guess``; the final iterate goes into ``q``
    (6,). Returns ``(iterations, squared residual, outcome code)``."""
    legs = np.empty((3, 6))
    y = np.empty(6)
    res = np.empty(6)
    J = np.empty((6, 6))
    dq = np.empty(6)
    b = np.empty(6)
    q_new = np.empty(6)
    l_new = np.empty((3, 6))
    y_new = np.empty(6)
    res_new = np.empty(6)
    for k in range(6):
        q[k] = guess[k]
    _legs(q, P, offset, legs, y)
    rr = _residual(y, target, res)
    it = 0
    code = CONVERGED
    while rr > tol2:
        if it >= max_iterations:
            code = NO_CONVERGENCE
            break
        _jacobian(q, P, legs, y, J)
        for k in range(6):
            b[k] = res[k]
        if not _solve6(J, b, dq):
            code = SINGULAR
            break
        if rr > 1e-6:  # only a residual above 1 mm can ask for a step near the cap
            worst = 0.0
            for k in range(6):
                v = abs(dq[k]) / max_step[k]
                if v > worst:
                    worst = v
            if worst > 1.0:
                for k in range(6):
                    dq[k] /= worst
        for k in range(6):
            q_new[k] = q[k] - dq[k]
        _legs(q_new, P, offset, l_new, y_new)
        rr_new = _residual(y_new, target, res_new)
        halvings = 0
        while not rr_new < rr and halvings < 12:  # also catches NaN
            halvings += 1
            for k in range(6):
                dq[k] *= 0.5
                q_new[k] = q[k] - dq[k]
            _legs(q_new, P, offset, l_new, y_new)
            rr_new = _residual(y_new, target, res_new)
        if not rr_new < rr:
            code = NO_REDUCTION
            break
        for k in range(6):
            q[k] = q_new[k]
            y[k] = y_new[k]
            res[k] = res_new[k]
            for j in range(3):
                legs[j, k] = l_new[j, k]
        rr = rr_new
        it += 1
    if code == CONVERGED and not rr <= tol2:
        code = NOT_FINITE
    return it, rr, code
