"""tools/fuzz_udp.py: a small seeded run against a live daemon in each protocol (5 000
datagrams, short windows): the daemon lives, no internal error, the owner's stop arrives."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT

#: a daemon on the realtime clock: tools/test runs these after the rest, alone
pytestmark = pytest.mark.realtime


@pytest.mark.parametrize("protocol", ["stewartd", "moog"])
def test_small_run(tmp_path, protocol):
    out = tmp_path / "fuzz.json"
    cmd = [sys.executable, str(REPO_ROOT / "tools" / "fuzz_udp.py"), "--protocol", protocol,
           "--datagrams", "5000", "--idle-s", "2", "--foreign-rate", "5000", "--seed", "3",
           "--workdir", str(tmp_path), "--json", str(out)]
    p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=240)
    assert out.exists(), p.stdout + p.stderr
    rep = json.loads(out.read_text())
    assert "setup_error" not in rep, rep["setup_error"]
    f = rep["figures"]
    why = p.stdout + json.dumps(rep.get("death"))
    assert f["daemon_deaths"] == 0, why
    assert f["internal_errors"] == 0, why
    assert f["stop_arrived"], why
    assert f["datagrams_total"] >= 5000, why
    assert f["nobody_replies"] in (0, None), why
    assert not list(tmp_path.glob("fuzz_udp.*")), "the temp dir is left"
