#!/usr/bin/env python3
"""Per-call cost of the rig mathematics on this machine.

Usage: python tools/bench_kinematics.py [--config FILE] [--calls N] [--json OUT]

Each function is called once per pose over N reachable poses (not one pose again and again, so
that branch prediction and caches see realistic input); every call is timed alone with
perf_counter_ns and the table reports the median and the 99th percentile in microseconds. Warm
FK is the control loop's case: the previous solution is the guess and the platform has moved for
one 1 ms period at up to 0.1 m/s and 0.5 rad/s on every axis. The garbage collector is paused
while timing, as the control loop will pause it.
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stewartd.rig import (
    dynamics,
    kinematics,  # noqa: E402
)
from stewartd.rig.dynamics import nominal_body  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402
from stewartd.rig.workspace import sample_reachable  # noqa: E402

TARGETS_US = {"inverse": 10, "jacobian": 20, "forward_warm": 60, "linkspace": 50}


def timed(fn, args_list):
    out = np.empty(len(args_list))
    clock = time.perf_counter_ns
    for k, args in enumerate(args_list):
        t0 = clock()
        fn(*args)
        out[k] = clock() - t0
    return out / 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "config/motion-bed.toml"))
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--json", help="write the figures to this file")
    args = parser.parse_args()

    rig = load_rig(args.config)
    rng = np.random.default_rng(0)
    poses = sample_reachable(rig, args.calls, seed=1, margin_m=0.02)
    rates = rng.uniform(-1, 1, size=poses.shape) * np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
    moved = poses + rates * 1e-3
    lengths_moved = kinematics.inverse_many(rig, moved)
    lengths = kinematics.inverse_many(rig, poses)
    body_offset = nominal_body(rig).scaled(1.2, 1.2, (0.05, -0.05, 0.1))

    cases = {
        "inverse": (lambda q: kinematics.inverse(rig, q), [(q,) for q in poses]),
        "jacobian": (lambda q: kinematics.jacobian(rig, q), [(q,) for q in poses]),
        "jacobian_derivative": (lambda q, r: kinematics.jacobian_derivative(rig, q, r),
                                list(zip(poses, rates))),
        "forward_warm": (lambda y, g: kinematics.forward(rig, y, g), list(zip(lengths_moved, poses))),
        "forward_neutral": (lambda y: kinematics.forward(rig, y), [(y,) for y in lengths]),
        "linkspace": (lambda q, r: dynamics.linkspace(rig, q, r), list(zip(poses, rates))),
        "linkspace_offset_com": (lambda q, r: dynamics.linkspace(rig, q, r, body_offset),
                                 list(zip(poses, rates))),
    }
    # Iteration counts of FK, outside the timing.
    iters_warm = [kinematics.solve_forward(rig, y, g).iterations for y, g in zip(lengths_moved, poses)]
    iters_cold = [kinematics.solve_forward(rig, y).iterations for y in lengths]

    results = {}
    gc.collect()
    gc.disable()
    try:
        for name, (fn, arglist) in cases.items():
            timed(fn, arglist[:500])  # warm up
            t = timed(fn, arglist)
            results[name] = {"median_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99))}
    finally:
        gc.enable()
    results["forward_warm"]["iterations_max"] = int(max(iters_warm))
    results["forward_warm"]["iterations_mean"] = float(np.mean(iters_warm))
    results["forward_neutral"]["iterations_max"] = int(max(iters_cold))
    results["forward_neutral"]["iterations_mean"] = float(np.mean(iters_cold))

    print(f"{rig.rig.name}: {args.calls} calls each, Python {platform.python_version()}, "
          f"numpy {np.__version__}, {platform.machine()}")
    print("| call | median (us) | p99 (us) | target (us) | FK iterations (mean / max) |")
    print("|---|---:|---:|---:|---|")
    for name, r in results.items():
        target = TARGETS_US.get(name, "")
        it = (f"{r['iterations_mean']:.2f} / {r['iterations_max']}" if "iterations_max" in r else "")
        print(f"| {name} | {r['median_us']:.1f} | {r['p99_us']:.1f} | {target} | {it} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"rig": rig.rig.name, "calls": args.calls,
                                               "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
