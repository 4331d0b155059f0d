"""A plan's shared memory is released (issue 19, item 6): each ``move`` is planned in the
planning process into a file in ``/dev/shm`` that the daemon maps; once the move ends (finished,
replaced, stopped) the daemon unmaps it a piece a cycle and the file is removed, and after a
clean exit no plan file of the daemon's processes is left. Before the fix every plan stayed
mapped (and its pages locked) in the daemon and its file in ``/dev/shm``: the planner's
releaser, the one the plans are queued on, was never stepped.

The planning process runs only on the realtime clock (the lockstep clock plans inline, with no
file), so the daemon runs on it here."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from stewartd.interfaces.client import Connection
from stewartd.runtime.shm import descendants, shm_dir
from tests.stewartd.runtime.test_daemon_e2e import start, wait_for

#: a daemon on the realtime clock: tools/test runs these after the rest, alone
pytestmark = pytest.mark.realtime


def plan_files(pids: set[int]) -> list[str]:
    """The plan files of these processes in the daemon's shared-memory directory."""
    prefixes = tuple(f"stewartd-{p}-plan-" for p in pids)
    return sorted(n for n in os.listdir(shm_dir()) if n.startswith(prefixes))


def mapped_plans(pid: int) -> int:
    with open(f"/proc/{pid}/maps") as fh:
        return sum("-plan-" in line and "stewartd-" in line for line in fh)


def settle(pred, timeout_s=30.0):
    """Wait for a condition the daemon reaches by itself (a release takes a few cycles); the
    assertion is on the condition, not on how long it took."""
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            return False
        time.sleep(0.05)
    return True


def idle(conn):
    t_end = time.monotonic() + 30
    while conn.request("status")["busy"]:
        assert time.monotonic() < t_end, "the move did not end"
        time.sleep(0.01)


def test_plans_are_unmapped_and_removed_when_they_end_and_none_outlive_the_daemon(tmp_path):
    sock = tmp_path / "s.sock"
    proc = start(sock, "--clock", "realtime", config="config/prototype.toml")
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 60)
        with Connection(str(sock), timeout_s=60) as conn:
            conn.request("engage")
            wait_for(sock, lambda st: st["state"] == "ENGAGED" and not st["busy"], 60)
            pids = descendants(proc.pid)
            assert len(pids) >= 3  # the daemon, its front-end, its planning process
            baseline = len(plan_files(pids))
            for i in range(30):  # finished moves
                conn.request("move", {"pose": [0, 0, 0.002 * (i % 2), 0, 0, 0], "duration_s": 0.1})
                idle(conn)
            # a move a stop cuts short, and one a park replaces
            conn.request("move", {"pose": [0, 0, 0.01, 0, 0, 0], "duration_s": 2.0})
            conn.request("stop")
            idle(conn)
            conn.request("move", {"pose": [0, 0, 0.0, 0, 0, 0], "duration_s": 2.0})
            conn.request("park")
            wait_for(sock, lambda st: st["state"] == "STANDBY", 30)
            assert settle(lambda: len(plan_files(pids)) == baseline and mapped_plans(proc.pid) == 0), (
                f"{len(plan_files(pids))} plan files (baseline {baseline}), "
                f"{mapped_plans(proc.pid)} still mapped in the daemon")
            conn.request("engage")
            wait_for(sock, lambda st: st["state"] == "ENGAGED" and not st["busy"], 60)
            # the daemon exits during a move: the park replaces it, and no file outlives it
            conn.request("move", {"pose": [0, 0, 0.01, 0, 0, 0], "duration_s": 5.0})
    finally:
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=90)
    assert proc.returncode == 0, err
    stopped = [json.loads(line) for line in err.splitlines() if '"loop_stopped"' in line]
    assert stopped and stopped[-1]["state"] == "STANDBY"
    assert plan_files(pids) == []
