"""AD volts to physical quantities, by the rig's I/O ranges (the inverse of what a board's
converters and transducers do). The loop uses this on every read; nothing here knows the plant.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


class ChannelMap:
    """AD volts to leg lengths and the 14 pressures by the rig's channel layout
    (``rig.channel_layout``); a pressure the rig does not measure is NaN."""

    def __init__(self, rig: RigConfig):
        io, legs = rig.io, rig.legs
        layout = rig.channel_layout
        self._lvdt = layout.lvdt
        self._lvdt_index = layout.lvdt_index
        self._pressures = layout.pressures
        self._present = np.flatnonzero(layout.pressure_present)
        self._present_ch = layout.pressure_index[self._present]
        self._p_out = np.full(14, np.nan)  # pressures_pa's buffer (NaN where not measured)
        self._y_out = np.empty(6)
        vlo, vhi = io.lvdt_range_v
        self._m_per_v = legs.stroke_m / (vhi - vlo)
        self._m_at_0v = legs.min_length_m - vlo * self._m_per_v
        plo, phi = io.pressure_range_pa
        pvlo, pvhi = io.pressure_range_v
        self._pa_per_v = (phi - plo) / (pvhi - pvlo)
        self._pa_at_0v = plo - pvlo * self._pa_per_v
        self.lvdt_rails_v = (io.ad_range_v[0], io.ad_range_v[0] + (2**io.ad_bits - 1) * io.ad_step_v)
        self._fast: Callable[[np.ndarray, np.ndarray, np.ndarray], None] | None = None  # the compiled read_into (use_compiled)

    def use_compiled(self, enable: bool = True) -> bool:
        """Run :meth:`read_into` as one compiled call (:mod:`stewartd.control.compiled`, numba);
        False (numpy, the reference) where numba is not installed or ``enable`` is False."""
        self._fast = None
        if enable:
            try:
                from stewartd.control.compiled import channels
            except ImportError:
                return False
            lvdt = np.ascontiguousarray(self._lvdt_index, dtype=np.int64)
            present = np.ascontiguousarray(self._present, dtype=np.int64)
            present_ch = np.ascontiguousarray(self._present_ch, dtype=np.int64)
            m0, mv = float(self._m_at_0v), float(self._m_per_v)
            p0, pv = float(self._pa_at_0v), float(self._pa_per_v)

            def read_into(volts, y_out, p_out):
                channels(volts, lvdt, m0, mv, y_out, present, present_ch, p0, pv, p_out)

            self._fast = read_into
        return self._fast is not None

    @property
    def compiled(self) -> bool:
        return self._fast is not None

    def read_into(self, volts: np.ndarray, y_out: np.ndarray, p_out: np.ndarray) -> None:
        """The leg lengths into ``y_out`` (6,) and the 14 pressures into ``p_out`` (the
        loop's own buffers: nothing allocated). Where the rig has no transducer ``p_out``
        keeps what it holds: give it NaN there once (the loop does)."""
        fast = self._fast
        if fast is not None:
            fast(volts, y_out, p_out)
            return
        np.multiply(volts[self._lvdt], self._m_per_v, out=y_out)
        y_out += self._m_at_0v
        if self._pressures is not None:
            np.multiply(volts[self._pressures], self._pa_per_v, out=p_out)
            p_out += self._pa_at_0v
        else:
            p_out[self._present] = self._pa_at_0v + self._pa_per_v * volts[self._present_ch]

    def leg_lengths_m(self, volts: np.ndarray) -> np.ndarray:
        """The leg lengths (6,) of a sample, a new array (the loop uses :meth:`read_into`)."""
        y = np.empty(6)
        self.read_into(volts, y, self._p_out)
        return y

    def pressures_pa(self, volts: np.ndarray) -> np.ndarray:
        """(14,) chambers A1, B1, ..., A6, B6, supply, return in Pa (gauge); NaN where the
        rig has no transducer: a buffer of the map's, rewritten by the next call (the loop
        uses :meth:`read_into`)."""
        self.read_into(volts, self._y_out, self._p_out)
        return self._p_out

    @property
    def lvdt_step_m(self) -> float:
        return self._m_per_v
