"""Tach processing: speed, phase-locked rotor angle and the LMS reference from a once-per-rev signal.

The state lives in one caller-owned ``float64[TACH_LEN]`` array (``new_tach_state``).  Its first
:data:`N_TACH_STATUS` entries are the public status (``TS_*`` columns, also exposed as
``Bank.tach_status``); the rest is private PLL state and configuration.

Per tick (:func:`tach_tick`, jitted, RT-safe, no allocation):

1. *Edge detection.*  If the driver time-stamps edges (``TACH_EDGE_AGE`` finite), an edge is a
   change of the ``TACH_EDGES`` counter and its time is ``t_n − age`` (exact).  Otherwise an edge
   is a rising crossing of :data:`drivers.sample.TACH_THRESHOLD_V` between two samples and its
   time is interpolated linearly from the two sampled levels (sub-sample estimate).
2. *Plausibility.*  The period from the last accepted edge gives ``rpm_meas``.  An edge is
   rejected (state ``TACH_IMPLAUSIBLE``, counter ``TS_IMPLAUSIBLE``) when ``rpm_meas`` is outside
   ``[rpm_min, rpm_max]`` or, once a speed is known, differs from the running estimate by more
   than ``jump`` (relative) plus 1.5 samples, at most 25% (the uncertainty of a sampled edge).  Three consecutive jump-rejections are taken as a real speed step
   and the tracker re-acquires.  A step inside that tolerance (9,000 ↔ 12,000 rpm is) is caught
   by the loop's innovation gate once it has settled (8 edges): an accepted edge more than one
   sample (at most 0.4 period) from where the loop predicted it, or a period more than 1.5
   samples off the estimate, is "unpredicted"; :data:`OFF_EDGES` (3) in a row flag the step
   (``TACH_IMPLAUSIBLE`` for that edge, counter ``TS_IMPLAUSIBLE``) and restart the loop at the
   mean period of those edges.  Without it the wrapped phase error aliases (3 edges at 9,000
   rpm against 4 revolutions at 12,000 average out) and the loop stays at the old speed.
3. *Phase lock.*  A third-order tracking loop (a fading-memory α-β-γ filter on the edge
   phase): the angle integrates ``ω`` and ``ω`` integrates the acceleration every tick (smooth
   between edges); at each accepted edge the phase error ``φ`` (the edge is angle 0; ``φ`` is
   minus the angle predicted at the edge instant) corrects ``θ += α·φ``, ``ω += β·φ/P``,
   ``ω̇ += 2γ·φ/P²`` with ``α = 1−ϑ³``, ``β = 1.5(1−ϑ)²(1+ϑ)``, ``γ = 0.5(1−ϑ)³`` and
   ``ϑ = exp(−P/τ)`` for the period ``P`` and the loop memory ``τ`` (``tau_s``, 0.1 s, and at
   least 8 revolutions): the same smoothing in seconds at every speed above 4,800 rpm, and no steady phase error on a constant speed
   ramp.  The first accepted period sets ``ω`` and ``θ`` directly (acquisition).
4. *Loss.*  No edge for ``loss_periods`` (2) expected periods → ``TACH_LOST`` (counter
   ``TS_LOSSES``); the tracker re-acquires from the next edges.
5. *Reference.*  ``TS_PULSE`` is the paper's raw pulse train (Table 1): 1 on the sample after the
   edge, 0 elsewhere.  The mean-removed pulse and sin/cos of ``k·θ`` are derived by the bank.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers.sample import TACH_THRESHOLD_V
from lms_core.kernels import _zero_fields

# --- tach state codes (TS_STATE) ---------------------------------------------------------
TACH_NONE = 0          # no edge seen yet
TACH_ACQUIRING = 1     # edges seen, speed/phase not yet established (fewer than 2 periods)
TACH_LOCKED = 2        # speed and angle phase-locked
TACH_LOST = 3          # no edge within loss_periods expected periods
TACH_IMPLAUSIBLE = 4   # the latest edge(s) gave an implausible speed and were rejected
TACH_STATE_NAMES = ("none", "acquiring", "locked", "lost", "implausible")

# --- public status columns (Bank.tach_status) ------------------------------------------------
TS_RPM = 0             # speed estimate, rpm (0 when unknown)
TS_ANGLE = 1           # phase-locked rotor angle at this sample, rad in [0, 2π) (edge = 0)
TS_STATE = 2           # TACH_* code
TS_EDGES = 3           # accepted edges
TS_PERIOD_S = 4        # latest accepted measured period, s
TS_SINCE_EDGE_S = 5    # time since the latest edge (accepted or not), s
TS_IMPLAUSIBLE = 6     # rejected edges (count)
TS_LOSSES = 7          # tach-loss events (count)
TS_PULSE = 8           # raw pulse reference at this tick (1 on the sample after an edge)
TS_OMEGA = 9           # speed estimate, rad/s (kept while lost, for free-running)
N_TACH_STATUS = 10

# --- private state and configuration ------------------------------------------------------------
_T = 16                # internal clock (ticks/fs), s
_LAST_ACC_T = 17       # time of the last accepted edge
_LAST_ANY_T = 18       # time of the last edge of any kind
_PREV_LEVEL = 19
_PREV_COUNT = 20
_NGOOD = 21            # accepted periods since (re-)acquisition
_REJECT_RUN = 22       # consecutive jump rejections
_HAVE_EDGE = 23        # 1 once an edge anchors the period measurement
C_DT = 24              # 1/fs
C_RPM_MIN = 25
C_RPM_MAX = 26
C_JUMP = 27            # max relative period change of one accepted edge
C_TAU = 28            # loop memory, s
_ACCEL = 29           # angular acceleration estimate, rad/s²
_OFF_RUN = 30         # consecutive accepted edges the locked loop did not predict
C_LOSS_PERIODS = 31
C_THRESHOLD = 32
_OFF_T0 = 33          # time of the first edge of that run
_OFF_P0 = 34          # the period that ended at the run's latest edge
_OFF_P1 = 35          # the one before it
TACH_LEN = 40
#: what :func:`tach_reset` zeroes besides the status (``_PREV_LEVEL``, ``_PREV_COUNT``: NaN)
_RESET_ZERO = (_T, _LAST_ACC_T, _LAST_ANY_T, _NGOOD, _REJECT_RUN, _HAVE_EDGE, _ACCEL, _OFF_RUN,
               _OFF_T0, _OFF_P0, _OFF_P1)
MIN_EDGES = 8.0        # the loop memory spans at least this many revolutions
OFF_EDGES = 3.0        # this many unpredicted edges in a row: the speed stepped, re-acquire
#: a re-acquisition after such a run takes the acceleration the run's first and last periods
#: show if it is within this (rad/s², 5,000 rpm/s: beyond any spindle's ramp; a speed step
#: inside the run reads far larger and restarts with 0, as before)
RAMP_ACC_MAX = 5000.0 * 2.0 * math.pi / 60.0
#: ... and whose two periods differ by at least RAMP_DP_MIN samples (a 1,000 rpm/s ramp: 0.9 ms
#: at 1,500 rpm, 0.13 ms at 3,000 rpm; a step: the two periods after it are equal up to the edge
#: jitter, 6 µs at 9,000 rpm with 2 µs jitter, where two periods' acceleration reads -114 rad/s²)
RAMP_DP_MIN = 0.2


def new_tach_state(fs: float, rpm_min: float = 300.0, rpm_max: float = 60000.0, jump: float = 0.25,
                   tau_s: float = 0.1, loss_periods: float = 2.0,
                   threshold_v: float = TACH_THRESHOLD_V) -> np.ndarray:
    """Allocate and configure a tach state array (set-up only, not RT).

    Raises ``ValueError`` naming the bad argument.
    """
    for name, v in (("fs", fs), ("rpm_min", rpm_min), ("rpm_max", rpm_max), ("jump", jump),
                    ("loss_periods", loss_periods), ("tau_s", tau_s)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"tach: {name} must be a finite number > 0, got {v!r}")
    if rpm_max <= rpm_min:
        raise ValueError(f"tach: rpm_max ({rpm_max}) must exceed rpm_min ({rpm_min})")
    g = np.zeros(TACH_LEN, dtype=np.float64)
    g[C_DT] = 1.0 / fs
    g[C_RPM_MIN] = rpm_min
    g[C_RPM_MAX] = rpm_max
    g[C_JUMP] = jump
    g[C_TAU] = tau_s
    g[C_LOSS_PERIODS] = loss_periods
    g[C_THRESHOLD] = threshold_v
    tach_reset(g, 0)
    return g


@njit(cache=True)
def tach_reset(g, base):
    """Forget speed, phase and history (keeps the configuration)."""
    for i in range(N_TACH_STATUS):
        g[base + i] = 0.0
    _zero_fields(g, base, _RESET_ZERO)
    g[base + _PREV_LEVEL] = math.nan
    g[base + _PREV_COUNT] = math.nan


@njit(cache=True, inline="always")
def _edge_age(g, base, level, edge_age, edge_count, dt):
    """1. Edge detection: the time from the edge to this sample, s, or −1 (no edge).  A board
    time stamp (``edge_count`` changed) is exact; else a rising threshold crossing, interpolated
    between the two sampled levels."""
    age = -1.0
    if edge_age == edge_age and edge_count == edge_count:   # board time-stamps edges
        pc = g[base + _PREV_COUNT]
        if pc == pc and edge_count != pc:
            age = edge_age
            if age < 0.0:
                age = 0.0
        g[base + _PREV_COUNT] = edge_count
    else:
        pl = g[base + _PREV_LEVEL]
        thr = g[base + C_THRESHOLD]
        if level == level:
            if pl == pl and pl < thr and level >= thr:
                frac = (level - thr) / (level - pl)        # part of the last interval since the edge
                age = frac * dt
            g[base + _PREV_LEVEL] = level
    return age


@njit(cache=True, inline="always")
def _innovation_gate(g, base, te, period, phi, omega, acc, dt, ngood):
    """Count the accepted edges the settled loop did not predict (``_OFF_RUN``, with the run's
    first edge time and last two periods).

    Once the loop has settled, an edge more than a sample (at most 0.4 period) from where the
    loop predicted it, or a period more than 1.5 samples off, cannot come from the sampled edge
    of the tracked speed.  A step the jump test lets through (a 25 % step is inside it) would
    otherwise alias: the wrapped phase error of 3 edges at 9,000 rpm averages out against 4
    revolutions at 12,000 and the loop stays at the old speed."""
    if ngood >= MIN_EDGES:
        e_lim = dt if dt < 0.4 * period else 0.4 * period
        # (the period is the mean over the last revolution: compared with the
        # speed at its midpoint, ω − acc·period/2; with ω itself a 1,000 rpm/s
        # ramp failed the test on every edge below about 1,400 rpm)
        w_mid = omega - 0.5 * acc * period
        two_pi = 2.0 * math.pi
        off = (abs(phi) > e_lim * omega
               or abs(period * w_mid / two_pi - 1.0) * two_pi > 1.5 * dt * omega)
        if off:
            if g[base + _OFF_RUN] == 0.0:
                g[base + _OFF_T0] = te
            g[base + _OFF_P1] = g[base + _OFF_P0]
            g[base + _OFF_P0] = period
            g[base + _OFF_RUN] += 1.0
        else:
            g[base + _OFF_RUN] = 0.0
    else:
        g[base + _OFF_RUN] = 0.0


@njit(cache=True, inline="always")
def _loop_correct(g, base, theta, omega, acc, phi, period, age, w_meas, ngood):
    """3. Phase lock: the α-β-γ correction by the edge's phase error ``phi`` (memory τ, at least
    MIN_EDGES revolutions, expanding right after (re-)acquisition); a speed driven out of range
    restarts from this period.  Returns ``(theta, omega, acc, ngood)``."""
    two_pi = 2.0 * math.pi
    tau = g[base + C_TAU]
    if tau < MIN_EDGES * period:
        tau = MIN_EDGES * period       # at low speed: average at least 8 edges
    vt = math.exp(-period / tau)
    oa = 1.0 - vt
    # expanding memory for phase and speed right after (re-)acquisition
    ve = ngood / (ngood + 3.0)
    if ve < vt:
        vt = ve
    om = 1.0 - vt
    theta += (1.0 - vt * vt * vt) * phi
    omega += 1.5 * om * om * (1.0 + vt) * phi / period
    acc += oa * oa * oa * phi / (period * period)
    w_lo = two_pi * g[base + C_RPM_MIN] / 60.0
    if not (omega >= 0.5 * w_lo and omega <= 2.0 * two_pi * g[base + C_RPM_MAX] / 60.0):
        # a half-period phase error right after acquisition can drive the
        # speed out of range (or negative): start again from this period
        omega = w_meas
        theta = omega * age
        acc = 0.0
        ngood = 0.0
    return theta, omega, acc, ngood


@njit(cache=True, inline="always")
def _restart_after_run(g, base, te, period, age, dt):
    """OFF_EDGES unpredicted edges in a row: re-acquire at this edge.  Returns
    ``(theta, omega, acc)``.

    The speed stepped: flag it and re-acquire at this edge, the speed from the mean period of
    the run (all its edges come after the step), the loop memory expanding again from there
    (on a speed ramp the run is the loop lagging, not a step: the acceleration is then the
    run's from its last two periods, both after a step if there was one, so a step reads 0
    (and the first period, across the step, would not: 12,000 -> 9,000 rpm then locked at a
    wrong speed); the mean period's speed, the speed at the run's midpoint, is carried to this
    edge with it.  Restarted with acc = 0, a 1,000 rpm/s ramp lagged past the gate again within
    8-20 edges, 13 times from 1,000 to 5,000 rpm, each time an angle error of up to 9° and a
    fade of the correction; docs/lms.md "Crossing the critical speeds")."""
    two_pi = 2.0 * math.pi
    n_off = g[base + _OFF_RUN]
    span = te - g[base + _OFF_T0]
    p0 = g[base + _OFF_P1]       # (_OFF_P0 is this edge's own period)
    w_run = two_pi * (n_off - 1.0) / span
    a_run = 0.0
    if p0 > 0.0 and span > 1.5 * period:
        a_run = (two_pi / period - two_pi / p0) / (0.5 * (p0 + period))
    if abs(a_run) <= RAMP_ACC_MAX and abs(p0 - period) >= RAMP_DP_MIN * dt:
        acc = a_run      # a lag on a ramp: the speed is still the loop's
        omega = w_run + 0.5 * a_run * span
    else:
        acc = 0.0        # a step
        omega = w_run
    theta = omega * age
    g[base + _OFF_RUN] = 0.0
    g[base + _NGOOD] = 1.0
    g[base + TS_IMPLAUSIBLE] += 1.0
    return theta, omega, acc


@njit(cache=True, inline="always")
def _accept_edge(g, base, te, period, age, theta, omega, acc, ngood, dt):
    """An edge that passed the plausibility tests: acquisition (first period), else the gate and
    the loop's correction; the run restart.  Returns ``(theta, omega, acc, state)``."""
    two_pi = 2.0 * math.pi
    w_meas = two_pi / period
    if ngood < 1.0:
        omega = w_meas
        theta = omega * age
        acc = 0.0
    else:
        phi = -((theta - omega * age + math.pi) % two_pi - math.pi)
        _innovation_gate(g, base, te, period, phi, omega, acc, dt, ngood)
        theta, omega, acc, ngood = _loop_correct(g, base, theta, omega, acc, phi, period, age,
                                                 w_meas, ngood)
    ngood += 1.0
    g[base + _NGOOD] = ngood
    g[base + _LAST_ACC_T] = te
    g[base + _REJECT_RUN] = 0.0
    g[base + TS_EDGES] += 1.0
    g[base + TS_PERIOD_S] = period
    state = TACH_LOCKED if ngood >= 2.0 else TACH_ACQUIRING
    if g[base + _OFF_RUN] >= OFF_EDGES:
        theta, omega, acc = _restart_after_run(g, base, te, period, age, dt)
        state = TACH_IMPLAUSIBLE
    return theta, omega, acc, state


