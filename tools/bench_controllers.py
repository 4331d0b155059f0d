#!/usr/bin/env python3
"""Cost of one control step per controller: velocity estimate plus controller (trajectory
sample lookup included, no I/O), over a recorded SIL run's inputs.

Usage: python tools/bench_controllers.py [--config FILE] [--scenario NAME] [--steps N]
                                         [--form {both,compiled,numpy}]

Inputs (measured leg lengths and the desired trajectory) come from a PD run of the scenario, so
every controller sees realistic, quantised signals. Each step is timed alone (perf_counter_ns,
garbage collector paused); reported p50, p99 and max in microseconds. A law that reads the
chamber pressures (``uses_pressures``: hydraulic-aware) is bound to a (14,) buffer rewritten in
place before each step, outside the timed part, as the loop does: hover pressures with 0.2 bar
of seeded noise (the SIL transducers'), so that its pressure branches run every step.

Each law is timed in both forms (``--form``): ``compiled`` (``use_compiled()``: the law's and
the estimator's numba kernels, as the loop runs them where numba is installed; a law without a
kernel, or without numba, says ``numpy`` in the form column) and ``numpy`` (the reference).
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stewartd.control.controllers import CONTROLLERS, controller_class  # noqa: E402
from stewartd.control.estimator import VelocityEstimator  # noqa: E402
from stewartd.control.trajectory import sample  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402
from stewartd.runtime.sim import design_for, run_scenario  # noqa: E402
from stewartd.studies.scenario import load_scenario  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config/motion-bed.toml"))
    ap.add_argument("--scenario", default="paper-angular")
    ap.add_argument("--steps", type=int, default=30000)
    ap.add_argument("--form", choices=("both", "compiled", "numpy"), default="both",
                    help="the compiled step (use_compiled), numpy's, or both (default)")
    args = ap.parse_args()
    rig = load_rig(args.config)
    sc = load_scenario(args.scenario)
    traj = sample(rig, sc.build_profile(rig.trajectory.ramp_s), rig.loop.rate_hz)
    y_m = run_scenario(rig, sc, "pd").record.y_m
    n = min(args.steps, len(y_m))
    design = design_for(rig, traj)
    print(f"{rig.rig.name}, {args.scenario}: {n} steps each")
    print("| controller | form | p50 (us) | p99 (us) | max (us) |")
    print("|---|---|---:|---:|---:|")
    clock = time.perf_counter_ns
    forms = {"both": (True, False), "compiled": (True,), "numpy": (False,)}[args.form]
    for name, fast in ((n, f) for n in CONTROLLERS for f in forms):
        cls = controller_class(name)
        ctl = cls(rig, design if cls.needs_design else None)
        est = VelocityEstimator(rig)
        law_compiled = ctl.use_compiled(fast)
        est.use_compiled(fast)
        form = "compiled" if law_compiled else "numpy"
        if fast and not law_compiled:
            form += " (no kernel)"
        pressures = np.empty(14)
        if cls.uses_pressures:
            ctl.bind_pressures(pressures)
        noise = np.random.default_rng(0).normal(0.0, 2e4, (n, 14))
        hover = np.array([50e5, 60e5] * 6 + [108e5, 3e5])
        dt = np.empty(n)
        gc.collect()
        gc.disable()
        try:
            for k in range(n):
                np.add(hover, noise[k], out=pressures)
                t0 = clock()
                yd = est.update(y_m[k])
                ctl.update(y_m[k], yd, traj.y_d[k], traj.yd_d[k], traj.ydd_d[k])
                dt[k] = clock() - t0
        finally:
            gc.enable()
        us = dt / 1e3
        print(f"| {name} | {form} | {np.median(us):.1f} | {np.percentile(us, 99):.1f} "
              f"| {us.max():.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
