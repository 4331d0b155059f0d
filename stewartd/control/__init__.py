"""What a control cycle computes: ``controllers`` (the linkspace laws, by name), ``design``
(their bounds), ``estimator`` (leg velocity), ``channels`` (AD volts to leg lengths and
pressures), ``trajectory`` (profiles sampled to leg space and checked), ``linear`` (the
linearised one-leg loop), ``cueing`` (host specific forces and rates to poses: classical
washout), ``effects`` (sines and band-limited noise overlaid on the cueing's pose).

Knows the rig model and linkspace quantities; never the HAL, a clock, a process or I/O. May
import ``stewartd.rig`` and the ground (``stewartd.errors``, ``stewartd.files``,
``stewartd.schema``); never ``hal`` or a layer above (``tests/test_layers.py``).
"""
