"""Shared-memory files and their release in bounded steps (stewartd.runtime.shm): the steps are bounded
in bytes (checked through pending_bytes, never by timing), the mapping ends closed and a
discarded file gone, the memory comes back, a view still alive holds its mapping, and stale
files of dead processes are removed (and nothing else)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np
import pytest

from stewartd.runtime import shm
from tests.conftest import REPO_ROOT

MIB = 1 << 20


def vm_rss_kib() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS")


@pytest.fixture
def cleanup():
    paths: list[str] = []
    yield paths
    for p in paths:
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass


def write_npy(array: np.ndarray, kind: str = "plan") -> str:
    path = shm.new_path(kind)
    with open(path, "wb") as fh:
        np.save(fh, array)
    return path


def release_all(r: shm.Releaser, max_bytes: int) -> list[int]:
    """Step until done; returns the bytes of work each step did (from pending_bytes)."""
    done = []
    for _ in range(1_000_000):
        before = r.pending_bytes
        more = r.step(max_bytes)
        done.append(before - r.pending_bytes)
        if not more:
            return done
    raise AssertionError("the release did not end")


def test_new_path_names_the_owner_and_is_private(cleanup):
    path = shm.new_path("run")
    cleanup.append(path)
    name = os.path.basename(path)
    assert os.path.dirname(path) == shm.shm_dir()
    pid, kind = name.split("-")[1:3]
    assert name.startswith("stewartd-") and name.endswith(".npy")
    assert int(pid) == os.getpid() and kind == "run"
    st = os.lstat(path)
    assert stat.S_ISREG(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600 and st.st_size == 0
    other = shm.new_path("run")
    cleanup.append(other)
    assert other != path
    spool = shm.new_path("upload", suffix=".bin")
    cleanup.append(spool)
    assert spool.endswith(".bin") and f"-{os.getpid()}-upload-" in spool
    with pytest.raises(ValueError):
        shm.new_path("cache")
    with pytest.raises(ValueError):
        shm.new_path("run", suffix=".sh")


def test_a_mapped_file_reads_as_written_and_a_record_is_sparse_and_shared(cleanup):
    table = np.arange(37 * 5000, dtype=np.float64).reshape(5000, 37)
    path = write_npy(table)
    cleanup.append(path)
    m = shm.MappedArray(path)
    np.testing.assert_array_equal(m.array, table)
    assert not m.array.flags.writeable
    assert m.address % shm.PAGE == 0 and m.nbytes == os.path.getsize(path)
    m.unlink()
    assert not os.path.exists(path) and m.array[4999, 36] == table[4999, 36]  # still mapped
    m.close()
    assert m.closed and m.array is None

    rec_path = shm.new_path("run")
    cleanup.append(rec_path)
    rec = shm.MappedArray.create(rec_path, (600_001, 13))
    assert rec.array.shape == (600_001, 13) and rec.array.flags.writeable
    assert os.stat(rec_path).st_blocks * 512 < MIB  # 62 MB long, nothing allocated
    rec.array[7] = 7.0
    np.testing.assert_array_equal(np.load(rec_path, mmap_mode="r")[7], 7.0)  # no flush needed
    rec.close()

    f = np.asfortranarray(table[:10])
    fpath = write_npy(f, "upload")
    cleanup.append(fpath)
    with shm.MappedArray(fpath) as fm:
        np.testing.assert_array_equal(fm.array, f)


@pytest.mark.parametrize("dontneed_locked", [True, False], ids=["dontneed-locked", "munlock"])
def test_a_large_mapping_is_released_in_bounded_steps_and_its_memory_comes_back(cleanup,
                                                                             dontneed_locked):
    size = 96 * MIB
    path = shm.new_path("plan")
    cleanup.append(path)
    with open(path, "wb") as fh:
        np.save(fh, np.ones((size // 8 // 37, 37)))
    m = shm.MappedArray(path)
    m.unlink()  # as the loop does: nothing left behind
    rss0 = vm_rss_kib()
    float(m.array.reshape(-1)[::shm.PAGE // 8].sum())  # touch every page
    rss1 = vm_rss_kib()
    assert rss1 - rss0 > 0.9 * size / 1024

    r = shm.Releaser(dontneed_locked)
    r.add(m, discard=True)
    file_bytes = m.file_bytes
    del m  # the Releaser holds it now
    work = r.pending_bytes
    assert work == 2 * file_bytes > 1.9 * size  # unmap work, then the file's pages to free
    chunk = 1 * MIB
    done = release_all(r, chunk)
    assert all(0 <= d <= chunk for d in done)  # every step bounded in bytes
    assert sum(done) == work and r.pending_bytes == 0 and len(r) == 0
    # unmap pieces of `chunk`, then free pieces of chunk / FREE_DIVISOR
    assert len(done) >= file_bytes // chunk + file_bytes // (chunk // shm.FREE_DIVISOR)
    assert max(done[-10:]) == chunk // shm.FREE_DIVISOR
    rss2 = vm_rss_kib()
    assert rss1 - rss2 > 0.9 * size / 1024


def test_steps_never_exceed_the_bound_for_odd_sizes_and_chunks(cleanup):
    path = write_npy(np.ones((12_345, 37)))  # not a whole number of pages
    cleanup.append(path)
    m = shm.MappedArray(path)
    float(m.array.sum())
    r = shm.Releaser()
    r.add(m, discard=True)
    for chunk in (3 * shm.PAGE + 1, shm.PAGE, 1):  # rounded down to pages, at least one
        before = r.pending_bytes
        r.step(chunk)
        assert before - r.pending_bytes == max(chunk - chunk % shm.PAGE, shm.PAGE)
    done = release_all(r, 5 * shm.PAGE)
    assert max(done) <= 5 * shm.PAGE and m.closed and not os.path.exists(path)


def test_a_view_still_alive_holds_its_mapping_until_it_is_dropped(cleanup):
    table = np.arange(37 * 20_000, dtype=np.float64).reshape(20_000, 37)
    path = write_npy(table)
    cleanup.append(path)
    m = shm.MappedArray(path)
    column = m.array[:, 5]  # e.g. a LegTrajectory's t_s kept somewhere
    float(column.sum())
    r = shm.Releaser()
    r.add(m, discard=True)
    release_all(r, 64 * 1024)  # ends when nothing more can be done now
    assert len(r) == 1 and r.blocked == 1 and not m.closed
    assert r.pending_bytes == m.file_bytes  # advised, but the file is not touched
    np.testing.assert_array_equal(column, table[:, 5])  # still valid: faulted back in
    assert not r.step()  # a retry, nothing else
    del column
    release_all(r, 64 * 1024)
    assert m.closed and len(r) == 0 and r.blocked == 0 and not os.path.exists(path)


def test_a_record_kept_for_the_planner_stays_with_its_data(cleanup):
    path = shm.new_path("run")
    cleanup.append(path)
    rec = shm.MappedArray.create(path, (50_000, 13))
    rec.array[:, 0] = np.arange(50_000)
    r = shm.Releaser()
    r.add(rec)  # not discarded
    assert r.pending_bytes == rec.nbytes
    done = release_all(r, 256 * 1024)
    assert max(done) <= 256 * 1024 and rec.closed
    np.testing.assert_array_equal(np.load(path)[:, 0], np.arange(50_000))


def test_on_closed_hands_the_file_over_once_this_process_holds_nothing_of_it(cleanup):
    path = write_npy(np.ones((20_000, 37)))
    cleanup.append(path)
    m = shm.MappedArray(path)
    float(m.array.sum())
    calls = []
    r = shm.Releaser()
    r.add(m, on_closed=lambda mapped: calls.append((mapped.path, mapped.closed, mapped._fd)))
    while r.step(64 * 1024):
        assert not calls or len(r) == 0
    assert calls == [(path, True, -1)] and os.path.exists(path)  # for another process to unlink
    gone = []
    r.add(shm.MappedArray(path), discard=True, on_closed=lambda mapped: gone.append(
        os.path.exists(mapped.path)))
    release_all(r, 64 * 1024)
    assert gone == [False]


def test_release_when_dropped_queues_the_mapping_with_its_owner(cleanup):
    @dataclass(frozen=True)
    class Owner:  # as a LegTrajectory on the plan's columns
        t_s: np.ndarray
        y_d: np.ndarray

    path = write_npy(np.ones((10_000, 37)))
    cleanup.append(path)
    m = shm.MappedArray(path)
    m.unlink()
    owner = Owner(m.array[:, 0], m.array[:, 1:7])
    r = shm.Releaser()
    r.release_when_dropped(owner, m, discard=True)
    assert len(r) == 0
    del owner
    assert len(r) == 1
    release_all(r, shm.DEFAULT_STEP_BYTES)
    assert m.closed and len(r) == 0


def test_close_releases_everything_at_once(cleanup):
    paths = [write_npy(np.ones((3000, 37))) for _ in range(3)]
    cleanup.extend(paths)
    r = shm.Releaser()
    maps = [shm.MappedArray(p) for p in paths]
    for m in maps:
        r.add(m, discard=True)
    r.step(shm.PAGE)
    r.close()
    assert len(r) == 0 and r.pending_bytes == 0
    assert all(m.closed for m in maps) and not any(os.path.exists(p) for p in paths)


_LOCKED_RELEASE = """
import ctypes, json, numpy as np, os, sys
from stewartd.runtime import shm
if shm._libc.mlockall(1) != 0 or shm._libc.mlockall(7) != 0:
    print(json.dumps({"refused": os.strerror(ctypes.get_errno())})); sys.exit()
