"""Robust control law 2, geometry-dependent Lyapunov function (PAPER-NOTES section 7).

``u = -Kp1 e - Kv1 e_dot + p1``, ``mu1 = (e_dot + S1 e) rho1``; ``p1 = -(mu1/|mu1|) rho1`` if
``|mu1| > eps1`` else ``-(mu1/eps1) rho1``. No inverse inertia at run time: the cheap one.
"""

from __future__ import annotations

import math

from stewartd.controllers.base import Controller, boundary_layer


class RobustGeometricController(Controller):
    name = "robust-geometric"
    needs_design = True

    def __init__(self, rig, design=None):
        super().__init__(rig, design)
        c = rig.controller
        self.kp, self.kv, self.s1, self.eps1 = c.kp_n_m, c.kv_n_s_m, c.s1_per_s, c.eps1

    def _force(self, y, y_dot, y_d, y_dot_d, y_ddot_d):
        e = y - y_d
        ed = y_dot - y_dot_d
        rho1 = self.design.rho1(math.sqrt(float(e @ e)), math.sqrt(float(ed @ ed)))
        mu1 = (ed + self.s1 * e) * rho1
        return -self.kp * e - self.kv * ed + boundary_layer(mu1, self.eps1, rho1)
