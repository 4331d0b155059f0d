"""The SIL plant as a HAL board (backend name ``sil``).

Writes go to the plant's DA at the start of the next simulated period; :meth:`SilBoard.advance`
steps the plant by one period in lockstep (the loop's ``lockstep`` clock calls it). A period
without a write is a period without a DA update: the plant's board watchdog nulls the valves
after ``io.watchdog_s``.
"""

from __future__ import annotations

import numpy as np

from hal.base import Board, BoardIOError, BoardTimeout
from hal.sil.plant import Fault, HydraulicPlant, PlantOverrides


class SilBoard(Board):
    name = "sil"
    lockstep = True

    def __init__(self, rig, seed: int = 0, overrides: PlantOverrides | None = None,
                 initial_pose=None, faults: tuple[Fault, ...] = ()):
        super().__init__(rig)
        self._plant_args = dict(seed=seed, overrides=overrides, initial_pose=initial_pose,
                                faults=faults)
        self.plant: HydraulicPlant | None = None
        self._pending: np.ndarray | None = None
        self._dump = False

    def _open(self) -> None:
        self.plant = HydraulicPlant(self.rig, **self._plant_args)

    def _read(self):
        plant = self.plant
        assert plant is not None  # opened
        t = plant.time_s
        if t < plant.link_fault_until_s:
            f = plant.link_fault
            assert f is not None  # a link fault is what sets link_fault_until_s
            # lockstep time does not pass while a read waits: the timeout is at once
            if f.kind == "board_timeout":
                raise BoardTimeout(f"sil: no sample within {self.read_timeout_s * 1e3:.2f} ms "
                                   f"(simulated link fault since {f.at_s:.3f} s)")
            raise BoardIOError(f"sil: sample frame failed its check (simulated link fault "
                               f"since {f.at_s:.3f} s)")
        return t, plant.read()

    def _reopen(self) -> None:
        """The plant is the simulated world, not a link: reopening keeps it."""

    def _write(self, valve_v, dump_open):
        self._pending = valve_v.copy()
        self._dump = dump_open

    @property
    def truth(self):
        """The simulated world's state (``PlantTruth``): for tests and for studies that set
        the measured against the true; the loop never sees it."""
        assert self.plant is not None  # opened
        return self.plant.truth

    @property
    def active_faults(self) -> list[Fault]:
        """The plant faults that have started so far."""
        assert self.plant is not None  # opened
        return list(self.plant.active_faults)

    def advance(self, dt_s: float) -> None:
        """Step the plant by ``dt_s`` with the last written command (lockstep clock)."""
        assert self.plant is not None  # opened
        self.plant.step(self._pending, dt_s, dump_open=self._dump)
        self._pending = None
