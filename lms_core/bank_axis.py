"""The two passes of one axis per tick: the first forms the error (input checks, DC trackers,
demodulators, error powers), the second runs the canceller (reference, output, LMS or sync
update, guard, output stage, state).

Owns: :func:`_axis_pre` and :func:`_axis_main` and their inline parts, the convergence
schedule (:func:`schedule_mu`) and the speed-ramp feed-forward (:func:`_ramp_feedforward`);
of the per-axis row, everything that :mod:`lms_core.bank_auto` and :mod:`lms_core.bank_shed`
do not own (the status, the weights and histories, the guard's and caches' columns).  RT-safe
jitted kernels on the bank's flat block.

May import: numba, :mod:`lms_core.bank_layout`, :mod:`lms_core.bank_tuning`,
:mod:`lms_core.bank_auto`, :mod:`lms_core.bank_ahead`, :mod:`lms_core.kernels`,
:mod:`lms_core.path`, :mod:`lms_core.tach`.
"""

from __future__ import annotations

import math

from numba import njit

from lms_core import kernels as K
from lms_core.bank_ahead import _ahead
from lms_core.bank_auto import _auto_power, _force_error
from lms_core.bank_layout import (_ASLOW, _BASE_OK, _CLAMPFRAC, _DC0, _DCF, _DCS, _DEF_CLAMP,
                                  _DEF_FADE, _DEF_SLEW, _DFIM, _DFRE, _DSIM, _DSRE, _E, _EAC,
                                  _EN_PREV, _FPOS, _FX_A, _FX_B, _FX_GI, _FX_GR, _FX_Q, _FX_WT,
                                  _GC_F, _GC_IM, _GC_MODE, _GC_RE, _GC_VER, _LATCH, _LOCK_S,
                                  _MODE_T, _OUT, _OVER, _PBASE, _PFAST, _POS, _PSLOW, _RPOS,
                                  _SEEN_S, _SET_OK, _SH_AGE, _SH_K, _SH_LIVE, _SH_OVER, _SH_RETRY,
                                  _SH_T, _STUCK,
                                  _TD_NOW, _TD_S, _UPOW,
                                  _UPOW_ALGO, _UPOW_K, _VPREV, _VS, _W0, _YHOLD, _w_fxhist,
                                  _w_rawhist, _w_xhist, ALGO_FXLMS, ALGO_PAPER, ALGO_SYNC,
                                  FAULT_BAD_SETTINGS, FAULT_DISPLACEMENT_LIMIT, FAULT_ERROR_GROWTH,
                                  FAULT_NONFINITE_INPUT, FAULT_NONFINITE_STATE,
                                  FAULT_SATURATION_TIMEOUT, FAULT_SENSOR_STUCK,
                                  FAULT_TACH_IMPLAUSIBLE, FAULT_TACH_LOST, FAULT_WEIGHT_LIMIT,
                                  G_FADE_CAP, G_FADE_CAP_STEP, G_HOLD, G_LOOKAHEAD, G_PATHVER,
                                  G_SIN, MAX_HARMONICS, MODE_LIMIT,
                                  PATH_FIR, REF_PULSE, REF_PULSE_ZERO_MEAN, RH_N, SET_ALGORITHM,
                                  SET_CLAMP_V, SET_CONVERGE_S, SET_DISP_LIMIT_V, SET_ENABLE,
                                  SET_ERROR, SET_ERROR_SCALE, SET_FADE_S, SET_GROWTH_LIMIT,
                                  SET_HARMONICS, SET_LEAK, SET_MU, SET_MU_PER_REV, SET_NLMS_EPS,
                                  SET_NORMALISE, SET_PATH_MODEL, SET_REFERENCE, SET_SAT_FAULT_S,
                                  SET_SLEW_V_PER_S, SET_WEIGHT_LIMIT, STATE_CONVERGING,
                                  STATE_FAULTED, STATE_IDLE, STATE_LOCKED, STATE_ORBIT_LIMIT,
                                  STATE_RECONVERGING, STATE_SATURATED, STATE_TOUCHDOWN,
                                  ST_ADAPTING,
                                  ST_BASELINE_RUNOUT_V, ST_CORRECTION_V, ST_DISP_RUNOUT_V,
                                  ST_ERROR_RMS_V, ST_FADE, ST_FAULT, ST_FORCE_RUNOUT_V, ST_MODE,
                                  ST_MU, ST_ON_S, ST_PATH_IM, ST_PATH_RE, ST_RUNOUT_V, ST_SAT_S,
                                  ST_STATE, ST_WEIGHT_NORM)
