"""The references attenuation is measured against.

Owns two references per axis, both taken from the drained records (never the hard loop):

* the **open-loop baseline** of ``status.axes.*.attenuation_db``: the settled 1× runout with
  no correction, measured (``"measured"``) or — for an axis enabled before one could be
  measured — estimated from the secondary-path model the bank runs with (``"model"``); NaN
  until either exists.  :meth:`Baseline.on_records` keeps it up to date.
* the **uncontrolled window** of the ``--summary-json`` summary: the records of the 0.2 s
  (``RUNOUT_WINDOW_S``) just before each axis was enabled, and :func:`runout_um`, the figure
  both ends of the summary are computed with.

May import: daemon.shm, daemon.config (``AXES``), daemon.logsetup, daemon.monitor (the
history's columns, the unit helpers), drivers.sample (``N_AXES``), lms_core (tach states, the
demodulator's time constant, the sensor model, ``sync_amplitude``, ``SecondaryPath``).  Reads the parameters (``Settings``),
the history (``Monitor.hist``) and the path file the bank runs with (``Identification``).
"""

from __future__ import annotations

import math
import threading

import numpy as np
import structlog

from daemon import shm
from daemon.config import AXES
from daemon.logsetup import RateLimiter
from daemon.monitor import H_ANGLE, H_CORR, H_SENSOR, History, volts_to_um
from drivers.sample import N_AXES
from lms_core import bank as B
from lms_core.measure import sensor_volts_to_metres, sync_amplitude
from lms_core.path import SecondaryPath
from lms_core.tach import TACH_LOCKED

log = structlog.get_logger("ambd")

RUNOUT_WINDOW_S = 0.2


def _runs(ok: np.ndarray, carry: int) -> tuple[np.ndarray, int]:
    """Length of the run of True ending at each row of ``ok`` (a run ``carry`` rows long was
    going on before the first row); returns (runs, the run at the last row)."""
    n = len(ok)
    if n == 0:
        return np.zeros(0, dtype=np.int64), carry
    idx = np.arange(1, n + 1)
    last_false = np.maximum.accumulate(np.where(ok, 0, idx))
    run = idx - last_false
    run = np.where(last_false == 0, run + carry, run)
    return run, int(run[-1])


def runout_um(sensor, window: np.ndarray | None) -> list[float | None]:
    """Zero-to-peak 1× runout per axis over recorded rows (tick, t, sensor ×4, angle), as
    ``amb-hil simulate`` measures it: sensor volts → metres (exact inverse of eq. 7), then
    projection on the rotor angle."""
    if window is None or len(window) < 8:
        return [None] * N_AXES
    out = []
    for i in range(N_AXES):
        x = sensor_volts_to_metres(window[:, 2 + i], sensor.lin_v_per_m, sensor.cubic_v_per_m3)
        try:
            amp, _ = sync_amplitude(x, window[:, 6], 1)
        except (ValueError, np.linalg.LinAlgError):
            out.append(None)
            continue
        out.append(float(amp) * 1e6)
    return out


