"""Robust control law 1, quadratic Lyapunov function (docs/paper-notes.md section 6, eq. 24-27).

``u = -K z + p`` with ``z = [e, e_dot]``, ``K = [Kp, Kv]``; ``mu = B_bar^T P z rho_bar``;
``p = -(mu / |mu|) rho_bar`` if ``|mu| > eps`` else ``-(mu / eps) rho_bar``. P solves
``P A_bar + A_bar^T P = -Q`` once, in the design; ``rho_bar(e, e_dot)`` is the design's bound.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from stewartd.control.controllers.base import Controller, boundary_layer

if TYPE_CHECKING:
    from stewartd.control.design import Design


class RobustLyapunovController(Controller):
    name = "robust-lyapunov"
    needs_design = True
    design: Design  # needs_design: Controller refuses None

    def __init__(self, rig, design=None):
        super().__init__(rig, design)
        if not design.assumption2:
            raise ValueError(f"robust-lyapunov needs Assumption 2 (lambda_E < 1); the design "
                             f"over {design.region} has lambda_E = {design.lambda_E:.3f}")
        self.K = design.K
        self.BtP = design.PB.T.copy()  # B_bar^T P (6, 12)
        self.eps = rig.controller.eps
        self._z = np.zeros(12)
        self._e = self._z[:6]
        self._ed = self._z[6:]

    def _force(self, y, y_dot, y_d, y_dot_d, y_ddot_d):
        z = self._z
        np.subtract(y, y_d, out=self._e)
        ed = np.subtract(y_dot, y_dot_d, out=self._ed)
        rho_bar = self.design.rho_bar(math.sqrt(float(ed @ ed)))
        mu = self.BtP @ z
        mu *= rho_bar
        u = self.K @ z
        np.negative(u, out=u)
        u += boundary_layer(mu, self.eps, rho_bar)
        return u

    def _kernel(self, compiled):
        kernel = compiled.robust_lyapunov
        d = self.design
        K, BtP = np.ascontiguousarray(self.K, dtype=float), np.ascontiguousarray(self.BtP, dtype=float)
        (eps, m1_norm, a_max, g_max, kappa, v_max, v_phys, one_minus_lambda, scale, lo, hi) = (
            float(x) for x in (self.eps, d.M1_bar_norm, d.a_max, d.g_max, d.kappa, d.v_max,
                               d.v_phys, 1.0 - d.lambda_E, self.force_scale_n_per_v,
                               self._lo, self._hi))
        z, u, force, volts = self._z, np.zeros(6), self.force_n, self.volts

        def step(y, y_dot, y_d, y_dot_d, y_ddot_d):
            return kernel(y, y_dot, y_d, y_dot_d, K, BtP, eps, m1_norm, a_max, g_max, kappa,
                          v_max, v_phys, one_minus_lambda, scale, lo, hi, z, u, force, volts)

        return step
