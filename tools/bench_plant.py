#!/usr/bin/env python3
"""Real-time factor of the SIL plant over a 1 kHz control tick.

Usage: python tools/bench_plant.py [--config FILE] [--seconds S] [--rate HZ] [--json OUT]

Each tick is what the control loop will do against the plant: ``step(valve_v, 1/rate)`` with a
fresh command (sines on all six valves, so the valves, chambers and platform all move) and one
``read()`` of the 20 AD channels. The compiled kernel is loaded (and compiled on a first run)
before timing. Reported: simulated seconds per wall second, and the per-tick cost.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hal.sil import HydraulicPlant  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "config/motion-bed.toml"))
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--json")
    args = parser.parse_args()
    rig = load_rig(args.config)
    dt = 1.0 / args.rate
    plant = HydraulicPlant(rig, seed=0)
    plant.step(np.zeros(6), dt)  # load the kernel
    ticks = int(round(args.seconds * args.rate))
    t = np.arange(ticks) * dt
    commands = 2.0 * np.sin(2 * np.pi * np.outer(t, [0.2, 0.3, 0.5, 0.7, 1.1, 1.3]))
    per_tick = np.empty(ticks)
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        start = time.perf_counter()
        for k in range(ticks):
            t0 = clock()
            plant.step(commands[k], dt)
            plant.read()
            per_tick[k] = clock() - t0
        wall = time.perf_counter() - start
    finally:
        gc.enable()
    substeps = max(1, int(np.ceil(dt / rig.sil.max_substep_s - 1e-9)))
    result = {
        "rig": rig.rig.name, "simulated_s": args.seconds, "wall_s": wall,
        "real_time_factor": args.seconds / wall, "rate_hz": args.rate, "substeps_per_tick": substeps,
        "tick_median_us": float(np.median(per_tick) / 1e3), "tick_p99_us": float(np.percentile(per_tick, 99) / 1e3),
    }
    print(f"{rig.rig.name}: {args.seconds:g} s simulated at {args.rate:g} Hz ({substeps} substeps a tick) "
          f"in {wall:.2f} s wall: real-time factor {result['real_time_factor']:.1f}x; "
          f"tick (step + read) median {result['tick_median_us']:.1f} us, p99 {result['tick_p99_us']:.1f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
