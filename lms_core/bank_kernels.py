"""The bank's entry kernels: one tick of the whole bank, and the settings copy and reset, each
one jitted call on the flat block (``Bank.tick``/``step``/``apply``/``reset`` bind them).

Owns: the order of a tick (tach, trig tables, lead, automatic modes, the first pass of every
axis, re-convergence, the second pass of every axis), the settings check
(:func:`_settings_ok`, also used off the loop by ``validate_settings``) and the axis reset.
RT-safe: no allocation.

May import: numba, :mod:`drivers.sample` (the sample layout), :mod:`lms_core.bank_layout`,
:mod:`lms_core.bank_axis`, :mod:`lms_core.bank_auto`, :mod:`lms_core.bank_shed`,
:mod:`lms_core.bank_ahead`, :mod:`lms_core.tach`, :mod:`lms_core.kernels` (``_zero_fields``).
"""

from __future__ import annotations

import math

from numba import njit

from drivers.sample import CONTROL, N_AXES, SAMPLE_LEN, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES
from lms_core.bank_ahead import _lead_table
from lms_core.bank_auto import _auto_modes
from lms_core.bank_axis import _axis_main, _axis_pre
from lms_core.bank_layout import (_AXIS_RESET, _M_AXLEN, _M_N, _M_OAX, _M_OG, _M_OIO, _M_OPATH,
                                  _M_OSET, _SET_OK, _W0, AHEAD, G_COS, G_FADE_CAP, G_FADE_CAP_STEP,
                                  G_HORIZON, G_LEAD, G_LOOKAHEAD, G_RCOS, G_ROT, G_RSIN, G_SIN,
                                  G_TAPS, G_TICKS, MAX_HARMONICS, N_SETTINGS, SET_ALGORITHM,
                                  SET_CLAMP_V, SET_CONVERGE_S, SET_DISP_LIMIT_V, SET_ERROR,
                                  SET_ERROR_SCALE, SET_FADE_S, SET_GROWTH_LIMIT, SET_HARMONICS,
                                  SET_LEAK, SET_MIMO, SET_MU, SET_MU_PER_REV, SET_NLMS_EPS,
                                  SET_ORBIT_LIMIT_V, SET_PATH_MODEL, SET_REFERENCE, SET_SAT_FAULT_S,
                                  SET_SLEW_V_PER_S, SET_WEIGHT_LIMIT)
from lms_core.bank_shed import _shed_tick
from lms_core.kernels import _zero_fields
from lms_core.tach import C_DT, TACH_LOCKED, TS_ANGLE, TS_OMEGA, TS_PULSE, TS_STATE, tach_tick


@njit(cache=True)
def _settings_ok(m, S):
    """True when the settings row at ``m[S:S+N_SETTINGS]`` is usable."""
    mu = m[S + SET_MU]
    if not (mu >= 0.0 and mu < 1e12):
        return False
    if not (m[S + SET_LEAK] >= 0.0 and m[S + SET_LEAK] < 1.0):
        return False
    if not (m[S + SET_CLAMP_V] > 0.0 and m[S + SET_CLAMP_V] < 1e6):
        return False
    if not (m[S + SET_SLEW_V_PER_S] > 0.0 and m[S + SET_SLEW_V_PER_S] < 1e12):
        return False
    if not (m[S + SET_FADE_S] >= 0.0 and m[S + SET_FADE_S] < 1e6):
        return False
    a = m[S + SET_ALGORITHM]
    if not (a == 0.0 or a == 1.0 or a == 2.0):
        return False
    r = m[S + SET_REFERENCE]
    if not (r == 0.0 or r == 1.0 or r == 2.0 or r == 3.0):
        return False
    er = m[S + SET_ERROR]
    if not (er == 0.0 or er == 1.0 or (er == 2.0 and a == 2.0)):
        return False          # auto needs the sync canceller (its weight is the 1× correction)
    if not (m[S + SET_ORBIT_LIMIT_V] > 0.0 and m[S + SET_ORBIT_LIMIT_V] < 1e6):
        return False
    h = m[S + SET_HARMONICS]
    if not (h >= 1.0 and h <= 255.0 and h == math.floor(h)):
        return False
    if not (m[S + SET_GROWTH_LIMIT] > 1.0 and m[S + SET_GROWTH_LIMIT] < 1e12):
        return False
    if not (m[S + SET_WEIGHT_LIMIT] > 0.0 and m[S + SET_WEIGHT_LIMIT] < 1e300):
        return False
    if not (m[S + SET_SAT_FAULT_S] >= 0.0 and m[S + SET_SAT_FAULT_S] < 1e12):
        return False
    if not (m[S + SET_NLMS_EPS] > 0.0 and m[S + SET_NLMS_EPS] < 1e12):
        return False
    if not (m[S + SET_PATH_MODEL] == 0.0 or m[S + SET_PATH_MODEL] == 1.0):
        return False
    if not (m[S + SET_ERROR_SCALE] > 0.0 and m[S + SET_ERROR_SCALE] < 1e12):
        return False
    if not (m[S + SET_MIMO] == 0.0 or m[S + SET_MIMO] == 1.0):
        return False
    if not (m[S + SET_MU_PER_REV] >= 0.0 and m[S + SET_MU_PER_REV] < 1e12):
        return False
    if not (m[S + SET_DISP_LIMIT_V] > 0.0 and m[S + SET_DISP_LIMIT_V] < 1e12):
        return False
    if not (m[S + SET_CONVERGE_S] >= 0.0 and m[S + SET_CONVERGE_S] < 1e6):
        return False
    return True