@njit(cache=True, inline="always")
def _on_edge(g, base, t, age, theta, omega, acc, state, dt):
    """2. Plausibility of the edge ``age`` s before this sample, then :func:`_accept_edge` or a
    rejection (three jump rejections in a row: a real new speed, re-acquire).  Returns
    ``(theta, omega, acc, state)``."""
    two_pi = 2.0 * math.pi
    te = t - age
    g[base + _LAST_ANY_T] = te
    if g[base + _HAVE_EDGE] == 0.0:
        g[base + _HAVE_EDGE] = 1.0
        g[base + _LAST_ACC_T] = te
        g[base + _NGOOD] = 0.0
        return theta, omega, acc, TACH_ACQUIRING
    period = te - g[base + _LAST_ACC_T]
    # the range test allows for the sampled edge (one sample, at most 25% of the period)
    slack = dt if dt < 0.25 * period else 0.25 * period
    ok_range = (period > 0.0 and period >= 60.0 / g[base + C_RPM_MAX] - slack
                and period <= 60.0 / g[base + C_RPM_MIN] + slack)
    ngood = g[base + _NGOOD]
    ok_jump = True
    if ngood >= 1.0 and omega > 0.0:
        # allowance for the sampled edge: 1.5 samples of the expected period, at most 25%
        q = 1.5 * dt * omega / two_pi
        tol = g[base + C_JUMP] + (q if q < 0.25 else 0.25)
        ok_jump = abs(period * omega / two_pi - 1.0) <= tol
    if ok_range and not ok_jump and g[base + _REJECT_RUN] >= 2.0:
        # a persistent new speed: re-acquire from this edge
        acc = 0.0
        g[base + _LAST_ACC_T] = te
        g[base + _NGOOD] = 0.0
        g[base + _REJECT_RUN] = 0.0
        g[base + _OFF_RUN] = 0.0
        state = TACH_ACQUIRING
    elif ok_range and ok_jump:
        theta, omega, acc, state = _accept_edge(g, base, te, period, age, theta, omega, acc, ngood, dt)
    else:
        if ok_range:
            g[base + _REJECT_RUN] += 1.0
        else:
            # out of range: re-anchor so the next period is measured from this edge
            # (a speed beyond rpm_max must not be taken for its sub-harmonic)
            g[base + _REJECT_RUN] = 0.0
            g[base + _LAST_ACC_T] = te
            g[base + _NGOOD] = 0.0
        g[base + TS_IMPLAUSIBLE] += 1.0
        state = TACH_IMPLAUSIBLE
    return theta, omega, acc, state


