"""What an operator can get wrong on stewartctl's command line, and what the machine can refuse
it (a full disk, a reader that went away), each through the real CLI as a subprocess: one line
that names the option or the file, no traceback, a documented exit status (2 for a usage error,
as argparse's own; 1 for a failure; 141 when standard output closed early). Issue 19, item 11.

The usage errors need no daemon (argparse refuses them before anything connects); the rest run
against a real daemon on a real Unix socket (the lockstep clock), one for the module."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO_ROOT

MOTION_BED = "config/motion-bed.toml"


def stewartctl(*args: str, sock: str = "/nonexistent/stewartd.sock", **kw) -> subprocess.CompletedProcess:
    if "stdout" not in kw:
        kw["capture_output"] = True
    kw.setdefault("timeout", 120)
    return subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", "--socket", sock, *args],
                          cwd=REPO_ROOT, text=True, **kw)


def one_line_refusal(p: subprocess.CompletedProcess, *needles: str) -> str:
    """The refusal's last line (argparse prints its usage before it), checked for the needles."""
    assert "Traceback" not in p.stderr, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    for needle in needles:
        assert needle in last, p.stderr
    return last


@pytest.mark.parametrize("args, option", [
    (("--timeout", "-1", "status"), "--timeout"),
    (("--timeout", "nan", "status"), "--timeout"),
    (("--timeout", "inf", "status"), "--timeout"),
    (("status", "--timeout", "0"), "--timeout"),
    (("wait", "STANDBY", "--timeout", "nan"), "--timeout"),  # waited forever
    (("record", "out.rec", "--duration", "1", "--decimation", "1e20"), "--decimation"),
    (("record", "out.rec", "--duration", "1", "--decimation", "100000000000000000000"), "--decimation"),
    (("watch", "--decimation", "0"), "--decimation"),
    (("record", "out.rec", "--duration", "nan"), "--duration"),
    (("move", "0", "0", "nan", "0", "0", "0", "--duration", "1"), "heave_m"),
    (("run", "x" * 300), "profile"),
    (("run", "x" * 5000), "profile"),
])
def test_a_value_out_of_range_is_a_usage_error_naming_the_option(args, option):
    p = stewartctl(*args)
    assert p.returncode == 2, p.stderr
    last = one_line_refusal(p, f"argument {option}")
    assert "expected" in last or "neither a built-in scenario" in last


def test_the_range_is_in_the_refusal():
    last = one_line_refusal(stewartctl("--timeout", "-1", "status"), "above 0", "at most 86400", "'-1'")
    assert last.startswith("stewartctl: error:")
    one_line_refusal(stewartctl("record", "f", "--duration", "1", "--decimation", "1e20"),
                     "from 1 to 1000000", "'1e20'")


def test_standard_output_closed_early_ends_quietly():
    """`stewartctl ... | head`: the reader is gone before the summary is written. Python ignores
    SIGPIPE, so each write raises BrokenPipeError: no traceback, no "Exception ignored", 141."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # no reader at all: the first write that reaches the pipe fails
    try:
        p = stewartctl("config", "check", "--no-system", MOTION_BED, stdout=write_end,
                       stderr=subprocess.PIPE)
    finally:
        os.close(write_end)
    assert p.returncode == 141, p.stderr
    assert p.stderr == "", p.stderr


def test_standard_output_on_a_full_disk_is_one_line():
    with open("/dev/full", "w") as full:
        p = stewartctl("config", "check", "--no-system", MOTION_BED, stdout=full,
                       stderr=subprocess.PIPE)
    assert p.returncode == 1, p.stderr
    assert p.stderr.strip() == "stewartctl: config: No space left on device"


# ---------------------------------------------------------------------------------------------
# against a daemon


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    from tests.stewartd.runtime.test_daemon_e2e import start, wait_for

    sock = tmp_path_factory.mktemp("ctl-errors") / "s.sock"
    proc = start(sock, "--clock", "lockstep")
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 90)
        yield str(sock)
    finally:
        proc.kill()
        proc.wait(10)


@pytest.mark.realtime
def test_watch_into_head_ends_quietly(daemon):
    """`stewartctl watch | head -3`: watch never ends by itself; when head leaves, watch ends
    with 141 and says nothing (it said "cannot talk to the daemon ... Broken pipe")."""
    ctl = subprocess.Popen([sys.executable, "-m", "stewartd.cli.stewartctl", "--socket", daemon,
                            "watch", "--decimation", "10"], cwd=REPO_ROOT, text=True,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    head = subprocess.run(["head", "-3"], stdin=ctl.stdout, capture_output=True, text=True, timeout=60)
    ctl.stdout.close()
    err = ctl.stderr.read()
    assert ctl.wait(60) == 141, err
    assert err == "", err
    assert len(head.stdout.splitlines()) == 3 and "state STANDBY" in head.stdout


@pytest.mark.realtime
def test_status_on_a_full_disk(daemon):
    with open("/dev/full", "w") as full:
        p = stewartctl("status", sock=daemon, stdout=full, stderr=subprocess.PIPE)
    assert p.returncode == 1 and p.stderr.strip() == "stewartctl: status: No space left on device", p.stderr


@pytest.fixture()
def small_disk(tmp_path):
    """A 64 KiB tmpfs: a recording fills it in well under a second of the rig's time."""
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    where = tmp_path / "small"
    where.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()}")
    try:
        yield where
    finally:
        for _ in range(50):  # the client has exited; a busy mount lets go at once
            if subprocess.run(["umount", str(where)], capture_output=True).returncode == 0:
                break
            time.sleep(0.1)


