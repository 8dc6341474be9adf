"""The four-axis balancing bank: tach processing, reference, LMS per axis, guard, output stage.

One object per daemon; one jitted call per tick::

    from lms_core.bank import Bank, SET_ENABLE, SET_MU, ALGO_SYNC
    bank = Bank(fs=2000.0, taps=20)           # allocates every state array once (not RT)
    s = bank.settings.copy(); s[0, SET_ENABLE] = 1; s[0, SET_MU] = 0.01
    bank.apply(s)                             # RT-safe: copies the block in place
    bank.tick(sample, out)                    # RT-safe: reads drivers.sample layout, writes out[4] V
    bank.status[0, ST_STATE]                  # STATE_* code; bank.tach_status[TS_RPM]

Axis order ``("1x", "1y", "2x", "2y")`` (``drivers.sample.AXES``).  Every code and column is a
module constant documented below (and in ``docs/lms.md``).

Settings (``bank.settings``, float64[4, N_SETTINGS], one row per axis)
---------------------------------------------------------------------
=====================  =====================================================================
column                 meaning (default)
=====================  =====================================================================
SET_ENABLE             0/1; a 0→1 transition clears latched faults and takes the baseline (0)
SET_ALGORITHM          ALGO_PAPER (eq. 11–12), ALGO_FXLMS, ALGO_SYNC (ALGO_SYNC)
SET_MU                 step size μ (0.01); must be finite and >= 0
SET_LEAK               leakage per sample, w ← (1−leak)·w − …, in [0, 1) (0)
SET_NORMALISE          0/1: NLMS μ/(eps+‖x‖²) for FIR modes; 1/Ĝ instead of conj(Ĝ) for sync (1)
SET_CLAMP_V            output clamp, V > 0 (always on) (1.5)
SET_SLEW_V_PER_S       output slew limit, V/s > 0 (always on) (50000)
SET_REFERENCE          REF_PULSE, REF_PULSE_ZERO_MEAN, REF_SINE, REF_SYNC (REF_SINE); FIR modes
SET_HARMONICS          bit mask of harmonics, bit k-1 = k× (1 = 1× only); 1..255
SET_ERROR              ERR_DISPLACEMENT (sensor V), ERR_FORCE (sync part of control V) or
                       ERR_AUTO (sync only: per bearing, displacement while the 1× correction
                       fits the clamp, force above; see bank_auto._auto_modes) (0)
SET_FADE_S             bumpless fade time on enable/disable/fault, s >= 0 (0.05)
SET_GROWTH_LIMIT       guard: fault when the error rms exceeds this × its value at enable (3)
SET_WEIGHT_LIMIT       guard: fault when the weight norm exceeds this (1e4)
SET_SAT_FAULT_S        fault after this long saturated; 0 = never (stay SATURATED) (0)
SET_NLMS_EPS           NLMS regulariser (1e-6)
SET_PATH_MODEL         PATH_GAIN (complex gain table at the running speed) or PATH_FIR (0)
SET_ERROR_SCALE        error scaling factor applied before the update (1)
SET_MIMO               0/1: sync only; use the bearing-to-bearing cross gains of the same
                       plane (1x↔2x, 1y↔2y) when both axes run sync (0)
SET_MU_PER_REV         fxlms/sync: μ is capped at this × f_rot/fs, i.e. at most this step per
                       revolution (time constant ≥ 1/this revolutions); 0 = no cap (0)
SET_DISP_LIMIT_V       guard: fault when the sensor leaves its value at enable by more than this
                       for 3 ticks, V (0.8 V ≈ 145 µm by eq. 7; touchdown at 200 µm) (0.8)
SET_CONVERGE_S         sync: the time to 20 dB the operator asks for, s; μ and the plane form
                       (per-axis or mimo) are then scheduled over speed from the path table and
                       SET_MU / SET_MIMO are ignored (docs/lms.md, "Convergence schedule");
                       0 = raw μ as set (0)
SET_ORBIT_LIMIT_V      error = auto: the 1× sensor runout force mode may reach, V (0.4123 V =
                       80 µm by eq. 7, 0.4 of the 200 µm touchdown clearance); past it the
                       bearing goes to MODE_LIMIT, state STATE_ORBIT_LIMIT
=====================  =====================================================================

Status (``bank.status``, float64[4, N_STATUS])
----------------------------------------------
ST_STATE (STATE_*), ST_FAULT (FAULT_*), ST_WEIGHT_NORM, ST_RUNOUT_V (synchronous 1× amplitude of
the error signal in use, V zero-to-peak, running demodulator τ = 0.1 s), ST_CORRECTION_V (output
this tick), ST_DISP_RUNOUT_V, ST_FORCE_RUNOUT_V (1× amplitude of sensor and of control voltage),
ST_BASELINE_RUNOUT_V (ST_RUNOUT_V when the axis was enabled), ST_ERROR_RMS_V (fast, DC removed),
ST_FADE (fade gain 0..1), ST_SAT_S (time continuously saturated), ST_ON_S (time since enable),
ST_PATH_RE / ST_PATH_IM (model gain in use at 1×), ST_ADAPTING (1 while weights are updated),
ST_MU (the step size in use: SET_MU, or the schedule's when SET_CONVERGE_S > 0), ST_MODE (the
error in use, MODE_*), ST_HEADROOM (sync: 1 − the 1× correction displacement mode needs over
the clamp), ST_ORBIT_MARGIN (1 − the 1× sensor runout over SET_ORBIT_LIMIT_V).

State codes: STATE_IDLE (disabled), STATE_CONVERGING, STATE_LOCKED (runout steady), STATE_SATURATED
(output held at the clamp), STATE_FAULTED (see ST_FAULT), STATE_RECONVERGING (5: for SHED_EVENT_S
after a sudden imbalance change, bank_shed._shed_tick), STATE_ORBIT_LIMIT (6, error = auto: the orbit
reached SET_ORBIT_LIMIT_V with the actuator at its limit; RECONVERGING shows over it while an
event lasts), STATE_TOUCHDOWN (7: in an event the sensor went past SET_DISP_LIMIT_V, the rotor
rides the backup bearing; bank_shed).  ``STATE_NAMES`` gives the strings.

Fault codes (ST_FAULT): FAULT_NONE; latched until ``reset`` or a re-enable —
FAULT_NONFINITE_INPUT (NaN/inf error signal), FAULT_NONFINITE_STATE (weights or output),
FAULT_ERROR_GROWTH, FAULT_WEIGHT_LIMIT, FAULT_SATURATION_TIMEOUT, FAULT_DISPLACEMENT_LIMIT,
FAULT_SENSOR_STUCK (the same sensor reading, bit for bit, for STUCK_S = 50 ms while the tach
runs); cleared by themselves when the
cause goes — FAULT_TACH_LOST, FAULT_TACH_IMPLAUSIBLE, FAULT_BAD_SETTINGS.  On any fault the
weights freeze and the output fades to zero over SET_FADE_S; nothing non-finite reaches ``out``.

Tach: ``bank.tach_status`` (float64[N_TACH_STATUS], columns TS_* from :mod:`lms_core.tach`).

This module is the bank's public face: the :class:`Bank` class, ``validate_settings``, and
every column, code and tuning constant above (defined in :mod:`lms_core.bank_layout` and
:mod:`lms_core.bank_tuning`, re-exported here: ``from lms_core.bank import SET_MU`` is the way
to name them).  The jitted tick lives in :mod:`lms_core.bank_kernels` (entry points),
:mod:`lms_core.bank_axis` (the two passes of one axis), :mod:`lms_core.bank_sync`,
:mod:`lms_core.bank_auto`, :mod:`lms_core.bank_shed` and :mod:`lms_core.bank_ahead`.
May import: numpy, :mod:`drivers.sample`, those modules, :mod:`lms_core.path`,
:mod:`lms_core.tach`.  Not RT except the methods that say so.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from drivers.sample import CONTROL, N_AXES, SAMPLE_LEN, SENSOR, TACH, new_sample
from lms_core.bank_kernels import _bank_apply, _bank_reset, _bank_step, _bank_tick, _settings_ok
from lms_core.bank_layout import *  # noqa: F401,F403 - the public columns and codes (bank_layout.__all__)
from lms_core.bank_layout import (_M_AXLEN, _M_HDR, _M_N, _M_OAX, _M_OG, _M_OIO, _M_OPATH, _M_OSET,
                                  _M_PLEN, _SH_COUNT, _TD_COUNT, AHEAD, ALGO_FXLMS, ALGO_PAPER, ALGO_SYNC,
                                  DEFAULT_SETTINGS, ERR_AUTO, ERR_DISPLACEMENT, ERR_FORCE,
                                  FAULT_NAMES, G_AHEAD, G_FADE_CAP, G_FADE_CAP_STEP, G_HOLD,
                                  G_HORIZON, G_LEAD, G_LEN, G_LOOKAHEAD, G_PATHVER, G_ROT, G_TAPS, MAX_HORIZON,
                                  MAX_PATH_FREQS, N_SETTINGS, N_STATUS, PATH_FIR, PATH_GAIN,
                                  REF_PULSE, REF_PULSE_ZERO_MEAN, REF_SINE, SET_ALGORITHM,
                                  SET_ENABLE, SET_ERROR, SET_HARMONICS, SET_MIMO, SET_MU,
                                  SET_NORMALISE, SET_PATH_MODEL, SET_REFERENCE, SETTING_NAMES,
                                  ST_FAULT, ST_STATE, STATE_NAMES, ax_len)
from lms_core.bank_sync import schedule_mu  # noqa: F401 - public (the sweep's design maps)
from lms_core.bank_tuning import *  # noqa: F401,F403 - the tuning constants (bank_tuning.__all__)
from lms_core.path import MAX_FIR, SecondaryPath, flat_len
from lms_core.tach import N_TACH_STATUS, TACH_LEN, TACH_STATE_NAMES, TS_STATE, new_tach_state, tach_reset


class Bank:
    """Four adaptive balancing channels (1x, 1y, 2x, 2y) stepped together.

    Construction allocates everything (not RT).  ``tick``, ``apply`` and ``reset`` are RT-safe.

    Parameters: ``fs`` sample rate (Hz), ``taps`` FIR length for the paper/fxlms algorithms,
    ``n_axes`` (4), ``path`` a :class:`~lms_core.path.SecondaryPath`, a JSON file name, or None
    for the shipped default; ``rpm_min``/``rpm_max`` plausible speed range; ``settings`` an
    initial block (default :data:`DEFAULT_SETTINGS` on every axis).
    """

    def __init__(self, fs: float = 2000.0, taps: int = 20, n_axes: int = N_AXES, path=None,
                 rpm_min: float = 300.0, rpm_max: float = 60000.0, settings=None, **tach_config):
        if not (isinstance(fs, (int, float)) and math.isfinite(fs) and fs > 0):
            raise ValueError(f"Bank: fs must be a finite number > 0 (Hz), got {fs!r}")
        if not (isinstance(taps, (int, np.integer)) and 1 <= taps <= 4096):
            raise ValueError(f"Bank: taps must be an integer in 1..4096, got {taps!r}")
        if not (isinstance(n_axes, (int, np.integer)) and 1 <= n_axes <= N_AXES):
            raise ValueError(f"Bank: n_axes must be an integer in 1..{N_AXES}, got {n_axes!r}")
        self.fs = float(fs)
        self.taps = int(taps)
        self.n_axes = int(n_axes)
        if path is None:
            path = SecondaryPath.default()
        elif not isinstance(path, SecondaryPath):
            path = SecondaryPath.load(path)
        axl = ax_len(self.taps)
        n = self.n_axes
        o_set = _M_HDR
        o_ax = o_set + n * N_SETTINGS
        o_g = o_ax + n * axl
        o_path = o_g + G_LEN
        plen = flat_len(MAX_PATH_FREQS, MAX_FIR)
        o_io = o_path + plen
        #: the one flat float64 block the jitted tick works on (views below alias it)
        self._mem = np.zeros(o_io + SAMPLE_LEN + N_AXES, dtype=np.float64)
        m = self._mem
        m[_M_OIO] = o_io
        m[_M_N] = n
        m[_M_AXLEN] = axl
        m[_M_OSET] = o_set
        m[_M_OAX] = o_ax
        m[_M_OG] = o_g
        m[_M_OPATH] = o_path
        #: float64[n_axes, N_SETTINGS] (write through :meth:`apply`)
        self.settings = m[o_set:o_ax].reshape(n, N_SETTINGS)
        self._ax = m[o_ax:o_g].reshape(n, axl)
        self._g = m[o_g:o_path]
        self._path_region = m[o_path:o_io]
        #: float64[SAMPLE_LEN] view: the sample buffer :meth:`step` reads (a driver can read
        #: straight into it) and float64[4] view: the output :meth:`step` writes
        self.sample = m[o_io:o_io + SAMPLE_LEN]
        self.sample[:] = new_sample()
        self.out = m[o_io + SAMPLE_LEN:o_io + SAMPLE_LEN + N_AXES]
        self._g[:TACH_LEN] = new_tach_state(fs, rpm_min=rpm_min, rpm_max=rpm_max, **tach_config)
        self._g[G_TAPS] = self.taps
        self.load_path(path)
        self.apply(np.tile(DEFAULT_SETTINGS, (n, 1)))
        if settings is not None:
            self.apply(np.asarray(settings, dtype=np.float64))
        #: float64[n_axes, N_STATUS] view (read-only by convention)
        self.status = self._ax[:, :N_STATUS]
        #: float64[N_TACH_STATUS] view (read-only by convention)
        self.tach_status = self._g[:N_TACH_STATUS]
        #: float64[AHEAD, 4] view: row j = the output predicted for the period after this
        #: tick's by lead+j periods (what ``tick`` would write then with the weights and speed
        #: of now); NaN for axes the bank does not have.  Refreshed by every ``tick``; the
        #: daemon sends it with the command (``Driver.write(out, ahead)``).  Read-only by
        #: convention.
        self.ahead = self._g[G_AHEAD:G_AHEAD + AHEAD * N_AXES].reshape(AHEAD, N_AXES)
        #: float64[1] view: the lead of the rows now in :attr:`ahead` (row j is for the period
        #: that starts at sample n + lead + j): 1 with the default horizon; with
        #: :meth:`set_horizon` (H > AHEAD) 1 on even ticks and H − 3 on odd ones.  Sent with the
        #: command (protocol v3 ``lead``).  Read-only by convention.
        self.lead = self._g[G_LEAD:G_LEAD + 1]
        self._g[G_HORIZON] = AHEAD
        self._g[G_FADE_CAP] = 1.0
        #: float64[1] view: cos(ω·dt), the 1× tone's rotation over one period, while the tach is
        #: locked (NaN otherwise or with the look-ahead off).  Sent with the command (``rot``)
        #: so the board can continue the correction past the look-ahead and fade it out along
        #: that continuation on a watchdog trip (docs/protocol.md).  Read-only by convention.
        self.rot = self._g[G_ROT:G_ROT + 1]
        self.set_lookahead(True)
        # bound fast paths: one C-level partial call into the jitted tick (3 arguments), and
        # the in-block form the hard loop uses (1 argument: ~0.3 µs less dispatch per tick)
        self.tick = functools.partial(_bank_tick, self._mem)
        self.step = functools.partial(_bank_step, self._mem)

    def tick(self, sample, out):  # noqa: F811 - replaced per instance by a partial (same contract)
        """RT-safe: process one sample (``drivers.sample`` layout) and write ``out[:n_axes]`` volts."""
        _bank_tick(self._mem, sample, out)

    def step(self):  # noqa: F811 - replaced per instance by a partial (same contract)
        """RT-safe: ``tick(self.sample, self.out)`` — the same tick on the bank's own sample
        buffer and output, with one array argument less to dispatch twice (the hard loop's form:
        the driver reads into ``bank.sample``)."""
        _bank_step(self._mem)

    def apply(self, new_settings) -> None:
        """RT-safe (no allocation for a float64 array of the right shape): copy a settings block in.

        Each row is validated here (once, jitted); a row with an invalid value faults that axis
        with FAULT_BAD_SETTINGS (output faded to zero) until a valid block is applied.  Write
        settings only through ``apply`` (``bank.settings`` is for reading).  Use
        :func:`validate_settings` off the loop for a descriptive error.
        """
        a = new_settings
        if not (isinstance(a, np.ndarray) and a.shape == self.settings.shape):
            raise ValueError(f"Bank.apply: expected an array of shape {self.settings.shape}, "
                             f"got {getattr(a, 'shape', type(a).__name__)}")
        if a.dtype != np.float64:
            raise ValueError(f"Bank.apply: expected float64, got {a.dtype}")
        _bank_apply(self._mem, a)

    def reset(self, axis: int | None = None) -> None:
        """RT-safe: zero weights and histories and clear latched faults of one axis (or all)."""
        if axis is not None and not (0 <= int(axis) < self.n_axes):
            raise ValueError(f"Bank.reset: axis must be in 0..{self.n_axes - 1} or None, got {axis!r}")
        _bank_reset(self._mem, -1 if axis is None else int(axis))

    def set_lookahead(self, on: bool) -> None:
        """Not RT (call before the loop starts): compute :attr:`ahead` every tick (``on``, the
        default) or not (every row NaN = "no prediction": a board then holds the last command
        over a late period, as protocol v1 did).  Costs a few tenths of a µs per tick (four
        rows × four axes; ``make bench`` reports the tick with and without it); the in-process
        ``sim`` driver never has a late command, so the daemon switches it off there."""
        self._g[G_LOOKAHEAD] = 1.0 if on else 0.0
        self.ahead[:] = math.nan
        self.rot[0] = math.nan
        self.lead[0] = 1.0
        if on:
            self.ahead[:, :self.n_axes] = 0.0

    @property
    def lookahead(self) -> bool:
        return bool(self._g[G_LOOKAHEAD] != 0.0)

    def set_horizon(self, periods: int) -> None:
        """Not RT (call before the loop starts): predict over ``periods`` = H periods, AHEAD (4,
        the default) .. MAX_HORIZON (255).  H = 4: every tick's rows are for the periods
        n+1 .. n+4 (lead 1, as before the horizon existed).  H > 4: the lead alternates with
        the bank's tick count, 1 on even ticks and H − 3 on odd ticks (rows n+H−3 .. n+H), and
        :attr:`lead` says which.  A board that keeps the newest prediction per sample index
        then holds one for every period up to H − 1 (last command from an even tick) or H + 1
        (odd) past the last command it got: n+1 .. n+4 from the near rows, the rest from the far
        rows of the odd ticks before (made up to H ticks earlier).  Costs a cos and a sin per odd
        tick and the far rows' sums (``make bench``).  Resets the rows as :meth:`set_lookahead`
        does."""
        if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) \
                or not (AHEAD <= periods <= MAX_HORIZON):
            raise ValueError(f"Bank.set_horizon: periods must be an integer in {AHEAD}..{MAX_HORIZON} "
                             f"(sample periods the predictions cover), got {periods!r}")
        self._g[G_HORIZON] = int(periods)
        self.set_lookahead(self.lookahead)

    @property
    def horizon(self) -> int:
        """The periods the predictions cover (:meth:`set_horizon`; AHEAD = 4 by default)."""
        return int(self._g[G_HORIZON])

    def set_hold(self, on: bool) -> None:
        """RT-safe: hold every axis (``on``): adaptation frozen, the correction fading to zero
        over ``fade_s`` as on a fault, but no fault code; clearing it fades back in with the
        weights kept.  The daemon holds while the link is degraded."""
        self._g[G_HOLD] = 1.0 if on else 0.0

    def cap_fade(self, gain: float, seconds: float) -> None:
        """RT-safe: cap every axis's fade gain at ``gain`` (0..1; a lower cap than the one in
        force replaces it, a higher one does not), the cap rising back to 1 over ``seconds``.
        An axis fading in rises at the slower of its own ``fade_s`` and the cap, and adapts
        only at full gain.  The predictions (:attr:`ahead`) follow the cap as it will be in
        their periods: a board that plays a far row while the cap rises gets the gain the
        bank will have then, not the faster rise of ``fade_s``.  The daemon caps after a
        board watchdog trip, at the board's fade position (``daemon.hardloop``)."""
        g = self._g
        gain = min(max(float(gain), 0.0), 1.0)
        if gain < g[G_FADE_CAP]:
            g[G_FADE_CAP] = gain
        g[G_FADE_CAP_STEP] = 1.0 / max(1.0, float(seconds) * self.fs)

    @property
    def fade_cap(self) -> float:
        """The fade cap in force this tick (1: none; :meth:`cap_fade`)."""
        return float(self._g[G_FADE_CAP])

    @property
    def holding(self) -> bool:
        return bool(self._g[G_HOLD] != 0.0)

    def reset_tach(self) -> None:
        """RT-safe: forget the tach tracker's speed and phase."""
        tach_reset(self._g, 0)

    def load_path(self, path) -> None:
        """Not RT: replace the secondary-path model (a SecondaryPath, a JSON file name, or None
        for the shipped default).  Copied into the bank's fixed region (at most
        MAX_PATH_FREQS frequencies and MAX_FIR FIR taps)."""
        if path is None:
            path = SecondaryPath.default()
        elif not isinstance(path, SecondaryPath):
            path = SecondaryPath.load(path)
        if path.freq_hz.size > MAX_PATH_FREQS:
            raise ValueError(f"Bank.load_path: at most {MAX_PATH_FREQS} frequencies, got {path.freq_hz.size}")
        flat = path.to_flat()
        self.load_path_flat(flat, flat.size)
        self.path_model = path

    def load_path_flat(self, flat, n: int) -> None:
        """RT-safe (no allocation; call at a tick boundary): replace the secondary-path model
        by the first ``n`` values of a flat table (:meth:`SecondaryPath.to_flat` layout, e.g.
        one the supervisor published in shared memory) and invalidate the gain caches — the
        second half of :meth:`load_path`, without its (allocating) conversion.
        :attr:`path_model` is left as it was (there is no object to keep)."""
        if not (isinstance(flat, np.ndarray) and flat.dtype == np.float64 and flat.ndim == 1):
            raise ValueError(f"Bank.load_path_flat: flat must be a 1-D float64 array, got "
                             f"{getattr(flat, 'dtype', type(flat).__name__)} {getattr(flat, 'shape', '')}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) \
                or not (1 <= n <= min(flat.size, self._path_region.size)):
            raise ValueError(f"Bank.load_path_flat: n must be an integer in "
                             f"1..{min(flat.size, self._path_region.size)}, got {n!r}")
        np.copyto(self._path_region[:n], flat[:n])
        self._mem[_M_PLEN] = n
        self._g[G_PATHVER] += 1.0

    # -- introspection (not RT) -----------------------------------------------------------------
    def reconverge_count(self, axis: int) -> int:
        """Re-convergence events (a sudden imbalance change detected) on ``axis`` since
        construction or its last reset (docs/lms.md, "After a mass shed")."""
        return int(self._ax[axis, _SH_COUNT])

    def touchdown_count(self, axis: int) -> int:
        """Touchdowns inside a re-convergence event (state TOUCHDOWN entered) on ``axis`` since
        construction or its last reset (docs/lms.md, "After a mass shed")."""
        return int(self._ax[axis, _TD_COUNT])

    def state_name(self, axis: int) -> str:
        return STATE_NAMES[int(self.status[axis, ST_STATE])]

    def fault_name(self, axis: int):
        return FAULT_NAMES[int(self.status[axis, ST_FAULT])]

    def tach_state_name(self) -> str:
        return TACH_STATE_NAMES[int(self.tach_status[TS_STATE])]

    def warmup(self) -> None:
        """Not RT: compile and exercise every kernel path (all algorithms, references, error
        modes, MIMO, faults), then restore a fresh state with the current settings."""
        saved = self.settings.copy()
        horizon = self.horizon
        # both leads: 1 on even ticks, a far one on odd ticks (the far rows' code and scratch)
        self._g[G_HORIZON] = horizon if horizon > AHEAD else 40
        lookahead = self.lookahead
        self._g[G_LOOKAHEAD] = 1.0
        fs = self.fs
        sample = new_sample()
        out = np.zeros(N_AXES)
        rev = max(3, int(fs / 200.0))
        combos = []
        for algo in (ALGO_PAPER, ALGO_FXLMS, ALGO_SYNC):
            for ref in (REF_PULSE, REF_PULSE_ZERO_MEAN, REF_SINE):
                for err in (ERR_DISPLACEMENT, ERR_FORCE, ERR_AUTO):
                    for pm in (PATH_GAIN, PATH_FIR):
                        combos.append((algo, ref, err, pm))
        s = np.empty_like(self.settings)
        s[:] = DEFAULT_SETTINGS
        n = 0
        for algo, ref, err, pm in combos:
            s[:, SET_ENABLE] = 1.0
            s[:, SET_ALGORITHM] = algo
            s[:, SET_REFERENCE] = ref
            s[:, SET_ERROR] = err
            s[:, SET_PATH_MODEL] = pm
            s[:, SET_MIMO] = 1.0 if n % 2 else 0.0
            s[:, SET_HARMONICS] = 3.0
            s[:, SET_NORMALISE] = float(n % 2)
            self.apply(s)
            for _ in range(4 * rev):
                n += 1
                sample[TACH] = 5.0 if n % rev == 0 else 0.0
                sample[SENSOR:SENSOR + 4] = 0.01 * math.sin(2 * math.pi * n / rev)
                sample[CONTROL:CONTROL + 4] = 0.02 * math.cos(2 * math.pi * n / rev)
                self.tick(sample, out)
        self.sample[:] = sample
        self.step()
        sample[SENSOR] = math.nan
        self.tick(sample, out)
        s[:, SET_MU] = -1.0
        self.apply(s)
        self.tick(sample, out)
        self.reset()
        self.reset(0)
        self.reset_tach()
        self._ax[:] = 0.0
        self.sample[:] = new_sample()
        self.out[:] = 0.0
        self.set_hold(False)
        self._g[G_FADE_CAP] = 1.0
        self._g[G_HORIZON] = horizon
        self.set_lookahead(lookahead)
        self.apply(saved)


def validate_settings(block) -> list[str]:
    """Not RT: human-readable problems with a settings block (empty list when valid)."""
    b = np.asarray(block, dtype=np.float64)
    problems = []
    if b.ndim != 2 or b.shape[1] != N_SETTINGS:
        return [f"settings must have shape (n_axes, {N_SETTINGS}), got {b.shape}"]
    for a in range(b.shape[0]):
        if not _settings_ok(b[a], 0):
            row = {SETTING_NAMES[i]: float(b[a, i]) for i in range(N_SETTINGS)}
            problems.append(f"axis {a}: invalid settings {row}")
    return problems
