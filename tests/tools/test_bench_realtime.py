"""tools/bench_realtime.py without a daemon: cyclictest's histogram, the percentiles, the
verdicts and the table."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[2] / "tools" / "bench_realtime.py"


def _load():
    spec = importlib.util.spec_from_file_location("bench_realtime", _PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_realtime", module)
    spec.loader.exec_module(module)
    return module


br = _load()


def _histogram_text(bins: dict[int, int], top: int, overflows: int = 0, max_us: int | None = None,
                    threads: int = 1) -> str:
    """What `cyclictest -q -h TOP` prints (one count column per thread; all counts in the first
    thread's column)."""
    lines = ["# /dev/cpu_dma_latency set to 0us", "# Histogram"]
    for v in range(top):
        counts = [bins.get(v, 0)] + [0] * (threads - 1)
        lines.append(f"{v:06d} " + " ".join(f"{c:06d}" for c in counts))
    total = sum(bins.values())
    pad = " ".join(["00000"] * (threads - 1))
    lines += [f"# Total: {total:09d}" + (" " + " ".join(["000000000"] * (threads - 1)) if threads > 1 else ""),
              f"# Min Latencies: {min(bins):05d} {pad}".rstrip(),
              "# Avg Latencies: 00025" + (" " + pad if pad else ""),
              f"# Max Latencies: {(max_us if max_us is not None else max(bins)):05d} {pad}".rstrip(),
              f"# Histogram Overflows: {overflows:05d} {pad}".rstrip(),
              "# Histogram Overflow at cycle number:",
              "# Thread 0:" + (" 00017" if overflows else ""), ""]
    return "\n".join(lines)


# 1000 samples: p50 = 20 us (500 at 20), p99 = 60 us (cumulative 990 at 60), max 250 us.
BINS = {20: 500, 21: 300, 30: 180, 60: 10, 100: 9, 250: 1}


def test_parse_histogram_counts_and_summary():
    h = br.parse_cyclictest_histogram(_histogram_text(BINS, 1000))
    assert h.samples == 1000
    assert h.overflows == 0
    assert h.min_us == 20 and h.max_us == 250 and h.avg_us == 25
    assert h.counts[21] == 300 and h.counts[59] == 0
    assert len(h.counts) == 1000


def test_percentiles_of_a_known_histogram():
    h = br.parse_cyclictest_histogram(_histogram_text(BINS, 1000))
    assert h.percentile(50) == 20.0
    assert h.percentile(80) == 21.0
    assert h.percentile(98) == 30.0
    assert h.percentile(99) == 60.0
    assert h.percentile(99.9) == 100.0
    assert h.percentile(100) == 250.0
    assert h.maximum() == 250.0


def test_percentile_function_nearest_rank():
    counts = [0, 1, 1, 1, 1]  # values 1, 2, 3, 4
    assert br.histogram_percentile(counts, 50) == 2.0
    assert br.histogram_percentile(counts, 51) == 3.0
    assert br.histogram_percentile(counts, 0) == 1.0
    assert br.histogram_percentile(counts, 100) == 4.0
    assert math.isnan(br.histogram_percentile([0, 0], 50))
    with pytest.raises(ValueError):
        br.histogram_percentile(counts, 101)


def test_overflows_count_above_the_histogram():
    # 95 in the histogram, 5 beyond it: p99 falls among the overflows
    h = br.parse_cyclictest_histogram(_histogram_text({10: 95}, 100, overflows=5, max_us=4321))
    assert h.samples == 100
    assert h.overflows == 5
    assert h.percentile(95) == 10.0
    assert math.isinf(h.percentile(99))
    assert h.maximum() == 4321.0
    assert h.at_least(50) == 5


def test_threads_are_summed():
    text = """# Histogram
000005 000002 000003
000006 000000 000005
# Total: 000000002 000000008
# Min Latencies: 00005 00005
# Avg Latencies: 00005 00006
# Max Latencies: 00005 00006
# Histogram Overflows: 00001 00002
"""
    h = br.parse_cyclictest_histogram(text)
    assert h.counts[5] == 5 and h.counts[6] == 5
    assert h.overflows == 3
    assert h.max_us == 6 and h.min_us == 5 and h.avg_us == 5.5


def test_missed_periods_like_cyclictest_skips_them():
    # period 1000 us: a wake-up 2500 us late skips 2 deadlines, one 1000 us late skips 1
    bins = {20: 100, 1000: 1, 2500: 2}
    h = br.parse_cyclictest_histogram(_histogram_text(bins, 3000))
    assert h.missed_periods(1000) == 1 + 2 * 2
    assert h.at_least(1000) == 3
    # an overflow beyond a 3000 us histogram: the largest is the reported maximum (7300 us)
    h = br.parse_cyclictest_histogram(_histogram_text({20: 100}, 3000, overflows=2, max_us=7300))
    assert h.missed_periods(1000) == 3 + 7


def test_no_histogram_is_an_error():
    with pytest.raises(br.BenchError):
        br.parse_cyclictest_histogram("cyclictest V 2.40\nUsage:\ncyclictest <options>\n")


def _run(name: str, flood: bool, lateness_p99_s: float, compute_p99_s: float, missed: int,
         ct_p99: float = 60.0) -> dict:
    stats = {"cycles": 59_000, "missed_deadlines": missed, "longest_overrun_streak": 3,
             "compute_p50_s": 150e-6, "compute_p99_s": compute_p99_s, "compute_max_s": 2e-3,
             "lateness_p50_s": 40e-6, "lateness_p99_s": lateness_p99_s, "lateness_max_s": 7e-3}
    d = br.daemon_figures(stats)
    d["faults"] = []
    ct = {"samples": 60_000, "p50_us": 22.0, "p99_us": ct_p99, "max_us": 4000.0, "avg_us": 25.0,
          "overflows": 0, "histogram_us": 10000, "late_by_a_period": 4, "missed_periods": 9}
    r = {"name": name, "daemon": d, "cyclictest": ct, "verdicts": br.verdicts(d, ct),
         "motion": "engage, paper-angular x1", "window_s": 60.0, "flood": None,
         "steal_pct": 0.5, "miss_correlation": {"missed_with_cyclictest_late": 7}}
    if flood:
        r["flood"] = {"status": {"answered": 420_000, "elapsed_s": 60.0},
                      "garbage": {"attempts": 3000, "refused": {"bad_frame": 1500, "frame_too_large": 1000},
                                  "no_reply": 0}}
    return r


def test_daemon_figures_in_us_and_percent():
    d = br.daemon_figures({"cycles": 999, "missed_deadlines": 1, "compute_p99_s": 250e-6,
                           "lateness_p99_s": None})
    assert d["missed_pct"] == pytest.approx(0.1)
    assert d["compute_p99_us"] == pytest.approx(250.0)
    assert d["lateness_p99_us"] is None


def test_verdicts():
    ok = _run("no flood", False, 120e-6, 200e-6, 10)["verdicts"]
    assert ok["ratio"] == pytest.approx(2.0)
    assert ok["ratio_ok"] and ok["compute_ok"] and ok["missed_ok"] and ok["all_ok"]
    bad = _run("flood", True, 150e-6, 300e-6, 200)["verdicts"]
    assert bad["ratio"] == pytest.approx(2.5)
    assert not bad["ratio_ok"] and not bad["compute_ok"] and not bad["missed_ok"]
    assert not bad["all_ok"]
    # over 0.1 %, but no more than cyclictest's own missed periods
    d = br.daemon_figures({"cycles": 5000, "missed_deadlines": 9, "compute_p99_s": 1e-4,
                           "lateness_p99_s": 1e-4})
    v = br.verdicts(d, {"p99_us": 60.0, "missed_periods": 9})
    assert v["missed_ok"] and v["missed_by"] == "cyclictest"
    # cyclictest's p99 among its overflows: no ratio
    v = br.verdicts(d, {"p99_us": math.inf, "missed_periods": 0})
    assert v["ratio"] is None and v["ratio_ok"] is None and not v["all_ok"]


def test_table():
    results = {"meta": {"config": "config/motion-bed.toml", "period_us": 1000, "priority": 80,
                        "duration_s": 60, "cpus": 2, "kernel": "6.1"},
               "runs": [_run("no flood", False, 120e-6, 200e-6, 10),
                        _run("flood", True, 150e-6, 300e-6, 200)]}
    text = br.format_table(results)
    lines = text.splitlines()
    assert lines[0].startswith("config/motion-bed.toml: 1000 us period, SCHED_FIFO 80, 60 s")
    header = next(ln for ln in lines if ln.startswith("figure"))
    assert "no flood" in header and header.rstrip().endswith("flood")
    row = {ln.split("  ")[0]: ln for ln in lines}
    assert "10 (0.017 %) PASS" in row["missed deadlines"]
    assert "200 (0.338 %) FAIL" in row["missed deadlines"]
    assert "40 / 120 / 7000" in row["lateness p50/p99/max (us)"]
    assert "150 / 200 / 2000 PASS" in row["compute p50/p99/max (us)"]
    assert "150 / 300 / 2000 FAIL" in row["compute p50/p99/max (us)"]
    assert "22 / 60 / 4000" in row["cyclictest p50/p99/max (us)"]
    ratio = row["ratio lateness p99 / ct p99"]
    assert "<= 2" in ratio and "2.00 PASS" in ratio and "2.50 FAIL" in ratio
    assert "420000 (7000/s)" in row["flood: status answered"]
    assert row["flood: status answered"].split()[3] == "-"  # no flood in the first run
    assert "PASS" in row["all targets"] and "FAIL" in row["all targets"]
    assert "7 of 10" in row["missed while cyclictest late"]
    assert "9 (in 4 late wake-ups)" in row["cyclictest missed periods"]
    assert "0.50 %" in row["CPU steal in the window"]
    # the columns line up: every cell of the first run starts where its header does
    col = header.index("no flood")
    assert all(ln[col - 2:col] == "  " for ln in lines[lines.index(header) + 2:] if len(ln) > col)


def test_table_marks_overflow_and_missing():
    r = _run("no flood", False, 120e-6, 200e-6, 10, ct_p99=math.inf)
    r["cyclictest"]["max_us"] = math.inf
    r["verdicts"] = br.verdicts(r["daemon"], r["cyclictest"])
    text = br.format_table({"runs": [r]})
    row = {ln.split("  ")[0]: ln for ln in text.splitlines()}
    assert "22 / overflow / overflow" in row["cyclictest p50/p99/max (us)"]
    assert "n/a n/a" in row["ratio lateness p99 / ct p99"]
    assert "FAIL" in row["all targets"]


def test_finite_for_json():
    assert br._finite({"a": [math.inf, 1.0, math.nan], "b": {"c": 2}}) == {"a": [None, 1.0, None],
                                                                       "b": {"c": 2}}


def test_rig_copy(tmp_path):
    import tomllib

    out = tmp_path / "out"
    out.mkdir()
    src = tmp_path / "rig.toml"
    src.write_text('[loop]\nrate_hz = 1000.0\nrt_priority = 80   # comment\n\n[daemon]\nx = 1\n')
    assert br.rig_copy(src, out, {"rt_priority": 80}) == src  # nothing to change: the file itself
    copy = br.rig_copy(src, out, {"rt_priority": 70})
    data = tomllib.loads(copy.read_text())
    assert data["loop"] == {"rate_hz": 1000.0, "rt_priority": 70} and data["daemon"] == {"x": 1}
    copy = br.rig_copy(src, out, {"rt_priority": 80, "cpu": 1})  # cpu added at the end of [loop]
    assert tomllib.loads(copy.read_text())["loop"] == {"rate_hz": 1000.0, "rt_priority": 80, "cpu": 1}
    src.write_text('[daemon]\nx = 1\n[loop]\nrate_hz = 1000.0\n')  # [loop] last, no rt_priority
    assert br.rig_copy(src, out, {"rt_priority": 80}) == src  # the daemon's default
    copy = br.rig_copy(src, out, {"rt_priority": 60})
    assert tomllib.loads(copy.read_text())["loop"]["rt_priority"] == 60


def test_garbage_kinds_are_what_they_say():
    import struct

    from stewartd.interfaces.framing import BadFrame, FrameDecoder, FrameTooLarge
    from stewartd.interfaces.messages import RequestError, parse_request

    for kind in br.GARBAGE_KINDS:
        data, expected, closes = br.garbage_bytes(kind)
        dec = FrameDecoder(65536)
        if kind == "oversized":
            with pytest.raises(FrameTooLarge):
                dec.feed(data)
        elif kind in ("bad_msgpack", "not_a_map"):
            with pytest.raises(BadFrame):
                dec.feed(data)
        elif kind == "truncated":
            assert dec.feed(data) == [] and expected == 0
        elif kind == "bad_envelope":
            frames = dec.feed(data)
            assert len(frames) == expected == 3 and not closes
            for f in frames:
                with pytest.raises(RequestError):
                    parse_request(f)
        elif kind == "random":
            (n,) = struct.unpack_from(">I", data)
            assert len(data) == 4 + n and closes


def test_spikes_and_their_correlation_with_misses():
    text = """# Histogram
000020 000010
T: 0 Spike:    2772: TS:   1362155585
T: 0 Spike:    1001: TS:   1364000000
spikes = 2
"""
    spikes = br.parse_cyclictest_spikes(text)
    assert spikes == [(1362.155585, 2772), (1364.0, 1001)]
    t0 = 1360.0  # the window started at 1360 s: spikes at 2.16 s and 4.0 s of the window
    misses = [{"from_s": 2.0, "to_s": 2.25, "missed": 3}, {"from_s": 3.0, "to_s": 3.25, "missed": 5},
              {"from_s": 4.05, "to_s": 4.3, "missed": 1}]  # 4.0 is within the 50 ms slop
    c = br.correlate_misses(misses, spikes, t0)
    assert [m["cyclictest_late_us"] for m in misses] == [[2772], [], [1001]]
    assert c == {"missed_with_cyclictest_late": 4, "missed_alone": 5, "intervals": 3,
                 "intervals_with_cyclictest_late": 2}


def test_missing_cyclictest_says_how_to_install(monkeypatch):
    monkeypatch.setattr(br.shutil, "which", lambda name: None)
    monkeypatch.setattr(br.os, "access", lambda path, mode: False)
    with pytest.raises(br.BenchError, match="apt-get install rt-tests"):
        br._find_cyclictest()
