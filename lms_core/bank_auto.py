"""Automatic force mode (error = auto): per bearing, the error in use switches between the
sensor (displacement), the control voltage (force) and the orbit limit, from estimates of the
1× correction each mode needs (docs/lms.md, "Force mode, automatic").

Owns: :func:`_auto_modes` (once per tick, before the errors are formed) and its estimates, the
per-axis columns ``_AM_*``, ``_MODE_T``, ``ST_MODE``, ``ST_HEADROOM``, ``ST_ORBIT_MARGIN``, and
:func:`_force_error` (which signal an axis's error is, read by every pass).  RT-safe jitted
kernels on the bank's flat block (offsets from :mod:`lms_core.bank_layout`).

May import: numba, :mod:`lms_core.bank_layout`, :mod:`lms_core.bank_tuning`,
:mod:`lms_core.kernels`, :mod:`lms_core.path` (``gain_at``).
"""

from __future__ import annotations

import math

from numba import njit

from lms_core.bank_layout import (_AM_CONF, _AM_F, _AM_G, _AM_NEED, _AM_ORBF, _AM_PSD, _AM_PSF,
                                  _AM_VER, _DCF, _DCS, _DFIM, _DFRE, _DSIM, _DSRE, _LOCK_S, _MODE_T,
                                  _PBASE, _PFAST, _PSLOW, _SET_OK, _SH_K, _w_sync, ALGO_SYNC,
                                  G_PATHVER, MODE_DISPLACEMENT, MODE_FORCE, MODE_LIMIT, N_SETTINGS,
                                  SET_ALGORITHM, SET_CLAMP_V, SET_ENABLE, SET_ERROR,
                                  SET_ORBIT_LIMIT_V, ST_FADE, ST_HEADROOM, ST_MODE, ST_ORBIT_MARGIN)
from lms_core.bank_tuning import (AUTO_CONFIRM_S, AUTO_DWELL_S, AUTO_OFF_FRAC, AUTO_ON_FRAC,
                                  GAIN_REUSE_REL, LIMIT_BACK_FRAC, TAU_SLOW_S)
from lms_core.kernels import _hyp
from lms_core.path import gain_at


@njit(cache=True)
def _force_error(m, S, A):
    """True when the axis's error is the control voltage: error = force, or auto in force mode."""
    er = m[S + SET_ERROR]
    return er == 1.0 or (er == 2.0 and m[A + ST_MODE] == MODE_FORCE)


@njit(cache=True)
def _auto_power(m, A, vs, vc, dt):
    """The slow power of the sensor's and the control voltage's AC parts (both, whatever the
    error in use): the growth guard's baseline is re-taken from them at a mode change."""
    b = dt / TAU_SLOW_S
    if math.isfinite(vs):
        d = vs - m[A + _DCS]
        m[A + _AM_PSD] += b * (d * d - m[A + _AM_PSD])
    if math.isfinite(vc):
        d = vc - m[A + _DCF]
        m[A + _AM_PSF] += b * (d * d - m[A + _AM_PSF])


@njit(cache=True)
def _auto_row(m, A, a, pa, P, G, f1):
    """This axis's row of its plane's 1× table, both modes (cached while the speed stays within
    GAIN_REUSE_REL and the table is the same)."""
    if abs(m[A + _AM_F] - f1) > GAIN_REUSE_REL * f1 or m[A + _AM_VER] != m[G + G_PATHVER]:
        for mode in range(2):
            r, i = gain_at(m, P, mode, a, a, f1)
            m[A + _AM_G + 4 * mode] = r
            m[A + _AM_G + 4 * mode + 1] = i
            r, i = gain_at(m, P, mode, a, pa, f1)
            m[A + _AM_G + 4 * mode + 2] = r
            m[A + _AM_G + 4 * mode + 3] = i
        m[A + _AM_F] = f1
        m[A + _AM_VER] = m[G + G_PATHVER]


@njit(cache=True)
def _settle2(a11, a12, b1, a21, a22, b2, two):
    """The correction change ``Δu`` that zeroes the two error phasors ``b + A·Δu`` (``two``:
    both rows; else the first row alone with Δu₂ = 0, or both per axis when A is nearly
    singular)."""
    if two:
        det = a11 * a22 - a12 * a21
        if abs(det) > 1e-6 * abs(a11 * a22):
            return (a12 * b2 - a22 * b1) / det, (a21 * b1 - a11 * b2) / det
    return (-b1 / a11 if abs(a11) > 1e-15 else 0j), 0j


