"""``stewartctl characterise``: the motion-system tests of ``stewartd.studies.characterisation``
run on the simulated rig, through the daemon's loop, in lockstep.

The loop is the daemon's (``assemble``: board, supervisor, the controller with the daemon's
standing design), the plant starting at neutral, engaged. Every test signal reaches the loop
as a host's stream would: one ``setpoint`` a cycle, the pose of that instant and nothing of
what comes next (no controller can look ahead of it), rate-limited by the supervisor. A signal
fades in and out over a period (at least 0.5 s), settles, and is measured over whole periods;
the response is the plant's true pose (what a rig measures with its own instruments). A fault
during a test is recorded with that test, the loop is reset and engaged again (a fault that
cannot be reset within 180 s, its cause still there, builds the simulated rig again, recorded),
and the run goes on.

Time is the simulated clock; the wall time is what the run costs (``--quick``: a few minutes).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, cast

import numpy as np

from stewartd.errors import MissingExtra, StewartdError
from stewartd.runtime.assembly import assemble
from stewartd.runtime.loop import CommandRefused, State

if TYPE_CHECKING:
    from hal.sil.board import SilBoard
from stewartd.runtime.supervisor import CommandRejected
from stewartd.studies import characterisation as ch

LEVELS = (0.1, 0.3)
QUICK_LEVELS = (0.1,)
#: 1 % to 80 % of the excursion: at 100 % the leg speed limit itself is asked for, and what the
#: platform overshoots of it is the supervisor's leg-speed fault, not a linearity figure
LINEARITY_LEVELS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 0.8)
QUICK_LINEARITY_LEVELS = (0.01, 0.1)
EXCURSION_LEVEL = 0.8
LINEARITY_HZ = 0.5


class CharacterisationError(StewartdError, RuntimeError):
    """The rig could not be brought up for the tests (named)."""


@dataclass
class Trace:
    """One test's record (a row a cycle): time from its start, command and true pose (6),
    true pose rate (6), the true and the commanded leg lengths (6)."""

    t_s: np.ndarray
    command: np.ndarray
    pose: np.ndarray
    rate: np.ndarray
    legs: np.ndarray
    legs_cmd: np.ndarray
    fault: dict | None = None


class Bench:
    """The simulated rig on the loop, engaged at neutral, fed a stream."""

    def __init__(self, rig, controller: str | None = None, seed: int = 0):
        self.rig = rig
        self._controller, self._seed = controller, seed
        self.simulated_s = 0.0
        self.rebuilt = 0
        self._build()

    def _build(self) -> None:
        self.asm = assemble(self.rig, "sil", controller=self._controller, seed=self._seed,
                            initial_pose=np.zeros(6), lockstep=True)
        self.loop = self.asm.loop
        self.dt_s = self.asm.period_s
        self._engage()

    def _step(self) -> None:
        self.asm.step()
        self.simulated_s += self.dt_s

    def _engage(self) -> None:
        loop = self.loop
        for _ in range(int(5.0 / self.dt_s)):
            if loop.state is State.STANDBY:
                break
            self._step()
        if loop.state is not State.STANDBY:
            raise CharacterisationError(f"the rig did not come up to STANDBY ({loop.state.value}: "
                                        f"{loop.fault.message if loop.fault else ''})")
        loop.engage()
        for _ in range(int(60.0 / self.dt_s)):
            if loop.state is State.ENGAGED and not loop.busy:
                return
            self._step()
        raise CharacterisationError(f"the engage did not finish ({loop.state.value}: "
                                    f"{loop.fault.message if loop.fault else ''})")

    def _recover(self) -> None:
        """Back to ENGAGED at neutral after a fault: its fade or park finishes, the platform
        comes to rest (a reset before that is refused, or faults again), reset, engage."""
        loop = self.loop
        for _ in range(int(180.0 / self.dt_s)):
            if loop.state is State.ENGAGED and not loop.busy:
                if np.abs(loop.pose_cmd).max() < 1e-9:
                    return
                # a refused setpoint left the platform off neutral: the loop's own move back
                try:
                    loop.move(np.zeros(6), 4.0)
                except (CommandRefused, CommandRejected):
                    pass
            if loop.state is State.STANDBY:
                loop.engage()
            elif loop.state is State.FAULT or loop.state is State.ESTOP:
                try:
                    loop.reset()
                except CommandRefused:
                    pass
            self._step()
        # a fault whose cause stays (a chamber pressure trapped above its limit with the
        # valves at null): on a rig, someone relieves it by hand; here, a new simulated rig
        self.asm.close()
        self.rebuilt += 1
        self._build()

    def stream(self, pose_at: Callable[[float], np.ndarray], duration_s: float) -> Trace:
        """Feed ``pose_at(t)`` one setpoint a cycle for ``duration_s``; the trace of it. A
        refused setpoint or a fault ends the test (recorded) and the rig is recovered."""
        n = int(round(duration_s / self.dt_s))
        t = np.arange(n) * self.dt_s
        cmd, pose, rate = np.zeros((n, 6)), np.zeros((n, 6)), np.zeros((n, 6))
        legs, legs_cmd = np.zeros((n, 6)), np.zeros((n, 6))
        loop = self.loop
        board = cast("SilBoard", self.asm.board)  # the bench assembles a "sil" rig
        fault = None
        k = 0
        for k in range(n):
            p = pose_at(t[k])
            cmd[k] = p
            try:
                loop.setpoint(p)
            except (CommandRefused, CommandRejected) as err:
                fault = {"code": "setpoint_refused", "message": str(err), "t_s": float(t[k])}
                break
            self._step()
            truth = board.truth
            pose[k], rate[k], legs[k] = truth.pose, truth.pose_rate, truth.leg_lengths_m
            legs_cmd[k] = loop.y_setpoint
            if loop.state is not State.ENGAGED:
                fault = loop.fault.as_dict() if loop.fault else {"code": loop.state.value}
                break
        else:
            k = n
        if fault is not None:
            rebuilt = self.rebuilt
            self._recover()
            if self.rebuilt != rebuilt:
                fault = {**fault, "recovery": "the fault could not be reset (its cause stayed): "
                                              "the simulated rig was built again"}
            n = k
        return Trace(t[:n], cmd[:n], pose[:n], rate[:n], legs[:n], legs_cmd[:n], fault)

    def hold(self, seconds: float) -> None:
        self.stream(lambda t: np.zeros(6), seconds)

    def close(self) -> None:
        self.asm.close()


def _window(t: float, duration: float, fade: float) -> float:
    """0 -> 1 over ``fade`` at the start, 1 -> 0 over ``fade`` at the end (smoothstep)."""
    x = min(1.0, t / fade, max(0.0, (duration - t) / fade))
    x = max(0.0, x)
    return x * x * (3 - 2 * x)


def _sine(dof: int, amplitude: float, f_hz: float, duration: float, fade: float):
    w = 2 * math.pi * f_hz
    base = np.zeros(6)

    def pose_at(t):
        p = base.copy()
        p[dof] = amplitude * _window(t, duration, fade) * math.sin(w * t)
        return p

    return pose_at


@dataclass(frozen=True)
class SinePlan:
    fade_s: float
    settle_s: float
    measure_s: float

    @property
    def duration_s(self) -> float:
        return self.fade_s + self.settle_s + self.measure_s + self.fade_s

    @classmethod
    def at(cls, f_hz: float, quick: bool) -> SinePlan:
        period = 1.0 / f_hz
        fade = max(period, 0.5)
        settle = max(period, 0.5)
        measure = period * max(2, math.ceil((1.0 if quick else 2.0) / period))
        return cls(fade, settle, measure)


def sine_point(bench: Bench, dof: int, amplitude: float, f_hz: float, quick: bool):
    """Stream one sinusoid; (trace, the measurement window's slice)."""
    plan = SinePlan.at(f_hz, quick)
    trace = bench.stream(_sine(dof, amplitude, f_hz, plan.duration_s, plan.fade_s), plan.duration_s)
    start = int(round((plan.fade_s + plan.settle_s) / bench.dt_s))
    stop = start + int(round(plan.measure_s / bench.dt_s))
    return trace, slice(start, stop)


def _measured(trace: Trace, window: slice) -> bool:
    return trace.fault is None and len(trace.t_s) >= window.stop


def run(rig, controller: str | None = None, *, dofs=ch.DOFS, quick: bool = False, seed: int = 0,
        config_text: str = "", progress: Callable[[str, float], None] | None = None) -> dict:
    """All the tests; the report (plain data, JSON-ready)."""
    bench = Bench(rig, controller, seed)
    limits = ch.dof_limits(rig)
    freqs = list(ch.QUICK_FREQUENCIES_HZ) if quick else ch.third_octaves()
    levels = QUICK_LEVELS if quick else LEVELS
    dof_index = {d: ch.DOFS.index(d) for d in dofs}
    plan_s = sum(SinePlan.at(f, quick).duration_s for f in freqs) * len(levels) * len(dofs)
    plan_s += len(dofs) * (3 * SinePlan.at(LINEARITY_HZ, quick).duration_s + 45.0)
    if not quick:
        plan_s += len(dofs) * len(LINEARITY_LEVELS) * SinePlan.at(LINEARITY_HZ, quick).duration_s

    def tick(what: str) -> None:
        if progress is not None:
            progress(what, min(1.0, bench.simulated_s / plan_s))

    report: dict = {"dofs": {}, "faults": []}
    try:
        for dof, k in dof_index.items():
            lim = limits[dof]
            entry: dict = {"limits": {"position": lim.position, "velocity": lim.velocity,
                                      "acceleration": lim.acceleration}}
            entry["excursion"] = _excursion(bench, k, lim, quick)
            tick(f"{dof} excursion")
            if entry["excursion"].get("fault"):
                report["faults"].append({"test": f"excursion {dof}", **entry["excursion"]["fault"]})
            # describing function, per level
            entry["describing_function"] = {}
            for level in levels:
                rows: dict[str, list[float]] = {"f": [], "ratio": [], "phase": [], "amplitude": []}
                for f in freqs:
                    amp = ch.test_amplitude(lim, level, f)
                    trace, win = sine_point(bench, k, amp, f, quick)
                    tick(f"{dof} {int(level * 100)} % {f:g} Hz")
                    if not _measured(trace, win):
                        report["faults"].append({"test": f"describing function {dof} {level:g} {f:g} Hz",
                                                 **(trace.fault or {})})
                        continue
                    ratio, phase = ch.response_point(trace.t_s[win], trace.command[win, k],
                                                     trace.pose[win, k], f)
                    rows["f"].append(f)
                    rows["ratio"].append(ratio)
                    rows["phase"].append(phase)
                    rows["amplitude"].append(amp)
                figures = ch.describing_function_figures(rows["f"], rows["ratio"], rows["phase"]) \
                    if rows["f"] else {"frequencies_hz": []}
                figures["amplitude"] = rows["amplitude"]
                entry["describing_function"][f"{int(round(level * 100))}%"] = figures
            # linearity, noise, parasitic motion at 0.5 Hz
            lin_levels = QUICK_LINEARITY_LEVELS if quick else LINEARITY_LEVELS
            gains, lin_amps = [], []
            noise = parasitic = None
            for level in lin_levels:
                amp = ch.test_amplitude(lim, level, LINEARITY_HZ)
                trace, win = sine_point(bench, k, amp, LINEARITY_HZ, quick)
                tick(f"{dof} linearity {level:g}")
                if not _measured(trace, win):
                    report["faults"].append({"test": f"linearity {dof} {level:g}", **(trace.fault or {})})
                    continue
                ratio, _ = ch.response_point(trace.t_s[win], trace.command[win, k], trace.pose[win, k],
                                             LINEARITY_HZ)
                gains.append(ratio)
                lin_amps.append(amp)
                if noise is None and level >= 0.1:  # at the first level of 10 % or more
                    acc = ch.moving_average(ch.acceleration(trace.t_s, trace.rate), 5)[win]
                    noise = ch.noise_ratio(trace.t_s[win], acc[:, k], LINEARITY_HZ)
                    parasitic = ch.parasitic(trace.t_s[win], acc, trace.pose[win], k, LINEARITY_HZ)
            entry["linearity"] = {"frequency_hz": LINEARITY_HZ, "amplitude": lin_amps, "gain": gains,
                                  "gain_spread": (max(gains) - min(gains)) / np.mean(gains) if gains else None}
            entry["acceleration_noise_ratio"] = noise
            entry["parasitic"] = parasitic
            # hysteresis: a slow small triangle (2 % of the excursion, 0.1 Hz, or 0.25 Hz
            # quick; two periods, the second measured)
            amp = 0.02 * lim.position
            period = 4.0 if quick else 10.0
            tri = np.zeros(6)

            def triangle(t, amp=amp, period=period, k=k, tri=tri):
                p = tri.copy()
                phase = (t / period) % 1.0
                p[k] = amp * (4 * phase if phase < 0.25 else 2 - 4 * phase if phase < 0.75 else 4 * phase - 4)
                return p

            trace = bench.stream(triangle, 2 * period)
            tick(f"{dof} hysteresis")
            half = len(trace.t_s) // 2
            entry["hysteresis"] = (ch.hysteresis(trace.command[half:, k], trace.pose[half:, k],
                                                 max_shift=int(0.5 / bench.dt_s))
                                   if trace.fault is None else None)
            # dynamic threshold: an acceleration step of 5 % of the limit, held 0.5 s, then the
            # same deceleration; the time to 63 % of it in the (25 ms averaged) response
            a0 = 0.05 * lim.acceleration
            t_step = 0.5

            def accel_step(t, a0=a0, k=k, t_step=t_step):
                p = np.zeros(6)
                if t < t_step:
                    p[k] = 0.5 * a0 * t * t
                elif t < 2 * t_step:
                    u = t - t_step
                    p[k] = 0.5 * a0 * t_step**2 + a0 * t_step * u - 0.5 * a0 * u * u
                else:
                    p[k] = a0 * t_step**2
                return p

            trace = bench.stream(accel_step, 3 * t_step)
            tick(f"{dof} threshold")
            if trace.fault is None:
                acc = ch.moving_average(ch.acceleration(trace.t_s, trace.rate), int(0.025 / bench.dt_s))
                entry["dynamic_threshold_s"] = ch.time_to_fraction(trace.t_s, acc[:, k], a0)
            else:
                entry["dynamic_threshold_s"] = None
            back = float(trace.command[-1, k]) if len(trace.t_s) else 0.0
            _move(bench, k, back, 0.0, lim)
            bench.hold(0.3)
            # repeatability: three moves (two, quick) to +30 % (15 %) and back; the spread of
            # the end positions
            target = (0.15 if quick else 0.3) * lim.position
            ends = []
            for _ in range(2 if quick else 3):
                fault = _move(bench, k, 0.0, target, lim)
                if not fault:
                    trace = bench.stream(_held(k, target), 0.5)
                    fault = trace.fault
                    if fault is None:
                        ends.append(float(trace.pose[-1, k]))
                        fault = _move(bench, k, target, 0.0, lim)
                if fault is not None:  # the rig is back at neutral: the next move starts there
                    report["faults"].append({"test": f"repeatability {dof}", **fault})
            tick(f"{dof} repeatability")
            entry["repeatability"] = {"target": target, "ends": ends,
                                      "spread": (max(ends) - min(ends)) if len(ends) > 1 else None}
            report["dofs"][dof] = entry
        # leg balance: a heave sine at 30 %, 0.5 Hz: each leg's RMS length error
        lim = limits["heave"]
        trace, win = sine_point(bench, 2, ch.test_amplitude(lim, 0.3, LINEARITY_HZ), LINEARITY_HZ, quick)
        tick("leg balance")
        if _measured(trace, win):
            err = trace.legs[win] - trace.legs_cmd[win]
            rms = np.sqrt(np.mean((err - err.mean(axis=0)) ** 2, axis=0))
            report["leg_balance"] = {"rms_error_m": rms.tolist(),
                                     "spread": float((rms.max() - rms.min()) / rms.mean())}
        else:
            report["leg_balance"] = None
            report["faults"].append({"test": "leg balance", **(trace.fault or {})})
    finally:
        simulated = bench.simulated_s
        bench.close()
    report["bandwidth_minus_3db_hz"] = {
        dof: next(iter(e["describing_function"].values())).get("bandwidth_minus_3db_hz")
        for dof, e in report["dofs"].items()}
    report["stamp"] = {
        "controller": controller or rig.controller.name, "rig": rig.rig.name,
        "rig_file_sha256": hashlib.sha256(config_text.encode()).hexdigest() if config_text else None,
        "seed": seed, "quick": quick, "loop_rate_hz": rig.loop.rate_hz,
        "plant": {"hydraulics": rig.hydraulics.model_dump(), "sil": rig.sil.model_dump()},
        "simulated_s": simulated, "levels": list(levels), "frequencies_hz": freqs,
        "stream": "one setpoint a cycle, no preview (the loop's setpoint command)"}
    return report


def _excursion(bench: Bench, k: int, lim: ch.DofLimits, quick: bool) -> dict:
    """What the DOF actually reaches: a move to 80 % of its position limit (less where the
    workspace refuses it, in 5 % steps) and back; and a sinusoid at the frequency where its
    velocity and acceleration limits bind together (w = a / v), at 80 % of both. (With the
    motion bed's robust-geometric law, the heave move trips the chamber-pressure limit, 113 bar
    in a B chamber, on the way back down: recorded as the test's fault.)"""
    from stewartd.runtime.supervisor import check_move

    out: dict = {}
    target = (0.4 if quick else EXCURSION_LEVEL) * lim.position
    while target > 0.2 * lim.position:
        try:
            check_move(bench.rig, _at(k, target))
            check_move(bench.rig, _at(k, -target))
            break
        except CommandRejected:
            target -= 0.05 * lim.position
    reached = []
    for sign in (1.0, -1.0):
        # a fault ends this part: the rig is back at neutral, not where the next move starts
        fault = _move(bench, k, 0.0, sign * target, lim)
        if not fault:
            trace = bench.stream(_held(k, sign * target), 0.5)
            fault = trace.fault
            if fault is None:
                reached.append(float(np.abs(trace.pose[:, k]).max()))
                fault = _move(bench, k, sign * target, 0.0, lim)
        if fault is not None:
            out["fault"] = fault
            break
    out["position_commanded"] = target
    out["position_reached"] = min(reached) if len(reached) == 2 else None
    # velocity at 0.5 Hz (inside every law's bandwidth), acceleration where the limits bind
    # together (w = a / v: above the bandwidth, so what is reached there is what the platform
    # can follow, not the limit)
    for kind, f in (("velocity", LINEARITY_HZ), ("acceleration", lim.acceleration / lim.velocity / (2 * math.pi))):
        w = 2 * math.pi * f
        amp = EXCURSION_LEVEL * min(lim.position, lim.velocity / w, lim.acceleration / w**2)
        trace, win = sine_point(bench, k, amp, f, quick)
        if not _measured(trace, win):
            out.setdefault("fault", trace.fault)
            continue
        if kind == "velocity":
            out["velocity_commanded"] = amp * w
            out["velocity_reached"] = float(np.abs(trace.rate[win, k]).max())
        else:
            acc = ch.moving_average(ch.acceleration(trace.t_s, trace.rate), 5)
            out["acceleration_commanded"] = amp * w**2
            out["acceleration_reached"] = float(np.abs(acc[win, k]).max())
        out[f"{kind}_test_hz"] = f
    return out


def _held(k: int, value: float) -> Callable[[float], np.ndarray]:
    """A setpoint stream (pose_at) that holds DOF ``k`` at ``value``."""
    return lambda t: _at(k, value)


def _at(k: int, value: float) -> np.ndarray:
    p = np.zeros(6)
    p[k] = value
    return p


def _move(bench: Bench, k: int, a: float, b: float, lim: ch.DofLimits) -> dict | None:
    """A quintic from ``a`` to ``b`` on DOF ``k``, streamed, within a quarter of the rate
    limits (a stream has no preview: the platform lags it, and a setpoint further than half the
    supervisor's divergence limit from the measured pose is refused)."""
    d = abs(b - a)
    if d == 0:
        return None
    duration = max(1.875 * d / (0.25 * lim.velocity), math.sqrt(5.774 * d / (0.25 * lim.acceleration)), 0.2)

    def pose_at(t):
        s = min(1.0, t / duration)
        return _at(k, a + (b - a) * s**3 * (10 - 15 * s + 6 * s * s))

    return bench.stream(pose_at, duration + bench.dt_s).fault


def write_report(report: dict, out_dir: str | Path) -> list[Path]:
    """``report.json``, ``report.md`` and (with matplotlib) a Bode plot of each DOF."""
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "report.json"]
    written[0].write_text(json.dumps(report, indent=2, default=float) + "\n")
    plots = {}
    try:
        plots = _plots(report, out)
    except MissingExtra:
        pass  # the report without its plots (install the plots extra for them)
    written += list(plots.values())
    md = out / "report.md"
    md.write_text(_markdown(report, plots))
    written.append(md)
    return written


