"""Backends by name: ``backend = "sil"`` in config or ``--backend sil`` on the command line.

The table maps a name to (module, class) and imports the module only when that backend is
asked for, so a missing vendor library (or numba, for ``sil``) breaks only its own backend,
with an error that names it. Third-party boards register through the entry-point group
``stewartd.hal``.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any

from hal.base import Board, HALError

if TYPE_CHECKING:
    from stewartd.rig.config import RigConfig

BACKENDS: dict[str, tuple[str, str]] = {
    "sil": ("hal.sil.board", "SilBoard"),
    "serial": ("hal.serial.board", "SerialBoard"),
    "can": ("hal.can.board", "CanBoard"),
}
#: the install extra a backend's libraries come with
EXTRAS: dict[str, tuple[str, str]] = {
    "sil": ("sil", "numba"),
}


class BackendNotFound(HALError, LookupError):
    """Raised for a backend name that is neither built in nor registered."""


class BackendUnavailable(HALError, ImportError):
    """Raised when a known backend cannot be imported (a library it needs is missing)."""


def known_backends() -> list[str]:
    names = set(BACKENDS)
    names.update(ep.name for ep in entry_points(group="stewartd.hal"))
    return sorted(names)


def board_class(name: str) -> type[Board]:
    if name in BACKENDS:
        module_name, class_name = BACKENDS[name]
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            extra = EXTRAS.get(name)
            if extra is not None and getattr(err, "name", None) == extra[1]:
                raise BackendUnavailable(
                    f"HAL backend {name!r} needs {extra[1]}, which is not installed: "
                    f"pip install 'stewartd[{extra[0]}]'") from err
            raise BackendUnavailable(f"HAL backend {name!r} cannot load: {err}") from err
        try:
            cls: type[Board] = getattr(module, class_name)
            return cls
        except AttributeError:
            raise BackendUnavailable(f"HAL backend {name!r}: {module_name} has no {class_name}") from None
    for ep in entry_points(group="stewartd.hal"):
        if ep.name == name:
            loaded: type[Board] = ep.load()
            return loaded
    raise BackendNotFound(f"unknown HAL backend {name!r}; known: {', '.join(known_backends())}")


def open_board(name: str, rig: RigConfig, **options: Any) -> Board:
    """Build, configure and return the board ``name`` for ``rig`` (INACTIVE: ready to read)."""
    board = board_class(name)(rig, **options)
    board.configure()
    return board
