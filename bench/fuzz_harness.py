"""The fuzz harness shared by the targets (part of ``bench/bench_fuzz.py``): the per-target
:class:`Result` (inputs, kinds, failures with a few examples, parse time, memory), the time
limit (:class:`Hang` on SIGALRM) and :func:`_run_target`, which drives one target's ``one(rng)``
``n`` times."""

from __future__ import annotations

import os
import random
import resource
import signal
import time
from collections import Counter
from dataclasses import dataclass, field

N_FULL = 100_000
N_QUICK = 10_000
TIME_LIMIT_S = 600.0        # per target; beyond it the target is reported as hung
MAX_EXAMPLES = 3            # failing inputs shown per target

_PAGE = os.sysconf("SC_PAGE_SIZE")
_clock = time.perf_counter


def rss_bytes() -> int:
    """Current resident set size of this process (from /proc/self/statm)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


class Hang(Exception):
    pass


@dataclass
class Result:
    name: str
    inputs: int = 0
    seconds: float = 0.0
    kinds: Counter = field(default_factory=Counter)
    failures: Counter = field(default_factory=Counter)
    examples: list = field(default_factory=list)
    slowest_us: float = 0.0
    parse_s: float = 0.0          # time inside the parser under test alone
    rss_10: int = 0
    rss_end: int = 0
    note: str = ""

    def fail(self, kind: str, data) -> None:
        self.failures[kind] += 1
        if len(self.examples) < MAX_EXAMPLES:
            text = data.hex() if isinstance(data, (bytes, bytearray, memoryview)) else repr(data)
            self.examples.append(f"{kind}: {text[:300]}")


def _run_target(name: str, n: int, one, rng: random.Random) -> Result:
    """Call ``one(rng, res)`` n times, timing each; catch anything escaping as a crash."""
    res = Result(name)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, TIME_LIMIT_S)
    t_start = time.perf_counter()
    mark = max(1, n // 10)
    slowest = 0.0
    try:
        for i in range(n):
            if i == mark:
                res.rss_10 = rss_bytes()
            t0 = time.perf_counter()
            try:
                one(rng, res)
            except Hang:
                raise
            except Exception as exc:  # a crash: the parser let an exception escape
                res.fail(f"crash {type(exc).__name__}: {str(exc)[:80]}", getattr(exc, "_input", b""))
            dt = time.perf_counter() - t0
            if dt > slowest:
                slowest = dt
            res.inputs += 1
    except Hang:
        res.failures["hang (time limit)"] += 1
        res.note = f"stopped after {TIME_LIMIT_S:.0f} s at input {res.inputs}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    res.seconds = time.perf_counter() - t_start
    res.slowest_us = slowest * 1e6
    res.rss_end = rss_bytes()
    if not res.rss_10:
        res.rss_10 = res.rss_end
    return res


def _alarm(signum, frame):
    raise Hang()

