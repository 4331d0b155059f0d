"""The rig: its file (``config``, the schema; ``loader``, reading and checking it) and the
mathematics of the platform (``geometry``, ``kinematics``, ``dynamics``, ``workspace``,
``bounds``, ``summary``).

Pure mathematics on numbers and numpy arrays: no I/O but reading the rig file, no clock, no
logging, no processes. May import the ground only (``stewartd.errors``, ``stewartd.files``,
``stewartd.schema``). Inside, the schema is at the bottom: ``config`` imports ``layout`` and
``geometry`` (formulas on arrays) and nothing of ``kinematics`` or ``dynamics``, which derive
their objects from a rig (``kinematics.solver_of``, ``dynamics.nominal_body``); ``loader``,
above both, runs the checks that need them. No import circle (``tests/test_layers.py``).
"""

from stewartd.rig.config import RigConfig
from stewartd.rig.loader import load_rig

__all__ = ["RigConfig", "load_rig"]
