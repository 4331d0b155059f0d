#!/usr/bin/env python3
"""All three controllers on the reference scenarios, and the paper's claims checked.

Usage: python tools/compare.py [--scenarios paper-angular,paper-translational,...] [--jobs 2]
       [--json OUT] [--set KEY=VALUE ...]

Each scenario runs on its own rig's config (``config/<rig>.toml``) with the tuned gains there,
seed 0, in SIL lockstep. Per controller and scenario: amplitude error and phase lag at each
frequency (mean over the excited axes, pose from FK of the measured legs), chattering, share of
saturated cycles, smallest cushion margin, wall time. Then the claims of issue 4: on
paper-angular and paper-translational each robust law has a smaller amplitude error and a
smaller phase lag than PD at both frequencies, with every leg at least 20 mm from its cushions,
and at most 10 % amplitude error at 0.2 Hz; on paper-angular-heavy the robust laws lose less
tracking (RMS error, measured) than PD does, against their nominal runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CONTROLLERS = ("pd", "robust-lyapunov", "robust-geometric")
DEFAULT = ("paper-angular", "paper-translational", "paper-angular-heavy", "prototype-angular")


def _one(job):
    from stewartd.rig.loader import load_rig
    from stewartd.runtime.sim import run_scenario
    from stewartd.studies.scenario import load_scenario

    scenario, controller, overrides = job
    sc = load_scenario(scenario)
    rig = load_rig(ROOT / "config" / f"{sc.rig}.toml", overrides)
    t0 = time.perf_counter()
    s = run_scenario(rig, sc, controller).summary
    wall = time.perf_counter() - t0
    axes = [a for a in ("surge", "sway", "heave", "roll", "pitch", "yaw") if a in s]
    return {"scenario": scenario, "controller": controller, "wall_s": wall,
            "freqs": s[axes[0]]["frequencies_hz"],
            "amplitude_error": np.mean([s[a]["amplitude_error"] for a in axes], axis=0).tolist(),
            "phase_lag_deg": np.mean([s[a]["phase_lag_deg"] for a in axes], axis=0).tolist(),
            "rms_error": float(np.mean([s[a]["rms_error"] for a in axes])),
            "unit": s[axes[0]]["unit"], "chattering_v": s["chattering_v_rms_above_20hz"], "osc5_v": s["valve_v_rms_above_5hz"],
            "saturated": s["saturated_fraction"], "cushion_m": s["min_cushion_margin_m"],
            "compute_p99_s": s["timing"]["compute_p99_s"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default=",".join(DEFAULT))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json")
    args = ap.parse_args()
    scenarios = args.scenarios.split(",")
    jobs = [(s, c, args.set) for s in scenarios for c in CONTROLLERS]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(_one, jobs))
    print("| scenario | controller | amp err 0.2 / 0.6 Hz | lag 0.2 / 0.6 Hz (deg) | rms error | "
          "chatter (V rms > 20 Hz) | valve V rms > 5 Hz | saturated | cushion margin | compute p99 | wall |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        k = 1.0 if r["unit"] == "deg" else 1e3
        u = "deg" if r["unit"] == "deg" else "mm"
        print(f"| {r['scenario']} | {r['controller']} | "
              + " / ".join(f"{e * 100:.1f} %" for e in r["amplitude_error"]) + " | "
              + " / ".join(f"{p:.1f}" for p in r["phase_lag_deg"])
              + f" | {r['rms_error'] * k:.3f} {u} | {r['chattering_v']:.3f} | {r['osc5_v']:.3f} | {r['saturated'] * 100:.1f} % "
              f"| {r['cushion_m'] * 1e3:.0f} mm | {r['compute_p99_s'] * 1e6:.0f} us | {r['wall_s']:.1f} s |")
    by = {(r["scenario"], r["controller"]): r for r in rows}
    print()
    ok_all = True
    for sc in ("paper-angular", "paper-translational"):
        if (sc, "pd") not in by:
            continue
        pd = by[(sc, "pd")]
        for c in CONTROLLERS[1:]:
            r = by[(sc, c)]
            amp = all(a < b for a, b in zip(r["amplitude_error"], pd["amplitude_error"]))
            lag = all(a < b for a, b in zip(r["phase_lag_deg"], pd["phase_lag_deg"]))
            margin = r["cushion_m"] >= 0.020
            ten = r["amplitude_error"][0] <= 0.10
            quiet = r["chattering_v"] <= 0.5 and r["osc5_v"] <= 0.5
            ok = amp and lag and margin and ten and quiet
            ok_all &= ok
            print(f"{sc}: {c} beats pd in amplitude {amp}, in phase {lag}; legs >= 20 mm from "
                  f"cushions {margin}; <= 10 % at 0.2 Hz {ten}; valves <= 0.5 V rms above 20 Hz and 5 Hz {quiet}")
    if ("paper-angular-heavy", "pd") in by and ("paper-angular", "pd") in by:
        loss = {c: by[("paper-angular-heavy", c)]["rms_error"] - by[("paper-angular", c)]["rms_error"]
                for c in CONTROLLERS}
        for c in CONTROLLERS[1:]:
            ok = loss[c] < loss["pd"]
            ok_all &= ok
            print(f"paper-angular-heavy: {c} loses {loss[c]:+.4f} deg rms against nominal, pd "
                  f"{loss['pd']:+.4f}: less than pd {ok}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    print("all claims hold" if ok_all else "some claims fail (see above)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
