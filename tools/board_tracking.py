#!/usr/bin/env python3
"""Tracking over a board link against tracking in process, at the same rate and sample delay.

Usage: python tools/board_tracking.py [--transport serial|slcan] [--config FILE] [--rate-hz HZ]
                                      [--duration S] [--delays 1,2] [--json OUT]

1. stewartd --backend serial (or --backend can --can-interface slcan) on the realtime clock, its
   board tools/board-emulator (the SIL plant behind the serial protocol paced at the rig file's
   baud rate and USB latency, or behind the CAN protocol on an SLCAN adapter paced at its
   bitrate): engage, ``stewartctl run paper-angular``, the run's tracking summary
   (``status``'s ``last_run``). ``--rate-hz`` sets the loop rate of every run (slcan: 250 Hz
   by default, what python-can's slcan interface keeps up with).
2. The same daemon and run on the in-process SIL board on the realtime clock (the loop's missed
   deadlines and lateness beside the link's), and on the lockstep clock with
   ``sil.ad_delay_samples`` set to each of ``--delays`` (the sample age the link budget gives,
   hal/links.py, and one less).

Prints amplitude error and phase lag per axis and frequency for each, the link run's late
samples and link errors, and the missed deadlines, compute time and lateness of both realtime
runs.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


def ctl(sock: str, *args: str, timeout: float = 300) -> str:
    return subprocess.run([PY, "-m", "stewartd.cli.stewartctl", "--socket", sock, *args],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout, check=True).stdout


def status(sock: str) -> dict:
    return json.loads(ctl(sock, "status", "--json"))


def one_run(config: str, sock: str, backend_args: list[str], clock: str, duration: float) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    daemon = subprocess.Popen([PY, "-m", "stewartd.cli.daemon", "--config", config, "--socket",
                               sock, "--clock", clock, *backend_args], cwd=REPO, env=env,
                              stderr=subprocess.DEVNULL)
    try:
        try:
            ctl(sock, "wait", "STANDBY", "--timeout", "120")
            ctl(sock, "engage")
            ctl(sock, "wait", "ENGAGED", "--timeout", "120")
        except subprocess.CalledProcessError as err:
            raise SystemExit(f"board_tracking: {' '.join(err.cmd[3:])} failed: {err.stderr.strip()}"
                             f"; status: {status(sock).get('faults')}") from None
        ctl(sock, "stats", "--reset")
        ctl(sock, "run", "paper-angular", "--duration", str(duration), timeout=duration * 4 + 120)
        deadline = time.monotonic() + 60
        while (st := status(sock)).get("last_run") is None and time.monotonic() < deadline:
            time.sleep(0.2)
        return {"last_run": st.get("last_run"), "board_errors": st.get("board_errors"),
                "loop": st.get("loop")}
    finally:
        daemon.terminate()
        try:
            daemon.wait(60)
        except subprocess.TimeoutExpired:
            daemon.kill()


def rows(result: dict) -> dict:
    out = {}
    for axis, m in ((result.get("last_run") or {}).get("axes") or {}).items():
        for f, amp, lag in zip(m["frequencies_hz"], m["amplitude_error"], m["phase_lag_deg"]):
            out[f"{axis} {f:g} Hz"] = (amp, lag)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/motion-bed.toml")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--delays", default="1,2")
    ap.add_argument("--transport", choices=("serial", "slcan"), default="serial")
    ap.add_argument("--rate-hz", type=float)
    ap.add_argument("--json")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="board-tracking."))
    text = (REPO / args.config).read_text()
    rate = args.rate_hz or (250.0 if args.transport == "slcan" else None)
    if rate:
        text = re.sub(r"(?m)^rate_hz = [0-9.]+", f"rate_hz = {rate}", text, count=1)
    config = work / "rig.toml"
    config.write_text(text)
    link = str(work / "ttyEMU")
    emu = subprocess.Popen([PY, str(REPO / "tools/board-emulator"), "--config", str(config),
                            "--transport", args.transport, "--link", link], cwd=REPO,
                           stdout=subprocess.PIPE, text=True)
    backend = (["--backend", "serial", "--device", link] if args.transport == "serial"
               else ["--backend", "can", "--can-interface", "slcan", "--device", link])
    try:
        emu.stdout.readline()  # device: ...
        print(emu.stdout.readline().strip(), flush=True)
        results = {args.transport: one_run(str(config), str(work / "s.sock"), backend, "realtime",
                                           args.duration)}
    finally:
        emu.terminate()
        emu.wait(10)
    # the SIL board on the realtime clock at the link's delay: the loop's timing beside the link's
    cfg = work / "sil-realtime.toml"
    cfg.write_text(re.sub(r"(?m)^ad_delay_samples = \d+",
                          f"ad_delay_samples = {1 if args.transport == 'slcan' else 2}", text))
    results["sil, realtime"] = one_run(str(cfg), str(work / "rt.sock"), ["--backend", "sil"],
                                       "realtime", args.duration)
    for d in (int(x) for x in args.delays.split(",")):
        cfg = work / f"delay{d}.toml"
        cfg.write_text(re.sub(r"(?m)^ad_delay_samples = \d+", f"ad_delay_samples = {d}", text))
        results[f"sil, delay {d}"] = one_run(str(cfg), str(work / f"d{d}.sock"),
                                             ["--backend", "sil"], "lockstep", args.duration)
    names = list(results)
    table = {name: rows(r) for name, r in results.items()}
    keys = list(table[args.transport] or table[names[-1]])
    print(f"paper-angular, {args.duration:g} s, {args.config}: amplitude error % / phase lag deg")
    print(f"{'':16}" + "".join(f"{n:>24}" for n in names))
    for k in keys:
        cells = "".join(f"{100 * table[n][k][0]:>12.2f} {table[n][k][1]:>10.2f} " if k in table[n]
                        else f"{'-':>24}" for n in names)
        print(f"{k:16}{cells}")
    be = results[args.transport]["board_errors"] or {}
    print(f"{args.transport} run: late samples {be.get('late')}, board errors read {be.get('read')} write "
          f"{be.get('write')}, link {be.get('link')}")
    for name in (args.transport, "sil, realtime"):
        lp = results[name]["loop"] or {}
        print(f"{name} (realtime clock): missed deadlines {lp.get('missed_deadlines')} of "
              f"{lp.get('cycles')} cycles, compute p50 / p99 {1e6 * (lp.get('compute_p50_s') or 0):.0f} / "
              f"{1e6 * (lp.get('compute_p99_s') or 0):.0f} us, lateness p99 "
              f"{1e6 * (lp.get('lateness_p99_s') or 0):.0f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