from lms_core.bank_sync import _scheduled_mu, _sync_pass
from lms_core.bank_tuning import (AUTO_SOFT_MU, AUTO_SOFT_S, GAIN_REUSE_REL, GROWTH_FLOOR_V,
                                  LOCK_FLOOR_V, LOCK_HOLD_S, LOCK_TOL, SAT_FRAC, SHED_DISP_FACTOR,
                                  STUCK_S, TD_DISP_FACTOR, TAU_DC_S, TAU_DEMOD_S, TAU_FAST_S, TAU_LOCK_S,
                                  TAU_SLOW_S, UPOW_EXACT_TICKS)
from lms_core.kernels import _hyp
from lms_core.path import fir_tap, gain_at
from lms_core.tach import TACH_ACQUIRING, TACH_IMPLAUSIBLE, TACH_LOCKED


@njit(cache=True)
def _push_pow(m, A, base, pos, n, x):
    """:func:`lms_core.kernels.push` that also keeps ``m[A + _UPOW]`` = Σx² over the window:
    + the newest², − the one that drops out (the slot the push overwrites holds it)."""
    p = pos - 1
    if p < 0:
        p = n - 1
    old = m[base + p]
    m[A + _UPOW] += x * x - old * old
    return K._push(m, base, pos, n, x)


@njit(cache=True)
def _over_limit(m, S, A):
    """Sensor beyond ``disp_limit_v`` from its value at enable for 3 ticks in a row."""
    v = m[A + _VS]
    lim = m[S + SET_DISP_LIMIT_V]
    if m[A + _TD_S] > 0.0:
        lim *= TD_DISP_FACTOR       # touchdown in an event: the rotor rides the backup bearing
    elif m[A + _SH_T] > 0.0:
        lim *= SHED_DISP_FACTOR     # an event: the plant's first swing after the change
    if math.isfinite(v) and abs(v - m[A + _DC0]) > lim:
        m[A + _OVER] += 1.0
    else:
        m[A + _OVER] = 0.0
    return m[A + _OVER] >= 3.0


@njit(cache=True)
def _lowest_harmonic(mask):
    m = int(mask)
    for k in range(1, MAX_HARMONICS + 1):
        if (m >> (k - 1)) & 1:
            return k
    return 1


