"""One leg of the SIL plant on a test stand: the plant's own valve, chamber, friction, cushion
and supply code (:mod:`hal.sil.kernel`) driving a mass against a constant force.

It exists to check one leg against hand calculations (free speed, hydraulic natural
frequency) where the platform's coupling would blur them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hal.sil import kernel as K
from hal.sil.plant import HydraulicPlant, PlantOverrides


@dataclass(frozen=True)
class StandState:
    time_s: float
    position_m: float  # piston position from full retraction
    velocity_m_s: float
    spool: float
    pressure_a_pa: float
    pressure_b_pa: float
    supply_pa: float


class LegTestStand:
    """A single cylinder and valve of ``rig`` pushing ``mass_kg`` against ``load_n`` (N,
    positive resists extension), fed by the rig's power pack."""

    def __init__(self, rig, mass_kg: float, load_n: float = 0.0, position_m: float | None = None,
                 overrides: PlantOverrides | None = None):
        if not mass_kg > 0:
            raise ValueError(f"mass_kg must be positive, got {mass_kg!r}")
        self._par = HydraulicPlant._parameters(rig, overrides or PlantOverrides())
        self._par[K.P_ROD] = 0.0  # the stand's mass is all the moving mass
        self.mass_kg = float(mass_kg) + rig.hydraulics.rod_piston_mass_kg
        self.load_n = float(load_n)
        stroke = rig.legs.max_length_m - rig.legs.min_length_m
        self._s = np.zeros(7)
        self._s[K.L_X] = 0.5 * stroke if position_m is None else position_m
        self._s[K.L_PS] = rig.hydraulics.supply_pa
        pt = rig.hydraulics.tank_pa
        # rest pressures that carry the load: pA AA - pB AB = load, both near mid-supply
        mid = 0.5 * (rig.hydraulics.supply_pa + pt)
        AA, AB = rig.hydraulics.piston_area_m2, rig.hydraulics.annulus_area_m2
        self._s[K.L_PB] = mid
        self._s[K.L_PA] = (self.load_n + mid * AB) / AA
        self._flow = np.zeros(K.N_FLOW)
        self._max_sub = rig.sil.max_substep_s
        self._full_v = max(abs(v) for v in rig.io.da_range_v)

    def step(self, valve_v: float, dt_s: float) -> None:
        n_sub = max(1, math.ceil(dt_s / self._max_sub - 1e-9))
        frac = float(np.clip(valve_v / self._full_v, -1.0, 1.0))
        K.advance_leg_stand(self._s, self._par, self.mass_kg, self.load_n, frac, n_sub,
                            dt_s / n_sub, self._flow)

    @property
    def state(self) -> StandState:
        s = self._s
        return StandState(float(s[K.L_T]), float(s[K.L_X]), float(s[K.L_V]), float(s[K.L_SPOOL]),
                          float(s[K.L_PA]), float(s[K.L_PB]), float(s[K.L_PS]))
