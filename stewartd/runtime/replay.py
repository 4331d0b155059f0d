"""``stewartctl replay``: a recorded host stream through the whole path, offline, before anyone
sits on the rig: the daemon's own dispatcher (the ``setpoint``, ``setpoint_lengths`` or ``cue``
command a host's datagram becomes, with its interpolation and the classical washout), the
loop's supervisor and the SIL plant in lockstep. It reports what the rig would have done:
samples refused (and why), supervisor faults, valve saturation, how close a leg came to its
cushions and the fastest leg.

The input is a CSV: a header, then one host sample a row, ``time_s`` (from the stream's start,
increasing) and six values whose header names the mode (the host protocol's fields,
docs/host-protocol.md, with angles in degrees for a pose as on the Unix socket):

- pose: ``surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg``
- length: ``leg1_m`` .. ``leg6_m``
- cueing: ``fx_m_s2, fy_m_s2, fz_m_s2, p_rad_s, q_rad_s, r_rad_s`` (body axes, z down)

A malformed file is refused before anything runs, naming the line and the column.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from stewartd.errors import StewartdError
from stewartd.files import open_regular

if TYPE_CHECKING:
    from hal.sil.board import SilBoard

MODES: dict[str, tuple[str, ...]] = {
    "pose": ("surge_m", "sway_m", "heave_m", "roll_deg", "pitch_deg", "yaw_deg"),
    "length": tuple(f"leg{i}_m" for i in range(1, 7)),
    "cueing": ("fx_m_s2", "fy_m_s2", "fz_m_s2", "p_rad_s", "q_rad_s", "r_rad_s"),
}
MAX_ROWS = 2_000_000


class ReplayError(StewartdError, ValueError):
    """A host log that cannot be replayed; says where."""


@dataclass
class HostLog:
    mode: str
    t_s: np.ndarray  # (n,)
    values: np.ndarray  # (n, 6)
    source: str


def read_log(path: str | Path) -> HostLog:
    """The host log of a CSV file (module docstring); :class:`ReplayError` naming the line."""
    path = Path(path)
    try:
        fh = open_regular(path, "r", newline="", encoding="utf-8")  # a FIFO would block
    except OSError as err:
        raise ReplayError(f"{path}: cannot read: {err.strerror or err}") from None
    with fh:
        rows = csv.reader(fh)
        try:
            header = [h.strip() for h in next(rows)]
        except StopIteration:
            raise ReplayError(f"{path}: empty: a header line is expected") from None
        except (csv.Error, UnicodeDecodeError) as err:
            raise ReplayError(f"{path}: line 1: not CSV text: {err}") from None
        mode = next((m for m, cols in MODES.items() if tuple(header) == ("time_s", *cols)), None)
        if mode is None:
            expected = "; ".join(f"{m}: time_s," + ",".join(c) for m, c in MODES.items())
            raise ReplayError(f"{path}: line 1: header {','.join(header)[:120]!r} names no mode "
                              f"(expected one of {expected})")
        t: list[float] = []
        vals: list[list[float]] = []
        try:
            for line, row in enumerate(rows, start=2):
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != 7:
                    raise ReplayError(f"{path}: line {line}: {len(row)} values, expected 7 "
                                      f"(time_s and six {mode} values)")
                nums = []
                for col, text in zip(header, row):
                    try:
                        v = float(text)
                    except ValueError:
                        raise ReplayError(f"{path}: line {line}, column {col}: "
                                          f"{text.strip()[:40]!r} is not a number") from None
                    if not math.isfinite(v):
                        raise ReplayError(f"{path}: line {line}, column {col}: {text.strip()} is not finite")
                    nums.append(v)
                if t and nums[0] <= t[-1]:
                    raise ReplayError(f"{path}: line {line}, column time_s: {nums[0]:g} s does not "
                                      f"follow {t[-1]:g} s (times must increase)")
                t.append(nums[0])
                vals.append(nums[1:])
                if len(t) > MAX_ROWS:
                    raise ReplayError(f"{path}: more than {MAX_ROWS} samples")
        except (csv.Error, UnicodeDecodeError) as err:
            raise ReplayError(f"{path}: not CSV text: {err}") from None
    if not t:
        raise ReplayError(f"{path}: no samples after the header")
    if t[0] < 0:
        raise ReplayError(f"{path}: line 2, column time_s: {t[0]:g} s is before the stream's start")
    return HostLog(mode, np.array(t), np.array(vals), str(path))


@dataclass
class ReplayReport:
    source: str
    mode: str
    samples: int
    accepted: int = 0
    refused: int = 0
    refusals: list[dict] = field(default_factory=list)  #: the first 20: time and why
    faults: list[dict] = field(default_factory=list)
    saturated_fraction: float = 0.0
    min_cushion_margin_m: float = math.inf
    peak_leg_speed_m_s: float = 0.0
    final_state: str = ""
    duration_s: float = 0.0

    @property
    def clean(self) -> bool:
        return not (self.refused or self.faults)

    def as_dict(self) -> dict:
        out = dict(self.__dict__)
        out["clean"] = self.clean
        return out


def replay(rig, log: HostLog, controller: str | None = None, seed: int = 0,
           settle_s: float = 2.0) -> ReplayReport:
    """Engage the SIL rig in lockstep, then feed the log's samples at their times through the
    daemon's dispatcher, cycle by cycle, and ``settle_s`` more; what happened."""
    from stewartd.interfaces import messages
    from stewartd.interfaces.endpoint import Peer
    from stewartd.interfaces.messages import CommandRefused
    from stewartd.runtime.assembly import assemble
    from stewartd.runtime.daemon import Daemon
    from stewartd.runtime.loop import State

    asm = assemble(rig, "sil", controller=controller, seed=seed, initial_pose=np.zeros(6),
                   lockstep=True)  # hovering at neutral: the engage is a settle
    board = cast("SilBoard", asm.board)  # assemble(rig, "sil", ...) built it
    report = ReplayReport(log.source, log.mode, len(log.t_s))
    try:
        daemon = Daemon(asm, [], clock="lockstep")
        loop = asm.loop
        peer = Peer(0, pid=0, uid=0, gid=0, endpoint="replay")
        for _ in range(int(10.0 / asm.period_s)):
            if loop.state is State.STANDBY:
                break
            asm.step()
        loop.engage()
        for _ in range(int(60.0 / asm.period_s)):
            if loop.state is State.ENGAGED and not loop.busy:
                break
            asm.step()
        if loop.state is not State.ENGAGED:
            raise ReplayError(f"the simulated rig did not engage ({loop.state.value})")
        t0 = loop.t_s
        lo, hi = rig.legs.min_length_m, rig.legs.max_length_m
        prev = board.truth.leg_lengths_m.copy()
        k, n = 0, len(log.t_s)
        end_s = float(log.t_s[-1]) + settle_s
        while loop.t_s - t0 <= end_s:
            t = loop.t_s - t0
            while k < n and log.t_s[k] <= t:
                v = log.values[k]
                cmd: messages.Command
                if log.mode == "pose":
                    name, cmd = "setpoint", messages.Setpoint(pose=tuple(v), interpolate=True)
                elif log.mode == "length":
                    name, cmd = "setpoint_lengths", messages.SetpointLengths(
                        lengths_m=tuple(v), interpolate=True)
                else:
                    name, cmd = "cue", messages.Cue(specific_force_m_s2=tuple(v[:3]),
                                                    angular_rate_rad_s=tuple(v[3:]))
                try:
                    daemon.dispatch(name, cmd, peer)
                    report.accepted += 1
                except CommandRefused as err:
                    report.refused += 1
                    if len(report.refusals) < 20:
                        report.refusals.append({"time_s": float(log.t_s[k]), "reason": err.message})
                k += 1
            asm.step()
            y = board.truth.leg_lengths_m
            report.min_cushion_margin_m = min(report.min_cushion_margin_m,
                                              float(min((y - lo).min(), (hi - y).min())))
            report.peak_leg_speed_m_s = max(report.peak_leg_speed_m_s,
                                            float(np.abs(y - prev).max()) / asm.period_s)
            prev = y.copy()
        report.duration_s = loop.t_s - t0
        report.faults = [f.as_dict() for f in loop.supervisor.history]
        report.saturated_fraction = loop.controller.saturated_fraction
        report.final_state = loop.state.value
    finally:
        asm.close()
    return report


def format_report(r: ReplayReport) -> str:
    lines = [f"{r.source}: {r.samples} {r.mode} samples over {r.duration_s:.1f} s"
             f" -> {r.accepted} followed, {r.refused} refused; final state {r.final_state}",
             f"  valves saturated {r.saturated_fraction:.2%} of the cycles; closest to a cushion "
             f"{r.min_cushion_margin_m * 1e3:.1f} mm; fastest leg {r.peak_leg_speed_m_s:.3f} m/s"]
    for ref in r.refusals[:10]:
        lines.append(f"  refused at {ref['time_s']:.3f} s: {ref['reason']}")
    for f in r.faults:
        lines.append(f"  fault at {f['time_s']:.3f} s: {f['code']} ({f['reaction']}): {f['message']}")
    lines.append("  clean: the rig would follow this stream" if r.clean
                 else "  NOT clean: see the refusals and faults above")
    return "\n".join(lines)
