"""The controller interface: linkspace quantities in, six valve volts out.

``update(y, y_dot, y_d, y_dot_d, y_ddot_d)`` takes the measured leg lengths, the estimated
leg velocities and the desired leg trajectory (m, m/s, m/s^2); a controller fills only
``_force`` (leg forces in N, positive extends, the paper's u). The base class maps force to
volts by the force scale (docs/paper-notes.md section 8: the paper treats the valve voltage as
proportional to force), refuses non-finite output (nulls the valves and counts it), clips to
the DA range and counts the cycles spent saturated. Controllers know nothing of I/O, clocks or
processes. A law that needs the measured chamber pressures says so (``uses_pressures``) and
reads them from the loop's buffer, bound once (``bind_pressures``).

A law may have a compiled form (:mod:`stewartd.control.compiled`, numba: the ``fast`` extra):
``use_compiled()`` asks the law's ``_kernel`` hook for it, and ``update`` then makes one kernel
call (the force and the output stage together) instead of the numpy code, which stays the
reference. The kernel reads the gains and the design when ``use_compiled`` is called;
``with_design`` makes the law with another design and keeps the choice.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    from stewartd.control.design import Design
    from stewartd.rig.config import RigConfig


class Controller(ABC):
    name: ClassVar[str] = "abstract"
    needs_design: ClassVar[bool] = False
    #: the law reads the measured pressures: the loop hands it a reference to its own (14,)
    #: buffer once (``bind_pressures``), which it rewrites in place each cycle before
    #: ``update``; ``update`` itself takes no pressures (no argument, no copy a cycle)
    uses_pressures: ClassVar[bool] = False
    #: the bound buffer: A1, B1, ..., A6, B6, supply, return in Pa gauge, NaN where the rig has
    #: no transducer (None until bound; read only)
    pressures_pa: np.ndarray | None = None

    def __init__(self, rig: RigConfig, design: Design | None = None):
        if self.needs_design and design is None:
            raise ValueError(f"controller {self.name} needs a design (stewartd.control.design.compute_design)")
        self.rig = rig
        self.design = design
        self.dt_s = 1.0 / rig.loop.rate_hz
        self.force_scale_n_per_v = rig.force_scale_n_per_v
        self._lo, self._hi = rig.io.da_range_v
        self.cycles = 0
        self.saturated_cycles = 0
        self.nonfinite_cycles = 0
        self.saturated = False  # the last cycle had a valve at a rail
        self.force_n = np.zeros(6)
        self.volts = np.zeros(6)
        self._fast = None  # the compiled step (use_compiled), else the numpy code below

    def use_compiled(self, enable: bool = True) -> bool:
        """Run ``update`` as one compiled kernel call where the law has one (``_kernel``) and
        numba is installed; False (the numpy code, the reference) otherwise or when ``enable``
        is False. The kernel takes the gains and the design as they are now."""
        self._fast = None
        if enable and self.force_scale_n_per_v > 0:
            try:
                from stewartd.control import compiled
            except ImportError:
                return False
            self._fast = self._kernel(compiled)
        return self._fast is not None

    @property
    def compiled(self) -> bool:
        """True when ``update`` runs the compiled kernel (:meth:`use_compiled`)."""
        return self._fast is not None

    def with_design(self, design: Design | None) -> Controller:
        """The same law and gains with another design (a run's own), compiled if this one is."""
        law = type(self)(self.rig, design)
        law.use_compiled(self.compiled)
        return law

    def _kernel(self, compiled):
        """The law's compiled step ``step(y, y_dot, y_d, y_dot_d, y_ddot_d) -> status``
        (``compiled.OK``, ``SATURATED`` or ``NONFINITE``), writing ``force_n`` and ``volts``
        as ``update`` does; None where the law has no compiled form."""
        return None

    def bind_pressures(self, pressures_pa: np.ndarray) -> None:
        """Keep a reference to the loop's pressure buffer (called by the loop for a law with
        ``uses_pressures``; the buffer must be rewritten in place, never replaced)."""
        self.pressures_pa = pressures_pa

    @abstractmethod
    def _force(self, y, y_dot, y_d, y_dot_d, y_ddot_d) -> np.ndarray:
        """Leg forces (N) for this cycle."""

    def update(self, y, y_dot, y_d, y_dot_d, y_ddot_d) -> np.ndarray:
        fast = self._fast
        if fast is not None:
            status = fast(y, y_dot, y_d, y_dot_d, y_ddot_d)
            self.cycles += 1
            if status == 0:
                self.saturated = False
            elif status == 1:
                self.saturated = True
                self.saturated_cycles += 1
            else:  # non-finite: the kernel has nulled force_n and volts
                self.nonfinite_cycles += 1
                self.saturated = False
            return self.volts
        u = self._force(y, y_dot, y_d, y_dot_d, y_ddot_d)
        self.cycles += 1
        u_l = u.tolist()  # six Python floats: cheaper to scan than numpy reductions
        if not all(map(math.isfinite, u_l)):
            self.nonfinite_cycles += 1
            self.force_n[:] = 0.0
            self.volts[:] = 0.0
            self.saturated = False
            return self.volts
        self.force_n[:] = u
        scale = self.force_scale_n_per_v
        volts = np.divide(u, scale, out=self.volts)
        lo, hi = self._lo, self._hi
        if scale > 0:
            # dividing by a positive number keeps the order: the extreme volts are the extreme
            # forces divided, so saturation is known without another pass over the array
            v_max, v_min = max(u_l) / scale, min(u_l) / scale
        else:
            v_max, v_min = volts.max(), volts.min()
        self.saturated = bool(v_max >= hi or v_min <= lo)
        if self.saturated:
            self.saturated_cycles += 1
            np.maximum(volts, lo, out=volts)  # clip to the DA range (only a saturated cycle
            np.minimum(volts, hi, out=volts)  # has anything outside it)
        return self.volts

    @property
    def saturated_fraction(self) -> float:
        return self.saturated_cycles / self.cycles if self.cycles else 0.0


def boundary_layer(mu: np.ndarray, eps: float, rho: float) -> np.ndarray:
    """The paper's switching term: ``-(mu/|mu|) rho`` outside the layer ``|mu| <= eps``,
    ``-(mu/eps) rho`` inside it (eq. 26, 42 as corrected in docs/paper-notes.md)."""
    norm = math.sqrt(float(mu @ mu))
    if norm > eps:
        return -(rho / norm) * mu
    return -(rho / eps) * mu
