"""stewartd: control software for hydraulic Stewart-platform motion bases."""

__version__ = "0.1.0"
