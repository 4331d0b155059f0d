"""The daemon's telemetry tap: one preallocated block of every field, filled a row a cycle
while someone subscribes, and its frames in the recording's frame format."""

from __future__ import annotations

import numpy as np

from stewartd.interfaces.recording import FIELDS, TelemetryValueError, _dtype


def stream_rows(block_cycles: int, decimation: int) -> int:
    """Rows per streamed frame of a subscription: ``block_cycles / decimation`` when the
    decimation divides the block, 1 when the block divides the decimation. Any other pair
    raises :class:`TelemetryValueError` (a frame must hold whole, evenly spaced cycles)."""
    if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
        raise TelemetryValueError(f"decimation must be an integer >= 1, got {decimation!r}")
    if decimation <= block_cycles and block_cycles % decimation == 0:
        return block_cycles // decimation
    if decimation > block_cycles and decimation % block_cycles == 0:
        return 1
    divisors = [d for d in range(1, block_cycles + 1) if block_cycles % d == 0]
    raise TelemetryValueError(
        f"decimation {decimation} does not fit telemetry blocks of {block_cycles} cycles: use a "
        f"divisor ({', '.join(map(str, divisors))}) or a multiple of {block_cycles}")


class TelemetryTap:
    """The daemon's per-cycle telemetry: one block of ``block_cycles`` rows of every field,
    preallocated. The loop stores one row a cycle (:meth:`store`, a handful of array copies);
    when :meth:`store` returns True the block is full and :meth:`frame` gives the data frame of
    a subscription (every ``decimation``-th cycle), in the format of a recording's frames, so
    a client can write it to a file as it comes."""

    def __init__(self, block_cycles: int):
        if isinstance(block_cycles, bool) or not isinstance(block_cycles, int) or block_cycles < 1:
            raise TelemetryValueError(f"block_cycles must be an integer >= 1, got {block_cycles!r}")
        self.block_cycles = block_cycles
        self.fields = tuple(FIELDS)
        self.buffers = {n: np.zeros((block_cycles, FIELDS[n][0]), dtype=_dtype(FIELDS[n][1]))
                        for n in self.fields}
        b = self.buffers
        self._scalars = (b["t_s"][:, 0], b["state"][:, 0], b["compute_s"][:, 0],
                         b["lateness_s"][:, 0], b["faults"][:, 0])
        self._rows = (b["pose_cmd"], b["y_d"], b["y_m"], b["y_dot_est"], b["pose_est"],
                      b["valve_v"], b["pressures_pa"], b["link_errors"])
        self.i = 0
        self.blocks = 0  # full blocks so far

    def store(self, t_s, state, compute_s, lateness_s, faults, pose_cmd, y_d, y_m, y_dot_est,
              pose_est, valve_v, pressures_pa, link_errors=None) -> bool:
        i = self.i
        s = self._scalars
        s[0][i] = t_s
        s[1][i] = state
        s[2][i] = compute_s
        s[3][i] = lateness_s
        s[4][i] = faults
        r = self._rows
        r[0][i] = pose_cmd
        r[1][i] = y_d
        r[2][i] = y_m
        r[3][i] = y_dot_est
        r[4][i] = pose_est
        r[5][i] = valve_v
        r[6][i] = pressures_pa
        if link_errors is not None:  # a board without a link: the zeros the block began with
            r[7][i] = link_errors
        i += 1
        if i == self.block_cycles:
            self.i = 0
            self.blocks += 1
            return True
        self.i = i
        return False

    def frame(self, decimation: int) -> dict | None:
        """The data frame of the block just completed for a subscription of ``decimation``, or
        None when no cycle of this block is due (a decimation larger than the block)."""
        n = self.block_cycles
        if decimation <= n:
            rows = slice(None, None, decimation)
            count = n // decimation
        else:
            first = (self.blocks - 1) * n  # absolute index of the block's first cycle
            if first % decimation:
                return None
            rows, count = slice(0, 1), 1
        return {"n": count, "data": {name: np.ascontiguousarray(buf[rows]).tobytes()
                                     for name, buf in self.buffers.items()}}