def _fmt(x, unit="", digits=3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}{unit}"


def _markdown(report: dict, plots: dict) -> str:
    s = report["stamp"]
    lines = [f"# Motion-system characterisation: {s['rig']}, {s['controller']}", "",
             f"Rig file SHA-256 `{s['rig_file_sha256']}`, seed {s['seed']}, loop {s['loop_rate_hz']:g} Hz, "
             f"{'quick' if s['quick'] else 'full'} run ({s['simulated_s']:.0f} s simulated). The command is a "
             f"stream: {s['stream']}. Response: the plant's true pose.", "",
             "## Describing function", "",
             "| DOF | level | -3 dB (Hz) | -90 deg (Hz) | phase at 1 Hz (deg) | tested (Hz) |",
             "|---|---:|---:|---:|---:|---|"]
    for dof, e in report["dofs"].items():
        for level, df in e["describing_function"].items():
            rng = df.get("tested_range_hz") or ["-", "-"]
            lines.append(f"| {dof} | {level} | {_fmt(df.get('bandwidth_minus_3db_hz'))} | "
                         f"{_fmt(df.get('minus_90deg_hz'))} | {_fmt(df.get('phase_at_1hz_deg'))} | "
                         f"{rng[0]}-{rng[1]} |")
    lines += ["", "A dash: no crossing inside the tested range.", "",
              "## Excursion, linearity, noise, hysteresis, threshold, repeatability", "",
              "| DOF | limits: position / velocity / acceleration | linearity (gain spread, 1-100 %) | "
              "acceleration noise | hysteresis | dynamic threshold (s) | repeatability |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for dof, e in report["dofs"].items():
        lim = e["limits"]
        lines.append(f"| {dof} | {_fmt(lim['position'])} / {_fmt(lim['velocity'])} / {_fmt(lim['acceleration'])} | "
                     f"{_fmt(e['linearity']['gain_spread'])} | {_fmt(e['acceleration_noise_ratio'])} | "
                     f"{_fmt(e['hysteresis'])} | {_fmt(e['dynamic_threshold_s'])} | "
                     f"{_fmt(e['repeatability']['spread'])} |")
    lines += ["", "Units are SI (m, rad); hysteresis over the triangle's peak-to-peak; repeatability "
              "the spread of three end positions.", ""]
    lb = report.get("leg_balance")
    if lb:
        lines += ["## Leg balance (heave, 30 %, 0.5 Hz)", "",
                  "RMS leg-length error (mm): " + ", ".join(f"{1e3 * v:.3f}" for v in lb["rms_error_m"])
                  + f"; spread {_fmt(lb['spread'])} of the mean.", ""]
    if report["faults"]:
        lines += ["## Faults during the tests", ""] + [f"- {f.get('test')}: {f.get('code')} {f.get('message', '')}"
                                                      for f in report["faults"]] + [""]
    for dof, path in plots.items():
        lines += [f"![{dof}]({path.name})", ""]
    return "\n".join(lines)


def _plots(report: dict, out: Path) -> dict:
    from stewartd.errors import require_matplotlib

    Figure, FigureCanvasAgg = require_matplotlib("the characterisation's Bode plots")
    paths = {}
    for dof, e in report["dofs"].items():
        fig = Figure(figsize=(6, 5))
        FigureCanvasAgg(fig)
        ax1, ax2 = fig.subplots(2, 1, sharex=True)
        for level, df in e["describing_function"].items():
            if not df.get("frequencies_hz"):
                continue
            f = df["frequencies_hz"]
            ax1.semilogx(f, 20 * np.log10(df["amplitude_ratio"]), "o-", label=level)
            ax2.semilogx(f, df["phase_deg"], "o-", label=level)
        ax1.axhline(-3, color="grey", lw=0.5)
        ax2.axhline(-90, color="grey", lw=0.5)
        ax1.set_ylabel("gain (dB)")
        ax2.set_ylabel("phase (deg)")
        ax2.set_xlabel("frequency (Hz)")
        ax1.set_title(f"{dof}: describing function")
        ax1.legend()
        path = out / f"bode_{dof}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=80)
        paths[dof] = path
    return paths
