"""Running a robustness sweep: every (controller, case) pair of a matrix through
:func:`stewartd.runtime.sim.run_scenario`, on local processes or a Dask cluster.

A job carries what a worker needs and nothing of this machine: the rig file's text (not its
path: a cluster's workers need not share a file system), the scenario (a pydantic model:
pickled), the case's plant section and the controller. A worker builds the rig, runs the
scenario in lockstep with the case applied to the plant only, and returns plain data: the
verdict's figures, the summary's faults, and how long the run took.

Executors: ``local_executor(jobs)`` (a ``ProcessPoolExecutor``), or ``dask_executor(address)``
(``distributed.Client(address).get_executor()``: the ``cluster`` extra). Both are
``concurrent.futures`` executors, so one loop runs either: results as they complete, a
progress callback after each, and a failed job (an exception in a worker) recorded as a failed
case with its message rather than ending the sweep.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import TYPE_CHECKING

from stewartd.errors import MissingExtra
from stewartd.studies import sweep as plan

if TYPE_CHECKING:
    from stewartd.studies.scenario import Scenario


@dataclass(frozen=True)
class Job:
    index: int
    controller: str
    case: dict
    plant: dict
    rig_text: str
    rig_source: str
    rig_overrides: tuple[str, ...]
    scenario: Scenario
    seed: int
    duration_s: float | None


def run_case(job: Job) -> dict:
    """One case, in a worker: a plain dict (the result row)."""
    from stewartd.rig.loader import rig_from_text
    from stewartd.runtime.sim import run_scenario

    t0 = time.perf_counter()
    rig = rig_from_text(job.rig_text, job.rig_source, list(job.rig_overrides) or None)
    scenario = job.scenario.model_copy(update={"plant": type(job.scenario.plant)(**job.plant)})
    summary = run_scenario(rig, scenario, job.controller, seed=job.seed,
                           duration_s=job.duration_s).summary
    v = plan.verdict(summary)
    return {"index": job.index, "controller": job.controller, "case": job.case,
            "amplitude_error": v.amplitude_error, "phase_lag_deg": v.phase_lag_deg,
            "min_cushion_margin_m": v.min_cushion_margin_m, "faults": v.faults,
            "problems": v.problems, "passed": v.passed,
            "valve_v_rms_above_5hz": summary.get("valve_v_rms_above_5hz"),
            "saturated_fraction": summary.get("saturated_fraction"),
            "final_state": summary.get("final_state"), "run_s": time.perf_counter() - t0}


def jobs_for(rig_text: str, rig_source: str, rig_overrides: list[str], rig, scenario,
             controllers: list[str], cases: list[dict], seed: int = 0,
             duration_s: float | None = None) -> list[Job]:
    """Every controller on every case (controller-major: a partial sweep has whole cases)."""
    out: list[Job] = []
    for c in controllers:
        for case in cases:
            out.append(Job(len(out), c, case, plan.plant_section(rig, case), rig_text, rig_source,
                           tuple(rig_overrides), scenario, seed, duration_s))
    return out


def local_executor(jobs: int) -> Executor:
    return ProcessPoolExecutor(max_workers=max(1, jobs))


def dask_executor(address: str):
    """A ``concurrent.futures`` executor on the Dask scheduler at ``address`` (the ``cluster``
    extra), and the client to close after it."""
    try:
        from distributed import Client
    except ImportError as err:
        raise MissingExtra("a sweep on a Dask cluster", "cluster", "dask.distributed") from err
    client = Client(address, timeout="5s")
    return client.get_executor(pure=False), client


def run_sweep(jobs: list[Job], executor: Executor,
              progress: Callable[[int, int, dict], None] | None = None) -> list[dict]:
    """Every job on ``executor``; results in job order. A job that raised is a failed row."""
    futures = {executor.submit(run_case, j): j for j in jobs}
    results: dict[int, dict] = {}
    for done, fut in enumerate(as_completed(futures), start=1):
        job = futures[fut]
        try:
            row = fut.result()
        except Exception as err:  # a worker's failure is this case's, not the sweep's
            row = {"index": job.index, "controller": job.controller, "case": job.case,
                   "amplitude_error": math.nan, "phase_lag_deg": math.nan,
                   "min_cushion_margin_m": math.nan, "faults": [],
                   "problems": [f"run failed: {type(err).__name__}: {err}"], "passed": False,
                   "valve_v_rms_above_5hz": None, "saturated_fraction": None,
                   "final_state": None, "run_s": None}
        results[job.index] = row
        if progress is not None:
            progress(done, len(jobs), row)
    return [results[j.index] for j in jobs]


def stamp(rig_text: str, rig_source: str, rig, scenario, controllers, design: str,
          axes, seed: int, samples: int) -> dict:
    """What a results file says about how it was made."""
    return {"rig_file": rig_source, "rig_sha256": hashlib.sha256(rig_text.encode()).hexdigest(),
            "rig": rig.rig.name, "scenario": scenario.name, "controllers": list(controllers),
            "design": design, "samples": samples, "seed": seed,
            "axes": [{"name": a.name, "low": a.low, "high": a.high, "nominal": a.nominal,
                      "description": a.description} for a in axes],
            "amplitude_error_limit": plan.AMPLITUDE_ERROR_LIMIT}
