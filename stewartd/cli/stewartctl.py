"""stewartctl: the operator's command-line tool.

Offline: ``config check``, ``design``, ``sim``, ``export``. Against a running daemon
(``--socket PATH``, default /run/stewartd/stewartd.sock): ``status``, ``engage``, ``park``,
``stop``, ``estop``, ``reset``, ``move``, ``run``, ``setpoint``, ``wait``, ``faults``,
``stats``, ``watch``, ``record``. Exit status 1 on any failure, with a message saying whether
the daemon is not running, refused (and why), or the user lacks permission; 2 for a usage error
(argparse's: an unknown option, or a value out of its range, named with the range); 141 when
standard output closes early (``stewartctl watch | head``: quietly, as a Unix tool killed by
SIGPIPE). No failure an operator can cause prints a traceback: :func:`main` is the boundary.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any

from stewartd.errors import ConfigError, StewartdError
from stewartd.files import open_regular

#: the longest --timeout (s): a socket's timeout must fit the kernel's and Python's clocks
MAX_TIMEOUT_S = 86400.0


def real(what: str, *, above: float | None = None, lo: float | None = None,
         hi: float | None = None):
    """An argparse ``type``: a finite float, above ``above`` (exclusive) and within ``lo`` ..
    ``hi`` (inclusive) where given; anything else is a usage error that names the option (argparse
    adds it), the value and the range."""
    bounds = [f"above {above:g}" if above is not None else None,
              f"at least {lo:g}" if lo is not None else None,
              f"at most {hi:g}" if hi is not None else None]
    expected = f"{what}" + (" " + " and ".join(b for b in bounds if b) if any(bounds) else "")

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if (not math.isfinite(x) or (above is not None and not x > above)
                or (lo is not None and x < lo) or (hi is not None and x > hi)):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return x
    return parse


def integer(lo: int, hi: int | None = None):
    """An argparse ``type``: a whole number from ``lo`` to ``hi`` (inclusive; no upper bound
    without it), refused naming the range (``1e20`` is not a whole number; 10**20 is out of
    range rather than a value no frame can carry)."""
    expected = f"a whole number from {lo} to {hi}" if hi is not None else f"a whole number, at least {lo}"

    def parse(text: str) -> int:
        try:
            n = int(text, 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if n < lo or (hi is not None and n > hi):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return n
    return parse


def _config_check(args: argparse.Namespace) -> int:
    """Validate a rig file and print its summary. Unless ``--no-system``, the users and groups
    of ``[daemon]`` must also exist on this machine (the daemon's start would fail otherwise);
    they are reported as problems with their key path, like the file's own."""
    from pathlib import Path

    from hal.links import budget_for
    from stewartd.rig.config import system_problems
    from stewartd.rig.loader import load_rig
    from stewartd.rig.summary import format_summary, rig_summary

    try:
        rig = load_rig(args.file)
        problems = [] if getattr(args, "no_system", False) else system_problems(rig)
        link = budget_for(rig)  # the board's link at the loop rate (None: the simulated rig)
        if link is not None and not link[0].fits:
            assert link[0].problem is not None  # a budget that does not fit says why
            problems.append((link[1], link[0].problem))
        if problems:
            raise ConfigError(str(Path(args.file)), problems)  # as load_rig names it
    except ConfigError as err:
        if args.json:
            print(json.dumps({"ok": False, "file": err.path,
                              "errors": [{"key": k, "reason": r} for k, r in err.problems]},
                             indent=2))
        else:
            print(f"{err.path}: {len(err.problems)} problem(s)", file=sys.stderr)
            print(str(err), file=sys.stderr)
        return 1
    from stewartd.rig.config import host_warnings

    warnings = host_warnings(rig)
    if not args.json:
        for key_path, text in warnings:
            print(f"{args.file}: warning: {key_path}: {text}", file=sys.stderr)
    summary = rig_summary(rig)
    budgets = []
    for name in ("serial", "can"):
        budget = budget_for(rig, name)
        assert budget is not None  # both are links
        budgets.append(budget[0])
    summary["link_budget"] = {
        "backend": rig.board.backend,
        "links": [{"link": b.link, "rate_hz": b.rate_hz, "load": b.load, "limit": b.limit,
                   "max_rate_hz": b.max_rate_hz, "sample_delay_cycles": b.sample_delay_cycles,
                   "fits": b.fits, **b.detail} for b in budgets]}
    if args.json:
        print(json.dumps({"ok": True, "file": args.file, "summary": summary,
                          "warnings": [{"key": k, "warning": t} for k, t in warnings]}, indent=2))
    else:
        print(format_summary(summary, args.file))
        print(f"link budget (board.backend = {rig.board.backend!r}; each board link at the loop rate):")
        for b in budgets:
            print(f"  {b.describe()}")
    return 0


def _load(file: str, overrides=None):
    from stewartd.rig.loader import load_rig

    try:
        return load_rig(file, overrides)
    except ConfigError as err:
        print(str(err), file=sys.stderr)
        return None


def _design(args: argparse.Namespace) -> int:
    from stewartd.control.design import compute_design

    rig = _load(args.file, args.set)
    if rig is None:
        return 1
    if args.scenario:
        from stewartd.control.trajectory import sample
        from stewartd.runtime.sim import design_for
        from stewartd.studies.scenario import load_scenario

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
    from stewartd.runtime.sim import run_scenario
    from stewartd.studies.scenario import load_scenario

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
        with open_regular(args.json, "w", encoding="utf-8") as fh:
            json.dump(s, fh, indent=2, default=float)
    if args.plot:
        from stewartd.rig.workspace import AXES
        from stewartd.runtime.sim import ANGULAR
        from stewartd.studies import metrics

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


def _characterise(args: argparse.Namespace) -> int:
    from pathlib import Path

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from stewartd.runtime.characterise import CharacterisationError, run, write_report
    from stewartd.studies.characterisation import DOFS

    rig = _load(args.config, args.set)
    if rig is None:
        return 1
    axes = tuple(args.axes.split(",")) if args.axes else DOFS
    unknown = [a for a in axes if a not in DOFS]
    if unknown:
        print(f"stewartctl characterise: --axes {', '.join(unknown)}: expected some of "
              f"{', '.join(DOFS)}", file=sys.stderr)
        return 2
    console = Console(stderr=True)
    columns = (TextColumn("{task.description:28s}"), BarColumn(), TextColumn("{task.percentage:3.0f} %"),
               TimeElapsedColumn())
    try:
        with Progress(*columns, console=console, disable=not console.is_terminal) as bar:
            task = bar.add_task("starting", total=1.0)
            report = run(rig, args.controller, dofs=axes, quick=args.quick, seed=args.seed,
                         config_text=Path(args.config).read_text(encoding="utf-8"),
                         progress=lambda what, done: bar.update(task, description=what, completed=done))
            bar.update(task, completed=1.0)
    except (CharacterisationError, ValueError) as err:
        print(f"stewartctl characterise: {err}", file=sys.stderr)
        return 1
    written = write_report(report, args.report)
    for dof, bw in report["bandwidth_minus_3db_hz"].items():
        e = report["dofs"][dof]["describing_function"]
        df = next(iter(e.values()))
        print(f"{dof:6s} -3 dB {bw if bw is None else round(bw, 2)} Hz, -90 deg "
              f"{df.get('minus_90deg_hz') and round(df['minus_90deg_hz'], 2)} Hz, phase at 1 Hz "
              f"{df.get('phase_at_1hz_deg') and round(df['phase_at_1hz_deg'], 1)} deg")
    if report["faults"]:
        print(f"{len(report['faults'])} test(s) ended by a fault (report.md lists them)")
    print(f"report: {', '.join(str(p) for p in written)}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from stewartd.control.controllers import CONTROLLERS
    from stewartd.errors import MissingExtra
    from stewartd.rig.config import read_rig_text
    from stewartd.runtime import sweep as runner
    from stewartd.studies import sweep as plan
    from stewartd.studies.scenario import check_rig, load_scenario

    rig = _load(args.config, args.set)
    if rig is None:
        return 1
    controllers = args.controller or [rig.controller.name]
    unknown = [c for c in controllers if c not in CONTROLLERS]
    if unknown:
        print(f"stewartctl sweep: --controller {', '.join(unknown)}: expected one of "
              f"{', '.join(CONTROLLERS)}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
        check_rig(scenario, rig)
        axes = plan.select_axes(plan.uncertainty_axes(rig), args.axes.split(",") if args.axes else None)
        cases = plan.matrix(axes, args.design, samples=args.samples, seed=args.seed)
    except ValueError as err:  # scenario, axes, design
        print(f"stewartctl sweep: {err}", file=sys.stderr)
        return 1
    text = read_rig_text(args.config)
    jobs = runner.jobs_for(text, args.config, args.set, rig, scenario, controllers, cases,
                           seed=args.seed, duration_s=args.duration)
    client = None
    try:
        if args.scheduler:
            executor, client = runner.dask_executor(args.scheduler)
            where = f"the Dask scheduler at {args.scheduler}"
        else:
            executor = runner.local_executor(args.jobs)
            where = f"{args.jobs} local process(es)"
    except MissingExtra as err:
        print(f"stewartctl sweep: {err}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as err:  # no scheduler there, or not an address
        print(f"stewartctl sweep: cannot reach the scheduler {args.scheduler}: {err}", file=sys.stderr)
        return 1
    console = Console(stderr=True)
    print(f"stewartctl sweep: {len(jobs)} runs ({len(controllers)} controller(s) x {len(cases)} "
          f"cases, design {args.design}) on {where}", file=sys.stderr)
    columns = (TextColumn("{task.description:24s}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn())
    try:
        with Progress(*columns, console=console, disable=not console.is_terminal) as bar:
            task = bar.add_task("sweep", total=len(jobs))
            results = runner.run_sweep(
                jobs, executor,
                progress=lambda done, total, row: bar.update(
                    task, completed=done, description=f"{row['controller']} {'ok' if row['passed'] else 'FAIL'}"))
    finally:
        executor.shutdown(wait=True)
        if client is not None:
            client.close()
    out: dict[str, Any] = {"stamp": runner.stamp(text, args.config, rig, scenario, controllers, args.design, axes,
                                 args.seed, args.samples),
           "summary": plan.summary_by_controller(results),
           "results": plan.worst_first(results)}
    if args.out:
        with open_regular(args.out, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2, default=float)
    print(plan.format_table(results, axes, limit=args.rows))
    for name, s in out["summary"].items():
        faults = ", ".join(f"{k} x{v}" for k, v in s["faults"].items()) or "none"
        print(f"{name}: {s['passed']}/{s['cases']} cases pass; worst amplitude error "
              f"{s['worst_amplitude_error']:.1%}, worst lag {s['worst_phase_lag_deg']:.1f} deg, "
              f"closest to a cushion {s['min_cushion_margin_m'] * 1e3:.1f} mm; faults: {faults}")
    if args.out:
        print(f"results: {args.out}")
    return 0 if all(r["passed"] for r in results) else 3


def _replay(args: argparse.Namespace) -> int:
    from stewartd.runtime.replay import format_report, read_log, replay

    rig = _load(args.config, args.set)
    if rig is None:
        return 1
    try:
        log = read_log(args.input)
        report = replay(rig, log, args.controller, seed=args.seed)
    except ValueError as err:  # the log, or a rig that does not engage
        print(f"stewartctl replay: {err}", file=sys.stderr)
        return 1
    if args.json:
        with open_regular(args.json, "w", encoding="utf-8") as fh:
            json.dump(report.as_dict(), fh, indent=2, default=float)
    print(format_report(report))
    return 0 if report.clean else 3


def _host_test(args: argparse.Namespace) -> int:
    from stewartd.interfaces.host_test import run, run_moog

    addr, sep, port = args.target.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536 or not addr:
        print(f"stewartctl host-test: --target {args.target!r}: expected HOST:PORT, e.g. "
              "127.0.0.1:7800", file=sys.stderr)
        return 2
    if args.mode == "moog":
        report = run_moog((addr, int(port)), bind=args.bind)
    else:
        key = None
        if args.key_file is not None:
            try:
                with open(args.key_file, encoding="ascii") as fh:
                    key = bytes.fromhex(fh.read().strip())
            except (OSError, ValueError, UnicodeDecodeError) as err:
                print(f"stewartctl host-test: --key-file {args.key_file}: {err}", file=sys.stderr)
                return 2
        report = run((addr, int(port)), stream_hz=args.rate, timeout_test=args.timeout_test,
                     host_timeout_s=args.host_timeout, bind=args.bind, key=key)
    if args.json:
        with open_regular(args.json, "w", encoding="utf-8") as fh:
            json.dump(report.as_dict(), fh, indent=2)
    print(report.format())
    return 0 if report.passed else 3


def axis_line(axis: str, m: dict) -> str:
    """One axis of a tracking summary: amplitude error and phase lag per frequency, RMS."""
    k, u = (1.0, "deg") if m["unit"] == "deg" else (1e3, "mm")
    freqs = ", ".join(f"{f:g} Hz: {e * 100:+.1f} % / {p:+.1f} deg"
                      for f, e, p in zip(m["frequencies_hz"], m["amplitude_error"], m["phase_lag_deg"]))
    line = f"  {axis:6s} amplitude error / phase lag  {freqs};  rms {m['rms_error'] * k:.3f} {u}"
    if "peak_error" in m:
        line += f", peak {m['peak_error'] * k:.3f} {u}"
    return line


def format_sim(s: dict) -> str:
    from stewartd.rig.workspace import AXES

    lines = [f"{s['controller']} on {s['scenario']}"]
    for a in AXES:
        if a in s:
            lines.append(axis_line(a, s[a]))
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


DEFAULT_SOCKET = "/run/stewartd/stewartd.sock"


def _report(args: argparse.Namespace, cmd: str, err: Exception) -> None:
    """One operator's message for a failure to talk to the daemon."""
    from stewartd.interfaces.client import (
        DaemonDisconnected,
        DaemonNotRunning,
        DaemonPermissionDenied,
        DaemonRefused,
        DaemonTimeout,
    )

    if isinstance(err, DaemonNotRunning):
        text = str(err)
    elif isinstance(err, DaemonPermissionDenied):
        text = f"permission denied: {err} (is your user in the daemon's group?)"
    elif isinstance(err, DaemonRefused):
        text = f"{cmd} refused: {err}"
    elif isinstance(err, DaemonTimeout):
        text = f"no answer from the daemon: {err}"
    elif isinstance(err, DaemonDisconnected):
        text = f"the daemon closed the connection during {cmd}: {err}"
    else:
        text = f"cannot talk to the daemon at {args.socket}: {err}"
    print(f"stewartctl: {text}", file=sys.stderr)


#: commands the daemon answers when their motion is planned (up to seconds for a long profile)
_PLANNED = {"engage", "park", "move", "run"}


def _daemon(args: argparse.Namespace, cmd: str, cmd_args: dict | None = None):
    from stewartd.interfaces.client import call

    timeout = max(args.timeout, 60.0) if cmd in _PLANNED else args.timeout
    try:
        return call(args.socket, cmd, cmd_args, timeout_s=timeout)
    except OSError as err:  # every Daemon* error is an OSError or a RuntimeError
        _report(args, cmd, err)
    except RuntimeError as err:
        _report(args, cmd, err)
    return None


def _query(args: argparse.Namespace, cmd: str):
    """A read-only daemon query; prints it as JSON when --json was given. Returns (result,
    done): done when nothing is left to print (failure or JSON)."""
    r = _daemon(args, cmd)
    if r is not None and args.json:
        print(json.dumps(r, indent=2))
        return r, True
    return r, r is None


def _status(args: argparse.Namespace) -> int:
    import math

    st, done = _query(args, "status")
    if done:
        return 0 if st is not None else 1
    p = st["pose"]
    lp = st["loop"]
    print(f"state   {st['state']}" + ("  (moving)" if st.get("busy") else ""))
    print(f"pose    surge {p[0] * 1e3:+.1f} sway {p[1] * 1e3:+.1f} heave {p[2] * 1e3:+.1f} mm, "
          f"roll {math.degrees(p[3]):+.2f} pitch {math.degrees(p[4]):+.2f} yaw {math.degrees(p[5]):+.2f} deg")
    print("legs    " + " ".join(f"{y:.4f}" for y in st["leg_lengths_m"]) + " m")
    pr = st["pressures_pa"]
    print(f"supply  {pr[12] / 1e5:.1f} bar; chambers A/B " + " ".join(
        f"{pr[2 * i] / 1e5:.0f}/{pr[2 * i + 1] / 1e5:.0f}" for i in range(6)) + " bar")
    print(f"loop    {lp['cycles']} cycles, missed {lp['missed_deadlines']}, compute p99 "
          f"{lp['compute_p99_s'] * 1e6:.0f} us, lateness p99 {lp['lateness_p99_s'] * 1e6:.0f} us")
    for f in st["faults"]:
        print(f"FAULT   {f['code']} ({f['reaction']}): {f['message']}")
    return 0


def _simple(cmd: str):
    def run(args: argparse.Namespace) -> int:
        r = _daemon(args, cmd)
        if r is None:
            return 1
        print(f"{cmd}: state {r['state']}")
        return 0
    return run


def _move(args: argparse.Namespace) -> int:
    r = _daemon(args, "move", {"pose": [args.surge_m, args.sway_m, args.heave_m, args.roll_deg,
                                        args.pitch_deg, args.yaw_deg], "duration_s": args.duration})
    if r is None:
        return 1
    print(f"move: state {r['state']}")
    return 0


def _read_run_files(name: str) -> tuple[str, dict[str, bytes]]:
    """The scenario text to send (a built-in name as it is) and the files it names, read here
    as the user who runs stewartctl: the daemon opens no path a client gives it. Raises
    ``ValueError`` naming the file."""
    import tomllib
    from pathlib import Path

    from stewartd.studies.scenario import BUILT_IN, MAX_SCENARIO_BYTES

    path = Path(name)
    if name in BUILT_IN:
        return name, {}
    try:
        path.stat()
    except (FileNotFoundError, NotADirectoryError):
        return name, {}  # not a file: the daemon says whether it is a scenario's name
    except OSError as err:
        raise ValueError(f"{name}: cannot read: {err.strerror or err}") from None
    if not path.is_file():
        raise ValueError(f"{name}: not a regular file")
    if path.stat().st_size > MAX_SCENARIO_BYTES:
        raise ValueError(f"{name}: {path.stat().st_size} bytes, above the {MAX_SCENARIO_BYTES}-byte "
                         "limit of a scenario (a long profile goes in a CSV file)")
    try:
        with open_regular(path, "rb") as fh:  # never a FIFO: it blocks
            text = fh.read().decode("utf-8")
        data = tomllib.loads(text)
    except UnicodeDecodeError:
        raise ValueError(f"{name}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{name}: not valid TOML: {err}") from None
    except RecursionError:
        raise ValueError(f"{name}: its TOML nests too deeply") from None
    except OSError as err:
        raise ValueError(f"{name}: cannot read: {err.strerror or err}") from None
    csv = data.get("profile", {}).get("csv") if isinstance(data.get("profile"), dict) else None
    files: dict[str, bytes] = {}
    if isinstance(csv, str):
        csv_path = Path(csv) if Path(csv).is_absolute() else path.parent / csv
        try:
            with open_regular(csv_path, "rb") as fh:  # never a FIFO: it blocks
                files[csv] = fh.read()
        except OSError as err:
            raise ValueError(f"{name}: profile.csv: cannot read {csv_path}: "
                             f"{err.strerror or err}") from None
    return text, files


def _run(args: argparse.Namespace) -> int:
    from stewartd.interfaces.client import Connection
    from stewartd.interfaces.messages import MAX_UPLOAD_CHUNK_BYTES

    try:
        text, files = _read_run_files(args.profile)
    except ValueError as err:
        print(f"stewartctl: run: {err}", file=sys.stderr)
        return 1
    try:
        with Connection(args.socket, args.timeout) as conn:
            for name, data in files.items():  # in pieces, on the connection that runs them
                for offset in range(0, max(len(data), 1), MAX_UPLOAD_CHUNK_BYTES):
                    piece = data[offset:offset + MAX_UPLOAD_CHUNK_BYTES]
                    conn.request("upload", {"name": name, "offset": offset, "data": piece,
                                            "final": offset + len(piece) >= len(data)})
            r = conn.request("run", {"scenario": text, "duration_s": args.duration},
                             timeout_s=max(args.timeout, 60.0))
    except (OSError, RuntimeError) as err:  # every Daemon* error is one of them
        _report(args, "run", err)
        return 1
    total = r["duration_s"]
    import time

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    console = Console(stderr=True)
    columns = (TextColumn("run"), BarColumn(), TextColumn("{task.completed:5.1f}/{task.total:.1f} s"),
               TimeRemainingColumn())
    # a progress bar on a terminal only: a script or a log gets the summary lines alone
    with Progress(*columns, console=console, disable=not console.is_terminal) as bar:
        task = bar.add_task("run", total=total)
        while True:  # until the profile ends
            st = _daemon(args, "status")
            if st is None:
                return 1
            run = st.get("run")
            if run is None:
                break
            bar.update(task, completed=run["progress"] * total)
            time.sleep(0.2)
        bar.update(task, completed=total)
    last = st.get("last_run") or {}
    if st["faults"]:
        f = st["faults"][0]
        print(f"run ended by a fault: {f['code']}: {f['message']}", file=sys.stderr)
        return 1
    for axis, m in last.get("axes", {}).items():
        print(axis_line(axis, m))
    if last.get("note"):
        print(f"  {last['note']}")
    if not last.get("completed", False):
        print("stewartctl: run: the profile did not run to its end (stopped?)", file=sys.stderr)
        return 1
    return 0


def _setpoint(args: argparse.Namespace) -> int:
    r = _daemon(args, "setpoint", {"pose": [args.surge_m, args.sway_m, args.heave_m, args.roll_deg,
                                            args.pitch_deg, args.yaw_deg]})
    if r is None:
        return 1
    print(f"setpoint: state {r['state']} (the daemon now watches this host: without another "
          f"setpoint within the host timeout it fades to neutral)")
    return 0


def _wait(args: argparse.Namespace) -> int:
    """Poll the state until it is one of the wanted ones; a fault or estop on the way ends the
    wait with a failure (unless that is what was asked for)."""
    import time

    from stewartd.interfaces.client import DaemonNotRunning, DaemonRefused, DaemonTimeout, call
    from stewartd.runtime.loop import State

    wanted = {w.strip().upper() for w in args.states.split(",")}
    unknown = wanted - {s.value for s in State}
    if unknown:
        print(f"stewartctl: wait: unknown state {', '.join(sorted(unknown))} (states: "
              f"{', '.join(s.value for s in State)})", file=sys.stderr)
        return 2
    t_end = time.monotonic() + args.timeout_s
    st = None
    while True:
        try:  # a daemon still starting (no socket yet, or answering "starting") is waited for
            st = call(args.socket, "status", timeout_s=args.timeout)
        except (DaemonNotRunning, DaemonTimeout, DaemonRefused) as err:
            if isinstance(err, DaemonRefused) and err.code != "starting":
                _report(args, "wait", err)
                return 1
            if time.monotonic() > t_end:
                _report(args, "wait", err)
                return 1
            time.sleep(0.1)
            continue
        except (OSError, RuntimeError) as err:
            _report(args, "wait", err)
            return 1
        if st["state"] in wanted:
            print(f"wait: state {st['state']}")
            return 0
        if st["state"] in ("FAULT", "ESTOP"):
            why = f": {st['faults'][0]['code']}: {st['faults'][0]['message']}" if st["faults"] else ""
            print(f"stewartctl: wait for {args.states}: the daemon is in {st['state']}{why}", file=sys.stderr)
            return 1
        if time.monotonic() > t_end:
            print(f"stewartctl: wait for {args.states}: still {st['state']} after {args.timeout_s:g} s",
                  file=sys.stderr)
            return 1
        time.sleep(0.1)


def _stats(args: argparse.Namespace) -> int:
    r = _daemon(args, "stats", {"reset": args.reset})
    if r is None:
        return 1
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    n = max(r["cycles"], 1)
    print(f"cycles   {r['cycles']}, missed deadlines {r['missed_deadlines']} "
          f"({100 * r['missed_deadlines'] / n:.3f} %), longest overrun streak {r['longest_overrun_streak']}")
    for what in ("compute", "lateness"):
        print(f"{what:8s} p50 {r[what + '_p50_s'] * 1e6:.0f} us, p99 {r[what + '_p99_s'] * 1e6:.0f} us, "
              f"max {r[what + '_max_s'] * 1e6:.0f} us")
    if args.reset:
        print("statistics reset")
    return 0


def _subscribe(args: argparse.Namespace, decimation: int, duration_s: float | None):
    """(connection, header) of a telemetry subscription, or None after reporting why not."""
    from stewartd.interfaces.client import Connection

    try:
        conn = Connection(args.socket, args.timeout)
    except (OSError, RuntimeError) as err:
        _report(args, "subscribe", err)
        return None
    try:
        header = conn.request("subscribe", {"decimation": decimation, "duration_s": duration_s})["header"]
    except (OSError, RuntimeError) as err:
        conn.close()
        _report(args, "subscribe", err)
        return None
    return conn, header


def _push_timeout(header: dict) -> float:
    meta = header["meta"]
    return max(5.0, 4.0 * header["frame_cycles"] * meta["decimation"] / meta["rate_hz"])


def _record_stream(conn, writer, header: dict, args: argparse.Namespace, rate: float) -> bool:
    """Write pushed frames until the subscription ends; False when the stream stopped early."""
    from stewartd.interfaces.client import DaemonDisconnected, DaemonTimeout
    from stewartd.interfaces.recording import TelemetryError

    while True:
        try:
            msg = conn.next_push(_push_timeout(header))
        except (DaemonDisconnected, DaemonTimeout) as err:
            print(f"\nstewartctl: record: the stream stopped early ({err}); {args.file} keeps "
                  f"the {writer.cycles} samples that arrived", file=sys.stderr)
            return False
        if "telemetry_end" in msg:
            return True
        if "telemetry" in msg:
            try:
                writer.write(msg["telemetry"])
            except TelemetryError as err:
                print(f"\nstewartctl: record: bad telemetry from the daemon: {err}", file=sys.stderr)
                return False
            if sys.stderr.isatty():
                sys.stderr.write(f"\rrecording {writer.cycles / rate:6.1f}/{args.duration:g} s")


def _record(args: argparse.Namespace) -> int:
    """Record every cycle (or every --decimation-th) for --duration seconds to FILE."""
    from stewartd.interfaces.recording import StreamWriter, TelemetryError

    got = _subscribe(args, args.decimation, args.duration)
    if got is None:
        return 1
    conn, header = got
    rate = header["meta"]["rate_hz"] / args.decimation
    try:
        writer = StreamWriter(args.file, header)
    except (OSError, TelemetryError) as err:
        conn.close()
        print(f"stewartctl: record: cannot write {args.file}: {getattr(err, 'strerror', None) or err}",
              file=sys.stderr)
        return 1
    write_error = None
    with conn:
        try:
            ok = _record_stream(conn, writer, header, args, rate)
        except KeyboardInterrupt:  # the frames that arrived are in the file
            print(f"\nstewartctl: record: interrupted; {args.file} keeps what arrived", file=sys.stderr)
            ok = False
        except OSError as err:  # writing the file (a full disk): the stream's errors are caught
            write_error = err
    try:
        writer.close()  # the last buffered frames: a full disk refuses them too
    except OSError as err:
        write_error = write_error or err
    if sys.stderr.isatty():
        sys.stderr.write("\n")
    if write_error is not None:
        print(f"stewartctl: record: cannot write {args.file}: {write_error.strerror or write_error}; "
              "it keeps the samples written before", file=sys.stderr)
        return 1
    print(f"record: {writer.cycles} samples ({writer.cycles / rate:.2f} s at {rate:g} Hz) in {args.file}")
    return 0 if ok else 1


def _state_and_faults(header: dict, row: dict) -> tuple[str, list[str]]:
    """A telemetry sample's state name and latched fault codes, by the header's tables."""
    meta = header["meta"]
    states = {code: name for name, code in meta["state_codes"].items()}
    bits = int(row["faults"][0])
    return (states.get(int(row["state"][0]), "?"),
            [code for i, code in enumerate(meta["fault_bits"]) if bits >> i & 1])


def format_watch(header: dict, row: dict) -> str:
    """The live view of one telemetry sample (``row``: field -> 1-D array)."""
    import math

    meta = header["meta"]
    state, faults = _state_and_faults(header, row)
    pc, pm = row["pose_cmd"], row["pose_est"]

    def pose(p):
        return (f"{p[0] * 1e3:+7.1f} {p[1] * 1e3:+7.1f} {p[2] * 1e3:+7.1f} mm  "
                f"{math.degrees(p[3]):+6.2f} {math.degrees(p[4]):+6.2f} {math.degrees(p[5]):+6.2f} deg")
    pr = row["pressures_pa"]
    lines = [
        f"{meta['rig']}  t {row['t_s'][0]:9.3f} s  state {state}"
        + (f"  FAULT {', '.join(faults)}" if faults else ""),
        "             surge    sway   heave        roll  pitch    yaw",
        f"command  {pose(pc)}",
        f"measured {pose(pm)}",
        "legs     " + " ".join(f"{y:.4f}" for y in row["y_m"]) + " m",
        "speed    " + " ".join(f"{v:+.3f}" for v in row["y_dot_est"]) + " m/s",
        "valves   " + " ".join(f"{v:+.2f}" for v in row["valve_v"]) + " V",
        f"supply   {_bar(pr[12]):>6s} bar   A/B " + " ".join(
            f"{_bar(pr[2 * i])}/{_bar(pr[2 * i + 1])}" for i in range(6)) + " bar",
        f"cycle    compute {row['compute_s'][0] * 1e6:5.0f} us  lateness {row['lateness_s'][0] * 1e6:5.0f} us",
    ]
    return "\n".join(lines)


def watch_table(header: dict, row: dict):
    """The live view of one telemetry sample as a rich table (a terminal's ``watch``)."""
    import math

    from rich.table import Table

    meta = header["meta"]
    state, faults = _state_and_faults(header, row)
    title = f"{meta['rig']}  t {row['t_s'][0]:.3f} s  state {state}"
    table = Table(title=title + (f"  [bold red]FAULT {', '.join(faults)}[/]" if faults else ""),
                  title_justify="left")
    table.add_column("")
    for axis in ("surge mm", "sway mm", "heave mm", "roll deg", "pitch deg", "yaw deg"):
        table.add_column(axis, justify="right")
    for name, p in (("command", row["pose_cmd"]), ("measured", row["pose_est"])):
        table.add_row(name, *(f"{v * 1e3:+.1f}" for v in p[:3]),
                      *(f"{math.degrees(v):+.2f}" for v in p[3:]))
    legs = Table(show_header=True, title=None)
    legs.add_column("")
    for i in range(1, 7):
        legs.add_column(f"leg {i}", justify="right")
    pr = row["pressures_pa"]
    legs.add_row("length m", *(f"{y:.4f}" for y in row["y_m"]))
    legs.add_row("speed m/s", *(f"{v:+.3f}" for v in row["y_dot_est"]))
    legs.add_row("valve V", *(f"{v:+.2f}" for v in row["valve_v"]))
    legs.add_row("A/B bar", *(f"{_bar(pr[2 * i])}/{_bar(pr[2 * i + 1])}" for i in range(6)))
    grid = Table.grid()
    grid.add_row(table)
    grid.add_row(legs)
    grid.add_row(f"supply {_bar(pr[12])} bar   compute {row['compute_s'][0] * 1e6:.0f} us   "
                 f"lateness {row['lateness_s'][0] * 1e6:.0f} us")
    return grid


def _bar(pa: float) -> str:
    """Pa as whole bar; '-' for a pressure the rig does not measure (NaN)."""
    return "-" if pa != pa else f"{pa / 1e5:.0f}"


def _last_row(header: dict, frame: dict) -> dict:
    import numpy as np

    out = {}
    n = frame["n"]
    for name, width, dt in header["fields"]:
        a = np.frombuffer(frame["data"][name], dtype=np.dtype(dt).newbyteorder("<")).reshape(n, width)
        out[name] = a[-1]
    return out


def _watch(args: argparse.Namespace) -> int:
    """A live view of the daemon from its telemetry, refreshed about ten times a second."""
    got = _subscribe(args, args.decimation, args.duration)
    if got is None:
        return 1
    conn, header = got
    from contextlib import nullcontext

    from rich.console import Console
    from rich.live import Live

    console = Console()
    # a terminal gets a live table (rich redraws it in place); a pipe gets plain text blocks
    tty = console.is_terminal
    live = Live(console=console, refresh_per_second=10, auto_refresh=False) if tty else None
    shown = 0
    try:
        with conn, live or nullcontext():
            while args.count is None or shown < args.count:
                msg = conn.next_push(_push_timeout(header))
                if "telemetry_end" in msg:
                    break
                if "telemetry" not in msg:
                    continue
                row = _last_row(header, msg["telemetry"])
                if live is not None:  # a terminal (tty)
                    live.update(watch_table(header, row), refresh=True)
                else:
                    print(format_watch(header, row) + "\n", flush=True)
                shown += 1
    except KeyboardInterrupt:
        return 0
    except StewartdError as err:  # the client's errors only: standard output's are main's
        _report(args, "watch", err)
        return 1
    return 0


def _export(args: argparse.Namespace) -> int:
    from stewartd.interfaces.export import export_csv, plot_recording
    from stewartd.interfaces.recording import TelemetryError, read_recording

    if not args.csv and not args.plot:
        print("stewartctl: export: say --csv OUT.csv and/or --plot OUT.png", file=sys.stderr)
        return 2
    path = args.file  # the file in hand, for an error that does not name it (a full disk)
    try:
        rec = read_recording(path)
        if args.csv:
            path = args.csv
            export_csv(rec, path)
        if args.plot:
            path = args.plot
            plot_recording(rec, path)
    except TelemetryError as err:
        print(f"stewartctl: export: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # a FIFO or a device (refused unopened), a full disk, no such file
        text = str(err) if isinstance(err, StewartdError) else f"{path}: {err.strerror or err}"
        print(f"stewartctl: export: {text}", file=sys.stderr)
        return 1
    print(f"export: {len(rec)} samples of {rec.meta.get('rig', '?')}"
          + (" (the file ends inside a frame: a cut recording)" if rec.truncated else "")
          + "".join(f" -> {p}" for p in (args.csv, args.plot) if p))
    return 0


def _faults(args: argparse.Namespace) -> int:
    r, done = _query(args, "faults")
    if done:
        return 0 if r is not None else 1
    if not r["faults"]:
        print("no faults")
    for f in r["faults"]:
        print(f"{f['time_s']:10.3f} s  {f['code']:18s} {f['reaction']:6s} {f['message']}")
    if r["latched"]:
        print(f"latched: {r['latched']['code']}: {r['latched']['message']}")
    return 0


def _scenario_name(text: str) -> str:
    """``run``'s profile: a built-in name or a path; one too long to be either (the system
    refuses it as a file name) is a usage error rather than an ``ENAMETOOLONG`` traceback."""
    import errno

    from stewartd.studies.scenario import BUILT_IN

    if text in BUILT_IN:
        return text
    try:
        os.stat(text)
    except OSError as err:
        if err.errno == errno.ENAMETOOLONG:
            shown = text if len(text) <= 40 else text[:40] + "..."
            raise argparse.ArgumentTypeError(
                f"{shown!r} ({len(text)} characters) is neither a built-in scenario "
                f"({', '.join(BUILT_IN)}) nor a file name this system takes: "
                f"{err.strerror}") from None
    except ValueError:  # a NUL byte
        raise argparse.ArgumentTypeError(f"{text!r}: a file name holds no NUL byte") from None
    return text


TIMEOUT = real("a number of seconds", above=0.0, hi=MAX_TIMEOUT_S)
DURATION = real("a number of seconds", above=0.0)
SEED = integer(0, 2**32 - 1)


def _decimation(text: str) -> int:
    from stewartd.interfaces.messages import MAX_DECIMATION

    return integer(1, MAX_DECIMATION)(text)


DECIMATION = _decimation


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stewartctl", description=__doc__.splitlines()[0])
    parser.add_argument("--socket", default=DEFAULT_SOCKET, help=f"daemon socket (default {DEFAULT_SOCKET})")
    parser.add_argument("--timeout", type=TIMEOUT, default=5.0,
                        help=f"seconds to wait for the daemon (above 0, at most {MAX_TIMEOUT_S:g})")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    status = sub.add_parser("status", help="state, pose, legs, pressures, faults, loop statistics")
    status.add_argument("--json", action="store_true")
    status.set_defaults(func=_status)
    for name, text in (("engage", "rise smoothly to neutral"), ("park", "return smoothly to the settled pose"),
                       ("stop", "stop the motion and hold"), ("estop", "valves to null, dump valve open"),
                       ("reset", "clear a latched fault whose cause is gone")):
        sub.add_parser(name, help=text).set_defaults(func=_simple(name))
    move = sub.add_parser("move", help="move to a pose (m and deg) over a duration")
    for axis in ("surge_m", "sway_m", "heave_m", "roll_deg", "pitch_deg", "yaw_deg"):
        move.add_argument(axis, type=real("a finite number"))
    move.add_argument("--duration", type=DURATION, required=True, help="seconds")
    move.set_defaults(func=_move)
    run = sub.add_parser("run", help="run a profile: a built-in scenario name or a scenario TOML file")
    run.add_argument("profile", type=_scenario_name)
    run.add_argument("--duration", type=DURATION, help="seconds (default: the scenario's)")
    run.set_defaults(func=_run)
    setpoint = sub.add_parser("setpoint", help="send one streamed host setpoint (m and deg); the host "
                              "is then watched and silence fades to neutral")
    for axis in ("surge_m", "sway_m", "heave_m", "roll_deg", "pitch_deg", "yaw_deg"):
        setpoint.add_argument(axis, type=real("a finite number"))
    setpoint.set_defaults(func=_setpoint)
    wait = sub.add_parser("wait", help="wait until the state is one of STATES (comma-separated)")
    wait.add_argument("states", metavar="STATES", help="e.g. STANDBY or ENGAGED,STANDBY")
    wait.add_argument("--timeout", dest="timeout_s", type=real("a number of seconds", lo=0.0), default=120.0, help="seconds (default 120)")
    wait.set_defaults(func=_wait)
    stats = sub.add_parser("stats", help="loop statistics (compute time, lateness, missed deadlines)")
    stats.add_argument("--reset", action="store_true", help="start the statistics again")
    stats.add_argument("--json", action="store_true")
    stats.set_defaults(func=_stats)
    watch = sub.add_parser("watch", help="live view of commands, measurements, valves and timing")
    watch.add_argument("--decimation", type=DECIMATION, default=100, help="every N-th cycle (default 100: 10 Hz at 1 kHz)")
    watch.add_argument("--duration", type=DURATION, help="seconds (default: until Ctrl-C)")
    watch.add_argument("--count", type=integer(1), help="stop after this many updates")
    watch.set_defaults(func=_watch)
    record = sub.add_parser("record", help="record every cycle to a telemetry file")
    record.add_argument("file", metavar="FILE")
    record.add_argument("--duration", type=DURATION, required=True, help="seconds")
    record.add_argument("--decimation", type=DECIMATION, default=1, help="every N-th cycle (default 1: all)")
    record.set_defaults(func=_record)
    export = sub.add_parser("export", help="a telemetry recording to CSV and/or a PNG plot")
    export.add_argument("file", metavar="FILE")
    export.add_argument("--csv", metavar="OUT.csv")
    export.add_argument("--plot", metavar="OUT.png")
    export.set_defaults(func=_export)
    faults = sub.add_parser("faults", help="fault history")
    faults.add_argument("--json", action="store_true")
    faults.set_defaults(func=_faults)
    config = sub.add_parser("config", help="rig configuration files")
    config_sub = config.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    check = config_sub.add_parser(
        "check", help="validate a rig file and print its summary",
        description="Validate a rig file and print its summary. The users and groups of [daemon] "
        "(permitted_users, permitted_groups, socket_group) must also exist on this system, as "
        "the daemon needs them at start; --no-system skips that (a file checked on another "
        "machine, CI).")
    check.add_argument("file", help="rig configuration (TOML)")
    check.add_argument("--json", action="store_true", help="machine-readable output")
    check.add_argument("--no-system", action="store_true",
                       help="do not look up [daemon] users and groups on this system")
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
    sim.add_argument("--controller", help="pd, robust-lyapunov, robust-geometric or hydraulic-aware "
                     "(default: controller.name of the config)")
    sim.add_argument("--scenario", required=True, help="built-in name or scenario TOML file")
    sim.add_argument("--duration", type=DURATION, help="seconds of profile (default: the scenario's)")
    sim.add_argument("--seed", type=SEED, default=0)
    sim.add_argument("--json", metavar="OUT", help="write the metrics as JSON")
    sim.add_argument("--plot", metavar="OUT.png", help="plot command against response")
    sim.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                     help="override a config value, e.g. controller.kv_n_s_m=2e4 (repeatable)")
    sim.add_argument("--unsupervised", action="store_true",
                     help="studies only: no supervisor faults, so an unstable setting runs to the end")
    sim.set_defaults(func=_sim)
    chz = sub.add_parser("characterise", help="motion-system characterisation on the SIL plant "
                         "(describing function, excursion, linearity, noise, hysteresis, ...)")
    chz.add_argument("--config", required=True, help="rig configuration (TOML)")
    chz.add_argument("--controller", help="pd, robust-lyapunov, robust-geometric or hydraulic-aware "
                     "(default: controller.name of the config)")
    chz.add_argument("--axes", help="comma-separated DOFs (default: all six)")
    chz.add_argument("--quick", action="store_true",
                     help="fewer frequencies, one level, shorter tests: minutes, for CI")
    chz.add_argument("--seed", type=SEED, default=0)
    chz.add_argument("--report", required=True, metavar="DIR",
                     help="where report.md, report.json and the Bode plots go")
    chz.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                     help="override a config value (repeatable)")
    chz.set_defaults(func=_characterise)
    sw = sub.add_parser("sweep", help="robustness sweep: controllers x plant parameters over the "
                        "uncertainty set, on local processes or a Dask cluster")
    sw.add_argument("--config", required=True, help="rig configuration (TOML)")
    sw.add_argument("--controller", action="append", metavar="NAME",
                    help="a controller to sweep (repeatable; default: controller.name of the config)")
    sw.add_argument("--scenario", default="paper-angular", help="built-in name or scenario TOML "
                    "(default paper-angular); its [plant] section is replaced by each case")
    sw.add_argument("--design", choices=("oat", "lhs", "corners"), default="oat",
                    help="oat: each parameter to each end alone (default); lhs: a Latin "
                    "hypercube of --samples points; corners: every combination of the ends")
    sw.add_argument("--samples", type=integer(1, 100_000), default=20, help="points of the Latin hypercube")
    sw.add_argument("--axes", help="comma-separated uncertainty axes (default: all)")
    sw.add_argument("--duration", type=DURATION, help="seconds of profile (default: the scenario's)")
    sw.add_argument("--seed", type=SEED, default=0, help="plant noise seed and the hypercube's")
    sw.add_argument("--jobs", type=integer(1, 1024), default=os.cpu_count() or 1,
                    help="local worker processes (default: one per CPU)")
    sw.add_argument("--scheduler", metavar="ADDRESS",
                    help="a Dask scheduler (tcp://HOST:PORT): run there instead of locally")
    sw.add_argument("--out", metavar="FILE.json", help="write every result and the stamp as JSON")
    sw.add_argument("--rows", type=integer(0), help="table rows to show (default: all)")
    sw.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                    help="override a config value (repeatable)")
    sw.set_defaults(func=_sweep)
    rp = sub.add_parser("replay", help="a recorded host stream (CSV) through the dispatcher, "
                        "the supervisor and the SIL plant, offline: limit hits and saturation")
    rp.add_argument("--config", required=True, help="rig configuration (TOML)")
    rp.add_argument("--input", required=True, metavar="FILE.csv",
                    help="time_s and six pose, leg-length or cueing values a row")
    rp.add_argument("--controller", help="the law (default: controller.name of the config)")
    rp.add_argument("--seed", type=SEED, default=0)
    rp.add_argument("--json", metavar="OUT", help="write the report as JSON")
    rp.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                    help="override a config value (repeatable)")
    rp.set_defaults(func=_replay)
    ht = sub.add_parser("host-test", help="conformance test of a daemon's UDP host interface "
                        "(docs/host-protocol.md): plays a host, moves the platform a little")
    ht.add_argument("--target", required=True, metavar="HOST:PORT", help="the daemon's [host] address")
    ht.add_argument("--mode", choices=("stewartd", "moog"), default="stewartd",
                    help="the protocol the daemon's [host] speaks (default stewartd's)")
    ht.add_argument("--rate", type=real("a rate in Hz", above=0.0, hi=10_000.0), default=60.0, help="the pose stream's rate (Hz)")
    ht.add_argument("--timeout-test", action="store_true",
                    help="also fall silent past the host timeout (the platform fades: a latched fault)")
    ht.add_argument("--host-timeout", type=real("a number of seconds", above=0.0, hi=3600.0), default=2.0, metavar="S",
                    help="the daemon's supervisor.host_timeout_s (for the pause and silence checks)")
    ht.add_argument("--bind", default="127.0.0.1", help="the host's own address (allowlisted)")
    ht.add_argument("--key-file", metavar="FILE", help="the daemon's host key ([host] key_file); "
                    "without it the datagrams are version 1 (a daemon with require_key = false)")
    ht.add_argument("--json", metavar="OUT", help="write the checks as JSON")
    ht.set_defaults(func=_host_test)
    # --socket and --timeout after the command too (`stewartctl status --socket P`); given
    # there, they win over the ones before it
    for name, p in sub.choices.items():
        if name not in ("config", "design", "sim", "export"):
            p.add_argument("--socket", default=argparse.SUPPRESS, help="daemon socket")
            if "--timeout" not in p._option_string_actions:  # wait has a --timeout of its own
                p.add_argument("--timeout", type=TIMEOUT, default=argparse.SUPPRESS,
                               help="seconds to wait for the daemon's answer")
    return parser


#: the exit status when standard output closed early (128 + SIGPIPE, as a shell reports a tool
#: that SIGPIPE ended: ``stewartctl watch | head``)
EXIT_BROKEN_PIPE = 141


def _stdout_to_devnull() -> None:
    """Point standard output at /dev/null, so that the interpreter's last flush of what is
    still buffered neither fails nor prints "Exception ignored"."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no real stdout (a test's capture)
        pass


def main(argv: list[str] | None = None) -> int:
    """Parse, run the command and be the boundary of its failures: a reader of standard output
    that went away ends the command quietly (``EXIT_BROKEN_PIPE``); standard output on a full
    disk, or a file error no command foresaw, is one line naming the command (status 1);
    Ctrl-C is status 130. A failure an operator cannot cause still shows its traceback."""
    args = build_parser().parse_args(argv)
    try:
        code = args.func(args)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        _stdout_to_devnull()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        _stdout_to_devnull()
        print(f"stewartctl: {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as err:  # ENOSPC on standard output, or an output file
        _stdout_to_devnull()
        where = f"{err.filename}: " if err.filename else ""
        text = str(err) if isinstance(err, StewartdError) else f"{where}{err.strerror or err}"
        print(f"stewartctl: {args.command}: {text}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
