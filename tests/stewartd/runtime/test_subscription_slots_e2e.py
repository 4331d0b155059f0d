"""Telemetry subscriptions under the permission model (issue 19, item 11): a user who may not
move the platform, reading telemetry on every connection it may open, could hold all of
``daemon.max_subscribers`` (4) and root's ``stewartctl record`` was refused. A quarter of the
subscriptions (at least one) is now kept for permitted users, as the socket keeps a quarter of
its connections. The daemon is a real process on a real Unix socket; the unprivileged client is
a forked child that became nobody (a real foreign uid, through SO_PEERCRED)."""

from __future__ import annotations

import json
import os
import select
import shutil
import tempfile

import pytest

from stewartd.interfaces.recording import read_recording
from tests.conftest import REPO_ROOT
from tests.stewartd.runtime.test_daemon_e2e import ctl, start, wait_for

pytestmark = pytest.mark.realtime

NOBODY = 65534


def hold_subscriptions(sock: str, count: int, report_fd: int, stop_fd: int) -> None:
    """In a forked child, as nobody: ``count`` connections each ask for a subscription; the
    answers go to ``report_fd`` as JSON, then every granted stream is read (a client that
    keeps up, not one dropped for not reading) until ``stop_fd`` closes."""
    from stewartd.interfaces.client import Connection, DaemonTimeout

    os.setgroups([])
    os.setgid(NOBODY)
    os.setuid(NOBODY)
    answers, held = [], []
    for _ in range(count):
        conn = Connection(sock, 10.0)
        try:
            conn.request("subscribe", {"decimation": 1000})
            answers.append("ok")
            held.append(conn)
        except Exception as exc:  # noqa: BLE001 (reported to the test, not raised)
            answers.append(f"{type(exc).__name__}: {exc}")
            conn.close()
    os.write(report_fd, json.dumps(answers).encode())
    os.close(report_fd)
    while not select.select([stop_fd], [], [], 0)[0]:
        for conn in held:
            try:
                while True:
                    conn.next_push(0.02)
            except DaemonTimeout:
                pass


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client as another user")
def test_an_unprivileged_user_cannot_keep_roots_record_out():
    directory = tempfile.mkdtemp(prefix="stewartd-test-")
    os.chmod(directory, 0o711)  # nobody may reach the socket, not list the folder
    text = (REPO_ROOT / "config" / "prototype.toml").read_text().replace(
        'socket_mode = "0660"', 'socket_mode = "0666"')
    assert "max_subscribers = 4" in text
    config = os.path.join(directory, "open.toml")
    with open(config, "w") as fh:
        fh.write(text)
    sock = os.path.join(directory, "s.sock")
    proc = start(sock, "--clock", "lockstep", config=config)
    child = None
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 60)
        report_r, report_w = os.pipe()
        stop_r, stop_w = os.pipe()
        child = os.fork()
        if child == 0:  # no pytest, no exceptions out of here
            try:
                os.close(report_r)
                os.close(stop_w)
                hold_subscriptions(sock, 4, report_w, stop_r)
            finally:
                os._exit(0)
        os.close(report_w)
        os.close(stop_r)
        with os.fdopen(report_r) as fh:
            answers = json.loads(fh.read())
        # three of the four: the fourth is kept for a permitted user, and the refusal says so
        assert answers[:3] == ["ok"] * 3, answers
        assert answers[3].startswith("DaemonRefused: too_many_subscribers"), answers
        assert "kept for permitted users" in answers[3] and f"uid {NOBODY}" in answers[3], answers
        # while nobody holds and reads its three, root records
        out = os.path.join(directory, "root.rec")
        p = ctl(sock, "record", out, "--duration", "0.2")
        assert p.returncode == 0, p.stderr
        assert len(read_recording(out)) >= 200  # whole telemetry blocks
    finally:
        if child:
            os.close(stop_w)  # the child stops reading and leaves
            os.waitpid(child, 0)
        proc.kill()
        proc.wait(10)
        shutil.rmtree(directory, ignore_errors=True)
