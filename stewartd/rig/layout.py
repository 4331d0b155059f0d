"""The AD channel layout of a rig: which converter channel carries which transducer.

The rig file names its AD channels in order (``io.ad_channels``): ``lvdt1`` .. ``lvdt6`` (all
six, each once), the chamber pressures ``a1`` .. ``a6`` and ``b1`` .. ``b6``, ``supply`` and
``return`` (each at most once; a rig may lack any of them), and extra channels ``aux_<name>``
that stewartd records nothing of but the board carries. The default is the paper's board:
six LVDTs, then A1, B1, ..., A6, B6, supply, return (20 channels).

Everything that slices AD volts (the channel map, the supervisor, the boards, the SIL plant)
takes its indices from :class:`ChannelLayout`, never from literals. Pressures inside stewartd
are always the 14 quantities A1, B1, ..., A6, B6, supply, return (telemetry's schema); one a rig
does not measure is NaN, and the checks that need it are skipped, said so at start-up.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

LVDTS = tuple(f"lvdt{i}" for i in range(1, 7))
#: the 14 pressures in stewartd's order (the telemetry field ``pressures_pa``)
PRESSURES = tuple(f"{c}{leg}" for leg in range(1, 7) for c in "ab") + ("supply", "return")
STANDARD = LVDTS + PRESSURES
_AUX = re.compile(r"^aux_[a-z0-9_]{1,32}$")
MAX_CHANNELS = 64


def layout_problems(names: Sequence[object]) -> list[str]:
    """What is wrong with a list of AD channel names (empty: nothing)."""
    problems = []
    if not 6 <= len(names) <= MAX_CHANNELS:
        problems.append(f"{len(names)} channels; a board has 6 to {MAX_CHANNELS}")
    seen = set()
    for i, name in enumerate(names):
        if not isinstance(name, str):
            problems.append(f"channel {i}: a name, not {type(name).__name__}")
            continue
        if name not in STANDARD and not _AUX.match(name):
            problems.append(f"channel {i}: unknown name {name[:40]!r} (lvdt1-6, a1-6, b1-6, "
                            "supply, return, or aux_<name>)")
        if name in seen:
            problems.append(f"channel {i}: {name!r} appears twice")
        seen.add(name)
    missing = [n for n in LVDTS if n not in seen]
    if missing:
        problems.append(f"no channel for {', '.join(missing)}: the loop needs all six LVDTs")
    return problems


@dataclass(frozen=True)
class ChannelLayout:
    """Indices of each quantity in a board's AD sample."""

    names: tuple[str, ...]
    # derived from names in __post_init__; declared (outside __init__, repr, == and hash) so
    # that their types are known
    _index: dict[str, int] = field(init=False, repr=False, compare=False)
    lvdt_index: np.ndarray = field(init=False, repr=False, compare=False)
    pressure_index: np.ndarray = field(init=False, repr=False, compare=False)
    lvdt_contiguous: bool = field(init=False, repr=False, compare=False)
    lvdt: slice | np.ndarray = field(init=False, repr=False, compare=False)
    pressure_present: np.ndarray = field(init=False, repr=False, compare=False)
    pressures_contiguous: bool = field(init=False, repr=False, compare=False)
    pressures: slice | None = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems = layout_problems(self.names)
        if problems:
            raise ValueError("; ".join(problems))
        index = {n: i for i, n in enumerate(self.names)}
        object.__setattr__(self, "_index", index)
        lvdt = np.array([index[n] for n in LVDTS])
        object.__setattr__(self, "lvdt_index", lvdt)
        pidx = np.array([index.get(n, -1) for n in PRESSURES])
        object.__setattr__(self, "pressure_index", pidx)
        #: the LVDTs are channels 0..5 (the hot path then slices instead of gathering)
        object.__setattr__(self, "lvdt_contiguous", bool(np.array_equal(lvdt, np.arange(6))))
        #: what picks the six LVDT channels out of a sample: a slice where they are contiguous
        object.__setattr__(self, "lvdt", slice(0, 6) if self.lvdt_contiguous else lvdt)
        present = pidx >= 0
        object.__setattr__(self, "pressure_present", present)
        first = int(pidx[0]) if present.all() else -1
        #: the 14 pressures are channels first .. first+13, in stewartd's order
        object.__setattr__(self, "pressures_contiguous",
                           bool(present.all() and np.array_equal(pidx, np.arange(first, first + 14))))
        #: the slice of the 14 pressures where they are contiguous, else None (gathered)
        object.__setattr__(self, "pressures",
                           slice(first, first + 14) if self.pressures_contiguous else None)

    @classmethod
    def standard(cls) -> ChannelLayout:
        return cls(STANDARD)

    @property
    def count(self) -> int:
        """AD channels a sample carries."""
        return len(self.names)

    def index(self, name: str) -> int | None:
        """The channel carrying ``name``, or None when the rig does not measure it."""
        return self._index.get(name)

    @property
    def missing(self) -> tuple[str, ...]:
        """The pressures (of the 14) this rig does not measure."""
        return tuple(n for n, p in zip(PRESSURES, self.pressure_present) if not p)

    @property
    def chambers_present(self) -> np.ndarray:
        """Which of the 12 chamber pressures (A1, B1, ..., A6, B6) are measured."""
        return self.pressure_present[:12]

    @property
    def aux(self) -> tuple[str, ...]:
        return tuple(n for n in self.names if n.startswith("aux_"))
