"""Software-in-the-loop hydraulic plant: the rig that CI, developers and rehearsals drive.

``HydraulicPlant(rig, seed=0)`` is the simulated motion base (``step``, ``read``, ``truth``);
:class:`hal.sil.board.SilBoard` puts it behind the HAL interface. Importing this package loads
numba (the plant's compiled kernel); nothing else in stewartd imports it unless the SIL backend
is chosen.
"""

from hal.sil.plant import Fault, HydraulicPlant, PlantError, PlantOverrides, PlantTruth

__all__ = ["Fault", "HydraulicPlant", "PlantError", "PlantOverrides", "PlantTruth"]
