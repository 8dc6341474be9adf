"""bench/_procs.busy_cores, the self-made noise of the real-time runs (conftest's cpu_noise):
busy at normal priority while it runs, and never a process left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from bench._procs import alive, busy_cores

ROOT = Path(__file__).resolve().parents[3]


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])          # utime + stime


def _wait_gone(pids, timeout: float) -> list[int]:
    end = time.monotonic() + timeout
    while time.monotonic() < end and any(alive(p) for p in pids):
        time.sleep(0.02)
    return [p for p in pids if alive(p)]


def test_one_busy_process_per_core_at_normal_priority_gone_after():
    ncpu = len(os.sched_getaffinity(0))
    with busy_cores() as pids:
        assert len(pids) == ncpu
        time.sleep(0.5)
        t0 = {p: _cpu_ticks(p) for p in pids}
        time.sleep(0.5)
        for p in pids:
            assert os.sched_getscheduler(p) == os.SCHED_OTHER
            assert os.getpriority(os.PRIO_PROCESS, p) == 0
            assert _cpu_ticks(p) > t0[p], "not busy"        # it ran on the CPU meanwhile
    assert not any(alive(p) for p in pids)                 # killed and reaped on the way out


def test_busy_processes_end_by_themselves():
    with busy_cores(1, seconds=0.3) as pids:
        assert _wait_gone(pids, 10.0) == [], "outlived its time bound"


def test_busy_processes_die_with_their_parent():
    """A run SIGKILLed in the middle leaks nothing: each busy process notices its parent is
    gone and exits."""
    code = ("import sys, time; sys.path.insert(0, %r); from bench._procs import busy_cores\n"
            "with busy_cores(2) as pids:\n    print(*pids, flush=True)\n    time.sleep(60)\n"
            % str(ROOT))
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(x) for x in parent.stdout.readline().split()]
        assert len(pids) == 2 and all(alive(p) for p in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        assert _wait_gone(pids, 10.0) == [], "busy processes outlived their SIGKILLed parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)
