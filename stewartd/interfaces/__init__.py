"""The bytes between stewartd and its clients: length-prefixed msgpack framing with bounded
parsing, the message models of the commands, the endpoints the daemon serves, the client,
and the telemetry file format, its tap and its export.

Knows nothing of the loop, the HAL or hydraulics: an endpoint hands validated commands to a
handler and sends back what it returns. May import the ground only (``stewartd.errors``,
``stewartd.files``, ``stewartd.schema``: the Moog envelope's model), and ``numpy`` for
telemetry; never ``rig``, ``hal``, ``control`` or ``studies`` (``tests/test_layers.py``).
"""
