#!/usr/bin/env python3
"""Run one scenario over a grid of config values and tabulate tracking against chattering.

Usage:
  python tools/sweep.py --scenario paper-angular --controller robust-geometric \\
      --grid controller.s1_per_s=50.0,100.0 --grid controller.eps1=3e5,1e6 [--set KEY=VALUE ...]
      [--config config/motion-bed.toml] [--duration S] [--jobs 2] [--json OUT]

Every combination of the --grid values is run in SIL (lockstep, seed 0) with the --set values
on top of the config. Table columns: amplitude error and phase lag per frequency (mean over
the excited axes, measured pose), valve chattering (V rms above 20 Hz, mean over valves), share
of cycles with a valve on its rail, and the smallest leg distance to the cushions.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _one(job):
    from stewartd.rig.loader import load_rig
    from stewartd.runtime.sim import run_scenario
    from stewartd.studies.scenario import load_scenario

    config, overrides, scenario, controller, duration = job
    rig = load_rig(config, overrides)
    s = run_scenario(rig, load_scenario(scenario), controller, duration_s=duration,
                     supervised=False).summary
    axes = [a for a in ("surge", "sway", "heave", "roll", "pitch", "yaw") if a in s]
    amp = np.mean([s[a]["amplitude_error"] for a in axes], axis=0).tolist()
    lag = np.mean([s[a]["phase_lag_deg"] for a in axes], axis=0).tolist()
    return {"overrides": overrides, "amplitude_error": amp, "phase_lag_deg": lag,
            "chattering_v": s["chattering_v_rms_above_20hz"], "osc5_v": s["valve_v_rms_above_5hz"], "saturated": s["saturated_fraction"],
            "min_cushion_margin_m": s["min_cushion_margin_m"], "freqs": s[axes[0]]["frequencies_hz"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config/motion-bed.toml"))
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--controller", required=True)
    ap.add_argument("--grid", action="append", default=[], help="KEY=V1,V2,...")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--duration", type=float)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args()
    keys, values = [], []
    for g in args.grid:
        k, _, v = g.partition("=")
        keys.append(k)
        values.append(v.split(","))
    combos = [list(args.set) + [f"{k}={v}" for k, v in zip(keys, vals)]
              for vals in itertools.product(*values)] or [list(args.set)]
    jobs = [(args.config, c, args.scenario, args.controller, args.duration) for c in combos]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(_one, jobs))
    freqs = rows[0]["freqs"]
    head = " | ".join([*keys, *(f"amp err {f:g} Hz" for f in freqs), *(f"lag {f:g} Hz" for f in freqs),
                       "chatter V rms", "valve V rms > 5 Hz", "saturated", "cushion margin mm"])
    print(f"{args.controller} on {args.scenario}" + (f" with {' '.join(args.set)}" if args.set else ""))
    print(f"| {head} |")
    print("|" + "---|" * (len(keys) + 2 * len(freqs) + 4))
    for r in rows:
        vals = [o.partition("=")[2] for o in r["overrides"][len(args.set):]]
        cells = [*vals, *(f"{e * 100:.1f} %" for e in r["amplitude_error"]),
                 *(f"{p:.1f} deg" for p in r["phase_lag_deg"]), f"{r['chattering_v']:.3f}", f"{r['osc5_v']:.3f}",
                 f"{r['saturated'] * 100:.1f} %", f"{r['min_cushion_margin_m'] * 1e3:.0f}"]
        print("| " + " | ".join(cells) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
