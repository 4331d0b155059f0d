"""The loop on a clock: ``loop`` (the cycle and the state machine), ``supervisor`` (the
checks, which do not trust the controller), ``planner`` (slow work off the loop's thread),
``daemon`` (the realtime or lockstep clock, the endpoints served in the slack), ``sim`` (a
scenario run in lockstep and its summary), ``shm`` (shared-memory files and their release).

May import every layer below (``rig``, ``control``, ``studies``, ``interfaces``), ``hal``
and the ground (``stewartd.errors``, ``stewartd.files``, ``stewartd.schema``); never ``cli``
(``tests/test_layers.py``).
"""
