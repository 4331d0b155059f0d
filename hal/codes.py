"""The converters' codes and volts of a rig's board (``io``): one place for what the hardware
boards, their drivers and their emulators all convert.

An AD code k reads ``ad_lo + k * ad_step`` volts; a DA code k drives ``da_lo + k * da_step``;
volts go to the nearest code, clipped to the converter's range (the SIL plant's kernel does the
same arithmetic in its own compiled form).
"""

from __future__ import annotations

import numpy as np


class Codes:
    """Code and volt conversions of ``rig.io``'s AD and DA converters."""

    def __init__(self, io):
        self.ad_lo_v, self.ad_step_v, self.ad_max = io.ad_range_v[0], io.ad_step_v, 2**io.ad_bits - 1
        self.da_lo_v, self.da_step_v, self.da_max = io.da_range_v[0], io.da_step_v, 2**io.da_bits - 1

    def ad_volts(self, codes) -> np.ndarray:
        return self.ad_lo_v + self.ad_step_v * np.asarray(codes, dtype=float)

    def ad_codes(self, volts) -> list[int]:
        codes = np.clip(np.rint((np.asarray(volts) - self.ad_lo_v) / self.ad_step_v), 0, self.ad_max)
        return codes.astype(int).tolist()

    def da_volts(self, codes) -> np.ndarray:
        return self.da_lo_v + self.da_step_v * np.asarray(codes, dtype=float)

    def da_codes(self, volts) -> list[int]:
        codes = np.clip(np.rint((np.asarray(volts) - self.da_lo_v) / self.da_step_v), 0, self.da_max)
        return codes.astype(int).tolist()
