"""The defects found by probing the daemon as an outside tester would, each end to end: the
daemon as a real process on a real Unix socket, clients as raw sockets or ``stewartctl``. Each
test failed on the code before the hardening (the issue's numbered findings)."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import msgpack
import pytest

from stewartd.interfaces.client import Connection, DaemonRefused
from stewartd.interfaces.framing import FrameDecoder, encode_frame
from tests.conftest import REPO_ROOT
from tests.stewartd.runtime.test_daemon_e2e import ctl, start, status, wait_for

#: wall-clock tests (a real process or emulator thread on the realtime clock): tools/test
#: runs them after the rest, alone, so that no other test's load is on the machine
pytestmark = pytest.mark.realtime


def short_timeouts(tmp_path, rig="prototype"):
    """A rig file with connection timeouts short enough for a test (1 s idle, 0.5 s a frame)."""
    text = (REPO_ROOT / "config" / f"{rig}.toml").read_text()
    text = (text.replace("idle_timeout_s = 300.0", "idle_timeout_s = 1.0")
            .replace("frame_timeout_s = 2.0", "frame_timeout_s = 0.5"))
    path = tmp_path / f"{rig}-short.toml"
    path.write_text(text)
    return path


def rss_kb(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def exchange(sock_path, data: bytes, timeout_s: float = 10.0) -> list[dict]:
    """Send raw bytes, read until the daemon closes the connection or the timeout."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(sock_path))
        try:
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)  # all it sends: the daemon answers, then closes
        except BrokenPipeError:
            # the daemon answered a bad frame and closed before the rest was sent: its reply
            # is still in this socket's receive queue
            pass
        decoder = FrameDecoder(1 << 24)
        out: list[dict] = []
        try:
            while chunk := s.recv(1 << 16):
                out += decoder.feed(chunk)
        except (TimeoutError, ConnectionResetError):
            pass
        return out


def frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


@pytest.fixture(scope="module")
def engaged(tmp_path_factory):
    """The prototype rig on the lockstep clock, engaged at neutral and at rest."""
    tmp = tmp_path_factory.mktemp("hardening")
    sock = tmp / "s.sock"
    proc = start(sock, "--clock", "lockstep", config=short_timeouts(tmp))
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 60)
        assert ctl(sock, "engage").returncode == 0
        wait_for(sock, lambda st: st["state"] == "ENGAGED" and not st["busy"], 120)
        yield proc, sock, tmp
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def test_1_a_frame_nested_a_thousand_deep_is_refused_and_the_daemon_lives(engaged):
    proc, sock, _ = engaged
    payload = b"\x83\xa2id\x01\xa3cmd\xa6status\xa4args\x81\xa1x" + b"\x91" * 1000 + b"\xc0"
    replies = exchange(sock, frame(payload))
    assert len(replies) == 1 and replies[0]["error"]["code"] == "bad_frame"
    assert "nested deeper" in replies[0]["error"]["message"]
    assert proc.poll() is None and status(sock)["state"] == "ENGAGED"


def test_2_bad_frames_do_not_grow_the_daemon(engaged):
    """60 KB a connection before (116 MB after 2 000): now flat within a few MB."""
    proc, sock, _ = engaged
    bad = [frame(b"\xc1"), frame(b"\x91" * 200 + b"\xc0"), struct.pack(">I", 1 << 31),
           frame(msgpack.packb({"id": 1, "cmd": "status", "args": {"nope": 1}}))]
    # what follows a bad frame in the same send is in the decoder's buffer when it fails (the
    # old decoder's stored traceback kept it, and the decoder, alive)
    tail = b"\x00" * 48_000
    for data in bad * 25:  # warm-up: first-use caches are not a leak
        exchange(sock, data + tail)
    before = rss_kb(proc.pid)
    for i in range(2000):
        replies = exchange(sock, bad[i % len(bad)] + tail)
        assert replies and replies[0]["ok"] is False
    grown_mb = (rss_kb(proc.pid) - before) / 1024
    # 2 000 connections at the old ~50 KB each would be ~100 MB; allocator noise is a few MB
    assert grown_mb < 8, f"RSS grew {grown_mb:.1f} MB over 2000 bad-frame connections"
    assert proc.poll() is None


def test_3_costly_requests_are_refused_by_their_shape_not_paid_for(engaged):
    """A status with 6 000 unknown keys, a 56 KB scenario: refused by the decoder's counts and
    the command's size, without validation or parsing (on the realtime clock these cost
    14.5 ms and ~46 missed deadlines each; see test_3_realtime below)."""
    _, sock, _ = engaged
    many = encode_frame({"id": 1, "cmd": "status", "args": {f"k{i}": i for i in range(6000)}})
    replies = exchange(sock, many)
    assert replies[0]["error"]["code"] == "bad_frame" and "6000 entries" in replies[0]["error"]["message"]
    big = "duration_s = 10\n" + "".join(f"# {'x' * 70}\n" for _ in range(780))
    assert len(big) > 56_000
    with Connection(sock) as conn:
        with pytest.raises(DaemonRefused) as info:
            conn.request("run", {"scenario": big})
    assert info.value.code in ("bad_request", "bad_args") and "at most" in info.value.message