@njit(cache=True)
def _auto_axis(m, S, A, Sp, Ap, taps, partner):
    """The estimates of one axis against its same-plane partner (1x with 2x, 1y with 2y: the
    bearings are coupled, an imbalance at bearing 1 moves bearing 2 too), from the 1×
    demodulators (phasors D of the sensor, F of the control voltage, the sync weight's
    convention x = Re(X·e^{jθ})) and the plane's table at 1×.  The partner (``partner``: it runs
    sync and is on) keeps its own error at zero in its present mode; this axis:

    - in displacement mode would need the correction ``W·fade + Δu`` with ``D + Ĝ_d·Δu = 0``
      (exact once converged: D → 0), over ``clamp_v`` → ``_AM_NEED``, ``ST_HEADROOM`` = 1 − that;
    - in force mode (``F + Ĝ_f·Δu = 0``) would leave the orbit ``|D + Ĝ_d·Δu|`` → ``_AM_ORBF``.
    RT-safe."""
    g = A + _AM_G
    gp = Ap + _AM_G
    dO = complex(m[g], m[g + 1])          # displacement row: own, partner's correction
    dP = complex(m[g + 2], m[g + 3])
    fO = complex(m[g + 4], m[g + 5])
    fP = complex(m[g + 6], m[g + 7])
    force_p = _force_error(m, Sp, Ap)
    k = 4 if force_p else 0               # the partner's row in its present mode
    pO = complex(m[gp + k], m[gp + k + 1])        # partner's own correction
    pP = complex(m[gp + k + 2], m[gp + k + 3])    # this axis's correction
    if force_p:
        ep = complex(m[Ap + _DFRE], m[Ap + _DFIM])
    else:
        ep = complex(m[Ap + _DSRE], m[Ap + _DSIM])
    D = complex(m[A + _DSRE], m[A + _DSIM])
    F = complex(m[A + _DFRE], m[A + _DFIM])
    so = A + _w_sync(taps)
    W = complex(m[so], m[so + 1]) * m[A + ST_FADE]
    # rows: (this axis's error, coefficients of (Δu_this, Δu_partner)), (partner's error ...)
    u1, u2 = _settle2(dO, dP, D, pP, pO, ep, partner)
    clamp = m[S + SET_CLAMP_V]
    r = abs(W + u1) / clamp if clamp > 0.0 else math.nan
    m[A + _AM_NEED] = r
    m[A + ST_HEADROOM] = 1.0 - r
    u1, u2 = _settle2(fO, fP, F, pP, pO, ep, partner)
    m[A + _AM_ORBF] = abs(D + dO * u1 + dP * u2)


@njit(cache=True)
def _auto_estimates(m, O_S, O_A, axl, i, j, P, G, taps, f1, tach_ok):
    """The estimates of the plane of axes ``i`` and ``j`` (``j`` < 0: no partner), see
    :func:`_auto_axis`; ``ST_ORBIT_MARGIN`` = 1 − |D|/orbit_limit_v on every axis (RT-safe)."""
    Si = O_S + i * N_SETTINGS
    Ai = O_A + i * axl
    have_j = j >= 0
    Sj = O_S + (j if have_j else i) * N_SETTINGS
    Aj = O_A + (j if have_j else i) * axl
    for S, A in ((Si, Ai), (Sj, Aj)):
        lim = m[S + SET_ORBIT_LIMIT_V]
        d = _hyp(m[A + _DSRE], m[A + _DSIM])
        m[A + ST_ORBIT_MARGIN] = 1.0 - d / lim if lim > 0.0 else math.nan
        m[A + ST_HEADROOM] = math.nan
        m[A + _AM_NEED] = math.nan
        m[A + _AM_ORBF] = math.nan
    if not (tach_ok and f1 > 0.0):
        return
    sync_i = int(m[Si + SET_ALGORITHM]) == ALGO_SYNC
    sync_j = have_j and int(m[Sj + SET_ALGORITHM]) == ALGO_SYNC
    _auto_row(m, Ai, i, j if have_j else i, P, G, f1)
    if have_j:
        _auto_row(m, Aj, j, i, P, G, f1)
    # a partner takes part when it adapts (or is about to: enabled) a synchronous correction
    on_i = sync_i and m[Si + SET_ENABLE] > 0.5
    on_j = sync_j and m[Sj + SET_ENABLE] > 0.5
    if sync_i:
        _auto_axis(m, Si, Ai, Sj, Aj, taps, have_j and on_j)
    if sync_j:
        _auto_axis(m, Sj, Aj, Si, Ai, taps, on_i)


