"""``stewartctl sweep``: a sweep on local processes, the same sweep on a Dask cluster (a
``LocalCluster``: a real scheduler and a real worker process on 127.0.0.1) giving the same
figures, a case's plant section reaching the plant and not the controller, a failed worker
run recorded as a failed case, and the refusals.

The cases run a short scenario (roll at 0.6 Hz for 7 s: the analysis window from 5 s holds one
whole period) so that a case takes about two seconds."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor

import pytest

from stewartd.rig.config import read_rig_text
from stewartd.rig.loader import load_rig
from stewartd.runtime import sweep as runner
from stewartd.studies import sweep as plan
from stewartd.studies.scenario import load_scenario
from tests.conftest import REPO_ROOT

CONFIG = "config/motion-bed.toml"
SHORT = """
duration_s = 7.0
[profile.roll]
amplitudes_deg = [0.5]
frequencies_hz = [0.6]
"""


def stewartctl(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stewartd.cli.stewartctl", *args], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "short.toml"
    path.write_text(SHORT)
    return str(path)


def _sweep(short, out, *extra):
    return stewartctl("sweep", "--config", CONFIG, "--controller", "pd", "--scenario", short,
                      "--axes", "friction_scale", "--out", str(out), *extra)


@pytest.fixture(scope="module")
def local_run(short, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "r.json"
    p = _sweep(short, out, "--jobs", "2")
    return p, json.loads(out.read_text()) if out.exists() else None


def test_a_local_sweep_writes_every_case_worst_first(local_run):
    p, data = local_run
    assert p.returncode in (0, 3), p.stderr  # 3: some case failed its targets
    assert "3 runs (1 controller(s) x 3 cases, design oat) on 2 local process(es)" in p.stderr
    rows = data["results"]
    assert sorted(r["case"]["friction_scale"] for r in rows) == [0.5, 1.0, 2.0]
    assert all(r["controller"] == "pd" and r["final_state"] for r in rows)
    assert rows == plan.worst_first(rows)
    s = data["summary"]["pd"]
    assert s["cases"] == 3 and s["passed"] == sum(r["passed"] for r in rows)
    assert p.returncode == (0 if s["passed"] == 3 else 3)
    assert data["stamp"]["rig_sha256"] and data["stamp"]["axes"][0]["name"] == "friction_scale"
    # the table: a header and one line per case, and the summary line
    lines = p.stdout.splitlines()
    assert lines[0].startswith("controller") and len([ln for ln in lines if ln.startswith("pd ")]) == 3
    assert any(ln.startswith("pd: ") and "cases pass" in ln for ln in lines)


def test_the_same_sweep_on_a_dask_cluster_gives_the_same_figures(short, local_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    _, local = local_run
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        out = tmp_path / "cluster.json"
        p = _sweep(short, out, "--scheduler", cluster.scheduler_address)
        assert p.returncode in (0, 3), p.stderr
        assert f"on the Dask scheduler at {cluster.scheduler_address}" in p.stderr
        with distributed.Client(cluster.scheduler_address) as client:
            ran = client.run(lambda: True)  # the worker is there (and did the runs)
        assert len(ran) == 1
    remote = json.loads(out.read_text())
    key = lambda r: r["case"]["friction_scale"]  # noqa: E731
    for a, b in zip(sorted(local["results"], key=key), sorted(remote["results"], key=key)):
        # lockstep, seeded: the same run wherever it runs
        for k in ("amplitude_error", "phase_lag_deg", "min_cushion_margin_m", "faults", "passed"):
            assert a[k] == b[k], (k, a, b)


def _job(motion_bed, short, plant_case=None, plant=None, rig_text=None):
    text = read_rig_text(REPO_ROOT / CONFIG) if rig_text is None else rig_text
    sc = load_scenario(short)
    [job] = runner.jobs_for(text, CONFIG, [], motion_bed, sc, ["pd"], [plant_case or {}])
    if plant is not None:
        job = runner.Job(**{**job.__dict__, "plant": {**job.plant, **plant}})
    return job


def test_a_case_changes_the_plant_and_never_the_controller(motion_bed, short):
    """A supply sagged to 55 bar (below the supervisor's 60 bar minimum while moving) is the
    plant's: the run ends in supply_low. The controller is built from the rig file alone."""
    row = runner.run_case(_job(motion_bed, short, plant={"supply_pa": 55e5}))
    assert "supply_low" in row["faults"] and not row["passed"]
    nominal = runner.run_case(_job(motion_bed, short))
    assert "supply_low" not in nominal["faults"]
    assert load_rig(REPO_ROOT / CONFIG).hydraulics.supply_pa == 110e5


def test_a_run_that_fails_in_its_worker_is_a_failed_case(motion_bed, short):
    bad = read_rig_text(REPO_ROOT / CONFIG).replace("mass_kg = 2000.0", "mass_kg = -1.0", 1)
    jobs = [_job(motion_bed, short, rig_text=bad)]
    seen = []
    with ProcessPoolExecutor(1) as pool:
        [row] = runner.run_sweep(jobs, pool, progress=lambda done, total, r: seen.append((done, total)))
    assert not row["passed"] and row["problems"][0].startswith("run failed: ConfigError")
    assert "payload.mass_kg" in row["problems"][0] and seen == [(1, 1)]


@pytest.mark.parametrize("args, status, message", [
    (("--axes", "friction_scale,bob"), 1, "stewartctl sweep: unknown uncertainty axis 'bob'"),
    (("--controller", "fuzzy"), 2, "stewartctl sweep: --controller fuzzy: expected one of pd"),
    # (a usage error since --samples has a range: argparse's exit status 2)
    (("--design", "lhs", "--samples", "0"), 2, "stewartctl sweep: error: argument --samples: expected a whole number from 1"),
    (("--scheduler", "tcp://127.0.0.1:9"), 1, "stewartctl sweep: cannot reach the scheduler tcp://127.0.0.1:9"),
])
def test_refusals_are_one_line_and_run_nothing(args, status, message, tmp_path):
    out = tmp_path / "r.json"
    p = stewartctl("sweep", "--config", CONFIG, "--out", str(out), *args, timeout=60)
    assert p.returncode == status, p.stderr
    assert p.stderr.strip().splitlines()[-1].startswith(message), p.stderr
    assert "Traceback" not in p.stderr and not out.exists()