def test_4_idle_and_slow_connections_cannot_lock_out_estop(tmp_path):
    """16 idle connections and 50 slowloris clients left root's estop refused with
    too_many_clients; now it is served at once, and the idle and slow ones are closed by their
    timeouts."""
    sock = tmp_path / "s.sock"
    proc = start(sock, "--clock", "lockstep", config=short_timeouts(tmp_path, "motion-bed"))
    held = []
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 60)
        for _ in range(16):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(sock))
            held.append(s)
        slow_frame = encode_frame({"id": 1, "cmd": "status"})
        slow = []
        for _ in range(50):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                s.connect(str(sock))
            except BlockingIOError:
                pass
            slow.append(s)
        held += slow
        for k in range(2):  # a byte now and then
            for s in slow:
                try:
                    s.send(slow_frame[k:k + 1])
                except OSError:
                    pass
            time.sleep(0.1)
        t0 = time.monotonic()
        p = ctl(sock, "estop", timeout=30)
        assert p.returncode == 0, p.stderr
        took = time.monotonic() - t0
        # the idle ones are closed by the idle timeout (1 s here), naming it; until then the
        # socket is still full for this uid (a status would be refused: only stop and estop
        # pass over the limits)
        time.sleep(2.0)
        codes = set()
        for s in held[:8]:
            s.settimeout(5)
            data = b""
            try:
                while chunk := s.recv(65536):
                    data += chunk
            except (TimeoutError, ConnectionResetError):
                pass
            codes |= {m["error"]["code"] for m in FrameDecoder(1 << 20).feed(data) if not m.get("ok")}
        assert codes & {"idle_timeout", "too_many_clients"}, codes
        assert status(sock)["state"] == "ESTOP"  # the estop was done, and the socket is free
        print(f"estop answered in {took:.2f} s with the socket saturated")
    finally:
        for s in held:
            s.close()
        proc.kill()
        proc.wait(10)


def test_5_a_move_of_one_period_is_refused_stating_the_minimum(engaged):
    _, sock, _ = engaged
    before = status(sock)["leg_lengths_m"]
    p = ctl(sock, "move", "0", "0", "0.025", "0", "0", "0", "--duration", "0.001")
    assert p.returncode == 1 and "too short" in p.stderr and "needs at least" in p.stderr, p.stderr
    st = status(sock)
    assert st["state"] == "ENGAGED" and not st["busy"] and st["faults"] == []
    assert max(abs(a - b) for a, b in zip(before, st["leg_lengths_m"])) < 0.001  # nothing moved


def test_6_a_deeply_nested_scenario_is_a_refusal_not_an_internal_error(engaged):
    _, sock, _ = engaged
    with Connection(sock) as conn:
        with pytest.raises(DaemonRefused) as info:
            conn.request("run", {"scenario": "duration_s = 10\na = " + "[" * 3000 + "]" * 3000}, 60)
    assert info.value.code == "rejected" and "nests too deeply" in info.value.message
    assert status(sock)["state"] == "ENGAGED"


def test_7_the_daemon_opens_no_path_a_client_names(engaged):
    """/etc/shadow came back in an error message; a FIFO wedged the planner. The daemon only
    reads what was uploaded on the connection; nothing a client names is opened."""
    _, sock, tmp = engaged
    fifo = tmp / "wedge.fifo"
    os.mkfifo(fifo)
    for where in ("/etc/shadow", str(fifo), "relative/poses.csv"):
        scenario = f'duration_s = 5\n[profile]\ncsv = "{where}"\n'
        t0 = time.monotonic()
        with Connection(sock) as conn:
            with pytest.raises(DaemonRefused) as info:
                conn.request("run", {"scenario": scenario}, 60)
        assert "was not uploaded" in info.value.message and "root:" not in info.value.message
        assert time.monotonic() - t0 < 20
    # and the platform parks at once afterwards (parking needs no planner at all)
    st = status(sock)
    assert st["state"] == "ENGAGED" and not st["busy"]


def test_7b_stewartctl_uploads_the_csv_a_scenario_names(engaged):
    _, sock, tmp = engaged
    # a smooth 10 mm bump (sin^2: at rest at both ends); a trapezoid's corners had law 2 touch
    # the prototype's chamber limit once in a fresh-clone run (113.5 bar against 113): this test
    # is about the upload, not about how a kinked profile is followed
    rows = ["time_s,heave_m"] + [f"{t / 100:.2f},{0.01 * math.sin(math.pi * t / 300) ** 2:.5f}"
                                 for t in range(301)]
    (tmp / "heave.csv").write_text("\n".join(rows) + "\n")
    scenario = tmp / "play.toml"
    scenario.write_text('duration_s = 3\n[profile]\ncsv = "heave.csv"\n')
    p = ctl(sock, "run", str(scenario), timeout=120)
    assert p.returncode == 0, p.stderr
    st = status(sock)
    assert st["state"] == "ENGAGED" and st["faults"] == []
    # a bad row is refused naming the client's file and line, not the daemon's spool file
    (tmp / "heave.csv").write_text("time_s,heave_m\n0,0\n0.1,abc\n")
    p = ctl(sock, "run", str(scenario), timeout=120)
    assert p.returncode == 1 and "heave.csv:3" in p.stderr and "stewartd-" not in p.stderr, p.stderr


