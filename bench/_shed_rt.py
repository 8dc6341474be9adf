"""A mass shed through the real daemon in real time (issue 12 item 3), measured from the telemetry.

Shared by ``tests/e2e/test_shed_realtime.py`` (``from bench._shed_rt import ...``) and
``bench/bench_envelope.py`` (``from tests._shed_rt import ...``), so that the bench reports
exactly what the test asserts.  Not real-time code; nothing here imports pytest.

One run (:func:`run_shed`): ``amb-hil serve --transport serial`` in real time at 12,000 rpm
with the chosen ``--imbalance`` and ``--inject mass_shed@T_SHED:factor=F,phase_deg=P``, then
``ambd --driver serial`` over its pty with ``axes.default.converge_s`` 0.2 (sync, the shipped
path).  In the bench's plant time (the record's ``t``): the daemon up and the tach locked, the
record starts, ``BASELINE_S`` of uncontrolled rows, ``enable`` on all four axes, converged long
before ``T_SHED``, the shed, ``AFTER_S`` more.  (Bringing the daemon up on a first bench and
restarting the bench with the event, to shorten the wait, was tried: after the restart every
period was unbridged and the correction did not reach the plant until, ~0.3 s after the enable,
it did at once and kicked all four axes into ``error_growth``.)

The figures, from the daemon's full-rate record (:func:`shed_figures`): the uncontrolled 1×
runout per axis (sensor volts → metres, the exact inverse of eq. 7, projected on the loop's
rotor angle) over the last ``BASELINE_S`` before the enable; after the shed the same on
windows every 10 ms, the time stamped at each window's end (as ``hil_sim.closed_loop.time_to``
does on the true displacement, whose windows are 0.05 s), the window 0.05, 0.1 or 0.2 s by the
sensor noise's floor against the run's 20 dB limit (:data:`WINDOWS_S`, :func:`choose_window`); the
time back to 20 dB of the *new* uncontrolled runout (the old one × the factor: the plant is
linear in the imbalance); the fault codes, the state codes, the largest sensor excursion after
the shed; the daemon's ``reconverge_events`` and loop counters.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from bench._procs import AmbdProc, ServeProc, _failed
from drivers.sample import AXES

RPM = 12000.0
FS = 2000.0             # the daemon's loop rate: one record row per tick
CONVERGE_S = 0.2
#: board time of the shed: ambd must be up, the tach locked, BASELINE_S recorded and the LMS on
#: ARMED_BEFORE_S before it (run_shed fails naming the start-up time otherwise).  Measured on the
#: shared 2-core machine, warm numba cache, one busy process per core: ambd up with a locked
#: tach 6.4-33.1 s after the bench's ready line (a CI run and other helpers on the same 2 cores)
T_SHED = 45.0
AFTER_S = 1.2           # record this long after the shed
BASELINE_S = 0.3        # uncontrolled rows before the enable
#: the runout windows, every STEP_S: the shortest of WINDOWS_S whose floor is at most
#: FLOOR_FRAC of the 20 dB limit on every axis, else the longest.  closed_loop.time_to (the
#: offline figure) uses 0.05 s windows on the plant's true displacement; the record has the
#: sensor, whose noise (0.4 µm rms) puts a 1× floor of ~2σ/√(fs·W) under every window, and the
#: *floor* is measured per run: the largest window in the converged second before the shed.
#: Measured at 12,000 rpm: 0.05 s windows reach 0.12-0.21 µm there, 0.2 s windows 0.04-0.09
#: µm.  The natural × 0.3 shed's limit (0.10-0.15 µm) is above neither by FLOOR_FRAC: it takes
#: 0.2 s windows (the floor then up to 0.8 of the limit, reported beside it).  The paper
#: sheds' limits (1.5-7.5 µm) are 7-50× the 0.05 s floor: they take 0.05 s windows, the
#: offline figure's, where a 0.2 s window would add up to 0.15 s of its own length to the time
#: (paper 90° in one run: 0.19 s on 0.05 s windows, 0.33 s on 0.2 s ones).  ``t20_by_window``
#: reports every window's time for every run.
WINDOWS_S = (0.05, 0.1, 0.2)
FLOOR_FRAC = 1.0 / 3.0
STEP_S = 0.01
TARGET_DB = 20.0
TARGET_S = 0.3          # issue 12: back to 20 dB within 0.3 s
ARMED_BEFORE_S = 1.0    # the LMS must have been on this long at the shed (SHED_ARM_S 0.4 + converged)
CASES = (("natural", 0.3, 0.0), ("natural", 1.0, 90.0), ("natural", 0.3, 90.0),
         ("paper", 0.3, 0.0), ("paper", 1.0, 90.0), ("paper", 0.3, 90.0))


def change_label(factor: float, phase_deg: float) -> str:
    return " and ".join(x for x in ((f"× {factor:g}" if factor != 1.0 else ""),
                                    (f"{phase_deg:g}°" if phase_deg else "")) if x)


class LateStart(Exception):
    """ambd came up too late for the shed the bench had scheduled (``up_s``: seconds from the
    bench's ready line to a locked tach); the caller may run again with a later shed."""

    def __init__(self, msg: str, up_s: float):
        super().__init__(msg)
        self.up_s = up_s


def run_shed(tmp, imbalance: str, factor: float, phase_deg: float, *, priority: str | None = None,
             error=_failed, t_shed: float = T_SHED) -> dict:
    """One real-time run (module docstring); returns the record's columns, the daemon's final
    status and summary, its log events and the bench's summary (``shed_figures`` reads them).
    ``priority``: the bench's SCHED_FIFO priority (default 70 as root, as the fault matrix runs
    it: the bench plays the board, which does not share a CPU with the busy processes; at
    normal priority beside them it starved, and the daemon lost 17 s of samples in one run)."""
    if priority is None:
        priority = "70" if os.geteuid() == 0 else "0"
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    link = str(tmp / "board")
    spec = f"mass_shed@{t_shed:g}:factor={factor:g},phase_deg={phase_deg:g}"
    bench = ServeProc(tmp, "bench", "serial", link=link, priority=priority, error=error,
                      args=["--rpm", f"{RPM:g}", "--imbalance", imbalance, "--inject", spec])
    d = None
    try:
        bench.wait_ready()
        t_ready = time.monotonic()
        d = AmbdProc(tmp, "ambd", "serial", link=link, seconds=600.0, enable_at=None, error=error,
                     config=f"axes: {{default: {{converge_s: {CONVERGE_S}}}}}\n")
        d.wait_ready(poll_period_s=0.02)
        from daemon.ambctl import Client
        ctl = Client(d.sock, timeout=5.0)
        try:
            d.poller.wait_for(lambda s: s.get("tach") == "locked", 60, "the tach locked", proc=d.proc)
            up_s = time.monotonic() - t_ready
            rec = str(tmp / "shed.csv")
            ctl.call("record", action="start", path=rec)
            t0 = time.monotonic()
            while ctl.call("record", action="status")["rows"] < BASELINE_S * FS + 20:
                if time.monotonic() - t0 > 60:
                    raise error("the record holds no baseline after 60 s")
                time.sleep(0.02)
            enable_reply = ctl.call("enable")
            t_enable = ctl.call("status")["t"]
            if t_enable > t_shed - ARMED_BEFORE_S:
                raise LateStart(f"the LMS came on at board time {t_enable:.2f} s, less than "
                                f"{ARMED_BEFORE_S:g} s before the shed at {t_shed:g} s (ambd took "
                                f"{up_s:.1f} s from the bench's ready line to a locked tach)", up_s)
            d.poller.wait_for(lambda s: s.get("t", 0) >= t_shed + AFTER_S, t_shed + AFTER_S + 60,
                              f"board time {t_shed + AFTER_S:g} s", proc=d.proc)
            ctl.call("record", action="stop")
            final = ctl.call("status")
        finally:
            ctl.close()
        bench_summary = bench.stop()
        d.proc.terminate()
        summary = d.finish(timeout=60)
    finally:
        bench.stop()
        if d is not None:
            d.close()
    from recfile import read_record
    r = read_record(rec)
    # the figures need the whole AFTER_S: a record that stops short is the run's failure, named
    # (the daemon showed a board time in status before its recorder had the rows: 1-2 s of
    # record lost after the shed in two bench runs, fixed in daemon/monitor.py's drain)
    import numpy as np
    t = np.asarray(r.columns["t"], dtype=float)
    t_end = float(t[-1]) if t.size else math.nan
    n_after = int(np.count_nonzero((t >= t_shed) & (t < t_shed + AFTER_S)))
    if not t_end >= t_shed + AFTER_S - 0.01 or n_after < 0.95 * AFTER_S * FS:
        meta = (r.sidecar or {}).get("metadata", {})
        raise error(f"the record holds {n_after} of the {AFTER_S * FS:.0f} rows of the "
                    f"{AFTER_S:g} s after the shed at {t_shed:g} s and ends at board time "
                    f"{t_end:.3f} s (the last status showed {final.get('t')} s; missing ticks "
                    f"{meta.get('missing_ticks')}, telemetry lost "
                    f"{final.get('loop', {}).get('telemetry_lost')})")
    return {"imbalance": imbalance, "factor": factor, "phase_deg": phase_deg, "up_s": up_s,
            "t_shed": t_shed,
            "cols": r.columns, "side": r.sidecar, "final": final, "summary": summary,
            "enable_reply": enable_reply, "t_enable": t_enable, "events": d.events(),
            "bench": bench_summary, "obs": d.poller.obs}


def run_shed_in_time(tmp, imbalance: str, factor: float, phase_deg: float,
                     t_shed: float = T_SHED, **kw) -> dict:
    """:func:`run_shed`, and once more with a later shed if ambd came up too late for the first
    (:class:`LateStart`: a loaded host; the shed then at ``max(2 t_shed, up_s + 30)``, the
    same figures).  The run's ``late_up_s`` is the first attempt's start-up time (None if it
    was in time).  The e2e test and the bench table both run the cases this way."""
    tmp = Path(tmp)
    try:
        run = run_shed(tmp / "a", imbalance, factor, phase_deg, t_shed=t_shed, **kw)
        run["late_up_s"] = None
    except LateStart as late:
        later = max(2 * t_shed, late.up_s + 30.0)
        print(f"{late}; again with the shed at {later:g} s", flush=True)
        run = run_shed(tmp / "b", imbalance, factor, phase_deg, t_shed=later, **kw)
        run["late_up_s"] = late.up_s
    return run


def _runout_um(cols, rows):
    from lms_core.measure import sensor_volts_to_metres, sync_amplitude
    return [sync_amplitude(sensor_volts_to_metres(cols[f"sensor_{a}"][rows]), cols["angle"][rows], 1)[0] * 1e6
            for a in AXES]


def _track(c, t0: float, t1: float, t_shed: float, window_s: float):
    """1× runout (µm) per axis on ``window_s`` windows every STEP_S from ``t0`` to ``t1``:
    (window ends − t_shed, (m, 4)); a window with less than 80 % of its rows is left out."""
    import numpy as np
    t = c["t"]
    ends, vals = [], []
    k = 0
    while t0 + k * STEP_S + window_s <= t1 + 1e-9:
        ts = t0 + k * STEP_S
        rows = np.flatnonzero((t >= ts) & (t < ts + window_s))
        if rows.size >= 0.8 * window_s * FS:
            ends.append(ts + window_s - t_shed)
            vals.append(_runout_um(c, rows))
        k += 1
    return ends, np.array(vals).reshape(-1, 4)


def _t20(ends, vals, lim) -> float:
    """Seconds after the shed from which every axis stays at or below ``lim`` (window ends;
    ``inf`` if not at the record's end, ``nan`` if no window)."""
    import numpy as np
    ok = np.all(vals <= lim, axis=1)
    if ok.size == 0:
        return math.nan          # not measured: no full window after the shed in the record
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return float(ends[bad[-1] + 1]) if bad.size else float(ends[0])


def choose_window(floors: dict, lim) -> float:
    """The shortest window of ``floors`` (window s → floor per axis, µm) whose floor is at most
    FLOOR_FRAC of ``lim`` on every axis, else the longest (:data:`WINDOWS_S`)."""
    for w in sorted(floors):
        f = floors[w]
        if f is not None and len(f) and all(x <= FLOOR_FRAC * y for x, y in zip(f, lim)):
            return w
    return max(floors)


def shed_figures(run: dict) -> dict:
    """The balance figures of one :func:`run_shed` (module docstring).  ``t20`` is seconds after
    the shed from which every axis stays at or below 20 dB under the new uncontrolled runout
    (window ends, as ``closed_loop.time_to``; ``inf`` if never within the record, ``nan`` if
    the record holds no full window after the shed: not measured, never "never")."""
    import numpy as np
    from lms_core import bank as B

    t_shed = run["t_shed"]
    c = run["cols"]
    t = c["t"]
    st = np.stack([c[f"state_{a}"] for a in AXES], axis=1)
    fl = np.stack([c[f"fault_{a}"] for a in AXES], axis=1)
    idle = np.flatnonzero(np.all(st == B.STATE_IDLE, axis=1) & (t < run["t_enable"]))
    base = idle[t[idle] >= t[idle[-1]] - BASELINE_S] if idle.size else idle
    before = np.array(_runout_um(c, base)) if base.size > 100 else np.full(4, math.nan)
    on = np.flatnonzero(np.all(st != B.STATE_IDLE, axis=1))
    t_on = float(t[on[0]]) if on.size else math.nan
    new = before * run["factor"]
    lim = new * 10.0 ** (-TARGET_DB / 20.0)
    t_last = float(t[-1]) if t.size else math.nan
    tracks, floors, t20s = {}, {}, {}
    for w in WINDOWS_S:
        tracks[w] = _track(c, t_shed, t_last, t_shed, w)
        floors[w] = _track(c, t_shed - 1.0, t_shed, t_shed, w)[1]   # converged, before the shed
        t20s[w] = _t20(*tracks[w], lim)
    window = choose_window({w: (v.max(axis=0).tolist() if v.size else None)
                            for w, v in floors.items()}, lim)
    ends, vals = tracks[window]
    floor = floors[window]
    t20 = t20s[window]
    after = t >= t_shed
    from lms_core.measure import sensor_volts_to_metres
    dc = {a: float(np.mean(sensor_volts_to_metres(c[f"sensor_{a}"][base]))) if base.size else 0.0
          for a in AXES}
    peak = max(float(np.max(np.abs(sensor_volts_to_metres(c[f"sensor_{a}"][after]) - dc[a])))
               for a in AXES) * 1e6 if after.any() else math.nan
    codes = sorted({int(x) for x in fl[t >= t_on].ravel() if x}) if on.size else []
    # periods after the shed that had no fresh command and no prediction (flag 32, daemon.shm
    # F_*): the loaded machine's chain did not get the correction to the board in time
    flags = c["flags"].astype(np.int64)
    unbr = int(np.sum((flags[after] & 32) != 0))
    ev_t = sorted({round(e["t"] - t_shed, 4) for e in run["events"]
                   if e.get("event") == "axis_reconverge" and e.get("t") is not None})
    fin = run["final"]
    meta = run["side"].get("metadata", {})
    return {
        "before_um": before.round(3).tolist(), "new_um": new.round(3).tolist(),
        "t_on": t_on, "on_before_shed_s": t_shed - t_on, "t20": t20,
        # the window the time is measured on (choose_window) and the time on each of WINDOWS_S
        "window_s": window, "t20_by_window": t20s,
        # how far the record reaches past the shed, and the runout windows measured in it
        "record_after_s": round(t_last - t_shed, 4), "windows_after": len(ends),
        "lim_um": lim.round(3).tolist(),
        "floor_um": floor.max(axis=0).round(3).tolist() if floor.size else None,
        # the window that ends at the shed: converged when it came
        "at_shed_um": floor[-1].round(3).tolist() if floor.size else None,
        "worst_after_um": vals.max(axis=0).round(3).tolist() if vals.size else None,
        "final_um": vals[-1].round(3).tolist() if vals.size else None,
        "fault_codes": [B.FAULT_NAMES[k] if k < len(B.FAULT_NAMES) else k for k in codes],
        "fault_codes_after": [B.FAULT_NAMES[k] if k < len(B.FAULT_NAMES) else k
                              for k in sorted({int(x) for x in fl[after].ravel() if x})],
        "faults_final": {a: fin["axes"][a]["fault"] for a in AXES},
        "reconverge_events": [fin["axes"][a]["reconverge_events"] for a in AXES],
        "reconverging_rows": int(np.sum(st[after] == B.STATE_RECONVERGING)),
        "touchdown_rows": int(np.sum(st[after] == B.STATE_TOUCHDOWN)),
        # (axis, fault, seconds after the shed) of each fault the log names
        "faults_logged": [(e.get("axis"), e.get("fault"), round(e["t"] - t_shed, 4))
                          for e in run["events"] if e.get("event") == "axis_fault"
                          and e.get("t") is not None],
        "peak_um": peak,
        "axis_faults": [e for e in run["events"] if e.get("event") == "axis_fault"],
        # board times (relative to the shed) of the faults and re-convergence events, from the log
        "fault_t": sorted({round(e["t"] - t_shed, 3) for e in run["events"]
                           if e.get("event") == "axis_fault" and e.get("t") is not None}),
        "event_t": ev_t,
        # every axis detected the shed: an event within 10 ms of it
        "events_at_shed": sum(1 for e in run["events"] if e.get("event") == "axis_reconverge"
                              and 0.0 <= e.get("t", -1.0) - t_shed <= 0.01),
        # the other events, each with the rows of the 0.2 s before it whose period was
        # unbridged or held safe (flags 32, 1): a late chain's kick, not an imbalance change
        "other_events": [(x, int(np.sum((flags[(t >= t_shed + x - 0.2) & (t < t_shed + x)] & 33) != 0)))
                         for x in ev_t if not 0.0 <= x <= 0.01],
        "unbridged_after_s": unbr / FS, "up_s": run["up_s"], "t_shed": t_shed,
        "late_up_s": run.get("late_up_s"),
        "missing_ticks": meta.get("missing_ticks"), "missed_samples": meta.get("missed_samples"),
        "seq_restarts": meta.get("seq_restarts"),
        "samples_lost": run["summary"]["loop"].get("samples_lost"),
        "telemetry_lost": fin.get("loop", {}).get("telemetry_lost"),
        "stalls": sum(1 for e in run["events"] if e.get("event") == "loop_stalled"),
    }
