"""Hardware abstraction layer: one small interface (``hal.base.Board``), one package per backend
(sil, serial, can), the registry that names them; see docs/architecture.md, "The HAL contract".

May import ``stewartd.rig`` (a board knows its rig file) and the ground (``stewartd.errors``,
``stewartd.files``, ``stewartd.schema``); never ``control``, ``studies``, ``interfaces``,
``runtime`` or ``cli`` (``tests/test_layers.py``).
"""
