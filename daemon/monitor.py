"""The supervisor's monitor: the telemetry drain and what is read from it.

Owns, in the supervisor process (never the hard loop):

* the **drain** of the telemetry ring (``daemon/shm.py``): the last record (``status`` reads
  it), the runout history (:class:`History`, the last two seconds for the runout figures) and
  the count of records the ring lost; every drained block goes, oldest first, to the sinks the
  supervisor connected (the attenuation references, the recorder), and only then becomes the
  last record (what ``status`` shows is already in the recording);
* the **faults** in the records: one log line per axis fault raised or cleared, the counts for
  ``status.safety``, the tick and code of the fault each axis now holds, and the entries into
  state ``reconverging`` and into state ``touchdown`` (the rotor on the backup bearing inside
  an event: a warning line each);
* the **loop's health**: the heartbeat (a loop that stops ticking is noticed within
  ``loop.stall_ms``), the loop process's exit, the systemd watchdog fed only while the loop
  ticks, the loop's event counters summarised in the log once a second at most, and the
  daemon state (running / safe / stalled / failed) derived from them;
* the **subscriptions** (:class:`Subscription`): the decimated telemetry stream of
  ``ambctl watch``;
* **automatic recovery** (:class:`AutoReset`, ``safety.auto_reset``).

The monitor thread runs every 5 ms: drain, auto-reset, health, subscriptions, event lines.

May import: daemon.shm, daemon.config (``AXES``), daemon.errors, daemon.logsetup, daemon.notify,
drivers.sample (``N_AXES``), lms_core (the bank's names, the sensor model).  It reads the parameters (``Settings``,
``daemon/params.py``) and the process (``Lifecycle``, ``daemon/lifecycle.py``) it is given;
it imports neither, nor the control API.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from typing import Callable

import numpy as np
import structlog

from daemon import notify, shm
from daemon.config import AXES
from daemon.errors import ControlError
from daemon.logsetup import RateLimiter
from drivers.sample import N_AXES
from lms_core import bank as B
from lms_core.measure import sensor_volts_to_metres

log = structlog.get_logger("ambd")

#: History columns: tick, t, sensor V ×4, angle, correction V ×4, tach state, loop flags
H_TICK, H_T, H_SENSOR, H_ANGLE, H_CORR, H_TACH, H_FLAGS, H_LEN = 0, 1, 2, 6, 7, 11, 12, 13


def finite_round(v, nd: int = 3):
    """JSON-safe: a rounded float, or None for NaN/inf (headroom of a non-sync axis)."""
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def volts_to_um(sensor, v) -> float:
    """Sensor volts -> micrometres (the exact inverse of eq. 7, ``cfg.sensor``'s constants)."""
    return float(sensor_volts_to_metres(float(v), sensor.lin_v_per_m, sensor.cubic_v_per_m3)) * 1e6


def code_name(names, code):
    """``names[code]`` for a code in range, else the code as given (a record never lies)."""
    return names[code] if 0 <= code < len(names) else code


class History:
    """The last few seconds of records (``H_*`` columns) for the runout figures."""

    def __init__(self, n: int):
        self.buf = np.zeros((n, H_LEN))
        self.n = n
        self.w = 0

    def add(self, rows: np.ndarray) -> None:
        m = len(rows)
        if m >= self.n:
            rows = rows[-self.n:]
            m = self.n
        i = self.w % self.n
        first = min(m, self.n - i)
        self.buf[i:i + first] = rows[:first]
        if first < m:
            self.buf[:m - first] = rows[first:]
        self.w += m

    def last(self, k: int) -> np.ndarray:
        k = min(k, self.w, self.n)
        idx = (np.arange(self.w - k, self.w)) % self.n
        return self.buf[idx].copy()

    def before(self, tick: int, k: int) -> np.ndarray | None:
        """The last ``k`` records (at most) of ticks before ``tick``, or None while no record of
        ``tick`` or later has arrived yet (the drain is behind the loop)."""
        rows = self.last(self.n)
        if not len(rows) or rows[-1, H_TICK] < tick:
            return None
        return rows[rows[:, H_TICK] < tick][-k:]


class Subscription:
    """A decimated telemetry stream: ``get(timeout) -> dict | None``; ``close()``.

    The monitor puts messages; a full queue drops the oldest (counted)."""

    def __init__(self, monitor: "Monitor", rate_hz: float, maxsize: int = 256):
        self._monitor = monitor
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.next_t = 0.0
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.closed = False

    def put(self, msg: dict) -> None:
        try:
            self.q.put_nowait(msg)
        except queue.Full:
            try:
                self.q.get_nowait()
            except queue.Empty:
                pass
            self.dropped += 1
            try:
                self.q.put_nowait(msg)
            except queue.Full:
                pass

    def get(self, timeout: float | None = None) -> dict | None:
        if self.closed:
            raise ControlError("subscription ended: the daemon is stopping")
        try:
            return self.q.get(timeout=timeout) if timeout else self.q.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed = True
        self._monitor.unsubscribe(self)


#: the loop's event counters summarised by the monitor (log name -> LoopStatus word)
EVENT_COUNTERS = {"deadline_misses": shm.S_DEADLINE_MISSES, "overruns": shm.S_OVERRUNS,
                  "seq_gaps": shm.S_SEQ_GAPS, "sample_loss": shm.S_SAMPLE_LOSS,
                  "link_holds": shm.S_LINK_HOLDS, "read_timeouts": shm.S_TIMEOUT_TICKS,
                  "commands_late": shm.S_CMDS_LATE, "periods_unbridged": shm.S_UNBRIDGED,
                  "backlogs": shm.S_BACKLOGS}


class Monitor:
    """The drain, the faults, the loop's health and the subscriptions (see the module)."""

    def __init__(self, settings, life):
        cfg = settings.cfg
        self._settings = settings
        self._life = life
        self._sinks: tuple[Callable[[np.ndarray], None], ...] = ()
        self._after_drain: Callable[[], None] = lambda: None
        self._buf = np.empty((cfg.telemetry.ring_records, shm.REC_LEN))
        self.last = np.zeros(shm.REC_LEN)   # the newest record (valid once have_last)
        self.have_last = False
        self.hist = History(max(1024, int(cfg.fs * 2.0)))
        self.lost_telemetry = 0
        self.stalled = False
        # faults in the records: the last code seen per axis, counts, and the fault now held
        self._fault_prev = np.zeros(N_AXES)
        self.faults_raised = {a: 0 for a in AXES}
        self.faults_cleared = {a: 0 for a in AXES}
        self.fault_tick = {a: 0 for a in AXES}
        self.fault_code = {a: 0 for a in AXES}
        self._state_prev = np.zeros(N_AXES)
        self.reconverge_events = {a: 0 for a in AXES}   # entries into state "reconverging"
        self.touchdown_events = {a: 0 for a in AXES}    # entries into state "touchdown"
        self._limiter = RateLimiter(1.0)
        self._prev_counts: dict[str, int] = {}
        self._subs: list[Subscription] = []
        self._subs_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def connect(self, sinks, after_drain: Callable[[], None]) -> None:
        """Wiring: ``sinks`` get every drained block (after the monitor's own bookkeeping, in
        this order); ``after_drain`` runs after each drain of the monitor thread."""
        self._sinks = tuple(sinks)
        self._after_drain = after_drain

    # ------------------------------------------------------------------ the thread
    def start(self) -> None:
        self._thread = threading.Thread(target=self._main, name="ambd-monitor", daemon=True)
        self._thread.start()

    def stop(self, join_s: float) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(join_s)

    def _main(self) -> None:
        life = self._life
        stall_ms = self._settings.cfg.loop.stall_ms
        # noticed *within* stall_ms: the check runs every 5 ms against stall_ms - 10 ms
        stall_ns = int(max(0.5 * stall_ms, stall_ms - 10.0) * 1e6)
        st = life.status_blk
        next_status = time.monotonic() + 5.0
        while not self._stop.is_set() and life.ring is not None:
            try:
                self.drain()
                self._after_drain()
                self._watch_health(st, stall_ns)
                self._publish_subs()
                self._log_events()
                if time.monotonic() > next_status:
                    next_status = time.monotonic() + 5.0
                    notify.status(self.status_line())
            except Exception as exc:  # noqa: BLE001 - the monitor must survive
                if self._limiter.ready("monitor_error"):
                    log.error("monitor_error", reason=f"{type(exc).__name__}: {exc}")
            self._stop.wait(0.005)

    def _watch_health(self, st, stall_ns: int) -> None:
        """The heartbeat (stalled / resumed), the process's exit, the watchdog."""
        life = self._life
        now_ns = time.monotonic_ns()
        alive_ns = st.get(shm.S_ALIVE_NS)
        proc_alive = life.alive()
        # no deadlines (lockstep, the loop's S_DEADLINES_ON): ticks follow the plant,
        # not the wall clock, so a slow tick is no stall; a dead loop still is one
        timed = bool(st.get(shm.S_DEADLINES_ON))
        stalled = (not proc_alive) or (timed and now_ns - alive_ns > stall_ns)
        if stalled and not self.stalled and timed:
            log.error("loop_stalled", ms_since_tick=round((now_ns - alive_ns) / 1e6, 1),
                      process_alive=proc_alive, exitcode=life.exitcode, loop_state=st.state)
        elif not stalled and self.stalled:
            log.info("loop_resumed")
        self.stalled = stalled
        if not proc_alive and life.state == "running":
            life.loop_exited()
        life.feed_watchdog(not stalled)

    # ------------------------------------------------------------------ the drain
    def drain(self) -> int:
        """Take every record the ring holds; returns how many."""
        total = 0
        while True:
            n, lost = self._life.ring.read(self._buf)
            if lost:
                self.lost_telemetry += lost
            if n == 0:
                break
            total += n
            blk = self._buf[:n]
            self._log_faults(blk)
            self._count_reconverge(blk)
            h = np.empty((n, H_LEN))
            h[:, H_TICK] = blk[:, shm.R_TICK]
            h[:, H_T] = blk[:, shm.R_T]
            h[:, H_SENSOR:H_SENSOR + 4] = blk[:, shm.R_SENSOR:shm.R_SENSOR + 4]
            h[:, H_ANGLE] = blk[:, shm.R_ANGLE]
            h[:, H_CORR:H_CORR + 4] = blk[:, shm.R_CORR:shm.R_CORR + 4]
            h[:, H_TACH] = blk[:, shm.R_TACH_STATE]
            h[:, H_FLAGS] = blk[:, shm.R_FLAGS]
            self.hist.add(h)
            for sink in self._sinks:
                sink(blk)
            # published last: a client that saw this record's time in ``status`` finds its row
            # in the recording it stops next (set before the sinks, a loaded supervisor's large
            # block went to a recording already stopped: 1-2 s of record lost at its end)
            self.last = blk[-1].copy()       # one reference swap: readers never see a torn record
            self.have_last = True
            if n < len(self._buf):
                break
        return total

    def record(self) -> np.ndarray | None:
        """The newest record, or None before the first one."""
        return self.last if self.have_last else None

    def _count_reconverge(self, blk: np.ndarray) -> None:
        """Count and log each entry of an axis into state ``reconverging`` (info: the bank
        detected a sudden imbalance change, a mass shed, a tool change) and into state
        ``touchdown`` (warning: inside that event the rotor rides the backup bearing) from the
        records.  An event goes reconverging → touchdown → reconverging: the return is not a
        new event."""
        code, td = B.STATE_RECONVERGING, B.STATE_TOUCHDOWN
        for i, a in enumerate(AXES):
            col = blk[:, shm.R_STATE + i]
            prev = np.concatenate(([self._state_prev[i]], col[:-1]))
            for j in np.flatnonzero((col == code) & (prev != code) & (prev != td)):
                self.reconverge_events[a] += 1
                log.info("axis_reconverge", axis=a, t=round(float(blk[j, shm.R_T]), 4),
                         tick=int(blk[j, shm.R_TICK]), events=self.reconverge_events[a])
            for j in np.flatnonzero((col == td) & (prev != td)):
                self.touchdown_events[a] += 1
                log.warning("axis_touchdown", axis=a, t=round(float(blk[j, shm.R_T]), 4),
                            tick=int(blk[j, shm.R_TICK]), events=self.touchdown_events[a])
            self._state_prev[i] = col[-1]

    def _log_faults(self, blk: np.ndarray) -> None:
        """One log line per axis fault raised (error) or cleared (info), found in the records'
        fault codes; counted per axis for ``status()["safety"]``.  At most 4 lines per axis per
        drain (a flapping fault is still counted)."""
        names = B.FAULT_NAMES
        for i, a in enumerate(AXES):
            col = blk[:, shm.R_FAULT + i]
            prev = np.concatenate(([self._fault_prev[i]], col[:-1]))
            logged = 0
            for j in np.flatnonzero(col != prev):
                old, new = int(prev[j]), int(col[j])
                self.fault_tick[a] = int(blk[j, shm.R_TICK])
                self.fault_code[a] = new
                if new:
                    self.faults_raised[a] += 1
                if old:
                    self.faults_cleared[a] += 1
                if logged < 4:
                    logged += 1
                    kw = {"axis": a, "t": round(float(blk[j, shm.R_T]), 4),
                          "tick": int(blk[j, shm.R_TICK])}
                    if new:
                        log.error("axis_fault", fault=names[new] if new < len(names) else new,
                                  previous=names[old] if 0 < old < len(names) else None, **kw)
                    else:
                        log.info("axis_fault_cleared",
                                 fault=names[old] if old < len(names) else old, **kw)
            self._fault_prev[i] = col[-1]

    # ------------------------------------------------------------------ state and lines
    def daemon_state(self) -> str:
        """``status.state``: the lifecycle state, or while running: failed / stalled / safe."""
        life = self._life
        if life.state != "running":
            return life.state
        if life.failed:
            return "failed"
        if self.stalled:
            return "stalled"
        if life.status_blk.get(shm.S_SAFE):
            return "safe"
        return "running"

    def status_line(self) -> str:
        """The one-line summary systemd shows (``STATUS=``)."""
        try:
            rpm = float(self.last[shm.R_RPM]) if self.have_last else 0.0
            parts = []
            for i, a in enumerate(AXES):
                code = int(self.last[shm.R_STATE + i]) if self.have_last else 0
                parts.append(f"{a} {B.STATE_NAMES[code]}")
            return f"{self.daemon_state()}: {rpm:.0f} rpm; " + ", ".join(parts)
        except Exception:  # noqa: BLE001
            return self._life.state

    def _log_events(self) -> None:
        """One summary line per second at most for each kind of loop event."""
        st = self._life.status_blk
        counters = dict(EVENT_COUNTERS)
        if not st.get(shm.S_DEADLINES_ON):
            del counters["deadline_misses"]       # lockstep: there is no deadline to miss
        cur = {k: st.get(w) for k, w in counters.items()}
        cur["telemetry_lost"] = self.lost_telemetry
        cur["safe"] = st.get(shm.S_SAFE)
        if not self._prev_counts:
            self._prev_counts = dict(cur)
            return
        if not self._limiter.ready("loop_events"):
            return
        delta = {k: cur[k] - self._prev_counts.get(k, 0) for k in cur if k != "safe"}
        if any(delta.values()) or cur["safe"] != self._prev_counts.get("safe"):
            fields = {k: v for k, v in delta.items() if v}
            if cur["safe"] != self._prev_counts.get("safe"):
                fields["safe_state"] = bool(cur["safe"])
            # a late loop is bridged by the board (commands_late, backlogs, deadline misses:
            # information); what was lost or not bridged is a warning
            level = log.warning if (delta.get("sample_loss") or delta.get("seq_gaps")
                                    or delta.get("periods_unbridged") or delta.get("link_holds")
                                    or cur["safe"]) else log.info
            level("loop_events", window_s=1.0, totals={k: cur[k] for k in counters}, **fields)
        self._prev_counts = cur

    # ------------------------------------------------------------------ subscriptions
    def subscribe(self, rate_hz) -> Subscription:
        """A stream at ``rate_hz`` (capped at ``telemetry.subscribe_max_hz``)."""
        try:
            rate = float(rate_hz)
        except (TypeError, ValueError):
            raise ControlError(f"rate_hz {rate_hz!r}: expected a number > 0") from None
        cap = self._settings.cfg.telemetry.subscribe_max_hz
        if not (math.isfinite(rate) and rate > 0):
            raise ControlError(f"rate_hz {rate_hz!r}: expected a finite number > 0")
        rate = min(rate, cap)
        sub = Subscription(self, rate)
        with self._subs_lock:
            self._subs.append(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def end_subscriptions(self) -> None:
        """At shutdown: every stream ends (its next ``get`` says so)."""
        for sub in list(self._subs):
            sub.closed = True

    def _publish_subs(self) -> None:
        if not self._subs or not self.have_last:
            return
        now = time.monotonic()
        msg = None
        with self._subs_lock:
            subs = list(self._subs)
        for sub in subs:
            if now >= sub.next_t:
                sub.next_t = max(sub.next_t + sub.period, now)
                if msg is None:
                    msg = self._telemetry_msg()
                sub.put(msg)

    def _telemetry_msg(self) -> dict:
        rec = self.last
        s = self._settings
        axes = {}
        for i, a in enumerate(AXES):
            axes[a] = {"state": code_name(B.STATE_NAMES, int(rec[shm.R_STATE + i])),
                       "mode": code_name(B.MODE_NAMES, int(rec[shm.R_MODE + i])),
                       "headroom": finite_round(rec[shm.R_HEADROOM + i]),
                       "runout_um": round(volts_to_um(s.cfg.sensor, rec[shm.R_RUNOUT + i]), 3),
                       "sensor_v": float(rec[shm.R_SENSOR + i]),
                       "correction_v": float(rec[shm.R_CORR + i]),
                       "weight_norm": float(rec[shm.R_WNORM + i]),
                       "mu": s.axes[a].mu, "enabled": s.enabled[a]}
        return {"tick": int(rec[shm.R_TICK]), "seq": int(rec[shm.R_BSEQ]), "t": float(rec[shm.R_T]),
                "rpm": float(rec[shm.R_RPM]), "axes": axes, "state": self.daemon_state()}


class AutoReset:
    """Bounded automatic recovery (``safety.auto_reset``, docs/safety.md).

    Owns, per axis: the ticks of the automatic resets (sliding window), their total, the tick
    of the last one, whether the budget ran out for the latch now held, and the last reset
    (fault, time).  Reads the fault each axis holds from the :class:`Monitor`; resets through
    ``Settings.reset`` — the path of ``ambctl reset AXIS``."""

    def __init__(self, settings, monitor: Monitor, life, ident):
        self._settings = settings
        self._monitor = monitor
        self._life = life
        self._ident = ident            # an identification running holds every reset back
        self._limiter = RateLimiter(1.0)
        self._ticks: dict[str, list[int]] = {a: [] for a in AXES}
        self._total = {a: 0 for a in AXES}
        self._reset_tick = {a: -1 for a in AXES}
        self._exhausted: dict[str, int | None] = {a: None for a in AXES}   # its latch tick
        self._last: dict[str, dict | None] = {a: None for a in AXES}

    def status(self) -> dict:
        """``status.safety.auto_reset``: the policy and, per axis, ``auto_resets`` (since start),
        ``in_window`` (within the sliding window), ``exhausted`` (the latch now held stays:
        the budget is spent), ``pending`` (the fault waiting for its automatic reset) and
        ``last`` (fault, loop time of the last automatic reset)."""
        cfg, m = self._settings.cfg, self._monitor
        ar = cfg.safety.auto_reset
        now = int(m.last[shm.R_TICK]) if m.have_last else 0
        win = int(round(ar.window_s * cfg.fs))
        names = B.FAULT_NAMES
        axes = {}
        for a in AXES:
            code = m.fault_code[a]
            name = names[code] if 0 < code < len(names) else None
            exhausted = code != 0 and self._exhausted[a] == m.fault_tick[a]
            pending = (name if name in ar.faults and self._settings.enabled[a] and not exhausted
                       and m.fault_tick[a] > self._reset_tick[a] and ar.max_resets > 0
                       else None)
            axes[a] = {"auto_resets": self._total[a],
                       "in_window": sum(1 for t in self._ticks[a] if t > now - win),
                       "exhausted": exhausted, "pending": pending,
                       "last": self._last[a]}
        return {"faults": list(ar.faults), "after_s": ar.after_s, "max_resets": ar.max_resets,
                "window_s": ar.window_s, "axes": axes}

    def poll(self) -> None:
        """Called by the monitor after each drain (never the hard loop).  An axis whose records
        show a latched fault listed in ``safety.auto_reset.faults`` is reset once ``after_s``
        of loop time has passed since the fault latched (the correction has faded out), unless
        the operator disabled it, the daemon is in a safe state (``samples_lost``/
        ``link_degraded``: wait until it ends), stalled or stopping, or an identification runs.
        At most ``max_resets`` per axis in a sliding ``window_s``; past that the fault stays
        latched and one error line ``auto_reset_exhausted`` says so."""
        m, s = self._monitor, self._settings
        if not m.have_last or self._life.state != "running":
            return
        ar = s.cfg.safety.auto_reset
        now = int(m.last[shm.R_TICK])
        names = B.FAULT_NAMES
        for a in AXES:
            code = m.fault_code[a]
            if code == 0:
                continue
            name = names[code] if code < len(names) else None
            if (name not in ar.faults or ar.max_resets <= 0
                    or self._exhausted[a] == m.fault_tick[a]
                    or m.fault_tick[a] <= self._reset_tick[a]):
                continue        # not ours, off, given up, or records from before our reset
            if now - m.fault_tick[a] < ar.after_s * s.cfg.fs:
                continue        # the correction is still fading out
            if m.daemon_state() != "running" or self._ident.running:
                continue        # safe state / stalled: wait until it ends
            self._reset(a, name, now)

    def _reset(self, a: str, name: str, now: int) -> None:
        m, s = self._monitor, self._settings
        ar, fs = s.cfg.safety.auto_reset, s.cfg.fs
        win = int(round(ar.window_s * fs))
        with s.lock:
            if not s.enabled[a] or self._ident.running:
                return          # the operator disabled it meanwhile: theirs now
            ticks = [t for t in self._ticks[a] if t > now - win]
            self._ticks[a] = ticks
            if len(ticks) >= ar.max_resets:
                self._exhausted[a] = m.fault_tick[a]     # this latch stays
                log.error("auto_reset_exhausted", axis=a, fault=name, count=len(ticks),
                          max_resets=ar.max_resets, window_s=ar.window_s,
                          action="fault stays latched until `ambctl reset " + a + "`")
                return
            n = len(ticks) + 1
            try:
                s.reset([a], {"uid": os.getuid(), "gid": os.getgid(), "pid": os.getpid(),
                              "via": "auto_reset"})
            except ControlError as exc:
                if self._limiter.ready("auto_reset_failed_" + a):
                    log.warning("auto_reset_failed", axis=a, fault=name, reason=str(exc))
                return
            self._reset_tick[a] = now
            self._ticks[a].append(now)
            self._total[a] += 1
            t = round(float(m.last[shm.R_T]), 4)
            self._last[a] = {"fault": name, "t": t, "tick": now}
        log.warning("axis_auto_reset", axis=a, fault=name, attempt=n, of=ar.max_resets,
                    window_s=ar.window_s, waited_s=round((now - m.fault_tick[a]) / fs, 4), t=t)
