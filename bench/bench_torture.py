"""The torture bench (issue 10): the real daemon balancing while the host is made to misbehave.

Cases, each through the embedded rig (``ambd --sim``), the pty (``ambd --driver serial``
against ``amb-hil serve --transport serial``) and CAN FD (python-can udp_multicast against
``amb-hil serve --transport can``), LMS on all four axes after 0.5 s:

* **(a) loop stalled**: the hard-loop process SIGSTOPped, then SIGCONTed after 1, 2, 5, 10, 20,
  50, 100 ms, once a second; each length for a window of a few seconds, in that order, in one
  run (a fault latched in one window carries into the next: the table shows it);
* **(b) busy cores**: one busy process per core at normal priority beside the whole run
  (``bench/_procs.busy_cores``, the tests' ``cpu_noise``);
* **(c) bench stalled**: the ``amb-hil serve`` process stopped the same way as (a) (not for the
  sim: its plant lives in the loop process);
* **(d) host frozen**: the loop and the bench stopped together for 100, 200 and 400 ms, once a
  second, as a VM's vCPU being descheduled freezes both (this 2-core VM showed a 344 ms wake
  latency of the loop and a 125 ms late bench in the same second; hypervisor steal time in
  ``/proc/stat``).  The board trips at its watchdog; the loop wakes to a backlog of tripped
  samples (serial and CAN only: for the sim, (a) is the same thing).  These stalls are
  ``stall_period`` apart (1.4 and 1.6 s), not a second: each is followed by a whole second of
  recovery before the next.

The stalls come from a thread at SCHED_FIFO 90 where permitted (above the loop's 85), which
also measures each stall's real length (the table gives the longest of the window).  Figures
per window, from the daemon's ``status`` polled every 20 ms: the attenuation at the window's
end (the loop's 1× demodulator against each axis's uncontrolled baseline, the minimum over the
four axes), the worst runout in the window, samples lost and unbridged periods in it, the axis
faults raised in it; per run, the end-of-run figures of ``--summary-json`` and the targets that
the end-to-end tests assert (``bench/_figures.py``).  For reference, in the same run:
``cyclictest`` (rt-tests; installed with apt when missing and permitted, else said so) and
``ambd --probe-host`` (daemon/hostprobe.py) for the same duration.

``python -m bench.run --only bench_torture [--quick]`` (about 8 min; ``--quick`` about 4).
Each run's figures are kept as ``result.json`` beside its logs in the work directory named at
the end.  Not real-time code.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

from bench.bench_realtime import PRIORITY as REF_PRIO
from bench.bench_realtime import _cyclictest, _ensure_cyclictest
from bench._figures import (AXES, PROCESSED_MIN, RISE_MAX, SETTLE_S, TARGET_ATTENUATION, TARGETS,
                            failures, figures, status_counts)
from bench._procs import AmbdProc, ServeProc, busy_cores, mcast_group, warm_numba_cache

ROOT_USER = os.geteuid() == 0
LOOP_PRIO = "85" if ROOT_USER else "0"       # as the end-to-end tests (tests/e2e/test_e2e_transports)
BENCH_PRIO = "84" if ROOT_USER else "0"
STOPPER_PRIO = 90
STALLS_MS = (1, 2, 5, 10, 20, 50, 100)
FREEZE_MS = (100, 200, 400)     # case (d): loop and bench stopped together
QUICK_STALLS_MS = (1, 5, 20, 100)
ENABLE_AT = 0.5
QUIET_S = 56.0           # the quiet runs: 60 s in all (issue 10: serial and CAN, 60 s at 2 kHz)
RECOVERED_X = 100.0      # issue 10: back to >= 100x ...
RECOVERY_S = 1.0         # ... within 1 s of a 100 ms stall
SHORT_STALL_MS = 20      # issue 10: a loop stopped <= 20 ms once a second: >= 500x, no fault;
                         # longer (the 50 ms watchdog and past it): the 100 ms stall's target
TRANSPORTS = ("sim", "serial", "can")


def stall_period(ms: int) -> float:
    """Seconds from one stall of ``ms`` to the next: once a second, but a stall longer than
    100 ms (case d) is followed by RECOVERY_S + 0.2 s before the next, so that the second in
    which its recovery is judged holds no other stall."""
    return 1.0 if ms <= 100 else ms / 1e3 + RECOVERY_S + 0.2


class Stopper(threading.Thread):
    """SIGSTOP ``pids`` (one pid or a list, stopped together), SIGCONT them ``ms`` later, once a
    second per ``plan`` (a list of (ms, count)); keeps (monotonic stop time, real stall s, ms)
    per stall.  Always leaves the processes running."""

    def __init__(self, pids, plan):
        super().__init__(daemon=True)
        self.pids = [pids] if isinstance(pids, int) else list(pids)
        self.plan = plan
        self.stalls: list[tuple[float, float, int]] = []
        self.windows: list[tuple[int, float, float]] = []   # (ms, t_start, t_end)
        self.stop_evt = threading.Event()
        self.warning = None

    def run(self):
        from daemon import rt
        self.warning = rt.set_fifo(STOPPER_PRIO)
        try:
            t = time.monotonic()
            for ms, count in self.plan:
                t0 = t
                for _ in range(count):          # a stall in the middle of each second
                    if self.stop_evt.wait(max(0.0, t + 0.5 - time.monotonic())):
                        return
                    try:
                        for pid in self.pids:
                            os.kill(pid, signal.SIGSTOP)
                    except ProcessLookupError:
                        self._cont()
                        return
                    a = time.monotonic()
                    time.sleep(max(0.0, a + ms / 1e3 - time.monotonic()))
                    self._cont()
                    self.stalls.append((a, time.monotonic() - a, ms))
                    t += stall_period(ms)
                self.windows.append((ms, t0, t))
        finally:
            self._cont()

    def _cont(self):
        for pid in reversed(self.pids):
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass


def _att_x(st: dict) -> float | None:
    """The smallest status attenuation over the axes, as a ratio (None if not all known)."""
    db = [st["axes"][a]["attenuation_db"] for a in AXES]
    if any(x is None for x in db):
        return None
    return 10 ** (min(db) / 20)


def _window_rows(obs, stopper: Stopper, faults) -> list[dict]:
    rows = []
    for ms, t0, t1 in stopper.windows:
        inside = [(t, st) for t, st in obs if t0 <= t < t1]
        if not inside:
            rows.append({"ms": ms, "note": "no status polls in the window"})
            continue
        first, last = inside[0][1], inside[-1][1]
        c0, c1 = status_counts(first), status_counts(last)
        worst = max((st["axes"][a]["runout_um"] or 0.0) for _, st in inside for a in AXES)
        real = [s for a, s, m in stopper.stalls if t0 <= a < t1]
        un = (None if c1["periods_unbridged"] is None
              else c1["periods_unbridged"] - c0["periods_unbridged"])
        rec, low = _recovery(obs, [(a, s) for a, s, m in stopper.stalls if t0 <= a < t1],
                             [a for a, _, _ in stopper.stalls])
        rows.append({"ms": ms, "real_ms": max(real) * 1e3 if real else None, "stalls": len(real),
                     "att": _att_x(last), "worst_um": worst, "lost": c1["lost"] - c0["lost"],
                     "unbridged": un, "recovered_s": rec, "lowest_x": low,
                     "faults": sum(1 for t, _ in faults if t0 <= t < t1)})
    return rows


def _recovery(obs, stalls, starts) -> tuple[float | None, float | None]:
    """Over the stalls (start, length) of a window: the longest time from a stall's end until
    the status attenuation is >= RECOVERED_X on every axis for the rest of the second after it
    (None: not within that second, for some stall), and the lowest attenuation in those seconds
    (issue 10: after a 100 ms stall, back to >= 100x within 1 s)."""
    worst, low, never = 0.0, None, False
    for a, s in stalls:
        end = a + s
        nxt = min([b for b in starts if b > a + 1e-6] + [end + RECOVERY_S])
        seq = [(t - end, _att_x(st)) for t, st in obs if end <= t < min(nxt, end + RECOVERY_S)]
        vals = [x for _, x in seq if x is not None]
        if vals:
            low = min(vals) if low is None else min(low, min(vals))
        rec = next((dt for i, (dt, x) in enumerate(seq)
                    if all(y is not None and y >= RECOVERED_X for _, y in seq[i:])), None)
        if rec is None:
            never = True
        else:
            worst = max(worst, rec)
    return (None if never or not stalls else worst), low


def _fault_times(d: AmbdProc) -> list[tuple[float, str]]:
    """(monotonic time, axis:fault) of each ``axis_fault`` log line (from its ISO timestamp)."""
    import datetime as dt
    off = time.time() - time.monotonic()
    out = []
    for e in d.events():
        if e.get("event") == "axis_fault" and "timestamp" in e:
            ts = dt.datetime.fromisoformat(e["timestamp"].replace("Z", "+00:00")).timestamp()
            out.append((ts - off, f"{e.get('axis')}:{e.get('fault')}"))
    return out


def _run(tmp: Path, transport: str, case: str, stalls_ms, per_window: int,
         busy_s: float) -> dict:
    """One daemon run of ``case`` ("a", "b", "c" or "none") over ``transport``."""
    group = mcast_group() if transport == "can" else None
    link = str(tmp / "board") if transport == "serial" else None
    if case == "d":
        stalls_ms = FREEZE_MS
    plan = [(ms, per_window) for ms in stalls_ms] if case in ("a", "c", "d") else []
    settle = ENABLE_AT + SETTLE_S + 1.0
    # the stalls come out of the run's time: each is followed by a second of polls
    seconds = settle + (sum(n * (stall_period(ms) + ms / 1e3) for ms, n in plan) if plan
                        else busy_s) + 0.5
    bench = None
    d = None
    stopper = None
    res = {"transport": transport, "case": case}
    with contextlib.ExitStack() as stack:
        if case == "b":
            res["busy_pids"] = stack.enter_context(busy_cores())
        stack.callback(lambda: _stop_all(stopper, d, bench))
        if transport != "sim":
            bench = ServeProc(tmp, "bench", transport, link=link, group=group,
                              priority=BENCH_PRIO, error=RuntimeError)
            bench.wait_ready()
        d = AmbdProc(tmp, "ambd", transport, link=link, group=group, seconds=seconds,
                     enable_at=ENABLE_AT, priority=LOOP_PRIO, error=RuntimeError)
        d.wait_ready(poll_period_s=0.02)
        t_ready = time.monotonic()
        if plan:
            pid = {"a": d.loop_pid, "c": lambda: bench.proc.pid,
                   "d": lambda: [d.loop_pid(), bench.proc.pid]}[case]()
            if pid is None or (case == "d" and None in pid):
                raise RuntimeError("the loop's pid is neither in status nor in the log")
            time.sleep(max(0.0, t_ready + settle - 0.5 - time.monotonic()))
            stopper = Stopper(pid, plan)
            stopper.start()
        summary = d.finish(timeout=seconds + 120)
        if stopper is not None:
            stopper.stop_evt.set()
            stopper.join(5)
        b = bench.stop() if bench is not None else None
        res.update(summary=summary, bench=b, figures=figures(summary, d.poller.obs, b),
                   windows=_window_rows(d.poller.obs, stopper, _fault_times(d)) if stopper else [],
                   stopper_warning=stopper.warning if stopper else None)
        # the runout-rise target is the quiet and busy runs' (60 s, nothing stalled on purpose);
        # a run that stalls its loop or bench is judged per window by the stall targets
        res["failures"] = failures(res["figures"], ("samples",) if plan else TARGETS)
        res["failures"] += [f"{w['ms']} ms stalls: {m}" for w in res["windows"]
                            for m in _window_misses(w)]
        return res


def _window_misses(w: dict) -> list[str]:
    """The issue 10 stall target a window misses (``w`` a row of :func:`_window_rows`): stalls
    of at most SHORT_STALL_MS: >= TARGET_ATTENUATION at the window's end and no fault; longer
    ones (at or past the board watchdog, 50 ms): back to >= RECOVERED_X within RECOVERY_S of
    every stall and no fault (a displacement_limit latches until its auto-reset)."""
    if "note" in w:
        return [w["note"]]
    out = []
    if w["ms"] <= SHORT_STALL_MS:
        if not (w["att"] is not None and w["att"] >= TARGET_ATTENUATION):
            out.append(f"{_fmt(w['att'], '{:.0f}×')} at the end < {TARGET_ATTENUATION:g}×")
    elif w["recovered_s"] is None:
        out.append(f"not back to ≥ {RECOVERED_X:g}× within {RECOVERY_S:g} s")
    if w["faults"]:
        out.append(f"{w['faults']} fault{'s' if w['faults'] > 1 else ''}")
    return out


def _window_target(ms: int) -> str:
    return (f"≥ {TARGET_ATTENUATION:g}×, no fault" if ms <= SHORT_STALL_MS
            else f"≥ {RECOVERED_X:g}× in {RECOVERY_S:g} s, no fault")


def _stop_all(stopper, d, bench) -> None:
    """However the run ended: the stopper stopped (its process continued), ambd and the
    bench gone."""
    if stopper is not None:
        stopper.stop_evt.set()
        stopper.join(5)
    if d is not None:
        d.close()
    if bench is not None:
        bench.stop()


def _fmt(v, spec="{:.0f}", none="—"):
    return none if v is None else spec.format(v)


def _missed(fails: list[str], f: dict, windows=()) -> str:
    """The targets a run missed, short: which, and by how much (``windows``: a stalled run's,
    judged by the stall targets instead of the end attenuation and the runout rise)."""
    if windows:
        bad = [f"{w['ms']} ms" for w in windows if _window_misses(w)]
        out = [f"the stall target in the {', '.join(bad)} window{'s' if len(bad) > 1 else ''}"] \
            if bad else []
        if any(m.startswith("samples") for m in fails):
            s = f["samples"]
            out.append(f"processed {100.0 * s['processed'] / max(s['sent'], 1):.2f} % < "
                       f"{PROCESSED_MIN * 100:g} %")
        return ("misses: " + "; ".join(out)) if out else \
            "meets the stall targets (the runout rise is the quiet runs' target)"
    if not fails:
        return "meets the targets"
    s = f["samples"]
    out = []
    if any(v is None for v in f["attenuation"].values()):
        out.append("no attenuation figure on " + ", ".join(a for a, v in f["attenuation"].items()
                                                          if v is None)
                   + " (the summary has no uncontrolled runout_um_before)")
    elif f["attenuation_min"] < TARGET_ATTENUATION:
        out.append(f"attenuation < {TARGET_ATTENUATION:g}×")
    if any(m.startswith("samples") for m in fails):
        out.append(f"processed {100.0 * s['processed'] / max(s['sent'], 1):.2f} % < "
                   f"{PROCESSED_MIN * 100:g} %")
    if any(m[:2] in AXES for m in fails):
        out.append(f"runout rose ×{_fmt(f['rise_max'], '{:.1f}')} > {RISE_MAX:g}")
    return "misses: " + "; ".join(out)


def _run_rows(res: dict) -> list[str]:
    """Table rows of one run: its windows (cases a, c), then the end of the run."""
    t, case = res["transport"], res["case"]
    if "error" in res:
        return [f"| {case} | {t} | — | FAILED: {res['error'][:200]} ||||||||"]
    rows = []
    for w in res["windows"]:
        if "note" in w:
            rows.append(f"| {case} | {t} | {w['ms']} | {w['note']} ||||||||")
            continue
        back = ("not within 1 s" if w.get("recovered_s") is None
                else f"{w['recovered_s']:.2f} s")
        miss = _window_misses(w)
        verdict = ("misses: " + "; ".join(miss)) if miss else "meets"
        rows.append(f"| {case} | {t} | {w['ms']} ({_fmt(w['real_ms'], '{:.1f}')}) × {w['stalls']} | "
                    f"{_fmt(w['att'], '{:.0f}×')} | {_fmt(w.get('lowest_x'), '{:.0f}×')} | {back} | "
                    f"{w['worst_um']:.3f} | {_fmt(w['unbridged'])} | "
                    f"{w['lost']} | {w['faults']} | {_window_target(w['ms'])}: {verdict} |")
    f = res["figures"]
    s = f["samples"]
    label = {"a": "end of run", "c": "end of run", "d": "end of run", "b": "busy, whole run",
             "none": "quiet, whole run"}[case]
    att = "—" if any(v is None for v in f["attenuation"].values()) else f"{f['attenuation_min']:.0f}×"
    rows.append(f"| {case} | {t} | **{label}** | **{att}** | | | "
                f"{_fmt(f['worst_runout_um'], '{:.3f}')} (×{_fmt(f['rise_max'], '{:.1f}')}) | "
                f"{_fmt(s['periods_unbridged'])} | {s['lost']} of {s['sent']} | | "
                f"{_missed(res['failures'], f, res['windows'])}{_host_note(res)} |")
    return rows


def _host_note(res: dict) -> str:
    """``; board trips N, loop wake max M ms``: the board's watchdog trips in the run (the bench's
    count includes the one after ambd stopped) and the loop's longest wake-up, so a host frozen
    past the 50 ms watchdog (by design a fade-out, docs/safety.md) shows beside the runout rise
    it causes."""
    from bench.bench_realtime import _trips
    summ = res.get("summary") or {}
    s = dict(summ, bench=res.get("bench") or {})
    mx = summ.get("loop", {}).get("wake_latency_us", {}).get("max")
    return f"; board trips {_trips(s)}, loop wake max {_fmt(None if mx is None else mx / 1e3, '{:.0f}')} ms"


def run(quick: bool = False) -> str:
    stalls = QUICK_STALLS_MS if quick else STALLS_MS
    per_window = 2 if quick else 3
    busy_s = 5.0 if quick else 8.0
    cases = [("a", t) for t in TRANSPORTS] + [("b", t) for t in TRANSPORTS] + \
        [("c", t) for t in TRANSPORTS if t != "sim"] + [("d", t) for t in TRANSPORTS if t != "sim"]
    if not quick:
        cases = [("none", t) for t in TRANSPORTS] + cases
    results = []
    base = Path(tempfile.mkdtemp(prefix="ambtorture-"))
    w = warm_numba_cache()              # the runs measure real time, not a cold compile
    if w.returncode != 0:
        raise RuntimeError(f"warming the numba cache: ambd exited {w.returncode}: {w.stderr[-500:]}")
    for case, transport in cases:
        tmp = base / f"{case}_{transport}"
        tmp.mkdir()
        t0 = time.monotonic()
        print(f"bench_torture: case {case} over {transport} ...", flush=True)
        try:
            r = _run(tmp, transport, case, stalls, per_window,
                     QUIET_S if case == "none" and not quick else busy_s)
        except Exception as exc:  # noqa: BLE001 - report it, run the others
            r = {"transport": transport, "case": case, "error": f"{type(exc).__name__}: {exc}"}
        r["took_s"] = time.monotonic() - t0
        results.append(r)
        (tmp / "result.json").write_text(json.dumps(r, default=str))
    # the host's own limit, in the same run
    ref_s = 5.0 if quick else 15.0
    exe = _ensure_cyclictest()
    cyc = _cyclictest(exe, 500, ref_s) if exe else None
    from daemon import hostprobe
    probe = hostprobe.probe(ref_s, 500e-6, REF_PRIO if ROOT_USER else 0)
    lines = [
        "## Torture: stalls and busy cores against the balancer",
        "",
        f"`ambd` (loop SCHED_FIFO {LOOP_PRIO}) balancing all four axes from {ENABLE_AT} s, "
        f"through the embedded rig (sim), the pty (serial) and CAN FD (udp_multicast) against "
        f"`amb-hil serve` (SCHED_FIFO {BENCH_PRIO}). Case (a): the loop process SIGSTOPped for "
        "the stall, once a second, each length for a window of "
        f"{per_window} stalls in one run; (b): one busy process per core at normal priority "
        "beside the whole run; (c): the bench process stopped as in (a); (d): the host frozen, "
        f"loop and bench stopped together for {', '.join(map(str, FREEZE_MS))} ms (a VM's vCPU "
        "descheduled; judged as the long stalls; the 200 and 400 ms ones 1.4 and 1.6 s apart, so a second of recovery follows each); none: a quiet run for "
        f"comparison. Bold rows also give the board's watchdog trips (a bench's count includes "
        "the one after ambd stopped) and the loop's longest wake-up. Torture starts {SETTLE_S + 1.0:g} s after the enable. Per window: the "
        "attenuation at its end (status, the loop's 1× demodulator against each axis's "
        "uncontrolled baseline, min over the axes), the worst runout in it (max over the "
        "axes), unbridged periods, samples lost, axis faults raised; *lowest* and *back to "
        f"≥ {RECOVERED_X:g}×*: over the second after each stall of the window, the lowest "
        "status attenuation and the longest time from a stall's end until it stays at or above "
        f"{RECOVERED_X:g}×. Each window is judged by issue 10's target for its stall: at most "
        f"{SHORT_STALL_MS} ms, ≥ {TARGET_ATTENUATION:g}× at the window's end and no fault; "
        f"longer (at or past the board's 50 ms watchdog), a fade-out, back to ≥ {RECOVERED_X:g}× "
        f"within {RECOVERY_S:g} s of every stall and no fault. Bold rows: the run's end "
        "(`--summary-json`: attenuation from the recorded volts, min over the axes; worst "
        f"runout from {SETTLE_S:g} s after the enable, × its settled value). The quiet and "
        "busy runs are judged by the targets of bench/_figures.py (end attenuation, samples "
        "processed, runout never above twice its settled value); a stalled run by its "
        "windows and the samples processed (its runout rise is shown, not judged: it stalls "
        "on purpose). Stall column: asked ms (longest real ms) × stalls. "
        "Reproduce: `python -m bench.run --only bench_torture [--quick]`.",
        "",
        "| case | transport | stall ms | attenuation at end | lowest | back to ≥ 100× "
        "| worst runout µm | unbridged periods | samples lost | faults | target: verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        lines += _run_rows(r)
    took = ", ".join(f"{r['case']}/{r['transport']} {r['took_s']:.0f} s" for r in results)
    lines += ["", f"Runs took {took}."]
    warns = sorted({r.get('stopper_warning') for r in results if r.get('stopper_warning')})
    if warns:
        lines += ["", f"Stopper thread: {'; '.join(warns)} (stall lengths may overshoot)."]
    lines += ["", f"Host reference in the same run ({ref_s:g} s each, 500 µs period, "
                  f"SCHED_FIFO {REF_PRIO}):", "",
              "| tool | p50 µs | p99 µs | p99.9 µs | max µs |", "|---|---|---|---|---|"]
    if cyc:
        lines.append(f"| `cyclictest -m -p{REF_PRIO} -i500` | {cyc['p50']:.0f} | {cyc['p99']:.0f} | "
                     f"{cyc['p999']:.0f} | {cyc['max']:.0f} |")
    else:
        lines.append("| cyclictest | rt-tests not installed (and not installable here): no "
                     "figure |||| ")
    lat = probe["latency_us"]
    lines.append(f"| `ambd --probe-host` ({probe['policy']} {probe['priority']}, {probe['sleep']}) | "
                 f"{lat['p50']:.0f} | {lat['p99']:.0f} | {lat['p999']:.0f} | {lat['max']:.0f} |")
    lines.append("")
    lines.append(f"Work directory (logs of every run): `{base}`.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys
    print(run(quick="--quick" in sys.argv))