def test_8_a_rig_file_that_is_not_utf8_is_one_line(tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes((REPO_ROOT / "config" / "motion-bed.toml").read_bytes().replace(
        b"2000 kg motion bed", "2000 kg motion b\xe9d".encode("latin-1")))
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.daemon", "--config", str(bad),
                        "--socket", str(tmp_path / "x.sock"), "--clock", "lockstep"],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "not UTF-8" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "x.sock").exists()


def test_9_a_second_daemon_stops_before_its_board_and_stale_files_go(engaged, tmp_path):
    proc, sock, _ = engaged
    p = subprocess.run([sys.executable, "-m", "stewartd.cli.daemon", "--config",
                        str(REPO_ROOT / "config" / "prototype.toml"), "--socket", str(sock),
                        "--clock", "lockstep"], cwd=REPO_ROOT, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1 and f"pid {proc.pid}" in p.stderr, p.stderr
    assert "board_opened" not in p.stderr  # it never touched the board
    assert status(sock)["state"] == "ENGAGED"  # and the first daemon's socket is still its own


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to run a client as another user")
def test_9b_stats_reset_needs_the_motion_permission():
    """``stats --reset`` wiped the missed-deadline record for any socket user; now a user who
    may read the statistics (on a 0666 socket) may not reset them. The client runs as nobody,
    a real foreign uid, through SO_PEERCRED."""
    import tempfile

    directory = tempfile.mkdtemp(prefix="stewartd-test-")
    os.chmod(directory, 0o711)  # nobody may reach the socket, not list the folder
    text = (REPO_ROOT / "config" / "prototype.toml").read_text().replace(
        'socket_mode = "0660"', 'socket_mode = "0666"')
    config = os.path.join(directory, "open.toml")
    with open(config, "w") as fh:
        fh.write(text)
    sock = os.path.join(directory, "s.sock")
    proc = start(sock, "--clock", "lockstep", config=config)
    try:
        wait_for(sock, lambda st: st["state"] == "STANDBY", 60)
        # a forked child becomes nobody (an exec would need the interpreter under /root)
        read_end, write_end = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: no pytest, no exceptions out of here
            out = {}
            try:
                from stewartd.interfaces.client import call

                os.setgroups([])
                os.setgid(65534)
                os.setuid(65534)
                for name, args in (("read", None), ("reset", {"reset": True})):
                    try:
                        out[name] = sorted(call(sock, "stats", args, timeout_s=10.0))
                    except Exception as exc:  # noqa: BLE001
                        out[name] = f"{type(exc).__name__}: {exc}"
                os.write(write_end, json.dumps(out).encode())
            finally:
                os._exit(0)
        os.close(write_end)
        os.waitpid(pid, 0)
        out = json.loads(os.read(read_end, 1 << 16))
        os.close(read_end)
        assert "missed_deadlines" in out["read"], out
        assert out["reset"].startswith("DaemonPermissionDenied"), out
        assert "stats --reset" in out["reset"] and "uid 65534" in out["reset"]
        assert ctl(sock, "stats", "--reset").returncode == 0  # root may
    finally:
        proc.kill()
        proc.wait(10)
        import shutil

        shutil.rmtree(directory, ignore_errors=True)


def test_3_realtime_costly_requests_cost_the_loop_nothing(tmp_path):
    """The realtime clock: 20 statuses with 6 000 unknown keys (each cost 14.5 ms of
    validation in the cycle; ten latched deadline_streak and parked the platform) and five
    56 KB scenarios (about 46 missed deadlines each) leave the platform engaged, no fault."""
    from tests.stewartd.runtime.test_daemon_e2e import engaged_realtime_prototype

    sock = tmp_path / "rt.sock"
    proc = engaged_realtime_prototype(sock)
    try:
        many = encode_frame({"id": 1, "cmd": "status", "args": {f"k{i}": i for i in range(6000)}})
        big = "duration_s = 10\n" + "".join(f"# {'x' * 70}\n" for _ in range(780))
        conns = []
        for _ in range(20):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.connect(str(sock))
            s.sendall(many)
            conns.append(s)
        for _ in range(5):
            with Connection(sock) as conn:
                with pytest.raises(DaemonRefused):
                    conn.request("run", {"scenario": big})
        time.sleep(0.5)
        for s in conns:
            s.close()
        st = status(sock)
        assert st["state"] == "ENGAGED" and st["faults"] == [], st["faults"]
        assert st["loop"]["longest_overrun_streak"] < 50
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
