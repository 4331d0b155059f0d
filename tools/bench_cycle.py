#!/usr/bin/env python3
"""Compute time of one control cycle (``ControlLoop.cycle``) on this machine.

Usage: python tools/bench_cycle.py [N] [--config FILE] [--controller NAME] [--scenario NAME]
                                   [--json [OUT]]

The loop is the daemon's: ``stewartd.runtime.assembly.assemble(rig, "sil")`` (board, controller with its
design, supervisor). It comes up to STANDBY, engages, and runs the built-in scenario (default
``paper-angular``) the way the daemon's ``run`` command does (``loop.run(profile,
redesign=True)``: a robust law gets bounds for the profile), in lockstep: the SIL board is
advanced one period after each cycle, outside the timed interval. Only ``loop.cycle()`` is timed
(``time.perf_counter``), with the garbage collector collected, frozen and disabled as the daemon
does. When the profile ends before N cycles, it is run again. A robust law that cannot engage
with the daemon's start-up design (the supervisor stops it: robust-lyapunov on the motion bed
today) is timed again with the profile's design from the start (``--design trajectory``); the
output says so.

Pass 1 times the whole cycle over N cycles (p50, p99, max). Pass 2, on a freshly built loop,
wraps the objects the cycle calls (``board.read``, ``channels`` (``read_into``), ``estimator.update``,
``solver_of(rig).solve_forward``, ``supervisor.limit_setpoint``, ``supervisor.check_cycle``,
``controller.update``, ``board.write``) in timers and reports each stage; ``loop body`` is the
rest of the cycle (the cycle's own code, plus the timers' overhead of about 0.1 us a stage).

``--json`` prints the figures as JSON instead of the table; ``--json OUT`` writes them to OUT.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stewartd.control.trajectory import sample  # noqa: E402
from stewartd.rig.kinematics import solver_of  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402
from stewartd.runtime.assembly import assemble  # noqa: E402
from stewartd.runtime.loop import State  # noqa: E402
from stewartd.studies.scenario import load_scenario  # noqa: E402

try:
    from stewartd.control.design import design_for
except ImportError:  # before design_for moved to stewartd.control.design
    from stewartd.runtime.sim import design_for

CONTROLLERS = ("pd", "robust-lyapunov", "robust-geometric", "hydraulic-aware")
BUDGET_P99_US = 250.0


def _run(loop, profile) -> None:
    """Start the profile as the daemon's ``run`` does: a robust law designed for the profile
    (``redesign=True``; a loop without that option keeps its design)."""
    if "redesign" in inspect.signature(loop.run).parameters:
        loop.run(profile, redesign=True)
    else:
        loop.run(profile)


def _prepare(config: str, controller: str | None, scenario: str, design: str, compiled: bool = True):
    """The loop as the daemon builds it, ENGAGED and running the scenario's profile.
    ``design="trajectory"``: a robust law is designed over the profile before the engage too
    (``design_for``, as ``stewartctl sim`` does), not only for the run."""
    overrides = [f'controller.name="{controller}"'] if controller else None
    rig = load_rig(config, overrides)
    try:
        loop = assemble(rig, "sil", compiled=compiled).loop
    except TypeError:  # before the compiled option
        loop = assemble(rig, "sil").loop
    board = loop.board
    dt = loop.dt_s
    sc = load_scenario(scenario)
    profile = sc.build_profile(rig.trajectory.ramp_s, sc.duration_s)
    if design == "trajectory" and type(loop.controller).needs_design:
        traj = sample(rig, profile, rig.loop.rate_hz)
        loop.controller = type(loop.controller)(rig, design_for(rig, traj))
    for _ in range(100_000):
        if loop.state is not State.OFF:
            break
        loop.cycle()
        board.advance(dt)
    if loop.state is not State.STANDBY:
        raise EngageFailed(f"the loop did not come up to STANDBY (state {loop.state.value})")
    loop.engage()
    while loop.state is State.ENGAGING:
        loop.cycle()
        board.advance(dt)
    if loop.state is not State.ENGAGED:
        raise EngageFailed(f"engage ended in {loop.state.value}: {loop.fault.message if loop.fault else ''}")
    _run(loop, profile)
    return rig, loop, profile


class EngageFailed(RuntimeError):
    pass


def _drive(loop, profile, n: int, stages: _Stages | None = None) -> tuple[np.ndarray, dict]:
    """N lockstep cycles; returns the cycle times (us) and counts of states and restarts."""
    board = loop.board
    dt = loop.dt_s
    out = np.empty(n)
    clock = time.perf_counter
    restarts = 0
    not_engaged = 0
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        for k in range(n):
            if not loop.busy and loop.state is State.ENGAGED:
                _run(loop, profile)
                restarts += 1
            if stages is not None:
                stages.k = k
                stages.attach(loop)  # a run's redesign replaces the controller
            t0 = clock()
            loop.cycle()
            out[k] = clock() - t0
            if loop.state is not State.ENGAGED:
                not_engaged += 1
            board.advance(dt)
    finally:
        gc.enable()
        gc.unfreeze()
    return out * 1e6, {"profile_restarts": restarts, "cycles_not_engaged": not_engaged,
                       "final_state": loop.state.value,
                       "fault": loop.fault.as_dict() if loop.fault else None}


class _Stages:
    """Timers around the objects the cycle calls (instance attributes shadow the methods), and
    the Newton iterations of each cycle's FK."""

    def __init__(self, n: int):
        self.n = n
        self.k = 0
        self.times: dict[str, np.ndarray] = {}
        self.iterations = np.zeros(n)
        self._wrapped: set[int] = set()

    def attach(self, loop) -> None:
        for obj, attr, stage in ((loop.board, "read", "board.read"),
                                 (loop.channels, "leg_lengths_m", "channels"),
                                 (loop.channels, "pressures_pa", "channels"),
                                 (loop.channels, "read_into", "channels"),
                                 (loop.estimator, "update", "estimator.update"),
                                 (solver_of(loop.rig), "solve_forward", "solver.solve_forward"),
                                 (loop.supervisor, "limit_setpoint", "supervisor.limit_setpoint"),
                                 (loop.supervisor, "check_cycle", "supervisor.check_cycle"),
                                 (loop.controller, "update", "controller.update"),
                                 (loop.board, "write", "board.write")):
            if (id(obj), attr) not in self._wrapped:
                self._wrap(obj, attr, stage)
                self._wrapped.add((id(obj), attr))

    def _wrap(self, obj, attr: str, stage: str) -> None:
        fn = getattr(obj, attr)
        buf = self.times.setdefault(stage, np.zeros(self.n))
        iterations = self.iterations if stage == "solver.solve_forward" else None
        clock = time.perf_counter

        def timed(*args, **kwargs):
            t0 = clock()
            result = fn(*args, **kwargs)
            buf[self.k] += clock() - t0
            if iterations is not None:
                iterations[self.k] = result.iterations
            return result

        setattr(obj, attr, timed)

    @staticmethod
    def detach(loop) -> None:
        for obj in (loop.board, loop.channels, loop.estimator, solver_of(loop.rig), loop.supervisor,
                    loop.controller):
            for attr in ("read", "write", "leg_lengths_m", "pressures_pa", "read_into", "update",
                         "solve_forward", "limit_setpoint", "check_cycle"):
                if attr in getattr(obj, "__dict__", {}):
                    delattr(obj, attr)


