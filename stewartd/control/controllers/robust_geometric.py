"""Robust control law 2, geometry-dependent Lyapunov function (docs/paper-notes.md section 7).

``u = -Kp1 e - Kv1 e_dot + p1``, ``mu1 = (e_dot + S1 e) rho1``; ``p1 = -(mu1/|mu1|) rho1`` if
``|mu1| > eps1`` else ``-(mu1/eps1) rho1``. No inverse inertia at run time: the cheap one.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from stewartd.control.controllers.base import Controller, boundary_layer

if TYPE_CHECKING:
    from stewartd.control.design import Design


class RobustGeometricController(Controller):
    name = "robust-geometric"
    needs_design = True
    design: Design  # needs_design: Controller refuses None

    def __init__(self, rig, design=None):
        super().__init__(rig, design)
        c = rig.controller
        self.kp, self.kv, self.s1, self.eps1 = c.kp_n_m, c.kv_n_s_m, c.s1_per_s, c.eps1
        self._e = np.zeros(6)
        self._ed = np.zeros(6)

    def _force(self, y, y_dot, y_d, y_dot_d, y_ddot_d):
        # the same operations as -kp e - kv e_dot + p1(mu1 = (e_dot + s1 e) rho1), in buffers
        e = np.subtract(y, y_d, out=self._e)
        ed = np.subtract(y_dot, y_dot_d, out=self._ed)
        rho1 = self.design.rho1(math.sqrt(float(e @ e)), math.sqrt(float(ed @ ed)))
        mu1 = self.s1 * e
        mu1 += ed
        mu1 *= rho1
        u = -self.kp * e
        u -= self.kv * ed
        u += boundary_layer(mu1, self.eps1, rho1)
        return u

    def _kernel(self, compiled):
        kernel = compiled.robust_geometric
        d = self.design
        args = tuple(float(x) for x in (self.kp, self.kv, self.s1, self.eps1, d.sigma_hi, d.a_max,
                                        d.s1, d.kappa1, d.v_max, d.v_phys, d.g1_max,
                                        self.force_scale_n_per_v, self._lo, self._hi))
        (kp, kv, s1, eps1, sigma_hi, a_max, d_s1, kappa1, v_max, v_phys, g1_max,
         scale, lo, hi) = args
        e, ed, u, force, volts = self._e, self._ed, np.zeros(6), self.force_n, self.volts

        def step(y, y_dot, y_d, y_dot_d, y_ddot_d):
            return kernel(y, y_dot, y_d, y_dot_d, kp, kv, s1, eps1, sigma_hi, a_max, d_s1,
                          kappa1, v_max, v_phys, g1_max, scale, lo, hi, e, ed, u, force, volts)

        return step
