"""What the end-to-end board tests (tests/hal/serial, tests/hal/can) do with a real stewartd
process on an emulated board: wait for it to come up, engage, move 20 mm in heave."""

from __future__ import annotations

import time

from stewartd.interfaces.client import Connection, DaemonNotRunning, DaemonRefused


def wait_standby(daemon, sock: str, timeout_s: float = 120.0) -> None:
    """Until the daemon (a ``Popen`` with its stderr piped) says STANDBY; its log if it dies."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert daemon.poll() is None, daemon.stderr.read()
        try:
            if Connection(sock, 5).request("status")["state"] == "STANDBY":
                return
        except (DaemonNotRunning, DaemonRefused, OSError):
            pass
        assert time.monotonic() < deadline
        time.sleep(0.2)


def engage_and_move(sock: str) -> dict:
    """Engage, then a 2 s move to 20 mm heave; the status a second after it, engaged and without
    a fault, the pose from the LVDTs through the link at the move's end (2 mm: tracking and the
    LVDTs' 0.2 mm quanta)."""
    with Connection(sock, 30) as c:
        c.request("engage", timeout_s=30)
        deadline = time.monotonic() + 60
        while (st := c.request("status"))["state"] != "ENGAGED" or st["busy"]:
            assert st["state"] in ("ENGAGING", "ENGAGED"), st
            assert time.monotonic() < deadline
            time.sleep(0.2)
        c.request("move", {"pose": [0, 0, 0.02, 0, 0, 0], "duration_s": 2.0}, timeout_s=30)
        time.sleep(3.0)
        st = c.request("status")
    assert st["state"] == "ENGAGED" and st["faults"] == [], st
    assert abs(st["pose"][2] - 0.02) < 0.002, st["pose"]
    return st
