"""The host's wake-up latency, measured the way ``cyclictest -m -p80 -i500`` does.

``probe(seconds, interval_s, priority)`` runs one thread at SCHED_FIFO ``priority`` (if
permitted; ``daemon.rt``), with the process's memory locked (``mlockall``, if permitted and not
locked already), that sleeps to absolute deadlines ``t0 + k * interval_s`` on CLOCK_MONOTONIC and
records ``latency = wake - deadline`` of every wake-up in a preallocated histogram of 1 µs bins
(up to 100 ms; beyond that only counted, the maximum is kept exactly).  A wake-up later than
whole periods skips the deadlines already past, as cyclictest does (counted ``missed``).
It returns the percentiles as the loop reports its own wake latency (``wake_latency_us``:
p50 / p99 / p999 / max, µs).  ``ambd --probe-host`` prints them; the daemon runs the same probe
at start-up and warns through :func:`horizon_covers` when the board's prediction horizon does
not cover the measured p99.9.

The sleep: ``time.clock_nanosleep`` where Python has one, else libc's
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` through ctypes (Linux; Python 3.11 has no
``time.clock_nanosleep``), else ``time.sleep`` of what is left to the deadline; the result
names the one used.  The measuring loop allocates nothing but CPython's small integers (from
its own pools); the cyclic garbage collector is off while it runs.  Everything around it
(thread start, scheduler, mlockall, percentiles) is set-up, not real-time code.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import threading
import time

import numpy as np

from daemon import rt

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
#: 1 µs bins, 0 .. 100 ms; later wake-ups are counted in ``overflow`` (max kept exactly)
HIST_BINS = 100_000
#: the percentiles reported, as the loop's ``wake_latency_us`` keys
PERCENTILES = (("p50", 0.5), ("p99", 0.99), ("p999", 0.999))


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _sleeper():
    """``(name, sleep_until(deadline_ns))`` on the CLOCK_MONOTONIC of ``time.monotonic_ns``."""
    cn = getattr(time, "clock_nanosleep", None)
    if cn is not None:      # a future Python's own binding (absolute deadline, seconds)
        def until(deadline_ns: int) -> None:
            cn(time.CLOCK_MONOTONIC, TIMER_ABSTIME, deadline_ns * 1e-9)
        return "time.clock_nanosleep", until
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.clock_nanosleep
    except (OSError, AttributeError):
        fn = None
    if fn is not None:
        fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p]
        fn.restype = ctypes.c_int
        ts = _Timespec()
        ref = ctypes.byref(ts)

        def until(deadline_ns: int) -> None:
            ts.tv_sec = deadline_ns // 1_000_000_000
            ts.tv_nsec = deadline_ns % 1_000_000_000
            while fn(CLOCK_MONOTONIC, TIMER_ABSTIME, ref, None) != 0:
                pass                      # EINTR: the deadline is absolute, sleep again
        return "clock_nanosleep(TIMER_ABSTIME)", until

    def until(deadline_ns: int) -> None:
        left = deadline_ns - time.monotonic_ns()
        if left > 0:
            time.sleep(left * 1e-9)
    return "time.sleep", until


def _measure(n: int, interval_ns: int, hist: np.ndarray, until, now_ns) -> tuple[int, int, int]:
    """The measuring loop over ``n`` deadlines: each wake-up's latency into ``hist`` (1 µs
    bins); ``(overflow, max_ns, missed)`` where ``missed`` deadlines were already past at a
    wake-up (skipped, not slept to: ``n - missed`` wake-ups are in the histogram)."""
    nbins = hist.shape[0]
    over = 0
    mx = 0
    missed = 0
    k = 0
    t = now_ns() + interval_ns
    while k < n:
        until(t)
        lat = now_ns() - t
        if lat < 0:
            lat = 0
        b = lat // 1000
        if b < nbins:
            hist[b] += 1
        else:
            over += 1
        if lat > mx:
            mx = lat
        t += interval_ns
        k += 1
        while lat >= interval_ns and k < n:      # woke past the next deadline(s): skip them
            t += interval_ns
            lat -= interval_ns
            missed += 1
            k += 1
    return over, mx, missed


def _percentiles(hist: np.ndarray, overflow: int, max_us: float) -> dict:
    """p50/p99/p999 from the histogram (each the upper edge of its 1 µs bin, at most the
    maximum) and the exact maximum, µs."""
    total = int(hist.sum()) + overflow
    out = {}
    cum = np.cumsum(hist)
    for key, q in PERCENTILES:
        i = int(np.searchsorted(cum, math.ceil(q * total)))
        out[key] = round(min(float(i + 1), max_us), 3) if i < len(hist) else round(max_us, 3)
    out["max"] = round(max_us, 3)
    return out


def _locked_kb() -> int:
    """VmLck of this process, kB (0 when unknown)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def probe(seconds: float = 3.0, interval_s: float = 500e-6, priority: int = 80,
          mlock: bool = True) -> dict:
    """Measure the wake-up latency for ``seconds`` with one wake-up every ``interval_s``, in a
    thread at SCHED_FIFO ``priority`` (0 = the default scheduler) with memory locked if
    ``mlock``.  Returns ``{"seconds", "interval_us", "samples", "missed", "overflow",
    "latency_us": {"p50", "p99", "p999", "max"}, "policy", "priority", "mlocked", "sleep",
    "warnings"}``; ``warnings`` holds one line per real-time step not permitted (the
    measurement still runs, without it); ``mlocked`` says whether the process's memory was
    locked while it measured (by this call, or already, e.g. by the loop's ``rt.apply``)."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds={seconds!r}: expected a finite number of seconds > 0")
    if not (isinstance(interval_s, (int, float)) and math.isfinite(interval_s)
            and 1e-6 <= interval_s <= 1.0):
        raise ValueError(f"interval_s={interval_s!r}: expected 1e-6 .. 1 s")
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise ValueError(f"priority={priority!r}: expected an integer 0 .. 99 (0 = no SCHED_FIFO)")
    interval_ns = int(round(interval_s * 1e9))
    n = max(1, int(round(seconds / interval_s)))
    hist = np.zeros(HIST_BINS, dtype=np.int64)
    name, until = _sleeper()
    res: dict = {"warnings": []}

    def body():
        try:
            w = rt.set_fifo(priority)
            if w:
                res["warnings"].append(f"host probe: {w}")
            res["policy"], res["priority"] = rt.current_policy()
            res["mlocked"] = _locked_kb() > 0     # this process's memory, however locked
            gc_was = gc.isenabled()
            gc.disable()
            try:
                res["counts"] = _measure(n, interval_ns, hist, until, time.monotonic_ns)
            finally:
                if gc_was:
                    gc.enable()
        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
            res["error"] = exc

    locked_here = False
    if mlock and _locked_kb() == 0:
        w = rt.lock_memory()
        if w:
            res["warnings"].append(f"host probe: {w}")
        else:
            locked_here = True
    try:
        th = threading.Thread(target=body, name="ambd-hostprobe", daemon=True)
        th.start()
        th.join()
    finally:
        if locked_here:
            rt.unlock_memory()
    if "error" in res:
        raise res["error"]
    over, mx, missed = res.pop("counts")
    return {"seconds": round(n * interval_s, 6), "interval_us": round(interval_ns / 1e3, 3),
            "samples": n - missed, "missed": missed, "overflow": over,
            "latency_us": _percentiles(hist, over, mx / 1e3),
            "policy": res["policy"], "priority": res["priority"],
            "mlocked": res["mlocked"], "sleep": name,
            "warnings": res["warnings"]}


def horizon_covers(probe_result: dict, horizon_s: float) -> tuple[bool, str]:
    """Whether the board's prediction horizon ``horizon_s`` covers the measured p99.9 wake-up
    latency of ``probe_result`` (from :func:`probe`); ``(covers, one-line message)`` naming both
    (and the maximum when the horizon covers the p99.9 but not the maximum)."""
    if not (isinstance(horizon_s, (int, float)) and math.isfinite(horizon_s) and horizon_s > 0):
        raise ValueError(f"horizon_s={horizon_s!r}: expected a finite number of seconds > 0")
    try:
        lat = probe_result["latency_us"]
        p999, mx = float(lat["p999"]), float(lat["max"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"probe_result={probe_result!r:.200}: expected the dict of "
                         "daemon.hostprobe.probe() with latency_us p999 and max") from None
    h_ms, p_ms, m_ms = horizon_s * 1e3, p999 / 1e3, mx / 1e3
    where = (f"over {probe_result.get('seconds', '?')} s at {probe_result.get('policy', '?')} "
             f"{probe_result.get('priority', '?')}")
    if p999 * 1e-6 > horizon_s:
        return False, (f"host wake-up latency p99.9 {p_ms:.3f} ms (max {m_ms:.3f} ms, {where}) "
                       f"exceeds the prediction horizon {h_ms:.3f} ms: expect periods the board "
                       "cannot bridge; use a real-time kernel, isolate a CPU or lengthen the horizon")
    if mx * 1e-6 > horizon_s:
        return True, (f"host wake-up latency p99.9 {p_ms:.3f} ms is within the prediction horizon "
                      f"{h_ms:.3f} ms, but the max {m_ms:.3f} ms ({where}) is not: rare "
                      "unbridged periods are possible")
    return True, (f"host wake-up latency p99.9 {p_ms:.3f} ms and max {m_ms:.3f} ms ({where}) are "
                  f"within the prediction horizon {h_ms:.3f} ms")


def format_result(r: dict) -> str:
    """The one-line human report of :func:`probe`'s result (``ambd --probe-host``)."""
    lat = r["latency_us"]
    return (f"host wake-up latency over {r['seconds']:g} s, one wake-up every "
            f"{r['interval_us']:g} µs at {r['policy']} {r['priority']} ({r['sleep']}, memory "
            f"{'locked' if r['mlocked'] else 'not locked'}): p50 {lat['p50']:g} µs, p99 "
            f"{lat['p99']:g} µs, p99.9 {lat['p999']:g} µs, max {lat['max']:g} µs "
            f"({r['samples']} wake-ups, {r['missed']} deadlines missed)")


__all__ = ["probe", "horizon_covers", "format_result", "HIST_BINS"]