@njit(cache=True)
def _axis_reset(m, A, axl):
    """Zero the weights and reference histories, clear latched faults (RT-safe)."""
    for i in range(_W0, axl):
        m[A + i] = 0.0
    _zero_fields(m, A, _AXIS_RESET)


@njit(cache=True, inline="always")
def _trig_tables(m, G, theta, omega, dt):
    """cos/sin of kθ and of k·ω·dt (the per-period rotation), k = 1..MAX_HARMONICS, into
    G_COS/G_SIN/G_RCOS/G_RSIN by the angle-sum recurrence; returns ``(cos θ, sin θ, cos ω·dt)``."""
    c1 = math.cos(theta)
    s1 = math.sin(theta)
    r1 = math.cos(omega * dt)
    q1 = math.sin(omega * dt)
    ck = c1
    sk = s1
    rk = r1
    qk = q1
    for k in range(MAX_HARMONICS):
        m[G + G_COS + k] = ck
        m[G + G_SIN + k] = sk
        m[G + G_RCOS + k] = rk
        m[G + G_RSIN + k] = qk
        ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        rk, qk = rk * r1 - qk * q1, qk * r1 + rk * q1
    return c1, s1, r1


@njit(cache=True, inline="always")
def _set_lead(m, G, theta, omega, dt):
    """The lead of this tick's look-ahead rows: 1, or with a horizon H > AHEAD, H − 3 on odd
    ticks (and then the lead table for it)."""
    hz = int(m[G + G_HORIZON])
    lead = 1
    if hz > AHEAD and (int(m[G + G_TICKS]) & 1) == 1:
        lead = hz - AHEAD + 1
        _lead_table(m, G, theta, omega, dt, lead)
    m[G + G_LEAD] = lead


@njit(cache=True)
def _bank_tick(m, sample, out):
    """One tick of the whole bank held in the flat block ``m`` (RT-safe: no allocation).

    ``m`` = header (offsets), settings rows, per-axis state rows, globals ``g`` (tach state,
    trig table), secondary-path table; every access is an offset into it, so one call costs
    one dispatch of three arrays and no view construction.
    """
    n = int(m[_M_N])
    axl = int(m[_M_AXLEN])
    O_S = int(m[_M_OSET])
    O_A = int(m[_M_OAX])
    G = int(m[_M_OG])
    P = int(m[_M_OPATH])
    dt = m[G + C_DT]
    taps = int(m[G + G_TAPS])
    tach_tick(m, G, sample[TACH], sample[TACH_EDGE_AGE], sample[TACH_EDGES])
    tstate = int(m[G + TS_STATE])
    theta = m[G + TS_ANGLE]
    omega = m[G + TS_OMEGA]
    pulse = m[G + TS_PULSE]
    tach_ok = tstate == TACH_LOCKED
    c1, s1, r1 = _trig_tables(m, G, theta, omega, dt)
    if m[G + G_LOOKAHEAD] != 0.0:
        _set_lead(m, G, theta, omega, dt)
    _auto_modes(m, n, axl, O_S, O_A, P, G, taps, omega, tach_ok, dt)
    for a in range(n):
        _axis_pre(m, O_S + a * N_SETTINGS, O_A + a * axl, sample[SENSOR + a], sample[CONTROL + a],
                  c1, s1, tach_ok, dt)
    _shed_tick(m, n, O_S, O_A, axl, G, P, taps, tach_ok, c1, s1, omega, dt)
    for a in range(n):
        p = a + 2 if a < 2 else a - 2
        if p >= n:
            p = a
        out[a] = _axis_main(m, a, O_S + a * N_SETTINGS, O_A + a * axl, O_S + p * N_SETTINGS,
                            O_A + p * axl, P, G, taps, tstate, omega, pulse, dt)
    m[G + G_ROT] = r1 if (tach_ok and m[G + G_LOOKAHEAD] != 0.0) else math.nan
    m[G + G_TICKS] += 1.0
    cap = m[G + G_FADE_CAP]
    if cap < 1.0:             # Bank.cap_fade: the cap rises back to 1
        cap += m[G + G_FADE_CAP_STEP]
        m[G + G_FADE_CAP] = cap if cap < 1.0 else 1.0


@njit(cache=True)
def _bank_step(m):
    """:func:`_bank_tick` on the block's own sample buffer and output (RT-safe).  One array
    argument instead of three: each array argument costs the numba dispatcher ~0.15 µs per call,
    about a sixth of a whole four-axis tick."""
    o = int(m[_M_OIO])
    _bank_tick(m, m[o:o + SAMPLE_LEN], m[o + SAMPLE_LEN:o + SAMPLE_LEN + N_AXES])


@njit(cache=True)
def _bank_apply(m, new):
    """Copy a settings block in and validate each row once (RT-safe)."""
    n = int(m[_M_N])
    axl = int(m[_M_AXLEN])
    O_S = int(m[_M_OSET])
    O_A = int(m[_M_OAX])
    for a in range(n):
        for c in range(N_SETTINGS):
            m[O_S + a * N_SETTINGS + c] = new[a, c]
        m[O_A + a * axl + _SET_OK] = 1.0 if _settings_ok(m, O_S + a * N_SETTINGS) else 0.0


@njit(cache=True)
def _bank_reset(m, axis):
    """Reset one axis (``axis`` >= 0) or all of them (RT-safe)."""
    n = int(m[_M_N])
    axl = int(m[_M_AXLEN])
    O_A = int(m[_M_OAX])
    for a in range(n):
        if axis < 0 or a == axis:
            _axis_reset(m, O_A + a * axl, axl)
