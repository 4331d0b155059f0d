"""tools/fuzz_socket.py: what it generates (offline), and a small seeded run against a live
daemon on the lockstep clock."""

from __future__ import annotations

import importlib.util
import json
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

from tests.conftest import REPO_ROOT

_PATH = Path(__file__).resolve().parents[2] / "tools" / "fuzz_socket.py"


def _load():
    spec = importlib.util.spec_from_file_location("fuzz_socket", _PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("fuzz_socket", module)
    spec.loader.exec_module(module)
    return module


fz = _load()


def _streams(seed: int, connections: int = 40, per_connection: int = 25) -> list[bytes]:
    """The byte streams of ``connections`` planned connections, as the tool draws them."""
    rng = random.Random(seed)
    verdicts = fz.Verdicts("/nonexistent/canary.csv")
    out = []
    for _ in range(connections):
        plan = fz.Plan("fuzz", fz.Shapes(random.Random(rng.getrandbits(64)), 65536, "/nonexistent/canary.csv"),
                       per_connection)
        model = fz.StreamModel(65536, verdicts)
        data = bytearray()
        while (got := plan.take(model)) is not None:
            data += got[1]
        out.append(bytes(data))
    return out


def test_same_seed_same_bytes_and_nothing_that_moves_or_stops():
    from stewartd.interfaces.framing import BadFrame, FrameDecoder, FrameTooLarge
    from stewartd.interfaces.messages import RequestError, parse_request

    a, b = _streams(7), _streams(7)
    assert a == b and a != _streams(8)
    cmds = Counter()
    for stream in a:
        dec = FrameDecoder(65536)
        try:
            frames = dec.feed(stream)
        except (BadFrame, FrameTooLarge) as err:
            frames = err.frames  # what the daemon answers before the stream breaks
        for obj in frames:
            try:
                _rid, cmd, args = parse_request(obj)
            except RequestError:
                cmds["refused"] += 1
                continue
            cmds[cmd] += 1
            # what is accepted reads, or is a run / upload the daemon refuses for its content
            assert cmd in ("status", "faults", "stats", "run", "upload"), cmd
            if cmd == "stats":
                assert not args.reset
            if cmd == "run":
                assert fz.Verdicts("/nonexistent/canary.csv").scenario_refused(args.scenario)
            if cmd == "upload":
                assert bytes(args.data)[:1] in (b"\xff", b"")
    assert cmds["refused"] > cmds["status"] > 0  # mostly adversarial, some valid reads


def test_raw_msgpack_helpers():
    import msgpack

    deep = fz.deep_value(random.Random(0), 500)
    assert len(deep) >= 501  # built flat: nothing here recursed to make it
    assert msgpack.unpackb(bytes(fz.envelope(3, "status", fz.rmap([("detail", True)])))) == \
        {"id": 3, "cmd": "status", "args": {"detail": True}}
    assert fz.split_messages(random.Random(0), 1500, 60) == fz.split_messages(random.Random(0), 1500, 60)
    parts = fz.split_messages(random.Random(1), 1500, 60)
    assert sum(parts) == 1500 and len(parts) == 60 and min(parts) >= 1


def test_small_lockstep_run(tmp_path):
    # About 20 s on an idle 2-core machine (the daemon's start and engage are half of it).
    # Four fuzzing connections at a time: with the statistics connection and the observer the
    # tool's own connections stay within the daemon's per-user share (daemon.max_clients_per_uid,
    # 8), so that the observer measures the daemon under attack, not that limit; the held idle
    # and slow clients connect as nobody when the test runs as root (the tool's default).
    out = tmp_path / "fuzz.json"
    cmd = [sys.executable, str(_PATH), "--clock", "lockstep", "--seed", "1", "--messages", "1500",
           "--connections", "60", "--concurrency", "4", "--idle-s", "1", "--bad-frame-connections", "200",
           "--idle-clients", "4", "--slow-clients", "4", "--workdir", str(tmp_path), "--json", str(out)]
    p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=150)
    assert p.returncode in (0, 1), p.stdout + p.stderr  # 2: it could not run at all
    rep = json.loads(out.read_text())
    why = p.stdout + json.dumps(rep.get("death"))
    assert rep["daemon_deaths"] == 0, why
    assert rep["fuzz"]["messages_sent"] >= 750, why  # the budget reached the daemon
    assert rep["unanswered"] == 0, json.dumps(rep["fuzz"]["unanswered_by_shape"])
    assert rep["observer"]["answered"] >= 1, why
    assert "timeout" not in rep["observer"]["failure_kinds"], why
    assert rep["held"]["sockets_opened"] >= 8, rep["held"]["session_ends"]  # they were there
    assert rep["stop_under_saturation"]["answered"], rep["stop_under_saturation"]
    assert rep["bad_frames"]["connections"] == 200 and rep["bad_frames"].get("no_refusal", 0) == 0, why
    # The daemon's memory must not grow with what it was sent: per connection it holds at most
    # one frame (64 KiB) and a bounded output (1 MiB), a few connections at a time, and the
    # loop runs with the garbage collector frozen, so a leak per request (a reference cycle
    # through a stored exception, say) adds up. 1500 messages and 200 bad frames leaking 10 KiB
    # each would be 17 MB; 20 MB leaves room for the allocator and for modules imported on
    # first use (the scenario parser on the first `run`).
    rss = rep["rss_kb"]
    assert rss["end"] - rss["start"] < 20 * 1024, rss