@pytest.mark.realtime
def test_a_recording_that_fills_the_disk(daemon, small_disk):
    out = small_disk / "r.rec"
    p = stewartctl("record", str(out), "--duration", "5", sock=daemon)
    assert p.returncode == 1, p.stderr
    last = one_line_refusal(p, f"cannot write {out}", "No space left on device")
    assert "keeps the samples written before" in last
    assert out.stat().st_size > 0


# ---------------------------------------------------------------------------------------------
# a FIFO where a file was named: refused at once (an open() of one waits for its other end, for
# ever when there is none); the subprocess's timeout only guards the unfixed code's hang


def fifo(tmp_path, name="x.csv"):
    path = tmp_path / name
    os.mkfifo(path)
    return path


def test_a_fifo_as_the_runs_csv_profile_is_refused(tmp_path):
    (tmp_path / "s.toml").write_text('duration_s = 5\n[profile]\ncsv = "poses.csv"\n')
    path = fifo(tmp_path, "poses.csv")
    p = stewartctl("run", str(tmp_path / "s.toml"), timeout=60)
    assert p.returncode == 1, p.stderr
    one_line_refusal(p, "profile.csv", str(path), "not a regular file (a FIFO)")


def test_a_fifo_as_the_replays_csv_is_refused(tmp_path):
    path = fifo(tmp_path)
    p = stewartctl("replay", "--config", MOTION_BED, "--input", str(path), timeout=60)
    assert p.returncode == 1, p.stderr
    one_line_refusal(p, str(path), "not a regular file (a FIFO)")


def test_a_fifo_as_a_recording_to_export_is_refused(tmp_path):
    path = fifo(tmp_path, "r.rec")
    p = stewartctl("export", str(path), "--csv", str(tmp_path / "out.csv"), timeout=60)
    assert p.returncode == 1, p.stderr
    one_line_refusal(p, str(path), "not a regular file (a FIFO)")


@pytest.mark.realtime
def test_a_fifo_as_the_exports_csv_or_the_recording_is_refused(daemon, tmp_path):
    rec = tmp_path / "r.rec"
    assert stewartctl("record", str(rec), "--duration", "0.1", sock=daemon).returncode == 0
    for option in ("--csv", "--plot"):
        path = fifo(tmp_path, f"out{option[2:]}")
        p = stewartctl("export", str(rec), option, str(path), timeout=60)
        assert p.returncode == 1, p.stderr
        one_line_refusal(p, str(path), "not a regular file (a FIFO)")
    path = fifo(tmp_path, "out.rec")
    p = stewartctl("record", str(path), "--duration", "0.1", sock=daemon, timeout=60)
    assert p.returncode == 1, p.stderr
    one_line_refusal(p, f"cannot write {path}", "not a regular file (a FIFO)")
    # a regular file is still written, and one there already is replaced
    out = tmp_path / "out.csv"
    out.write_text("old contents that are longer than nothing\n" * 1000)
    p = stewartctl("export", str(rec), "--csv", str(out))
    assert p.returncode == 0, p.stderr
    assert out.read_text().startswith("t_s,") and "old contents" not in out.read_text()