@njit(cache=True)
def _auto_switch(m, S, A, mode):
    """Change an axis's mode.  The weights carry on (the correction is continuous: bumpless);
    the growth guard's baseline is re-taken from the new error signal's power, the lock test
    restarts."""
    m[A + ST_MODE] = mode
    m[A + _MODE_T] = 0.0
    m[A + _AM_CONF] = 0.0
    p = m[A + _AM_PSF] if mode == MODE_FORCE else m[A + _AM_PSD]
    m[A + _PFAST] = p
    m[A + _PSLOW] = p
    m[A + _PBASE] = p
    m[A + _LOCK_S] = 0.0


@njit(cache=True)
def _auto_modes(m, n, axl, O_S, O_A, P, G, taps, omega, tach_ok, dt):
    """Once per tick, before the error is formed: the estimates of every axis, then per bearing
    (1x with 1y, 2x with 2y) the mode of its axes with error = auto (RT-safe)."""
    f1 = omega / (2.0 * math.pi)
    for i in range(2 if n > 2 else n):
        _auto_estimates(m, O_S, O_A, axl, i, i + 2 if i + 2 < n else -1, P, G, taps, f1, tach_ok)
    for b in range(0, n, 2):
        need = -1.0
        orb = -1.0
        orbf = -1.0
        cur = -1.0
        t = 0.0
        for a in range(b, min(b + 2, n)):
            S = O_S + a * N_SETTINGS
            A = O_A + a * axl
            lim = m[S + SET_ORBIT_LIMIT_V]
            rn = m[A + _AM_NEED]
            ro = 1.0 - m[A + ST_ORBIT_MARGIN]
            rf = m[A + _AM_ORBF] / lim if lim > 0.0 else math.nan
            auto = m[S + SET_ERROR] == 2.0 and m[A + _SET_OK] != 0.0
            if not auto:
                er = m[S + SET_ERROR]
                m[A + ST_MODE] = er if (er == 0.0 or er == 1.0) else 0.0
                continue
            m[A + _MODE_T] += dt
            if cur < 0.0:
                cur = m[A + ST_MODE]
                t = m[A + _MODE_T]
            if math.isfinite(rn) and rn > need:
                need = rn
            if math.isfinite(ro) and ro > orb:
                orb = ro
            if math.isfinite(rf) and rf > orbf:
                orbf = rf
        if cur < 0.0 or not tach_ok or need < 0.0:
            continue          # no auto axis here, or no estimate (tach not locked): hold the mode
        # the condition for a (non-urgent) change, and how long it has held
        if cur == MODE_DISPLACEMENT:
            want = need >= AUTO_ON_FRAC
        elif cur == MODE_FORCE:
            want = need <= AUTO_OFF_FRAC
        else:
            want = need <= AUTO_OFF_FRAC or (orbf >= 0.0 and orbf <= LIMIT_BACK_FRAC)
        conf = 0.0
        block = False
        for a in range(b, min(b + 2, n)):
            A = O_A + a * axl
            m[A + _AM_CONF] = m[A + _AM_CONF] + dt if want else 0.0
            conf = m[A + _AM_CONF]
            block = block or m[A + _SH_K] > 0.0
        # a non-urgent change waits while a re-convergence block measures this bearing's error
        # (_shed_tick: a block that sees the error signal change is dropped, its step lost)
        ok = want and conf >= AUTO_CONFIRM_S and t >= AUTO_DWELL_S and not block
        new = cur
        if cur == MODE_DISPLACEMENT:
            if ok:
                new = MODE_LIMIT if orbf >= 1.0 else MODE_FORCE
        elif cur == MODE_FORCE:
            if orb >= 1.0:
                new = MODE_LIMIT                  # at once: the orbit is the touchdown margin
            elif ok:
                new = MODE_DISPLACEMENT
        elif ok:
            new = MODE_DISPLACEMENT if need <= AUTO_OFF_FRAC else MODE_FORCE
        if new != cur:
            for a in range(b, min(b + 2, n)):
                S = O_S + a * N_SETTINGS
                A = O_A + a * axl
                if m[S + SET_ERROR] == 2.0 and m[A + _SET_OK] != 0.0:
                    _auto_switch(m, S, A, new)
        else:
            # keep the bearing's axes on one mode (an axis just set to auto joins its partner)
            for a in range(b, min(b + 2, n)):
                S = O_S + a * N_SETTINGS
                A = O_A + a * axl
                if m[S + SET_ERROR] == 2.0 and m[A + _SET_OK] != 0.0 and m[A + ST_MODE] != cur:
                    _auto_switch(m, S, A, cur)
