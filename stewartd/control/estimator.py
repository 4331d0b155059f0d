"""Leg velocity from the quantised LVDT signal: the rig has no velocity sensor.

``filtered-derivative`` (the default): a second-order low-pass on each leg length,
``y_f'' = w^2 (y - y_f) - 2 zeta w y_f'``, whose state ``y_f'`` is the velocity estimate. It is
discretised exactly (zero-order hold, matrix exponential computed once), so it is stable at any
loop rate. Why this and not an observer: it needs no model of the plant (the valve's flow gain
and the load vary with the payload and the supply pressure), its lag is known in closed form
(about ``2 zeta / w`` = 9 ms at 25 Hz, 0.7071) and it rolls the quantisation noise off at
40 dB/decade. One AD step of the LVDT is 0.195 mm: differenced raw at 1 kHz that is a
0.195 m/s spike, which the paper's Kv = 2e5 N s/m turns into 39 kN (8 V) on the valve;
``raw-difference`` is kept to show exactly that.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import expm

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


class VelocityEstimator:
    """Per-leg velocity estimate; ``update(y)`` once per cycle with the measured lengths. The
    returned array is the estimator's own buffer, overwritten each cycle: copy to keep it."""

    def __init__(self, rig: RigConfig, dt_s: float | None = None):
        cfg = rig.estimator
        self.kind = cfg.kind
        self.dt_s = 1.0 / rig.loop.rate_hz if dt_s is None else dt_s
        w = 2 * math.pi * cfg.cutoff_hz
        z = cfg.damping
        A = np.array([[0.0, 1.0], [-w * w, -2 * z * w]])
        Bc = np.array([0.0, w * w])
        # exact ZOH discretisation of x' = A x + B y
        big = np.zeros((3, 3))
        big[:2, :2] = A * self.dt_s
        big[:2, 2] = Bc * self.dt_s
        E = expm(big)
        self._phi = E[:2, :2].copy()
        self._gamma = E[:2, 2].copy()
        self._gamma_col = self._gamma[:, None].copy()  # (2, 1): gamma y^T without np.outer
        self._x = np.zeros((2, 6))
        self._prev: np.ndarray | None = None
        self.velocity_m_s = np.zeros(6)
        self._fast: Callable[..., object] | None = None  # the compiled filter step (use_compiled)

    def use_compiled(self, enable: bool = True) -> bool:
        """Run the filtered derivative as one compiled call (:mod:`stewartd.control.compiled`,
        numba) instead of numpy's two products; False (numpy, the reference) where numba is
        not installed, ``enable`` is False or the kind is ``raw-difference``."""
        self._fast = None
        if enable and self.kind == "filtered-derivative":
            try:
                from stewartd.control.compiled import estimator_step
            except ImportError:
                return False
            self._x = np.ascontiguousarray(self._x)
            self._fast = estimator_step
        return self._fast is not None

    @property
    def compiled(self) -> bool:
        return self._fast is not None

    def reset(self, y: np.ndarray) -> None:
        self._x[0] = y
        self._x[1] = 0.0
        self._prev = np.array(y, dtype=float)
        self.velocity_m_s[:] = 0.0

    def update(self, y: np.ndarray) -> np.ndarray:
        if self._prev is None:
            self.reset(y)
            return self.velocity_m_s
        fast = self._fast
        if fast is not None:  # the same filter step, compiled, in place (use_compiled)
            fast(self._phi, self._gamma, self._x, y, self.velocity_m_s)
            return self.velocity_m_s  # (_prev is only the raw difference's: not kept here)
        if self.kind == "raw-difference":
            self.velocity_m_s[:] = (y - self._prev) / self.dt_s
        else:
            x = self._phi @ self._x
            x += self._gamma_col * y  # np.outer(gamma, y), the same products
            self._x = x
            self.velocity_m_s[:] = x[1]
        self._prev[:] = y
        return self.velocity_m_s
