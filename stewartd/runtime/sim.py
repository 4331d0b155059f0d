"""The SIL scenario runner: a controller against ``hal.sil`` in lockstep, through the same
control loop the daemon runs (``stewartd.runtime.loop.ControlLoop``, supervisor included), measured the
way docs/acceptance.md says.

Each cycle (period ``1 / loop.rate_hz``) is the loop's: read the board (AD volts at t_k), leg
lengths, velocity estimate, FK for monitoring, setpoint, supervisor, controller, write; then the
lockstep clock advances the plant one period, so the command computed from the sample at t_k
drives the valves over [t_k, t_k+1], as on a real rig with a one-period computation.

The measured pose is forward kinematics of the measured (quantised) leg lengths, warm-started;
the true pose comes from the plant (``truth``, test-only data) and is reported beside it.
``compute_s`` is the whole cycle from read to write (the SIL board's read and write included).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import numpy as np

from stewartd.control.controllers import controller_class
from stewartd.control.design import Design, design_for
from stewartd.control.trajectory import check_trajectory, sample
from stewartd.rig.workspace import AXES
from stewartd.runtime.assembly import assemble
from stewartd.runtime.loop import State
from stewartd.studies import metrics
from stewartd.studies.scenario import Scenario, check_rig

if TYPE_CHECKING:
    from hal.sil.board import SilBoard
    from stewartd.rig.config import RigConfig

ANGULAR = {"roll", "pitch", "yaw"}
SETTLE_S = 5.0


@dataclass
class SimRecord:
    """Arrays of one run, one row per cycle."""

    t_s: np.ndarray
    y_m: np.ndarray  # measured leg lengths
    y_true: np.ndarray
    y_d: np.ndarray
    valve_v: np.ndarray
    pose_cmd: np.ndarray
    pose_meas: np.ndarray
    pose_true: np.ndarray
    compute_s: np.ndarray
    supply_pa: np.ndarray


@dataclass
class SimResult:
    controller: str
    scenario: str
    record: SimRecord
    design: Design | None
    summary: dict = field(default_factory=dict)


def run_scenario(rig: RigConfig, scenario: Scenario, controller: str | None = None,
                 seed: int = 0, duration_s: float | None = None, supervised: bool = True) -> SimResult:
    """The scenario through the control loop (``stewartd.runtime.loop.ControlLoop``, supervisor
    included) in lockstep: the plant starts hovering at neutral, the loop comes up to STANDBY,
    engages (at neutral already: a short settle), then runs the profile. The record's time is
    measured from the start of the profile."""
    check_rig(scenario, rig)
    name = controller or rig.controller.name
    cls = controller_class(name)
    run_s = scenario.duration_s if duration_s is None else duration_s
    profile = scenario.build_profile(rig.trajectory.ramp_s, run_s)
    traj = sample(rig, profile, rig.loop.rate_hz)
    check_trajectory(rig, traj)  # raises before anything moves
    design = design_for(rig, traj) if cls.needs_design else None
    assembly = assemble(rig, "sil", controller=name, design=design, seed=seed,
                        overrides=scenario.plant_overrides(), faults=scenario.plant_faults(),
                        initial_pose=np.zeros(6), supervised=supervised, lockstep=True)
    loop, step = assembly.loop, assembly.step
    board = cast("SilBoard", assembly.board)  # assemble(rig, "sil", ...) built it
    ctl = loop.controller

    while loop.state is State.OFF:
        step()
    loop.engage()
    while loop.state is State.ENGAGING:
        step()
    t0 = loop.t_s
    if loop.state is State.ENGAGED:
        loop.run(profile)  # else the supervisor stopped the engage: record what happens
    n = len(traj.t_s)
    rec = SimRecord(traj.t_s.copy(), np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)),
                    np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)),
                    np.empty(n), np.empty(n))
    clock = time.perf_counter
    for k in range(n):
        c0 = clock()
        loop.cycle()
        rec.compute_s[k] = clock() - c0
        rec.y_m[k] = loop.y_m
        rec.y_d[k] = loop.y_setpoint
        rec.valve_v[k] = loop.volts
        rec.pose_cmd[k] = loop.pose_cmd
        rec.pose_meas[k] = loop.pose_meas
        truth = board.truth
        rec.y_true[k] = truth.leg_lengths_m
        rec.pose_true[k] = truth.pose
        rec.supply_pa[k] = truth.supply_pa
        assembly.advance()
    assembly.close()
    result = SimResult(name, scenario.name, rec, design)
    result.summary = summarise(rig, scenario, result, ctl, run_s, board)
    result.summary["faults"] = [f.as_dict() for f in loop.supervisor.history]
    result.summary["final_state"] = loop.state.value
    result.summary["profile_start_s"] = t0
    return result


def _axis_scale(axis: str) -> float:
    return math.degrees(1.0) if axis in ANGULAR else 1.0


def summarise(rig, scenario, result: SimResult, ctl, run_s: float, board) -> dict:
    rec = result.record
    t = rec.t_s
    out: dict = {"controller": result.controller, "scenario": scenario.name,
                 "faults": [], "plant_faults": [{"kind": f.kind, "at_s": f.at_s, "leg": f.leg}
                                                for f in board.active_faults]}
    q = np.percentile(rec.compute_s, [50, 99])
    out["timing"] = {"p50": float(q[0]), "p99": float(q[1]), "max": float(rec.compute_s.max()),
                     "compute_p50_s": float(q[0]), "compute_p99_s": float(q[1]),
                     "compute_max_s": float(rec.compute_s.max()),
                     "period_s": 1.0 / rig.loop.rate_hz, "unit": "s"}
    excited = scenario.excited_axes()
    all_freqs = sorted({f for fs in excited.values() for f in fs})
    try:
        i0, i1 = metrics.analysis_window(t, all_freqs, settle_s=SETTLE_S, end_s=run_s)
    except ValueError as err:  # too short for a whole number of periods: no tracking figures
        out["tracking_note"] = str(err)
        excited, i0, i1 = {}, int(np.searchsorted(t, SETTLE_S)), int(np.searchsorted(t, run_s, "right"))
        i0 = min(i0, max(0, i1 - 2))
    for axis, freqs in excited.items():
        a = AXES.index(axis)
        scale = _axis_scale(axis)
        m = metrics.axis_tracking(t, rec.pose_cmd[:, a], rec.pose_meas[:, a], freqs,
                                  settle_s=SETTLE_S, end_s=run_s, scale=scale)
        mt = metrics.axis_tracking(t, rec.pose_cmd[:, a], rec.pose_true[:, a], freqs,
                                   settle_s=SETTLE_S, end_s=run_s, scale=scale)
        out[axis] = {"amplitude_error": m["amplitude_error"], "phase_lag_deg": m["phase_lag_deg"],
                     "rms_error": m["rms_error"], "peak_error": m["peak_error"],
                     "frequencies_hz": list(freqs), "unit": "deg" if axis in ANGULAR else "m",
                     "true_state": {"amplitude_error": mt["amplitude_error"],
                                    "phase_lag_deg": mt["phase_lag_deg"],
                                    "rms_error": mt["rms_error"], "peak_error": mt["peak_error"]}}
    window = slice(i0, i1)  # whole periods of every excited frequency (no FFT leakage)
    leg_err = rec.y_m[window] - rec.y_d[window]
    out["leg_rms_error_m"] = float(np.sqrt(np.mean(leg_err**2)))
    out["leg_peak_error_m"] = float(np.abs(leg_err).max())
    lo, hi = rig.legs.min_length_m, rig.legs.max_length_m
    out["min_cushion_margin_m"] = float(min((rec.y_true - lo).min(), (hi - rec.y_true).min()))
    ch = metrics.chattering(t[window], rec.valve_v[window], cutoff_hz=20.0)
    out["chattering_v_rms_above_20hz"] = float(ch["mean_rms_above"])
    # The platform's lowest coupled modes lie near 14-32 Hz: a limit cycle in one of them shows
    # below 20 Hz. The test signals stop at 0.6 Hz, so valve content above 5 Hz is not tracking:
    # it is the stability indicator used for tuning.
    out["valve_v_rms_above_5hz"] = float(metrics.chattering(t[window], rec.valve_v[window],
                                                            cutoff_hz=5.0)["mean_rms_above"])
    out["valve_total_variation_v_per_s"] = float(np.mean(ch["total_variation_per_s"]))
    out["saturated_fraction"] = ctl.saturated_fraction
    out["nonfinite_cycles"] = ctl.nonfinite_cycles
    if getattr(ctl, "disabled", None):  # parts the rig's transducers cannot feed
        out["controller_disabled"] = dict(ctl.disabled)
    out["peak_leg_speed_m_s"] = float(np.abs(np.diff(rec.y_true, axis=0)).max() * rig.loop.rate_hz)
    out["min_supply_pa"] = float(rec.supply_pa.min())
    if result.design is not None:
        out["design"] = result.design.summary()
    return out
