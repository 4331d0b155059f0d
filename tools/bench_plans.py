#!/usr/bin/env python3
"""A daemon's memory over many moves: its RSS and its plan files in shared memory stay flat.

Usage: .venv/bin/python tools/bench_plans.py [--config FILE] [--moves 1000] [--every 100]
                                             [--duration S] [--json OUT]

Starts ``stewartd --backend sil --clock realtime`` on the rig file (default the prototype: a
5.7 s engage; the realtime clock because only there are plans made in the planning process and
handed over as files in ``/dev/shm``: the lockstep clock plans inline, with no file), engages
it, and makes ``--moves`` small moves (heave 0 and 2 mm in turn, ``--duration`` each, one at a
time: each waited for until the daemon is at rest). Every ``--every`` moves it samples the
daemon's ``VmRSS`` (``/proc/PID/status``), the plan files mapped in the daemon
(``/proc/PID/maps``) and the files of the daemon's processes (itself, its front-end, its
planning process: ``stewartd-{pid}-*`` in the shared-memory directory), their count and bytes;
prints a table; then stops the daemon with SIGTERM (it parks first) and lists what files of
those processes are left.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stewartd.interfaces.client import Connection, DaemonNotRunning, DaemonRefused  # noqa: E402
from stewartd.runtime.shm import descendants, shm_dir  # noqa: E402


def files_of(pids: set[int]) -> list[tuple[str, int]]:
    """``(name, bytes)`` of the shared-memory files these processes made."""
    prefixes = tuple(f"stewartd-{p}-" for p in pids)
    out = []
    d = shm_dir()
    for name in sorted(os.listdir(d)):
        if name.startswith(prefixes):
            try:
                out.append((name, os.stat(os.path.join(d, name)).st_size))
            except OSError:
                continue
    return out


def sample(pid: int, pids: set[int], moves: int) -> dict:
    rss = 0
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
    with open(f"/proc/{pid}/maps") as fh:
        mapped = sum("stewartd-" in line and "-plan-" in line for line in fh)
    files = files_of(pids)
    return {"moves": moves, "rss_kb": rss, "plans_mapped": mapped, "files": len(files),
            "file_bytes": sum(n for _name, n in files)}


def wait_state(conn: Connection, pred, timeout_s: float, what: str) -> dict:
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            st = conn.request("status")
        except DaemonRefused as err:  # "starting": the loop is being built
            if err.code != "starting" or time.monotonic() > t_end:
                raise
            time.sleep(0.2)
            continue
        if pred(st):
            return st
        if time.monotonic() > t_end:
            raise SystemExit(f"bench_plans: {what} not reached within {timeout_s:g} s "
                             f"(state {st['state']}, faults {st['faults']})")
        time.sleep(0.01)


def connect(sock: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> Connection:
    t_end = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"bench_plans: the daemon exited ({proc.returncode}): "
                             f"{proc.stderr.read()[-2000:]}")
        try:
            return Connection(sock, timeout_s=60)
        except (DaemonNotRunning, OSError):
            if time.monotonic() > t_end:
                raise SystemExit("bench_plans: the daemon's socket did not come up") from None
            time.sleep(0.2)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "prototype.toml"))
    ap.add_argument("--moves", type=int, default=1000)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--duration", type=float, default=0.1, help="each move's duration (s)")
    ap.add_argument("--json", help="write the samples and leftovers here")
    args = ap.parse_args(argv)
    tmp = tempfile.mkdtemp(prefix="bench-plans-")
    sock = os.path.join(tmp, "stewartd.sock")
    log_path = os.path.join(tmp, "stewartd.log")
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", args.config,
                             "--backend", "sil", "--clock", "realtime", "--socket", sock],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log, text=True)
    rows: list[dict] = []
    pids: set[int] = {proc.pid}
    t0 = time.monotonic()
    try:
        conn = connect(sock, proc)
        with conn:
            wait_state(conn, lambda st: st["state"] == "STANDBY", 120, "STANDBY")
            conn.request("engage")
            wait_state(conn, lambda st: st["state"] == "ENGAGED" and not st["busy"], 60, "ENGAGED")
            pids = descendants(proc.pid)
            rows.append(sample(proc.pid, pids, 0))
            for i in range(1, args.moves + 1):
                conn.request("move", {"pose": [0, 0, 0.002 * (i % 2), 0, 0, 0],
                                      "duration_s": args.duration})
                wait_state(conn, lambda st: not st["busy"], 30, f"the end of move {i}")
                if i % args.every == 0 or i == args.moves:
                    time.sleep(0.05)  # the last plan's release: a few cycles
                    rows.append(sample(proc.pid, pids, i))
            st = conn.request("status")
            faults = st["faults"]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()
    elapsed = time.monotonic() - t0
    left = files_of(pids)
    print(f"{args.moves} moves of {args.duration:g} s on {Path(args.config).name}, realtime clock, "
          f"{elapsed:.0f} s; daemon exit {proc.returncode}; faults {faults or 'none'}")
    print(f"{'moves':>6} {'RSS MB':>8} {'plans mapped':>13} {'shm files':>10} {'shm MB':>8}")
    for r in rows:
        print(f"{r['moves']:>6} {r['rss_kb'] / 1024:>8.1f} {r['plans_mapped']:>13} {r['files']:>10} "
              f"{r['file_bytes'] / 1e6:>8.2f}")
    print(f"left after exit: {len(left)} files, {sum(n for _f, n in left) / 1e6:.2f} MB"
          + "".join(f"\n  {name} ({n} B)" for name, n in left[:10])
          + (f"\n  ... and {len(left) - 10} more" if len(left) > 10 else ""))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "left": left, "exit": proc.returncode,
                                               "faults": faults}, indent=1))
    return 0 if proc.returncode == 0 and not left else 1


if __name__ == "__main__":
    sys.exit(main())