@njit(cache=True)
def _axis_pre(m, S, A, vs, vc, c, sn, tach_ok, dt):
    """First pass for one axis: input checks, DC trackers, demodulators, error (RT-safe).

    Returns the error for the update (NaN when the input is not finite).
    """
    en = m[S + SET_ENABLE] > 0.5
    if en and m[A + _EN_PREV] < 0.5:
        # enable transition: clear latched faults, take the baselines
        m[A + _LATCH] = 0.0
        m[A + ST_FAULT] = 0.0
        m[A + _PBASE] = max(m[A + _PSLOW], m[A + _PFAST])
        m[A + _DC0] = m[A + _DCS]
        m[A + _OVER] = 0.0
        m[A + _BASE_OK] = 1.0 if m[A + _SEEN_S] >= 2.0 * TAU_SLOW_S else 0.0
        m[A + ST_ON_S] = 0.0
        m[A + _LOCK_S] = 0.0
        m[A + ST_SAT_S] = 0.0
        m[A + ST_BASELINE_RUNOUT_V] = m[A + ST_RUNOUT_V]
        m[A + _SH_OVER] = 0.0
        m[A + _SH_K] = 0.0
        m[A + _SH_T] = 0.0
        m[A + _SH_AGE] = 0.0
        m[A + _SH_RETRY] = 0.0
        m[A + _SH_LIVE] = 0.0
        m[A + _TD_NOW] = 0.0
        m[A + _TD_S] = 0.0
    m[A + _EN_PREV] = 1.0 if en else 0.0
    force = _force_error(m, S, A)
    raw = vc if force else vs
    if not (math.isfinite(vs) and math.isfinite(vc)):
        if not math.isfinite(raw) and en and m[A + _LATCH] == 0.0:
            m[A + _LATCH] = FAULT_NONFINITE_INPUT
        if not math.isfinite(raw):
            m[A + _E] = math.nan
            return math.nan
    m[A + _VS] = vs
    # a live sensor on a turning rotor never repeats its reading bit for bit for long (1×
    # runout, noise); a stuck one (frozen ADC, broken cable held at a rail) does
    if vs == m[A + _VPREV]:
        m[A + _STUCK] += 1.0
    else:
        m[A + _STUCK] = 0.0
    m[A + _VPREV] = vs
    b_dc = dt / TAU_DC_S
    if math.isfinite(vs):
        m[A + _DCS] += b_dc * (vs - m[A + _DCS])
    if math.isfinite(vc):
        m[A + _DCF] += b_dc * (vc - m[A + _DCF])
    if tach_ok:
        bd = dt / TAU_DEMOD_S
        if math.isfinite(vs):
            v = 2.0 * (vs - m[A + _DCS])
            m[A + _DSRE] += bd * (v * c - m[A + _DSRE])
            m[A + _DSIM] += bd * (-v * sn - m[A + _DSIM])
        if math.isfinite(vc):
            v = 2.0 * (vc - m[A + _DCF])
            m[A + _DFRE] += bd * (v * c - m[A + _DFRE])
            m[A + _DFIM] += bd * (-v * sn - m[A + _DFIM])
    m[A + ST_DISP_RUNOUT_V] = _hyp(m[A + _DSRE], m[A + _DSIM])
    m[A + ST_FORCE_RUNOUT_V] = _hyp(m[A + _DFRE], m[A + _DFIM])
    m[A + ST_RUNOUT_V] = m[A + ST_FORCE_RUNOUT_V] if force else m[A + ST_DISP_RUNOUT_V]
    dc = m[A + _DCF] if force else m[A + _DCS]
    e_ac = raw - dc
    m[A + _EAC] = e_ac
    p = e_ac * e_ac
    _auto_power(m, A, vs, vc, dt)
    m[A + _PFAST] += (dt / TAU_FAST_S) * (p - m[A + _PFAST])
    m[A + _PSLOW] += (dt / TAU_SLOW_S) * (p - m[A + _PSLOW])
    if m[A + _SEEN_S] < 2.0 * TAU_SLOW_S:
        m[A + _SEEN_S] += dt
    if en and m[A + _BASE_OK] == 0.0:
        # enabled before the baseline had settled: let it settle first (the growth test
        # waits for it; NaN and weight checks run from the start)
        if m[A + _PSLOW] > m[A + _PBASE]:
            m[A + _PBASE] = m[A + _PSLOW]
        if m[A + ST_ON_S] >= 2.0 * TAU_SLOW_S:
            m[A + _BASE_OK] = 1.0
    m[A + ST_ERROR_RMS_V] = math.sqrt(m[A + _PFAST])
    e = (e_ac if force else raw) * m[S + SET_ERROR_SCALE]
    m[A + _E] = e
    return e


# --- the second pass, in its parts (each inlined into _axis_main) ------------------------------

