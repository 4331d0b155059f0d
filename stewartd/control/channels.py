"""AD volts to physical quantities, by the rig's I/O ranges (the inverse of what a board's
converters and transducers do). The loop uses this on every read; nothing here knows the plant.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig


class ChannelMap:
    """Channel layout: six LVDTs, then chambers A1, B1, ..., A6, B6, supply, return."""

    def __init__(self, rig: RigConfig):
        io, legs = rig.io, rig.legs
        vlo, vhi = io.lvdt_range_v
        self._m_per_v = legs.stroke_m / (vhi - vlo)
        self._m_at_0v = legs.min_length_m - vlo * self._m_per_v
        plo, phi = io.pressure_range_pa
        pvlo, pvhi = io.pressure_range_v
        self._pa_per_v = (phi - plo) / (pvhi - pvlo)
        self._pa_at_0v = plo - pvlo * self._pa_per_v
        self.lvdt_rails_v = (io.ad_range_v[0], io.ad_range_v[0] + (2**io.ad_bits - 1) * io.ad_step_v)

    def leg_lengths_m(self, volts: np.ndarray) -> np.ndarray:
        return self._m_at_0v + self._m_per_v * volts[:6]

    def pressures_pa(self, volts: np.ndarray) -> np.ndarray:
        """(14,) chambers A1, B1, ..., A6, B6, supply, return in Pa (gauge)."""
        return self._pa_at_0v + self._pa_per_v * volts[6:20]

    @property
    def lvdt_step_m(self) -> float:
        return self._m_per_v
