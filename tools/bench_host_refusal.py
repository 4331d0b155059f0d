#!/usr/bin/env python3
"""What a host's refused datagram costs the loop (issue 19, item 3): an out-of-workspace pose
through each stage, in process on the SIL board (lockstep), engaged at neutral.

Usage: .venv/bin/python tools/bench_host_refusal.py [--rig motion-bed] [--n 2000]

Stages, each timed per call (perf_counter_ns), p50 / p99 / max in microseconds:
- ``pose_accepted + pose_refusal``: the accept path and its single-pose why (the loop's);
- ``check_move`` (the batched check_pose the loop used before: for comparison);
- ``dispatch``: the daemon's dispatcher with a refused ``setpoint`` (host rules, ownership,
  the loop's checks, the refusal's exception);
- ``datagram``: one tagged version 2 pose datagram through a real UDP socket on loopback:
  the endpoint's read, tag, decode, dispatch and refusal reply (one poll per datagram);
- ``malformed``: one datagram with a bad tag: read, counted, dropped.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stewartd.interfaces import host_protocol as hp  # noqa: E402
from stewartd.interfaces.endpoint import Peer  # noqa: E402
from stewartd.interfaces.messages import COMMANDS, CommandRefused, Setpoint  # noqa: E402
from stewartd.interfaces.udp_host import UdpHostEndpoint  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402
from stewartd.rig.workspace import pose_accepted, pose_refusal  # noqa: E402
from stewartd.runtime.assembly import assemble  # noqa: E402
from stewartd.runtime.daemon import Daemon  # noqa: E402
from stewartd.runtime.loop import State  # noqa: E402
from stewartd.runtime.supervisor import CommandRejected, check_move  # noqa: E402

KEY = bytes(range(32))


def _stats(ns) -> str:
    us = np.asarray(ns) / 1e3
    return f"{np.percentile(us, 50):7.1f} {np.percentile(us, 99):7.1f} {us.max():7.1f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rig", default="motion-bed")
    ap.add_argument("--n", type=int, default=2000)
    args = ap.parse_args()
    rig = load_rig(Path(__file__).resolve().parents[1] / "config" / f"{args.rig}.toml")
    asm = assemble(rig, "sil", seed=0, initial_pose=np.zeros(6), lockstep=True)
    loop = asm.loop
    d = Daemon(asm, [], clock="lockstep")
    operator = Peer(0, pid=1, uid=0, gid=0, endpoint="bench")
    while loop.state is not State.STANDBY:
        asm.step()
    d.dispatch("engage", COMMANDS["engage"](), operator)
    while loop.state is not State.ENGAGED or loop.busy:
        asm.step()
    far = rig.pose_limits.as_array() * np.array([0, 0, 1.5, 0, 0, 0])  # heave past its limit
    rows = []
    t = []
    for _ in range(args.n):
        t0 = time.perf_counter_ns()
        if pose_accepted(rig, far) is None:
            pose_refusal(rig, far)
        t.append(time.perf_counter_ns() - t0)
    rows.append(("pose_accepted + pose_refusal", t))
    t = []
    for _ in range(args.n // 4):
        t0 = time.perf_counter_ns()
        try:
            check_move(rig, far)
        except CommandRejected:
            pass
        t.append(time.perf_counter_ns() - t0)
    rows.append(("check_move (before)", t))
    sp = Setpoint(pose=tuple(np.degrees(far[:3] * 0) + far[:3]) + (0.0, 0.0, 0.0), interpolate=True)
    t = []
    for _ in range(args.n):
        t0 = time.perf_counter_ns()
        try:
            d.dispatch("setpoint", sp, operator)
        except CommandRefused:
            pass
        t.append(time.perf_counter_ns() - t0)
    rows.append(("dispatch (refused setpoint)", t))
    ep = UdpHostEndpoint("127.0.0.1", 0, key=KEY, status_source=d.host_view)
    ep.set_handler(d.dispatch)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    for name, make in (("datagram (refused pose, v2)",
                        lambda k: hp.encode(hp.Kind.POSE, k, time.monotonic_ns(), far, KEY)),
                       ("malformed (bad tag)",
                        lambda k: hp.encode(hp.Kind.POSE, k, time.monotonic_ns(), far, bytes(32)))):
        t = []
        for k in range(1, args.n + 1):
            s.sendto(make(k), ep.address)
            time.sleep(0)
            t0 = time.perf_counter_ns()
            st = ep.poll(0.01)
            t.append(time.perf_counter_ns() - t0)
            if st.requests == 0:
                t.pop()
            try:
                s.recv(512)
            except BlockingIOError:
                pass
        rows.append((name, t))
    ep.close()
    s.close()
    asm.close()
    print(f"{'stage':32s} {'p50':>7s} {'p99':>7s} {'max':>7s}  (us; n)")
    for name, t in rows:
        print(f"{name:32s} {_stats(t)}  ({len(t)})")
    counters = ep.counters.as_dict()
    print(f"endpoint: refused {counters['refused']}, malformed {counters['malformed']}, "
          f"internal errors {counters['refused'].get('internal_error', 0)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
