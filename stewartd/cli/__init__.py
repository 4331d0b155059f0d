"""The command lines: ``stewartctl`` (operators, scripts, CI) and ``stewartd`` (the daemon's
start-up). The top layer: may import every layer below and ``hal``; nothing imports it
(``tests/test_layers.py``).
"""