@njit(cache=True, inline="always")
def _loss_check(g, base, t, omega, state):
    """4. Loss: no edge for ``loss_periods`` expected periods.  Returns the state."""
    if g[base + _HAVE_EDGE] != 0.0:
        if g[base + _NGOOD] >= 1.0 and omega > 0.0:
            p_exp = 2.0 * math.pi / omega
        else:
            p_exp = 60.0 / g[base + C_RPM_MIN]
        if t - g[base + _LAST_ANY_T] > g[base + C_LOSS_PERIODS] * p_exp:
            if state != TACH_LOST:
                g[base + TS_LOSSES] += 1.0
            state = TACH_LOST
            g[base + _HAVE_EDGE] = 0.0
            g[base + _NGOOD] = 0.0
            g[base + _REJECT_RUN] = 0.0
            g[base + _OFF_RUN] = 0.0
    return state


@njit(cache=True)
def tach_tick(g, base, level, edge_age, edge_count):
    """Advance the tracker by one sample (RT-safe).  Returns 1 if an edge was seen, else 0."""
    dt = g[base + C_DT]
    t = g[base + _T] + dt
    g[base + _T] = t
    omega = g[base + TS_OMEGA]
    acc = g[base + _ACCEL]
    theta = g[base + TS_ANGLE] + omega * dt + 0.5 * acc * dt * dt
    omega += acc * dt
    two_pi = 2.0 * math.pi

    age = _edge_age(g, base, level, edge_age, edge_count, dt)
    edge = age >= 0.0
    g[base + TS_PULSE] = 1.0 if edge else 0.0
    state = g[base + TS_STATE]
    if edge:
        theta, omega, acc, state = _on_edge(g, base, t, age, theta, omega, acc, state, dt)
    state = _loss_check(g, base, t, omega, state)
    g[base + TS_SINCE_EDGE_S] = t - g[base + _LAST_ANY_T] if g[base + _LAST_ANY_T] > 0.0 else t

    theta = theta % two_pi
    g[base + TS_ANGLE] = theta
    g[base + TS_OMEGA] = omega
    g[base + _ACCEL] = acc
    g[base + TS_STATE] = state
    if g[base + _NGOOD] >= 1.0 and state != TACH_LOST:
        g[base + TS_RPM] = omega * 60.0 / two_pi
    else:
        g[base + TS_RPM] = 0.0
    return 1 if edge else 0


