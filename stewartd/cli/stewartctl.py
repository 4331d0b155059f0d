"""stewartctl: the operator's command-line tool.

This release has ``config check``, ``design`` and ``sim``; the daemon commands (status,
engage, ...) arrive with the daemon.
"""

from __future__ import annotations

import argparse
import json
import sys

from stewartd.errors import ConfigError


def _config_check(args: argparse.Namespace) -> int:
    from stewartd.config import load_rig
    from stewartd.summary import format_summary, rig_summary

    try:
        rig = load_rig(args.file)
    except ConfigError as err:
        if args.json:
            print(json.dumps({"ok": False, "file": err.path,
                              "errors": [{"key": k, "reason": r} for k, r in err.problems]},
                             indent=2))
        else:
            print(f"{err.path}: {len(err.problems)} problem(s)", file=sys.stderr)
            print(str(err), file=sys.stderr)
        return 1
    summary = rig_summary(rig)
    if args.json:
        print(json.dumps({"ok": True, "file": args.file, "summary": summary}, indent=2))
    else:
        print(format_summary(summary, args.file))
    return 0


def _load(file: str, overrides=None):
    from stewartd.config import load_rig

    try:
        return load_rig(file, overrides)
    except ConfigError as err:
        print(str(err), file=sys.stderr)
        return None


def _design(args: argparse.Namespace) -> int:
    from stewartd.design import compute_design

    rig = _load(args.file, args.set)
    if rig is None:
        return 1
    if args.scenario:
        from stewartd.scenario import load_scenario
        from stewartd.sim import design_for
        from stewartd.trajectory import sample

        try:
            sc = load_scenario(args.scenario)
        except ValueError as err:
            print(str(err), file=sys.stderr)
            return 1
        d = design_for(rig, sample(rig, sc.build_profile(rig.trajectory.ramp_s), rig.loop.rate_hz))
    else:
        d = compute_design(rig)
    s = d.summary()
    ok = d.assumption2 and d.assumption3
    if args.json:
        print(json.dumps({"ok": ok, "design": s}, indent=2, default=float))
    else:
        yes = lambda b: "holds" if b else "FAILS"  # noqa: E731
        print(f"design for {rig.rig.name} over the {s['region']} ({s['poses_sampled']} poses) "
              f"and the uncertainty set (sampled bounds)")
        print(f"  |y_dot_d| <= {s['v_max_m_s']:.4g} m/s, |y_ddot_d| <= {s['a_max_m_s2']:.4g} m/s^2")
        print(f"  Assumption 2: lambda_E = {s['lambda_E']:.4f}  ({yes(d.assumption2)}: needs < 1)")
        print(f"  Assumption 3: sigma_lo = {s['sigma_lo_kg']:.1f} kg, sigma_hi = {s['sigma_hi_kg']:.1f} kg"
              f"  ({yes(d.assumption3)})")
        print(f"  law 1: rho(0) = {s['rho_at_zero_error_n']:.4g} N, rho_bar(0) = "
              f"{s['rho_bar_at_zero_error_n']:.4g} N, eta = {s['eta']:.4g}, R_z = {s['R_z']:.4g}"
              f"  (eps = {s['eps']:g})")
        print(f"         g_max = {s['g_max_m_s2']:.4g} m/s^2, kappa = {s['kappa_per_m']:.4g} 1/m")
        print(f"  law 2: rho1(0, 0) = {s['rho1_at_zero_error_n']:.4g} N, eta1 = {s['eta1']:.4g}, "
              f"R_z1 = {s['R_z1']:.4g}  (eps1 = {s['eps1']:g}, S1 = {s['s1_per_s']:g} 1/s)")
        print(f"         g1_max = {s['g1_max_n']:.4g} N, kappa1 = {s['kappa1_kg_per_m']:.4g} kg/m")
        if not ok:
            print("an assumption fails: the robust laws' guarantees do not hold over this region",
                  file=sys.stderr)
    return 0 if ok else 1


def _sim(args: argparse.Namespace) -> int:
    from stewartd.scenario import load_scenario
    from stewartd.sim import run_scenario

    rig = _load(args.config, args.set)
    if rig is None:
        return 1
    try:
        sc = load_scenario(args.scenario)
        result = run_scenario(rig, sc, args.controller, seed=args.seed, duration_s=args.duration,
                              supervised=not args.unsupervised)
    except ValueError as err:  # scenario, trajectory refusal, design: nothing moved
        print(f"stewartctl sim: {err}", file=sys.stderr)
        return 1
    s = result.summary
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(s, fh, indent=2, default=float)
    if args.plot:
        from stewartd import metrics
        from stewartd.sim import ANGULAR
        from stewartd.workspace import AXES

        rec = result.record
        axes = list(sc.excited_axes()) or list(AXES)
        conv = {a: (57.29577951308232 if a in ANGULAR else 1e3) for a in axes}
        metrics.plot_tracking(
            args.plot, rec.t_s,
            {a: rec.pose_cmd[:, AXES.index(a)] * conv[a] for a in axes},
            {a: rec.pose_meas[:, AXES.index(a)] * conv[a] for a in axes},
            {a: ("deg" if a in ANGULAR else "mm") for a in axes},
            f"{result.controller} on {sc.name} ({rig.rig.name}, seed {args.seed})")
    print(format_sim(s))
    return 0


