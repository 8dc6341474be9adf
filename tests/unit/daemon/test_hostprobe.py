"""daemon.hostprobe (``ambd --probe-host``): the cyclictest-style wake-up latency probe and the
prediction-horizon check the daemon runs at start-up."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon import hostprobe as H

ROOT = Path(__file__).resolve().parents[3]


class FakeClock:
    """A monotonic clock in ns whose sleeps wake ``late[k]`` ns after the k-th deadline."""

    def __init__(self, late):
        self.now = 1_000_000_000
        self.late = list(late)
        self.deadlines = []

    def now_ns(self):
        return self.now

    def until(self, deadline):
        self.deadlines.append(deadline)
        self.now = max(self.now, deadline) + self.late[len(self.deadlines) - 1]


def test_measure_histogram_max_and_skipped_deadlines():
    interval = 500_000
    # wake-ups 3 µs, 7.5 µs, 1.2 ms late (past the next two deadlines), then 0 and 200 ms late
    clock = FakeClock([3_000, 7_500, 1_200_000, 0, 200_000_000, 10, 10, 10])
    hist = np.zeros(H.HIST_BINS, dtype=np.int64)
    over, mx, missed = H._measure(8, interval, hist, clock.until, clock.now_ns)
    # the 1.2 ms wake-up skips 2 deadlines; the 200 ms one the remaining ones (8 in all)
    assert missed == 2 + 1
    assert len(clock.deadlines) == 8 - missed
    d = np.diff(clock.deadlines)
    assert list(d) == [interval, interval, 3 * interval, interval]
    assert over == 1 and mx == 200_000_000          # beyond 100 ms: counted, max exact
    assert hist[3] == 1 and hist[7] == 1 and hist[1200] == 1 and hist[0] == 1
    assert hist.sum() + over == 5


def test_percentiles_from_the_histogram():
    hist = np.zeros(H.HIST_BINS, dtype=np.int64)
    hist[10] = 990          # 990 wake-ups in [10, 11) µs
    hist[200] = 9           # 9 in [200, 201) µs
    r = H._percentiles(hist, overflow=1, max_us=150_000.0)
    # 1000 wake-ups: p50 and p99 in the 10 µs bin (its upper edge), p99.9 in the 200 µs one,
    # the overflowed one is the maximum
    assert r == {"p50": 11.0, "p99": 11.0, "p999": 201.0, "max": 150_000.0}
    one = np.zeros(H.HIST_BINS, dtype=np.int64)
    one[4] = 1
    assert H._percentiles(one, 0, 4.25) == {"p50": 4.25, "p99": 4.25, "p999": 4.25, "max": 4.25}


def test_probe_measures_real_wakeups():
    r = H.probe(0.2, 500e-6, 80)
    print(H.format_result(r))
    assert r["samples"] + r["missed"] == 400 and r["samples"] > 0
    lat = r["latency_us"]
    assert 0 <= lat["p50"] <= lat["p99"] <= lat["p999"] <= lat["max"]
    assert lat["max"] < 10e6                     # a real figure, not a sentinel
    assert r["sleep"] in ("time.clock_nanosleep", "clock_nanosleep(TIMER_ABSTIME)")
    assert r["interval_us"] == 500.0 and r["seconds"] == 0.2
    if r["warnings"]:            # not permitted here: said once each, measured anyway
        assert all(w.startswith("host probe: ") for w in r["warnings"])
    else:
        assert r["policy"] == "SCHED_FIFO" and r["priority"] == 80 and r["mlocked"]
    # the thread's policy was its own: this one is unchanged
    from daemon import rt
    assert rt.current_policy() == ("SCHED_OTHER", 0)


def test_probe_without_libc_sleeps_with_time_sleep(monkeypatch):
    def no_libc(*a, **k):
        raise OSError("no libc here")
    monkeypatch.delattr(H.time, "clock_nanosleep", raising=False)
    monkeypatch.setattr(H.ctypes, "CDLL", no_libc)
    r = H.probe(0.05, 1e-3, 0, mlock=False)
    assert r["sleep"] == "time.sleep" and r["samples"] + r["missed"] == 50
    assert r["policy"] == "SCHED_OTHER" and not r["mlocked"]


@pytest.mark.parametrize("kw, word", [({"seconds": 0}, "seconds=0"),
                                      ({"seconds": float("nan")}, "seconds=nan"),
                                      ({"interval_s": 0.0}, "interval_s=0.0"),
                                      ({"interval_s": 2.0}, "interval_s=2.0"),
                                      ({"priority": 100}, "priority=100"),
                                      ({"priority": 1.5}, "priority=1.5")])
def test_probe_bad_arguments_name_the_value(kw, word):
    with pytest.raises(ValueError, match=re.escape(word) + ": expected"):
        H.probe(**{"seconds": 0.01, **kw})


def _result(p999, mx):
    return {"seconds": 3.0, "policy": "SCHED_FIFO", "priority": 80,
            "latency_us": {"p50": 20.0, "p99": 100.0, "p999": p999, "max": mx}}


def test_horizon_covers():
    ok, msg = H.horizon_covers(_result(900.0, 1500.0), 0.004)
    assert ok and "p99.9 0.900 ms" in msg and "max 1.500 ms" in msg and "4.000 ms" in msg
    ok, msg = H.horizon_covers(_result(1900.0, 5200.0), 0.002)
    assert ok and "but the max 5.200 ms" in msg
    ok, msg = H.horizon_covers(_result(2100.0, 5200.0), 0.002)
    assert not ok and "p99.9 2.100 ms" in msg and "exceeds the prediction horizon 2.000 ms" in msg
    # the measured result itself goes in unchanged
    r = H.probe(0.05, 500e-6, 0, mlock=False)
    ok, msg = H.horizon_covers(r, 10.0)
    assert ok and "SCHED_OTHER 0" in msg
    for bad in (0, -1.0, float("inf"), "2 ms"):
        with pytest.raises(ValueError, match="horizon_s="):
            H.horizon_covers(r, bad)
    with pytest.raises(ValueError, match="expected the dict of daemon.hostprobe.probe"):
        H.horizon_covers({"latency_us": {"p50": 1}}, 0.002)


def test_ambd_probe_host_cli():
    r = subprocess.run([sys.executable, "-m", "daemon.cli", "--probe-host", "--probe-seconds",
                        "0.3", "--json"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)                   # exactly one object
    assert set(res["latency_us"]) == {"p50", "p99", "p999", "max"}
    assert res["interval_us"] == 500.0 and res["samples"] + res["missed"] == 600   # 1/fs, 2 kHz
    r = subprocess.run([sys.executable, "-m", "daemon.cli", "--probe-host", "--probe-seconds",
                        "0.1", "--priority", "0"], capture_output=True, text=True, timeout=60,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("ambd: host wake-up latency over 0.1 s") and "p99.9" in r.stdout
    assert "SCHED_OTHER 0" in r.stdout
    for argv, word in ((["--json"], "--json"), (["--probe-host", "--probe-seconds", "0"],
                                               "--probe-seconds")):
        r = subprocess.run([sys.executable, "-m", "daemon.cli", *argv], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and word in r.stderr and r.stderr.count("\n") == 1, r.stderr