@njit(cache=True, inline="always")
def _axis_limits(m, S, A, P, en, algo, tach_state, dt):
    """The settings in force this tick: ``(ok_set, fault_now, clamp_v, slew_step, fade_step, mu,
    leak, hmask)``.  A bad row (or the FIR model asked for without one loaded) falls back to the
    defaults for the output stage, μ 0: the correction fades out bumplessly."""
    ok_set = m[A + _SET_OK] != 0.0
    fault_now = 0
    if not ok_set:
        fault_now = FAULT_BAD_SETTINGS
    tach_ok = tach_state == TACH_LOCKED
    if ok_set and algo == ALGO_FXLMS and m[S + SET_PATH_MODEL] == PATH_FIR and int(m[P + 1]) == 0:
        # the FIR model was asked for but the loaded table has none
        ok_set = False
        fault_now = FAULT_BAD_SETTINGS
    if en and not tach_ok and fault_now == 0 and tach_state != TACH_ACQUIRING:
        fault_now = FAULT_TACH_IMPLAUSIBLE if tach_state == TACH_IMPLAUSIBLE else FAULT_TACH_LOST
    if not ok_set:
        # fall back to the defaults for the output stage: the correction fades out bumplessly
        clamp_v = _DEF_CLAMP
        slew_step = _DEF_SLEW * dt
        fade_step = dt / _DEF_FADE
        mu = 0.0
        leak = 0.0
        hmask = 1
    else:
        clamp_v = m[S + SET_CLAMP_V]
        slew_step = m[S + SET_SLEW_V_PER_S] * dt
        fade_step = 1.0 if m[S + SET_FADE_S] <= dt else dt / m[S + SET_FADE_S]
        mu = m[S + SET_MU]
        leak = m[S + SET_LEAK]
        hmask = int(m[S + SET_HARMONICS])
    return ok_set, fault_now, clamp_v, slew_step, fade_step, mu, leak, hmask


@njit(cache=True, inline="always")
def _model_gain(m, a, A, P, G, mode, fk1):
    """The model gain at the (lowest) cancelled harmonic, for status and fx/sync: the table is
    re-read only when the speed moved by more than GAIN_REUSE_REL (the path gain changes by far
    less than its own uncertainty over 0.1 % of frequency; the tach estimate jitters every tick,
    so an exact-equality cache would re-read it every tick), the mode or the table changed."""
    if abs(m[A + _GC_F] - fk1) > GAIN_REUSE_REL * fk1 or m[A + _GC_MODE] != mode \
            or m[A + _GC_VER] != m[G + G_PATHVER]:
        g_re, g_im = gain_at(m, P, mode, a, a, fk1)
        m[A + _GC_F] = fk1
        m[A + _GC_MODE] = mode
        m[A + _GC_VER] = m[G + G_PATHVER]
        m[A + _GC_RE] = g_re
        m[A + _GC_IM] = g_im
    else:
        g_re = m[A + _GC_RE]
        g_im = m[A + _GC_IM]
    return g_re, g_im


@njit(cache=True, inline="always")
def _fir_reference(m, S, G, hmask, pulse, omega, dt):
    """FIR modes: this tick's reference sample (the pulse, the zero-mean pulse, or Σ_k sin kθ)."""
    ref = int(m[S + SET_REFERENCE])
    x = 0.0
    if ref == REF_PULSE:
        x = pulse
    elif ref == REF_PULSE_ZERO_MEAN:
        spr = 2.0 * math.pi / (omega * dt) if omega > 0.0 else 0.0
        x = pulse - (1.0 / spr if spr > 1.0 else 0.0)
    else:
        for k in range(1, MAX_HARMONICS + 1):
            if (hmask >> (k - 1)) & 1:
                x += m[G + G_SIN + k - 1]
    return x


@njit(cache=True, inline="always")
def _filtered_x(m, a, S, A, P, mode, taps, x, omega, k1, g_re, g_im, dt):
    """fxlms: push ``x`` into the raw history and return it filtered by the path model (the
    identified FIR, or the two-tap filter that has the model gain at the running speed,
    re-derived only when the speed or the gain moved)."""
    ro = A + _w_rawhist(taps)
    rpos = K._push(m, ro, int(m[A + _RPOS]), RH_N, x)
    m[A + _RPOS] = rpos
    if m[S + SET_PATH_MODEL] == PATH_FIR:
        xf = 0.0
        nfir = int(m[P + 1])
        if nfir > RH_N:
            nfir = RH_N
        for j in range(nfir):
            xf += fir_tap(m, P, mode, a, j) * m[ro + rpos + j]
    else:
        wt = omega * k1 * dt
        if abs(wt - m[A + _FX_WT]) > GAIN_REUSE_REL * wt or m[A + _FX_GR] != g_re or m[A + _FX_GI] != g_im:
            # speed or model gain moved: re-derive the two-tap filter (else reuse it)
            q = K._quarter_period_delay(wt, RH_N - 1)
            ca, cb = K._two_tap_from_gain(g_re, g_im, wt, q)
            m[A + _FX_WT] = wt
            m[A + _FX_GR] = g_re
            m[A + _FX_GI] = g_im
            m[A + _FX_Q] = q
            m[A + _FX_A] = ca
            m[A + _FX_B] = cb
        q = int(m[A + _FX_Q])
        xf = m[A + _FX_A] * m[ro + rpos] + m[A + _FX_B] * m[ro + rpos + q]
    return xf