def format_sim(s: dict) -> str:
    from stewartd.workspace import AXES

    lines = [f"{s['controller']} on {s['scenario']}"]
    for a in AXES:
        if a not in s:
            continue
        m = s[a]
        unit = m["unit"]
        k = 1.0 if unit == "deg" else 1e3
        u = "deg" if unit == "deg" else "mm"
        freqs = ", ".join(f"{f:g} Hz: {e * 100:+.1f} % / {p:+.1f} deg"
                          for f, e, p in zip(m["frequencies_hz"], m["amplitude_error"], m["phase_lag_deg"]))
        lines.append(f"  {a:6s} amplitude error / phase lag  {freqs};  rms {m['rms_error'] * k:.3f} {u}, "
                     f"peak {m['peak_error'] * k:.3f} {u}")
    t = s["timing"]
    lines.append(f"  legs: rms error {s['leg_rms_error_m'] * 1e3:.3f} mm, peak {s['leg_peak_error_m'] * 1e3:.3f} mm;"
                 f" min cushion margin {s['min_cushion_margin_m'] * 1e3:.1f} mm; peak leg speed "
                 f"{s['peak_leg_speed_m_s']:.3f} m/s")
    lines.append(f"  valves: chattering {s['chattering_v_rms_above_20hz']:.3f} V rms above 20 Hz "
                 f"({s['valve_v_rms_above_5hz']:.3f} above 5 Hz), "
                 f"total variation {s['valve_total_variation_v_per_s']:.1f} V/s, saturated "
                 f"{s['saturated_fraction'] * 100:.1f} % of cycles")
    lines.append(f"  compute: p50 {t['compute_p50_s'] * 1e6:.1f} us, p99 {t['compute_p99_s'] * 1e6:.1f} us, "
                 f"max {t['compute_max_s'] * 1e6:.1f} us a cycle; supply min {s['min_supply_pa'] / 1e5:.1f} bar")
    if s.get("faults"):
        lines.append("  supervisor faults: " + "; ".join(f"{f['code']} at {f['time_s']:.2f} s ({f['reaction']}): "
                                                         f"{f['message']}" for f in s["faults"][:3])
                     + f"; final state {s.get('final_state')}")
    if s.get("plant_faults"):
        lines.append("  plant faults injected: " + ", ".join(f"{f['kind']} at {f['at_s']:g} s" for f in s["plant_faults"]))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stewartctl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    config = sub.add_parser("config", help="rig configuration files")
    config_sub = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = config_sub.add_parser("check", help="validate a rig file and print its summary")
    check.add_argument("file", help="rig configuration (TOML)")
    check.add_argument("--json", action="store_true", help="machine-readable output")
    check.set_defaults(func=_config_check)

    design = sub.add_parser("design", help="controller bounds and the paper's assumptions")
    design.add_argument("file", help="rig configuration (TOML)")
    design.add_argument("--scenario", help="design over the poses this scenario visits "
                        "(default: the whole reachable workspace)")
    design.add_argument("--json", action="store_true")
    design.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                        help="override a config value, e.g. controller.kv_n_s_m=2e4")
    design.set_defaults(func=_design)

    sim = sub.add_parser("sim", help="run a controller against the SIL plant in lockstep")
    sim.add_argument("--config", required=True, help="rig configuration (TOML)")
    sim.add_argument("--controller", help="pd, robust-lyapunov or robust-geometric "
                     "(default: controller.name of the config)")
    sim.add_argument("--scenario", required=True, help="built-in name or scenario TOML file")
    sim.add_argument("--duration", type=float, help="seconds of profile (default: the scenario's)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--json", metavar="OUT", help="write the metrics as JSON")
    sim.add_argument("--plot", metavar="OUT.png", help="plot command against response")
    sim.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                     help="override a config value, e.g. controller.kv_n_s_m=2e4 (repeatable)")
    sim.add_argument("--unsupervised", action="store_true",
                     help="studies only: no supervisor faults, so an unstable setting runs to the end")
    sim.set_defaults(func=_sim)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
