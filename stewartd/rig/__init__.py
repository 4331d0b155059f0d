"""The rig: its file (``config``) and the mathematics of the platform (``geometry``,
``kinematics``, ``dynamics``, ``workspace``, ``bounds``, ``summary``).

Pure mathematics on numbers and numpy arrays: no I/O but reading the rig file, no clock, no
logging, no processes. May import ``stewartd.errors`` only.
"""

from stewartd.rig.config import RigConfig, load_rig

__all__ = ["RigConfig", "load_rig"]