@njit(cache=True)
def _track(g, level, age, count, rpm, angle, state, pulse):
    for n in range(level.shape[0]):
        tach_tick(g, 0, level[n], age[n], count[n])
        rpm[n] = g[TS_RPM]
        angle[n] = g[TS_ANGLE]
        state[n] = g[TS_STATE]
        pulse[n] = g[TS_PULSE]


def track(level, fs: float, edge_age=None, edge_count=None, **config):
    """Offline: run the tracker over recorded tach samples (allocates; not RT).

    ``level`` (V) per sample; optionally ``edge_age`` (s, NaN where unknown) and ``edge_count``
    arrays of the same length (the ``TACH_EDGE_AGE`` / ``TACH_EDGES`` fields).  ``config`` goes to
    :func:`new_tach_state`.  Returns a dict of arrays ``rpm, angle, state, pulse``.
    """
    level = np.ascontiguousarray(level, dtype=np.float64)
    if level.ndim != 1:
        raise ValueError(f"tach.track: level must be 1-D, got shape {level.shape}")
    n = level.shape[0]
    if edge_age is None or edge_count is None:
        age = np.full(n, np.nan)
        count = np.full(n, np.nan)
    else:
        age = np.ascontiguousarray(edge_age, dtype=np.float64)
        count = np.ascontiguousarray(edge_count, dtype=np.float64)
        if age.shape != level.shape or count.shape != level.shape:
            raise ValueError(f"tach.track: edge_age {age.shape} and edge_count {count.shape} "
                             f"must match level {level.shape}")
    g = new_tach_state(fs, **config)
    out = {k: np.empty(n) for k in ("rpm", "angle", "state", "pulse")}
    _track(g, level, age, count, out["rpm"], out["angle"], out["state"], out["pulse"])
    return out