def _stats(us: np.ndarray) -> dict:
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "mean_us": float(us.mean())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cycles", nargs="?", type=int, default=20000, help="cycles to time (default 20000)")
    parser.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "config/motion-bed.toml"))
    parser.add_argument("--controller", choices=CONTROLLERS,
                        help="override controller.name of the config")
    parser.add_argument("--scenario", default="paper-angular", help="built-in scenario (default paper-angular)")
    parser.add_argument("--design", choices=("daemon", "trajectory"), default="daemon",
                        help="a robust law's design: the daemon's (default) or over the profile")
    parser.add_argument("--numpy", action="store_true",
                        help="the numpy stages (the reference), not the compiled ones (numba)")
    parser.add_argument("--no-stages", action="store_true", help="skip the per-stage pass")
    parser.add_argument("--json", nargs="?", const="-", metavar="OUT",
                        help="JSON instead of the table (to OUT if given)")
    args = parser.parse_args()
    n = args.cycles

    notes: list[str] = []
    design = args.design
    while True:
        try:
            rig, loop, profile = _prepare(args.config, args.controller, args.scenario, design,
                                          not args.numpy)
            total, info = _drive(loop, profile, n)
            failure = (f"the supervisor stopped the run: {info['fault']['message']}"
                       if info["cycles_not_engaged"] else None)
        except EngageFailed as err:
            failure = str(err)
        if failure is None:
            break
        if design == "trajectory":
            raise SystemExit(f"bench_cycle: {failure}")
        notes.append(f"with the daemon's design {failure}; timed with the trajectory design "
                     f"(as stewartctl sim) instead")
        design = "trajectory"
    result = {"config": args.config, "controller": rig.controller.name, "scenario": args.scenario,
              "cycles": n, "python": platform.python_version(), "numpy": np.__version__,
              "machine": platform.machine(), "cycle": _stats(total), "run": info,
              "budget_p99_us": BUDGET_P99_US, "design": design, "notes": notes,
              "fk_compiled": bool(getattr(solver_of(rig), "compiled", False))}

    if not args.no_stages:
        _, loop2, profile2 = _prepare(args.config, args.controller, args.scenario, design,
                                          not args.numpy)
        st = _Stages(n)
        total2, info2 = _drive(loop2, profile2, n, st)
        st.detach(loop2)  # do not leave timers on the rig's cached solver
        stages = {name: t * 1e6 for name, t in st.times.items()}
        rest = total2 - sum(stages.values())
        result["stages"] = {name: _stats(t) for name, t in stages.items()}
        result["stages"]["loop body"] = _stats(rest)
        result["stages_pass"] = {"cycle": _stats(total2), "run": info2,
                                 "fk_iterations_mean": float(st.iterations.mean()),
                                 "fk_iterations_max": int(st.iterations.max())}

    if args.json:
        text = json.dumps(result, indent=2)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n")
        return 0

    c = result["cycle"]
    fk = "compiled" if result["fk_compiled"] else "numpy"
    print(f"{result['controller']} on {args.scenario} ({rig.rig.name}), {n} cycles, lockstep, gc off, FK {fk}")
    print(f"cycle      p50 {c['p50_us']:7.1f} us   p99 {c['p99_us']:7.1f} us   max {c['max_us']:7.1f} us"
          f"   (budget p99 {BUDGET_P99_US:.0f} us: {'ok' if c['p99_us'] <= BUDGET_P99_US else 'OVER'})")
    for note in notes:
        print(f"note: {note}")
    if info["cycles_not_engaged"] or info["fault"]:
        print(f"warning: {info['cycles_not_engaged']} cycles not ENGAGED, fault {info['fault']}")
    if "stages" in result:
        sp = result["stages_pass"]
        print(f"\nper stage (second pass with timers: cycle p50 {sp['cycle']['p50_us']:.1f} us, "
              f"FK {sp['fk_iterations_mean']:.2f} Newton iterations on average, max {sp['fk_iterations_max']})")
        print(f"{'stage':28s} {'p50':>8s} {'p99':>8s} {'mean':>8s} {'max':>8s}  (us)")
        for name, s in result["stages"].items():
            print(f"{name:28s} {s['p50_us']:8.1f} {s['p99_us']:8.1f} {s['mean_us']:8.1f} {s['max_us']:8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
