"""Linkspace PD: ``u = -Kp e - Kv e_dot`` (the baseline of the paper's Figs. 6 and 8)."""

from __future__ import annotations

from stewartd.control.controllers.base import Controller


class PDController(Controller):
    name = "pd"

    def __init__(self, rig, design=None):
        super().__init__(rig, design)
        self.kp = rig.controller.kp_n_m
        self.kv = rig.controller.kv_n_s_m

    def _force(self, y, y_dot, y_d, y_dot_d, y_ddot_d):
        return -self.kp * (y - y_d) - self.kv * (y_dot - y_dot_d)
