"""Signals to an engaged daemon (issue 19, item 4), each sent to the daemon's whole process
group (as a terminal's SIGHUP or a Ctrl-C is: the daemon and its front-end process): SIGHUP,
SIGUSR1 and SIGUSR2 leave it running and ENGAGED, each with its log line, and the front-end
process alive; SIGINT, SIGTERM and SIGQUIT park the platform, then the daemon exits 0. Before,
SIGHUP and SIGUSR1 ended the engaged daemon at once (no park, no log line), SIGQUIT dumped core.

The lockstep clock (a real process, a real socket; the same signal handling as the realtime
clock's)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from stewartd.interfaces.client import Connection
from tests.conftest import REPO_ROOT
from tests.stewartd.runtime.test_daemon_e2e import wait_for


class Daemon:
    """``stewartd`` in a session of its own (so that its process group can be signalled), its
    log lines read as they come."""

    def __init__(self, sock):
        self.sock = sock
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "stewartd.cli.daemon", "--config", "config/prototype.toml",
             "--socket", str(sock), "--clock", "lockstep"], cwd=REPO_ROOT,
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            try:
                event = json.loads(line)
            except ValueError:
                event = {"event": "text", "line": line}
            with self._cond:
                self.events.append(event)
                self._cond.notify_all()

    def wait_event(self, pred, timeout_s=60.0) -> dict:
        """The first log event that ``pred`` accepts (waiting for the daemon to write it)."""
        with self._cond:
            ok = self._cond.wait_for(lambda: any(pred(e) for e in self.events) or self.proc.poll() is not None,
                                     timeout_s)
            found = [e for e in self.events if pred(e)]
        assert found, f"no such log event (exit {self.proc.poll()}, ok {ok}): {self.events[-5:]}"
        return found[0]

    def group(self) -> set[int]:
        """The live processes of the daemon's process group."""
        out = set()
        for name in os.listdir("/proc"):
            if name.isdigit():
                try:
                    if os.getpgid(int(name)) == self.proc.pid:
                        with open(f"/proc/{name}/stat") as fh:
                            if fh.read().rsplit(")", 1)[1].split()[0] != "Z":
                                out.add(int(name))
                except (OSError, IndexError):
                    continue
        return out

    def group_gone(self, timeout_s: float = 20.0) -> set[int]:
        """The group's live processes once they have all gone, or at the timeout: the
        front-end and the planning process end when their link closes, a moment after the
        daemon (a generous wait for a loaded machine; nothing is timed)."""
        end = time.monotonic() + timeout_s
        left = self.group()
        while left and time.monotonic() < end:
            time.sleep(0.05)
            left = self.group()
        return left

    def engage(self) -> None:
        wait_for(self.sock, lambda st: st["state"] == "STANDBY", 60)
        with Connection(str(self.sock), timeout_s=30) as conn:
            conn.request("engage")
        wait_for(self.sock, lambda st: st["state"] == "ENGAGED" and not st["busy"], 60)

    def finish(self, timeout_s=90) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
            self._reader.join(10)
        return rc


@pytest.fixture()
def engaged(tmp_path):
    d = Daemon(tmp_path / "s.sock")
    try:
        d.engage()
        yield d
    finally:
        if d.proc.poll() is None:
            os.killpg(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)


def test_hup_usr1_usr2_leave_the_engaged_daemon_running_and_say_so(engaged):
    d = engaged
    group = d.group()
    assert len(group) >= 2  # the daemon and its front-end process
    for sig, pred in ((signal.SIGHUP, lambda e: e.get("event") == "signal_ignored" and e.get("signal") == "SIGHUP"),
                      (signal.SIGUSR1, lambda e: e.get("event") == "summary" and e.get("signal") == "SIGUSR1"),
                      (signal.SIGUSR2, lambda e: e.get("event") == "signal_ignored" and e.get("signal") == "SIGUSR2")):
        os.killpg(d.proc.pid, sig)
        event = d.wait_event(pred)  # written by the loop once it has acted on the signal
        assert event["state"] == "ENGAGED"
        with Connection(str(d.sock), timeout_s=30) as conn:
            st = conn.request("status")
        assert st["state"] == "ENGAGED" and st["faults"] == [], st
        assert d.proc.poll() is None and d.group() == group  # no process died or was replaced
    hup = d.wait_event(lambda e: e.get("signal") == "SIGHUP")
    assert "restart" in hup["reason"]
    assert "cycles" in d.wait_event(lambda e: e.get("signal") == "SIGUSR1")  # the loop's figures
    assert not [e for e in d.events if e.get("event") == "frontend_lost"]
    os.kill(d.proc.pid, signal.SIGTERM)
    assert d.finish() == 0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGQUIT], ids=lambda s: s.name)
def test_int_term_quit_park_the_engaged_daemon_then_it_exits_0(engaged, sig):
    d = engaged
    os.killpg(d.proc.pid, sig)
    assert d.finish() == 0, d.events[-5:]
    names = [e.get("event") for e in d.events]
    stopping = d.wait_event(lambda e: e.get("event") == "stopping")
    assert stopping["signal"] == sig.name and stopping["state"] == "ENGAGED"
    assert d.wait_event(lambda e: e.get("event") == "park_on_stop")["state"] == "PARKING"
    assert d.wait_event(lambda e: e.get("event") == "state" and e.get("previous") == "PARKING")["state"] == "STANDBY"
    assert d.wait_event(lambda e: e.get("event") == "stopped_at_rest")["state"] == "STANDBY"
    assert d.wait_event(lambda e: e.get("event") == "loop_stopped")["state"] == "STANDBY"
    assert names.index("stopping") < names.index("park_on_stop") < names.index("stopped_at_rest")
    assert d.group_gone() == set()  # the front-end went with it