@njit(cache=True, inline="always")
def _fir_update(m, S, A, algo, taps, xo, pos, ub, y, e, mu, keep, normalise, sat_now):
    """The LMS update of the FIR weights on the reference vector at ``ub`` (NLMS: the window's
    power, kept running by the pushes and summed exactly every UPOW_EXACT_TICKS ticks and
    whenever the tracked buffer changed); at the clamp an update that would push |y| further
    out is skipped (anti-windup).  Returns Σw²."""
    wo = A + _W0
    wn2 = 0.0
    step = mu
    if normalise:
        k = m[A + _UPOW_K] + 1.0
        px = m[A + _UPOW]
        if k >= UPOW_EXACT_TICKS or px < 0.0 or m[A + _UPOW_ALGO] != algo + 1.0:
            px = K._window_power(m, ub, taps)
            m[A + _UPOW] = px
            m[A + _UPOW_ALGO] = algo + 1.0
            k = 0.0
        m[A + _UPOW_K] = k
        step = mu / (m[S + SET_NLMS_EPS] + px)
    # anti-windup: at the clamp, skip an update that would push |y| further out
    dy = 0.0
    if sat_now:
        for i in range(taps):
            dy += m[xo + pos + i] * m[ub + i]
        dy *= -step * e
    if sat_now and dy * y > 0.0:
        for i in range(taps):
            wn2 += m[wo + i] * m[wo + i]
    else:
        wn2 = K._lms_update(m, wo, m, ub, taps, step * e, keep)
    return wn2


@njit(cache=True, inline="always")
def _fir_pass(m, a, S, A, P, G, algo, mode, hmask, taps, pulse, omega, dt, k1, g_re, g_im,
              clamp_v, mu, keep, normalise, adapting, e):
    """The paper and fxlms canceller: push the reference, y = eq. 11, the update (eq. 12, on the
    filtered reference for fxlms).  Returns ``(y, Σw², at the clamp)``."""
    x = _fir_reference(m, S, G, hmask, pulse, omega, dt)
    wo = A + _W0
    xo = A + _w_xhist(taps)
    if algo == ALGO_PAPER:
        pos = _push_pow(m, A, xo, int(m[A + _POS]), taps, x)
    else:
        pos = K._push(m, xo, int(m[A + _POS]), taps, x)
    m[A + _POS] = pos
    y = K._fir_output(m, wo, m, xo + pos, taps)
    ub = xo + pos        # where the update's reference vector starts
    if algo == ALGO_FXLMS:
        xf = _filtered_x(m, a, S, A, P, mode, taps, x, omega, k1, g_re, g_im, dt)
        fo = A + _w_fxhist(taps)
        fpos = _push_pow(m, A, fo, int(m[A + _FPOS]), taps, xf)
        m[A + _FPOS] = fpos
        ub = fo + fpos
    sat_now = abs(y) >= clamp_v
    wn2 = 0.0
    if adapting:
        wn2 = _fir_update(m, S, A, algo, taps, xo, pos, ub, y, e, mu, keep, normalise, sat_now)
    else:
        for i in range(taps):
            wn2 += m[wo + i] * m[wo + i]
    return y, wn2, sat_now


