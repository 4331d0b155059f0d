"""What a run is asked to do and how it is measured: ``scenario`` (scenario TOML: a profile,
plant overrides and faults for the simulated rig; the built-ins in ``scenarios/``) and
``metrics`` (the measurements of docs/acceptance.md, pure functions).

May import ``stewartd.rig``, ``stewartd.control`` and, for a scenario's plant section,
``hal.sil`` (only when it is asked for), and the ground (``stewartd.errors``,
``stewartd.files``, ``stewartd.schema``); never ``interfaces``, ``runtime`` or ``cli``
(``tests/test_layers.py``).
"""
