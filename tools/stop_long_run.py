"""A stop during a long CSV run, on the realtime clock: does releasing the plan cost the loop?

The finding it checks: a ``stop`` during a 600 s CSV run tripped the supervisor's
``deadline_streak`` (70 cycles missed in a row), twice out of two, because the plan's 178 MB of
locked pages and the run record's 62 MB were unmapped and freed inside one cycle. Now they are
released a piece a cycle (stewartd.runtime.shm.Releaser). This starts the daemon (realtime clock, SIL
rig), engages, runs a CSV profile of ``--duration`` seconds (uploaded by ``stewartctl run``),
stops it after a few seconds, and reports the longest overrun streak and missed deadlines
around the stop, and any fault; ``--rounds`` times.

    .venv/bin/python tools/stop_long_run.py [--config config/prototype.toml] [--duration 600] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from stewartd.runtime.shm import descendants  # noqa: E402


def ctl(sock, *args, timeout=120):
    return subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "--socket", str(sock), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def status(sock):
    p = ctl(sock, "status", "--json")
    if p.returncode:
        raise RuntimeError(p.stderr)
    return json.loads(p.stdout)


def wait_for(sock, pred, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            st = status(sock)
            if pred(st):
                return st
        except RuntimeError:
            pass
        time.sleep(0.2)
    raise TimeoutError("condition not reached")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/prototype.toml")
    ap.add_argument("--duration", type=float, default=600.0, help="profile length (s)")
    ap.add_argument("--rate", type=float, default=100.0, help="CSV rows a second")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--stop-after", type=float, default=5.0, help="seconds of the run before stop")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="stewartd-stoprun-"))
    sock = work / "s.sock"
    n = int(args.duration * args.rate) + 1
    rows = ["time_s,heave_m"]
    for i in range(n):
        t = i / args.rate
        env = min(1.0, t / 2.0, (args.duration - t) / 2.0)
        rows.append(f"{t:.3f},{0.01 * env * math.sin(2 * math.pi * 0.2 * t):.6f}")
    (work / "long.csv").write_text("\n".join(rows) + "\n")
    (work / "long.toml").write_text(f'duration_s = {args.duration}\n[profile]\ncsv = "long.csv"\n')
    log = open(work / "daemon.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "stewartd.cli.daemon", "--config", args.config,
                             "--socket", str(sock), "--clock", "realtime"], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
    results = []
    pids = {proc.pid}
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 120)
        if ctl(sock, "engage").returncode:
            raise RuntimeError("engage refused")
        wait_for(sock, lambda st: st["state"] == "ENGAGED" and not st["busy"], 120)
        pids = descendants(proc.pid)  # the planning process makes the plan files
        for k in range(args.rounds):
            if k:  # a stopped run holds where it was: back to neutral, where a profile starts
                p = ctl(sock, "move", "0", "0", "0", "0", "0", "0", "--duration", "5")
                if p.returncode:
                    raise RuntimeError(f"move back to neutral refused: {p.stderr}")
                wait_for(sock, lambda st: not st["busy"], 60)
            runner = subprocess.Popen([sys.executable, "-m", "stewartd.cli.stewartctl", "--socket",
                                       str(sock), "run", str(work / "long.toml")], cwd=ROOT,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            wait_for(sock, lambda st: st.get("run") is not None, 120)
            time.sleep(args.stop_after)
            before = status(sock)["loop"]
            ctl(sock, "stats", "--reset")
            t0 = time.monotonic()
            p = ctl(sock, "stop")
            time.sleep(5.0)  # the release runs a piece a cycle (a few seconds for 240 MB)
            st = status(sock)
            runner.communicate(timeout=60)
            results.append({"round": k + 1, "stop_answered": p.returncode == 0,
                            "missed_after_stop": st["loop"]["missed_deadlines"],
                            "cycles_after_stop": st["loop"]["cycles"],
                            "longest_streak_after_stop": st["loop"]["longest_overrun_streak"],
                            "longest_streak_before": before["longest_overrun_streak"],
                            "faults": [f["code"] for f in st["faults"]], "state": st["state"],
                            "wall_s": round(time.monotonic() - t0, 2)})
            print(json.dumps(results[-1]))
            if st["faults"]:
                break
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    left = [f for f in os.listdir("/dev/shm") if f.startswith(tuple(f"stewartd-{p}-" for p in pids))]
    print(f"files left in /dev/shm by the daemon and its planning process: {len(left)}")
    ok = all(r["stop_answered"] and not r["faults"] and r["longest_streak_after_stop"] < 50
             for r in results) and not left
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