@njit(cache=True, inline="always")
def _guard(m, S, A, en, ok_set, running, wn, y, sat_now, dt):
    """Latch a fault (non-finite state, displacement limit, stuck sensor, weight limit, error
    growth, saturation timeout) and keep the saturation timer.  Returns whether the axis is
    saturated."""
    if en and m[A + _LATCH] == 0.0 and ok_set:
        if not (math.isfinite(wn) and math.isfinite(y)):
            m[A + _LATCH] = FAULT_NONFINITE_STATE
        elif running and _over_limit(m, S, A):
            m[A + _LATCH] = FAULT_DISPLACEMENT_LIMIT
        elif running and m[A + _STUCK] * dt >= STUCK_S:
            m[A + _LATCH] = FAULT_SENSOR_STUCK
        elif wn > m[S + SET_WEIGHT_LIMIT]:
            m[A + _LATCH] = FAULT_WEIGHT_LIMIT
        elif running and m[A + _BASE_OK] != 0.0 and m[A + _SH_T] <= 0.0 and \
                m[A + _PFAST] > m[S + SET_GROWTH_LIMIT] * m[S + SET_GROWTH_LIMIT] * \
                max(m[A + _PBASE], GROWTH_FLOOR_V * GROWTH_FLOOR_V):
            m[A + _LATCH] = FAULT_ERROR_GROWTH
    m[A + _CLAMPFRAC] += (dt / 0.05) * ((1.0 if sat_now else 0.0) - m[A + _CLAMPFRAC])
    saturated = running and m[A + _CLAMPFRAC] > SAT_FRAC
    if saturated:
        m[A + ST_SAT_S] += dt
        if m[S + SET_SAT_FAULT_S] > 0.0 and m[A + ST_SAT_S] > m[S + SET_SAT_FAULT_S] and m[A + _LATCH] == 0.0:
            m[A + _LATCH] = FAULT_SATURATION_TIMEOUT
    else:
        m[A + ST_SAT_S] = 0.0
    return saturated


@njit(cache=True, inline="always")
def _axis_state(m, A, en, fault_now, adapting, saturated, dt):
    """The status after the tick: fault code, adapting flag, the lock test, the STATE_* code."""
    latch = m[A + _LATCH]
    if en:
        m[A + ST_ON_S] += dt
    fault = latch if latch != 0.0 else float(fault_now)
    m[A + ST_FAULT] = fault if en or latch != 0.0 else 0.0
    m[A + ST_ADAPTING] = 1.0 if (adapting and latch == 0.0) else 0.0
    r = m[A + ST_RUNOUT_V]
    m[A + _ASLOW] += (dt / TAU_LOCK_S) * (r - m[A + _ASLOW])
    if adapting and (abs(r - m[A + _ASLOW]) <= LOCK_TOL * m[A + _ASLOW] or r < LOCK_FLOOR_V):
        m[A + _LOCK_S] += dt
    else:
        m[A + _LOCK_S] = 0.0
    if en and fault != 0.0:
        state = STATE_FAULTED
    elif not en:
        state = STATE_IDLE
    elif m[A + _TD_S] > 0.0:
        state = STATE_TOUCHDOWN       # in an event, the rotor on the backup bearing
    elif m[A + _SH_T] > 0.0:
        state = STATE_RECONVERGING    # for SHED_EVENT_S, also in mode limit (ST_MODE still says
    elif m[A + ST_MODE] == MODE_LIMIT:  # limit): the daemon counts the entries into this state
        state = STATE_ORBIT_LIMIT
    elif saturated:
        state = STATE_SATURATED
    elif m[A + _LOCK_S] > LOCK_HOLD_S:
        state = STATE_LOCKED
    else:
        state = STATE_CONVERGING
    m[A + ST_STATE] = state


