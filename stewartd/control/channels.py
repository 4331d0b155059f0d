"""AD volts to physical quantities, by the rig's I/O ranges (the inverse of what a board's
converters and transducers do). The loop uses this on every read; nothing here knows the plant.
"""

from __future__ import annotations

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
        self._pressures = layout.pressures
        self._present = np.flatnonzero(layout.pressure_present)
        self._present_ch = layout.pressure_index[self._present]
        self._p_out = np.full(14, np.nan)  # the gathered pressures (NaN where not measured)
        vlo, vhi = io.lvdt_range_v
        self._m_per_v = legs.stroke_m / (vhi - vlo)
        self._m_at_0v = legs.min_length_m - vlo * self._m_per_v
        plo, phi = io.pressure_range_pa
        pvlo, pvhi = io.pressure_range_v
        self._pa_per_v = (phi - plo) / (pvhi - pvlo)
        self._pa_at_0v = plo - pvlo * self._pa_per_v
        self.lvdt_rails_v = (io.ad_range_v[0], io.ad_range_v[0] + (2**io.ad_bits - 1) * io.ad_step_v)

    def leg_lengths_m(self, volts: np.ndarray) -> np.ndarray:
        return self._m_at_0v + self._m_per_v * volts[self._lvdt]

    def pressures_pa(self, volts: np.ndarray) -> np.ndarray:
        """(14,) chambers A1, B1, ..., A6, B6, supply, return in Pa (gauge); NaN where the
        rig has no transducer (then a buffer of the map's, rewritten by the next call)."""
        if self._pressures is not None:
            return self._pa_at_0v + self._pa_per_v * volts[self._pressures]
        out = self._p_out
        out[self._present] = self._pa_at_0v + self._pa_per_v * volts[self._present_ch]
        return out

    @property
    def lvdt_step_m(self) -> float:
        return self._m_per_v
