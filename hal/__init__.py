"""Hardware abstraction layer: one small interface, one module per backend (sil, serial, can).

The interface and the SIL hydraulic plant arrive with the SIL plant issue; see
docs/architecture.md, "The HAL contract".
"""