@njit(cache=True)
def _axis_main(m, a, S, A, SP, AP, P, G, taps, tach_state, omega, pulse, dt):
    """Second pass for one axis: reference, output, update, guard, output stage; returns volts.

    ``SP``/``AP`` are the settings and state rows of the same-plane partner axis (MIMO sync).
    """
    en = m[S + SET_ENABLE] > 0.5
    algo = int(m[S + SET_ALGORITHM])
    force = _force_error(m, S, A)
    mode = 1 if force else 0
    e = m[A + _E]
    tach_ok = tach_state == TACH_LOCKED
    ok_set, fault_now, clamp_v, slew_step, fade_step, mu, leak, hmask = \
        _axis_limits(m, S, A, P, en, algo, tach_state, dt)
    keep = 1.0 - leak
    normalise = m[S + SET_NORMALISE] > 0.5
    f1 = omega / (2.0 * math.pi)
    if algo != ALGO_PAPER and m[S + SET_MU_PER_REV] > 0.0:
        # the same noise averaging per revolution at low speed (eq. 12 itself keeps its μ)
        mr = m[S + SET_MU_PER_REV] * f1 * dt
        if mr < mu:
            mu = mr
    k1 = _lowest_harmonic(hmask)
    sched_mimo = -1.0     # the schedule's plane form (−1: no schedule, SET_MIMO as set)
    pa = a + 2 if a < 2 else a - 2
    if algo == ALGO_SYNC and ok_set and m[S + SET_CONVERGE_S] > 0.0:
        mu, sched_mimo = _scheduled_mu(m, a, pa, S, A, SP, AP, P, G, mode, force, hmask, k1 * f1, dt)
    g_re, g_im = _model_gain(m, a, A, P, G, mode, k1 * f1)
    m[A + ST_PATH_RE] = g_re
    m[A + ST_PATH_IM] = g_im
    if m[S + SET_ERROR] == 2.0 and m[A + _MODE_T] < AUTO_SOFT_S and m[A + ST_MODE] != MODE_LIMIT:
        mu *= AUTO_SOFT_MU    # just after an auto mode change: a soft transition
    m[A + ST_MU] = mu

    running = en and m[A + _LATCH] == 0.0 and fault_now == 0 and tach_ok and m[G + G_HOLD] == 0.0
    gain = K._fade_gain(m[A + ST_FADE], running, fade_step)
    cap = m[G + G_FADE_CAP]
    if gain > cap:            # the daemon's cap after a board watchdog trip (Bank.cap_fade)
        gain = cap
    m[A + ST_FADE] = gain
    # frozen while a re-convergence block measures, except the one after lift-off (bank_shed)
    adapting = running and gain >= 1.0 and math.isfinite(e) and \
        (m[A + _SH_K] == 0.0 or m[A + _SH_LIVE] != 0.0) and m[A + _SH_RETRY] < 2.0

    if algo != ALGO_SYNC:
        y, wn2, sat_now = _fir_pass(m, a, S, A, P, G, algo, mode, hmask, taps, pulse, omega, dt, k1,
                                    g_re, g_im, clamp_v, mu, keep, normalise, adapting, e)
    else:
        y, wn2, sat_now = _sync_pass(m, a, pa, S, A, SP, AP, P, G, mode, force, hmask, taps, omega,
                                     dt, k1, g_re, g_im, clamp_v, mu, keep, normalise, adapting, e,
                                     sched_mimo)
    wn = math.sqrt(wn2)
    m[A + ST_WEIGHT_NORM] = wn
    saturated = _guard(m, S, A, en, ok_set, running, wn, y, sat_now, dt)

    # ---- output stage -----------------------------------------------------------------------
    if math.isfinite(y):
        m[A + _YHOLD] = y
    else:
        y = m[A + _YHOLD]
    if m[A + _LATCH] != 0.0 and running:
        # tripped this tick: start fading now
        gain = K._fade_gain(gain, False, fade_step)
        m[A + ST_FADE] = gain
    o = K._output_stage(y, m[A + _OUT], gain, clamp_v, slew_step)
    m[A + _OUT] = o
    m[A + ST_CORRECTION_V] = o
    if m[G + G_LOOKAHEAD] != 0.0:
        _ahead(m, a, S, A, G, algo, hmask, taps, running and m[A + _LATCH] == 0.0, gain, fade_step,
               cap, m[G + G_FADE_CAP_STEP], clamp_v, slew_step, o, omega, dt)
    _axis_state(m, A, en, fault_now, adapting, saturated, dt)
    return o