class Baseline:
    """Both references (see the module)."""

    def __init__(self, settings, hist: History, ident):
        self._settings = settings
        self._hist = hist
        self._ident = ident              # .path_file: the table the bank runs with
        self._limiter = RateLimiter(1.0)
        # attenuation_db's reference: the settled 1× runout with no correction
        self._v = {a: math.nan for a in AXES}
        self._src: dict[str, str | None] = {a: None for a in AXES}
        self._lock_run = 0
        self._open_run = 0
        self._path_model: tuple[str | None, SecondaryPath] | None = None
        # the summary's uncontrolled windows, and the enable ticks whose window is awaited
        self._win_lock = threading.Lock()
        self._before: dict[str, np.ndarray] = {}
        self._before_at: dict[str, int] = {}

    # ------------------------------------------------------------------ readers
    def attenuation(self, a: str, rec: np.ndarray | None, i: int):
        """``(attenuation_db, attenuation_ref)`` of axis ``a`` (index ``i``) for ``status``."""
        base = self._v[a]
        att = None
        if self._settings.enabled[a] and rec is not None and base == base and base > 0:
            now_v = float(rec[shm.R_RUNOUT + i])
            if now_v > 0:
                att = round(20 * math.log10(base / now_v), 2)
        ref = None
        if base == base and base > 0:
            ref = {"runout_um": round(volts_to_um(self._settings.cfg.sensor, base), 3),
                   "source": self._src[a]}
        return att, ref

    def before(self, a: str) -> np.ndarray | None:
        """The uncontrolled window of axis ``a`` (None: not enabled yet, or still awaited)."""
        return self._before.get(a)

    # ------------------------------------------------------------------ writers
    def forget(self, axes) -> None:
        """The error signal of ``axes`` changes: their reference was in the other signal."""
        for a in axes:
            self._v[a] = math.nan
            self._src[a] = None

    def enabling(self, axes, tick: int) -> None:
        """``axes`` (those not enabled yet) are being enabled at the loop's ``tick``: their
        uncontrolled window is the records just before it -- taken when the drain has them (on
        a loaded host it can be behind the loop by more than the window: the records already
        in hand were then too few, and the summary had no attenuation at all)."""
        with self._win_lock:
            for a in axes:
                self._before.pop(a, None)
                self._before_at[a] = tick
        self._take_before()

    def on_records(self, blk: np.ndarray) -> None:
        """A drained block (a monitor sink): the awaited windows, then the baseline."""
        if self._before_at:
            self._take_before()
        self._track_open_loop(blk)

    def _take_before(self) -> None:
        """The uncontrolled window of each axis just enabled, once the drain holds the records
        up to its enable tick."""
        n = int(RUNOUT_WINDOW_S * self._settings.cfg.fs)
        with self._win_lock:
            for a, tick in list(self._before_at.items()):
                w = self._hist.before(tick, n)
                if w is not None:
                    self._before[a] = w
                    del self._before_at[a]

    def _track_open_loop(self, blk: np.ndarray) -> None:
        """The reference of ``status.axes.*.attenuation_db``: the axis's 1× runout with the
        balancer off, once the bank's runout demodulator has settled on it — the record's
        ``R_RUNOUT`` after 5 time constants of the demodulator (``lms_core.bank.TAU_DEMOD_S``,
        0.5 s) with the tach locked, the loop out of its safe state and all four corrections
        exactly 0 (disabled, or faded out by faults; one axis off alone is not enough: the other
        bearing's correction moves this sensor too).  The latest such value is the reference.

        An axis enabled before one was measured (enabled in the config, or switched on before
        the tach had locked for 0.5 s: the demodulator still read ~0) gets an estimate instead,
        once the tach has been locked 0.5 s: the uncorrected runout d = s − Ĝ·u from the last
        0.5 s of sensor and correction 1× phasors and the secondary-path model the bank runs
        with (displacement error only); a later measurement replaces it."""
        s = self._settings
        need = int(math.ceil(5.0 * B.TAU_DEMOD_S * s.cfg.fs))
        ok = (blk[:, shm.R_TACH_STATE] == TACH_LOCKED) & \
            ((blk[:, shm.R_FLAGS].astype(np.int64) & shm.F_SAFE) == 0)
        _, self._lock_run = _runs(ok, self._lock_run)
        off = ok & np.all(blk[:, shm.R_CORR:shm.R_CORR + N_AXES] == 0.0, axis=1)
        run, self._open_run = _runs(off, self._open_run)
        settled = np.flatnonzero(run >= need)
        pending = []
        for i, a in enumerate(AXES):
            if settled.size:
                v = float(blk[settled[-1], shm.R_RUNOUT + i])
                if v > 0.0:
                    self._v[a] = v
                    self._src[a] = "measured"
            if s.enabled[a] and self._src[a] is None and s.axes[a].error == "displacement":
                pending.append(i)
        if pending and self._lock_run >= need:
            est = self._model_open_runout_v(need, float(blk[-1, shm.R_RPM]))
            if est is not None:
                for i in pending:
                    if est[i] > 0.0:
                        self._v[AXES[i]] = float(est[i])
                        self._src[AXES[i]] = "model"

    def _model_open_runout_v(self, n: int, rpm: float):
        """Zero-to-peak 1× sensor runout (V) per axis that the last ``n`` recorded ticks would
        have shown with no correction: d = s − Ĝ(f)·u on the 1× phasors (``sync_amplitude`` on
        the rotor angle), Ĝ the bank's secondary-path table (4×4, displacement) at the running
        speed ``rpm`` (the newest record's).  None when it cannot be formed."""
        w = self._hist.last(n)
        if len(w) < n or not (rpm > 0.0):
            return None
        path_file = self._ident.path_file
        try:
            if self._path_model is None or self._path_model[0] != path_file:
                sp = SecondaryPath.load(path_file) if path_file else SecondaryPath.default()
                self._path_model = (path_file, sp)
            g = self._path_model[1].at(rpm / 60.0, 0)
            s = np.empty(N_AXES, dtype=np.complex128)
            u = np.empty(N_AXES, dtype=np.complex128)
            for i in range(N_AXES):
                amp, ph = sync_amplitude(w[:, H_SENSOR + i], w[:, H_ANGLE], 1)
                s[i] = amp * np.exp(1j * ph)
                if np.any(w[:, H_CORR + i] != 0.0):
                    amp, ph = sync_amplitude(w[:, H_CORR + i], w[:, H_ANGLE], 1)
                    u[i] = amp * np.exp(1j * ph)
                else:
                    u[i] = 0.0
        except Exception as exc:  # noqa: BLE001 - a figure in status must not stop the monitor
            if self._limiter.ready("baseline_model"):
                log.warning("attenuation_baseline_unavailable", reason=f"{type(exc).__name__}: {exc}")
            return None
        return np.abs(s - g @ u)