def status():
    d = {}
    for line in open("/proc/self/status"):
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmLck"):
            d[k] = int(v.split()[0])
    return d
size = 48 << 20
m = shm.MappedArray(sys.argv[1]); m.unlink()
s0 = status(); float(m.array.reshape(-1)[::512].sum()); s1 = status()
r = shm.Releaser(dontneed_locked=sys.argv[2] == "1"); r.add(m, discard=True); del m
steps = 0
while r.step(1 << 20): steps += 1
print(json.dumps({"s0": s0, "s1": s1, "s2": status(), "steps": steps, "size": size,
                  "locked_advice": r.dontneed_locked}))
"""


@pytest.mark.parametrize("dontneed_locked", [True, False], ids=["dontneed-locked", "munlock"])
def test_under_mlockall_onfault_the_locked_pages_are_released_too(cleanup, dontneed_locked):
    path = write_npy(np.ones((48 * MIB // 8 // 37, 37)))
    cleanup.append(path)
    out = subprocess.run([sys.executable, "-c", _LOCKED_RELEASE, path, str(int(dontneed_locked))],
                         capture_output=True, text=True, cwd=REPO_ROOT, timeout=120, check=True)
    got = json.loads(out.stdout)
    if "refused" in got:
        pytest.skip(f"mlockall refused here ({got['refused']})")
    size_kib = got["size"] / 1024
    assert got["s1"]["VmRSS"] - got["s0"]["VmRSS"] > 0.9 * size_kib  # touched, so locked
    assert got["s1"]["VmRSS"] - got["s2"]["VmRSS"] > 0.9 * size_kib  # given back
    assert got["s1"]["VmLck"] - got["s2"]["VmLck"] > 0.9 * size_kib  # the mapping is gone
    assert not os.path.exists(path)
    if not dontneed_locked:
        assert got["locked_advice"] is False


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_remove_stale_removes_a_dead_processes_files_and_nothing_else(tmp_path):
    dead = _dead_pid()
    d = str(tmp_path)
    made = {}
    for label, name in {
        "dead": f"stewartd-{dead}-plan-0123abcd.npy",
        "dead_run": f"stewartd-{dead}-run-89ef.npy",
        "dead_upload": f"stewartd-{dead}-upload-k3_x9zq1.bin",  # tempfile.mkstemp's random part
        "live": f"stewartd-{os.getpid()}-run-0123abcd.npy",
        "other_kind": f"stewartd-{dead}-cache-0123abcd.npy",
        "other_name": f"notstewartd-{dead}-plan-0123abcd.npy",
        "other_ext": f"stewartd-{dead}-plan-0123abcd.npz",
        "old_fresh": "stewartd-run-abc123.npy",
        "old_stale": "stewartd-plan-def456.npy",
        "old_stale_open": "stewartd-run-held.npy",
    }.items():
        made[label] = os.path.join(d, name)
        with open(made[label], "wb") as fh:
            fh.write(b"x")
    long_ago = time.time() - 2 * shm.OLD_NAMING_MIN_AGE_S
    os.utime(made["old_stale"], (long_ago, long_ago))
    os.utime(made["old_stale_open"], (long_ago, long_ago))
    target = os.path.join(d, "target.npy")
    with open(target, "wb") as fh:
        fh.write(b"keep")
    link = os.path.join(d, f"stewartd-{dead}-upload-0123abcd.npy")
    os.symlink(target, link)
    sub = os.path.join(d, f"stewartd-{dead}-plan-0a.npy")
    os.mkdir(sub)

    with open(made["old_stale_open"], "rb"):  # a process still has it open
        removed = shm.remove_stale(d)
    gone = ("dead", "dead_run", "dead_upload", "old_stale")
    assert sorted(removed) == sorted(made[label] for label in gone)
    for label, path in made.items():
        assert os.path.exists(path) == (label not in gone), label
    assert os.path.islink(link) and open(target, "rb").read() == b"keep" and os.path.isdir(sub)
    assert shm.remove_stale(d) == [made["old_stale_open"]]  # closed now: it goes too


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give a file away")
def test_remove_stale_leaves_another_users_files(tmp_path):
    path = os.path.join(tmp_path, f"stewartd-{_dead_pid()}-plan-0123abcd.npy")
    with open(path, "wb") as fh:
        fh.write(b"x")
    os.chown(path, 65534, 65534)
    assert shm.remove_stale(str(tmp_path)) == [] and os.path.exists(path)


def test_the_release_benchmark_runs(tmp_path):
    out = subprocess.run([sys.executable, str(REPO_ROOT / "tools" / "bench_release.py"),
                          "--seconds", "2", "--repeat", "1", "--chunks", "0.25",
                          "--json", str(tmp_path / "bench.json")],
                         capture_output=True, text=True, timeout=300, check=True)
    assert "| Releaser DONTNEED_LOCKED, 0.25 MiB | plan |" in out.stdout
    assert "| Releaser munlock + DONTNEED, 0.25 MiB | record |" in out.stdout
    assert "| munlock |" in out.stdout
    assert json.loads((tmp_path / "bench.json").read_text())["rows"]
