"""stewartd: control software for hydraulic Stewart-platform motion bases.

One subpackage per layer, each importing only the layers below it:

- ``rig``: the rig file and the mathematics of the platform (pure functions on arrays);
- ``control``: what a cycle computes from measurements (controllers, their design, the
  velocity estimator, the channel layout, trajectories);
- ``studies``: what a run is asked to do and how it is measured (scenario files, metrics);
- ``interfaces``: the bytes between stewartd and its clients (framing, message models, the
  endpoints, the client, the telemetry format);
- ``runtime``: the loop on a clock with its supervisor, planner, daemon and the one assembly;
- ``cli``: ``stewartctl`` and ``stewartd``.

The ground, importable from anywhere: ``stewartd.errors`` (typed errors, the link error kinds),
``stewartd.files`` (``open_regular``) and ``stewartd.schema`` (the rig file's field types and
the sections more than one layer reads: the Moog envelope). ``hal`` sits beside the package,
above ``rig`` (a board knows its rig file): ``studies`` (a scenario's plant, when asked for),
``runtime`` and ``cli`` import it, ``control`` and ``interfaces`` never. ``tests/test_layers.py``
walks the imports: no circle, no import a layer's rule does not allow.
"""

__version__ = "0.1.0"
