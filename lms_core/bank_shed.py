"""Re-convergence after a sudden imbalance change (mass shed, tool change; docs/lms.md, "After
a mass shed"): detect the step in the error, measure the new 1× error phasor over whole
revolutions, take one full plane-inverse step of the 1× weights; when the rotor touched down
during that measurement, that plane gives no step (the other, uncoupled, does), and each plane
measures again once it has lifted off and steps from there.  Until then a pressed plane's
weights stay on W = r·W₀ (one imbalance, one rotating vector): r the levitated plane's change
of imbalance, or, both planes pressed, one r adapted on the backup bearing; a plane that
touches down again after its step waits for a new lift-off the same way.

Owns: :func:`_shed_tick` (once per tick, between the first pass that forms the errors and the
second that updates), the per-axis columns ``_SH_*`` and ``_EAC``'s use as the innovation,
the state RECONVERGING's timer.  RT-safe jitted kernels on the bank's flat block.

May import: numba, :mod:`lms_core.bank_layout`, :mod:`lms_core.bank_tuning`,
:mod:`lms_core.bank_auto` (``_force_error``), :mod:`lms_core.kernels`, :mod:`lms_core.path`.
"""

from __future__ import annotations

import math

from numba import njit

from lms_core.bank_auto import _force_error
from lms_core.bank_layout import (_CLAMPFRAC, _DC0, _EAC, _LATCH, _PSLOW, _SET_OK, _SH_AGE,
                                  _SH_COUNT, _SH_EI, _SH_ER, _SH_K, _SH_LIVE, _SH_MODE, _SH_N,
                                  _SH_OVER, _SH_RETRY, _SH_T, _SH_TDN, _SH_W0I, _SH_W0R, _SH_WI,
                                  _SH_WR, _TD_COUNT, _TD_NOW, _TD_S, _VS, _w_sync, ALGO_SYNC, G_HOLD, MAX_HARMONICS,
                                  N_SETTINGS, SET_ALGORITHM, SET_CLAMP_V, SET_CONVERGE_S,
                                  SET_DISP_LIMIT_V, SET_ENABLE, SET_HARMONICS, SET_NORMALISE, ST_FADE, ST_MU,
                                  ST_ON_S, ST_PATH_IM, ST_PATH_RE, _E)
from lms_core.bank_tuning import (SHED_ARM_S, SHED_BLOCK_S, SHED_EVENT_S, SHED_FLOOR_V, SHED_K,
                                  SHED_RATIO_MIN, SHED_TICKS, TD_BLOCK_FRAC, TD_HOLD_S, TD_MAX_S)
from lms_core.kernels import _hyp, _phase_correction
from lms_core.path import gain_at


@njit(cache=True)
def _shed_armed(m, S, A, G, tach_ok):
    """The re-convergence detector runs on this axis: sync with the convergence schedule
    (converge_s > 0), 1× in the mask, enabled, valid, not faulted, faded in, on ≥ SHED_ARM_S,
    tach locked, no link hold."""
    return (tach_ok and m[S + SET_ENABLE] > 0.5 and int(m[S + SET_ALGORITHM]) == ALGO_SYNC
            and m[A + _SET_OK] != 0.0 and m[A + _LATCH] == 0.0 and m[S + SET_CONVERGE_S] > 0.0
            and (int(m[S + SET_HARMONICS]) & 1) == 1 and m[A + ST_FADE] >= 1.0
            and m[A + ST_ON_S] >= SHED_ARM_S and m[G + G_HOLD] == 0.0)


@njit(cache=True)
def _shed_step(m, A, taps, clamp_v, dr, di):
    """Add ``dr + j·di`` to the 1× sync weight of the axis at ``A``, then project the weights
    into the clamp (Σ|W_k| ≤ clamp_v) as the saturation rule does; a step that fits clears the
    clamp history (``_CLAMPFRAC``: state ``saturated``) (RT-safe)."""
    if not (math.isfinite(dr) and math.isfinite(di)):
        return
    so = A + _w_sync(taps)
    m[so] += dr
    m[so + 1] += di
    amp = 0.0
    for k in range(MAX_HARMONICS):
        amp += _hyp(m[so + 2 * k], m[so + 2 * k + 1])
    if amp > clamp_v:
        sc = clamp_v / amp
        for i in range(2 * MAX_HARMONICS):
            m[so + i] *= sc
    else:
        # the step measured the need and it fits: the ticks the weights spent at the clamp
        # before it (frozen there while a block measured) say nothing of saturation now
        m[A + _CLAMPFRAC] = 0.0


@njit(cache=True, inline="always")
def _shed_touchdown(m, S, A, dt):
    """Touchdown inside an event: a tick with the sensor past ``disp_limit_v`` from its value at
    enable is a touchdown tick (``_TD_NOW``: the sync update takes the contact path's direction,
    :func:`lms_core.bank_sync._sync_pass`); state TOUCHDOWN until TD_HOLD_S after the last one
    (counted once per entry); the event lasts while the touchdown does, at most TD_MAX_S from
    its detection.  Outside an event nothing here is set."""
    if m[A + _SH_T] <= 0.0:
        m[A + _TD_NOW] = 0.0
        m[A + _TD_S] = 0.0
        return
    m[A + _SH_AGE] += dt
    v = m[A + _VS]
    over = math.isfinite(v) and abs(v - m[A + _DC0]) > m[S + SET_DISP_LIMIT_V]
    if over:
        if m[A + _TD_S] <= 0.0:
            m[A + _TD_COUNT] += 1.0
        m[A + _TD_NOW] = 1.0
        m[A + _TD_S] = TD_HOLD_S
        if m[A + _SH_AGE] < TD_MAX_S and m[A + _SH_T] < TD_HOLD_S:
            m[A + _SH_T] = TD_HOLD_S
    else:
        m[A + _TD_NOW] = 0.0
        m[A + _TD_S] = max(0.0, m[A + _TD_S] - dt)


@njit(cache=True, inline="always")
def _shed_detect(m, n, O_S, O_A, axl, G, tach_ok, dt):
    """Count down the events in progress and run the innovation test on every armed axis;
    True when one of them saw SHED_TICKS ticks over the threshold in a row."""
    trigger = False
    for a in range(n):
        S = O_S + a * N_SETTINGS
        A = O_A + a * axl
        if m[A + _SH_T] > 0.0:
            m[A + _SH_T] = max(0.0, m[A + _SH_T] - dt)
        _shed_touchdown(m, S, A, dt)
        if not _shed_armed(m, S, A, G, tach_ok):
            m[A + _SH_OVER] = 0.0
            m[A + _SH_K] = 0.0
            continue
        if m[A + _SH_K] == 0.0 and m[A + _SH_T] <= 0.0:
            x = abs(m[A + _EAC])
            if x > SHED_K * math.sqrt(m[A + _PSLOW]) and x > SHED_FLOOR_V:
                m[A + _SH_OVER] += 1.0
            else:
                m[A + _SH_OVER] = 0.0
            if m[A + _SH_OVER] >= SHED_TICKS:
                trigger = True
    # one rigid rotor: pressed at one bearing it swings at every sensor, so the event lasts on
    # every axis in it while any axis is in touchdown (within TD_MAX_S of the detection)
    hold = 0.0
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_AGE] < TD_MAX_S:
            hold = max(hold, m[A + _TD_S])
    if hold > 0.0:
        for a in range(n):
            A = O_A + a * axl
            if m[A + _SH_T] > 0.0 and m[A + _SH_AGE] < TD_MAX_S:
                m[A + _SH_T] = max(m[A + _SH_T], hold)
    return trigger


@njit(cache=True, inline="always")
def _block_ticks(omega, dt):
    """A measuring block's length: the whole revolutions spanning SHED_BLOCK_S, in ticks."""
    spr = 2.0 * math.pi / (omega * dt)           # samples per revolution
    revs = math.ceil(SHED_BLOCK_S / (spr * dt))
    return float(max(4, int(round(revs * spr))))


@njit(cache=True, inline="always")
def _open_block(m, S, A, nb, live):
    """Open a measuring block of ``nb`` ticks on the axis at ``A``: adaptation frozen, or
    (``live``) going on while the block also sums the weight it measures with."""
    m[A + _SH_K] = nb
    m[A + _SH_N] = nb
    m[A + _SH_ER] = 0.0
    m[A + _SH_EI] = 0.0
    m[A + _SH_WR] = 0.0
    m[A + _SH_WI] = 0.0
    m[A + _SH_LIVE] = 1.0 if live else 0.0
    m[A + _SH_TDN] = 0.0
    m[A + _SH_RETRY] = 0.0
    m[A + _SH_MODE] = 1.0 if _force_error(m, S, A) else 0.0


@njit(cache=True, inline="always")
def _shed_start(m, n, O_S, O_A, axl, G, taps, tach_ok, omega, dt):
    """An event on every armed axis at once: open a measurement block of whole revolutions
    spanning SHED_BLOCK_S (adaptation frozen), start the RECONVERGING timer, count it, keep the
    1× weight the event found (the old optimum, :func:`_shed_ratio`)."""
    nb = _block_ticks(omega, dt)
    for a in range(n):
        S = O_S + a * N_SETTINGS
        A = O_A + a * axl
        if _shed_armed(m, S, A, G, tach_ok) and m[A + _SH_K] == 0.0 and m[A + _SH_T] <= 0.0:
            _open_block(m, S, A, nb, False)
            m[A + _SH_T] = SHED_EVENT_S
            m[A + _SH_AGE] = 0.0
            m[A + _SH_COUNT] += 1.0
            m[A + _SH_OVER] = 0.0
            so = A + _w_sync(taps)
            m[A + _SH_W0R] = m[so]
            m[A + _SH_W0I] = m[so + 1]


@njit(cache=True, inline="always")
def _shed_retouch(m, n, O_S, O_A, axl):
    """A plane that touches down again after its step, inside the event (within TD_MAX_S of
    the detection; no block open, no lift-off awaited), waits for a new lift-off along
    W = r·W₀ (``_SH_RETRY`` 2, :func:`_shed_contact`) and measures again then
    (:func:`_shed_liftoff`), when its weights at the detection carry the imbalance
    (Σ|W₀|² over the plane > (SHED_RATIO_MIN·clamp)²)."""
    for q in range(2):
        touch = False
        idle = True
        den = 0.0
        lim = 0.0
        for a in range(q, n, 2):
            A = O_A + a * axl
            if m[A + _SH_T] <= 0.0 or m[A + _SH_AGE] >= TD_MAX_S:
                idle = False
                break
            if m[A + _SH_K] != 0.0 or m[A + _SH_RETRY] != 0.0:
                idle = False
                break
            if m[A + _TD_NOW] != 0.0:
                touch = True
            den += m[A + _SH_W0R] ** 2 + m[A + _SH_W0I] ** 2
            lim = max(lim, SHED_RATIO_MIN * m[O_S + a * N_SETTINGS + SET_CLAMP_V])
        if touch and idle and den > lim * lim:
            for a in range(q, n, 2):
                m[O_A + a * axl + _SH_RETRY] = 2.0


@njit(cache=True, inline="always")
def _plane_clear(m, n, O_A, axl, q, rev_s):
    """No axis of plane ``q`` (x: 1x, 2x; y: 1y, 2y) has had a touchdown tick for a whole
    revolution (the pressed rotor meets the bearing once a revolution: a revolution clear is a
    lift-off)."""
    for a in range(q, n, 2):
        A = O_A + a * axl
        if m[A + _TD_S] > 0.0 and TD_HOLD_S - m[A + _TD_S] < rev_s:
            return False
    return True


@njit(cache=True, inline="always")
def _plane_can_block(m, n, O_S, O_A, axl, G, tach_ok, q, nb, dt):
    """Every axis of plane ``q`` in the event is still armed (a fault fades its correction: the
    plant a block would measure is not steady) and a block of ``nb`` ticks ends before
    TD_MAX_S from the detection."""
    for a in range(q, n, 2):
        A = O_A + a * axl
        if m[A + _SH_T] > 0.0 and (not _shed_armed(m, O_S + a * N_SETTINGS, A, G, tach_ok)
                                   or m[A + _SH_AGE] + nb * dt >= TD_MAX_S):
            return False
    return True


@njit(cache=True, inline="always")
def _shed_liftoff(m, n, O_S, O_A, axl, G, tach_ok, omega, dt):
    """Measure again once a plane is levitated: when the event's block on a plane (x: 1x, 2x;
    y: 1y, 2y) rode the backup bearing (``_SH_RETRY``) and that plane is clear
    (:func:`_plane_clear`), every axis of the plane in the event opens a new block at once, and
    so does every axis of the other plane if it is clear too and between blocks (its step, taken
    in the swing of the first block, is measured again), held in the event until it ends; the
    Newton step then maps the levitated response, which Ĝ does.  Per plane: the planes are
    uncoupled (no gyroscopics, the backup bearing per axis), and one plane still pressed must
    not keep the other from its step (the pressed one then takes the levitated one's change of
    imbalance, :func:`_shed_newton`; measured: paper 90° at 12,000 rpm shed 2.5-6 s after the
    enable, the x plane pressed at the clamp, 1x 1.5 V and 2x −1.5 V, for 0.22-0.45 s while the
    y plane waited).  A plane whose axes cannot all block (:func:`_plane_can_block`) gives up
    its retry."""
    rev_s = 2.0 * math.pi / omega
    nb = _block_ticks(omega, dt)
    go0 = False
    go1 = False
    for q in range(2):
        pending = False
        for a in range(q, n, 2):
            A = O_A + a * axl
            if m[A + _SH_RETRY] != 0.0:
                if m[A + _SH_T] <= 0.0:
                    m[A + _SH_RETRY] = 0.0       # the event is over: the LMS goes on alone
                else:
                    pending = True
        if pending and _plane_clear(m, n, O_A, axl, q, rev_s):
            if q == 0:
                go0 = True
            else:
                go1 = True
    if not (go0 or go1):
        return
    for q in range(2):
        go = go0 if q == 0 else go1
        if not go:
            # the other plane measures again with it if it is levitated, in the event, stepped
            # already (not waiting for its own lift-off) and no block is open
            idle = _plane_clear(m, n, O_A, axl, q, rev_s)
            for a in range(q, n, 2):
                A = O_A + a * axl
                if m[A + _SH_RETRY] != 0.0 or m[A + _SH_K] != 0.0:
                    idle = False
            if not idle:
                continue
        ok = _plane_can_block(m, n, O_S, O_A, axl, G, tach_ok, q, nb, dt)
        for a in range(q, n, 2):
            S = O_S + a * N_SETTINGS
            A = O_A + a * axl
            m[A + _SH_RETRY] = 0.0
            if ok and m[A + _SH_T] > 0.0:
                _open_block(m, S, A, nb, True)
                # held as an event from its detection is: SHED_EVENT_S (the step's swing is the
                # event's, not a fault), within TD_MAX_S of the detection
                hold = max((nb + 1.0) * dt, min(SHED_EVENT_S, TD_MAX_S - m[A + _SH_AGE]))
                m[A + _SH_T] = max(m[A + _SH_T], hold)


@njit(cache=True, inline="always")
def _shed_measure(m, n, O_S, O_A, axl, taps, c, sn):
    """One tick of each open block: the Hann-windowed sum of 2e·e^{−jθ}; a block whose error
    signal changed (error = auto) is dropped; a block that ends is marked −1 (step due)."""
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] > 0.0 and (1.0 if _force_error(m, O_S + a * N_SETTINGS, A) else 0.0) \
                != m[A + _SH_MODE]:
            m[A + _SH_K] = 0.0       # error = auto changed the error signal mid-block: no step
        if m[A + _SH_K] > 0.0:
            # Hann window over the block: the ring of the rigid modes (tens of Hz from 1×)
            # that the force step starts leaks ~40 dB less into the 1× phasor than a flat block
            nb = m[A + _SH_N]
            w = 1.0 - math.cos(2.0 * math.pi * (nb - m[A + _SH_K] + 0.5) / nb)
            e = m[A + _EAC] * w
            m[A + _SH_ER] += 2.0 * e * c
            m[A + _SH_EI] -= 2.0 * e * sn
            m[A + _SH_TDN] += m[A + _TD_NOW]
            if m[A + _SH_LIVE] != 0.0:
                so = A + _w_sync(taps)               # the weight this error was measured with
                m[A + _SH_WR] += w * m[so]
                m[A + _SH_WI] += w * m[so + 1]
            m[A + _SH_K] -= 1.0
            if m[A + _SH_K] == 0.0:
                m[A + _SH_K] = -1.0                  # measured this tick: step below


@njit(cache=True, inline="always")
def _plane_of(a):
    """The plane of axis ``a`` (1x, 1y, 2x, 2y): 0 for x (1x, 2x), 1 for y (1y, 2y)."""
    return a % 2


@njit(cache=True, inline="always")
def _shed_newton(m, n, O_S, O_A, axl, P, taps, omega):
    """The step of each axis whose block ended this tick: ΔW = −Ĝ⁻¹E with the plane's 2×2
    inverse where the partner measured the same error signal too, else −E/Ĝ_aa (marked −2:
    the partner still reads E this tick).  A plane whose block rode the backup bearing gives no
    step; when the other plane's block was levitated (the first block, or its block after its
    own lift-off while this one is still pressed), the pressed plane's 1× weights take that
    plane's change of imbalance, W ← r·W₀ (:func:`_shed_ratio`); with no such plane they
    start from r = 0 (W ← 0), when the weights at the detection carry the imbalance
    (Σ|W₀|² > (SHED_RATIO_MIN·clamp)²), and :func:`_shed_contact` adapts r from there."""
    f1 = omega / (2.0 * math.pi)
    # a touchdown at one bearing changes the response at every sensor of its plane (one rigid
    # rotor), so a block that rode the backup bearing (more than TD_BLOCK_FRAC of its ticks on
    # any axis of the plane) voids the plane's steps; the x and y planes are uncoupled (no
    # gyroscopics: the paper validated the axes as uncoupled), so the other plane's stand
    pressed0 = False
    pressed1 = False
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] == -1.0 and m[A + _SH_TDN] > TD_BLOCK_FRAC * m[A + _SH_N]:
            if _plane_of(a) == 0:
                pressed0 = True
            else:
                pressed1 = True
    # the levitated plane's change of imbalance, r = Σ conj(W₀)·W_new / Σ |W₀|² over its axes
    # that step this tick, W₀ the weight at the detection, W_new where the step lands (least
    # squares: the axes with the larger weights weigh more)
    rnum = 0j
    rden = 0.0
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] != -1.0:
            continue
        if (pressed0 if _plane_of(a) == 0 else pressed1):
            continue
        S = O_S + a * N_SETTINGS
        mode = int(m[A + _SH_MODE])              # the error the block measured (auto: its mode)
        ea = complex(m[A + _SH_ER], m[A + _SH_EI]) / m[A + _SH_N]
        p = a + 2 if a < 2 else a - 2
        AP = O_A + p * axl
        r, i = gain_at(m, P, mode, a, a, f1)
        gaa = complex(r, i)
        dw = 0j
        done = False
        if p < n and (m[AP + _SH_K] == -1.0 or m[AP + _SH_K] == -2.0) \
                and m[AP + _SH_MODE] == m[A + _SH_MODE]:
            ep = complex(m[AP + _SH_ER], m[AP + _SH_EI]) / m[AP + _SH_N]
            r, i = gain_at(m, P, mode, a, p, f1)
            gap = complex(r, i)
            r, i = gain_at(m, P, mode, p, a, f1)
            gpa = complex(r, i)
            r, i = gain_at(m, P, mode, p, p, f1)
            gpp = complex(r, i)
            det = gaa * gpp - gap * gpa
            if abs(det) > 1e-15:
                dw = -(gpp * ea - gap * ep) / det
                done = True
        if not done and abs(gaa) > 1e-15:
            dw = -ea / gaa
        m[A + _SH_K] = -2.0                          # stepped (the partner reads E until the end)
        so = A + _w_sync(taps)
        if m[A + _SH_LIVE] != 0.0:
            # the block adapted while it measured: E is the error of the weight's Hann-weighted
            # mean W̄ over it (to first order; the path is linear), so the step lands at
            # W̄ − Ĝ⁻¹E whatever the LMS did meanwhile (every axis of the plane likewise)
            nb = m[A + _SH_N]
            dw += complex(m[A + _SH_WR] / nb - m[so], m[A + _SH_WI] / nb - m[so + 1])
            m[A + _SH_LIVE] = 0.0
        if math.isfinite(dw.real) and math.isfinite(dw.imag):
            # the change of imbalance this plane measured: from the old optimum (the weight at
            # the detection) to where the step lands
            w0 = complex(m[A + _SH_W0R], m[A + _SH_W0I])
            rnum += w0.conjugate() * (complex(m[so], m[so + 1]) + dw)
            rden += w0.real * w0.real + w0.imag * w0.imag
        clamp_v = m[S + SET_CLAMP_V]
        _shed_step(m, A, taps, clamp_v, dw.real, dw.imag)
    w0den = 0.0
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] == -1.0:
            w0den += m[A + _SH_W0R] ** 2 + m[A + _SH_W0I] ** 2
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] != -1.0:
            continue
        # measured on the backup bearing: not the levitated response Ĝ maps; no Newton step;
        # until lift-off (then a new block) the weights stay on W = r·W₀ (_shed_contact) when
        # the weights at the detection carry the imbalance, else the LMS goes on in the contact
        # path's direction per axis (bank_sync)
        m[A + _SH_K] = -2.0
        m[A + _SH_RETRY] = 1.0
        if m[A + _SH_LIVE] == 0.0:
            S = O_S + a * N_SETTINGS
            if _shed_ratio(m, S, A, taps, rnum, rden):
                m[A + _SH_RETRY] = 2.0
            elif w0den > (SHED_RATIO_MIN * m[S + SET_CLAMP_V]) ** 2:
                # no levitated plane measured the change: r from nothing (W ← 0·W₀), then
                # adapted on the backup bearing along W = r·W₀ (_shed_contact)
                so = A + _w_sync(taps)
                m[so] = 0.0
                m[so + 1] = 0.0
                m[A + _SH_RETRY] = 2.0
        m[A + _SH_LIVE] = 0.0
    if rden > 0.0:
        # a plane still pressed since its first block, waiting for its lift-off, takes the change
        # the other plane's block (after that one's lift-off) measured (measured before: paper
        # 90° at 12,000 rpm, 2.5-6 s after the enable, the contact path's LMS held the x plane
        # at the clamp, 1x 1.5 V and 2x −1.5 V, for 0.22-0.45 s); _shed_contact then follows
        # that plane's weights
        for a in range(n):
            A = O_A + a * axl
            if m[A + _SH_RETRY] != 0.0 and m[A + _SH_K] == 0.0 and m[A + _SH_T] > 0.0:
                if _shed_ratio(m, O_S + a * N_SETTINGS, A, taps, rnum, rden):
                    m[A + _SH_RETRY] = 2.0


@njit(cache=True, inline="always")
def _shed_ratio(m, S, A, taps, rnum, rden):
    """A pressed plane's axis takes the levitated plane's change of imbalance: W ← r·W₀ with
    r = rnum/rden (:func:`_shed_newton`) and W₀ the axis's 1× weight at the detection.  One
    imbalance, one rotating vector: a change of it multiplies the optimum 1× weight of every
    axis, x and y alike, by the same complex r = u_new / u_old, whatever each plane's dynamics;
    the weights at the detection were that optimum for u_old (what the contact path's LMS did to
    them since is dropped).  Pressed, the rotor's response is not the levitated one Ĝ maps, so
    its own block cannot give the step (docs/lms.md, "After a mass shed").  None when the levitated plane's
    weights are below SHED_RATIO_MIN of the clamp (their phase is the converged LMS's jitter,
    not the imbalance's) or r is not finite."""
    clamp_v = m[S + SET_CLAMP_V]
    if not (rden > (SHED_RATIO_MIN * clamp_v) ** 2):
        return False
    r = rnum / rden
    if not (math.isfinite(r.real) and math.isfinite(r.imag)):
        return False
    so = A + _w_sync(taps)
    w = complex(m[so], m[so + 1])
    dw = r * complex(m[A + _SH_W0R], m[A + _SH_W0I]) - w
    _shed_step(m, A, taps, clamp_v, dw.real, dw.imag)
    return True


@njit(cache=True, inline="always")
def _pressed_axis(m, A):
    """The axis at ``A`` rides the backup bearing in an event, its weights on the family
    W = r·W₀ until its lift-off (``_SH_RETRY`` 2, no block open)."""
    return m[A + _SH_RETRY] == 2.0 and m[A + _SH_K] == 0.0 and m[A + _SH_T] > 0.0


@njit(cache=True, inline="always")
def _plane_r(m, n, O_S, O_A, axl, taps, q):
    """The change of imbalance that levitated plane ``q``'s weights carry now,
    r = Σ conj(W₀)·W / Σ|W₀|² over its axes in the event (least squares), when every one of
    them has stepped (no lift-off awaited, no frozen first block) and Σ|W₀|² exceeds
    (SHED_RATIO_MIN·clamp)²; else NaN."""
    num = 0j
    den = 0.0
    lim = 0.0
    for a in range(q, n, 2):
        A = O_A + a * axl
        if m[A + _SH_T] <= 0.0 or m[A + _SH_RETRY] != 0.0 or m[A + _TD_NOW] != 0.0 \
                or (m[A + _SH_K] > 0.0 and m[A + _SH_LIVE] == 0.0):
            return complex(math.nan, math.nan)
        so = A + _w_sync(taps)
        w0 = complex(m[A + _SH_W0R], m[A + _SH_W0I])
        num += w0.conjugate() * complex(m[so], m[so + 1])
        den += w0.real * w0.real + w0.imag * w0.imag
        lim = max(lim, SHED_RATIO_MIN * m[O_S + a * N_SETTINGS + SET_CLAMP_V])
    if not den > lim * lim:
        return complex(math.nan, math.nan)
    return num / den


@njit(cache=True, inline="always")
def _shed_contact(m, n, O_S, O_A, axl, taps, c, sn):
    """The weights of the axes riding the backup bearing until their lift-off
    (:func:`_pressed_axis`; RT-safe).  One imbalance, one rotating vector: they stay on the
    family W = r·W₀ (W₀ their weights at the detection), with
    * r the change the other plane's weights carry (:func:`_plane_r`) while that plane is
      levitated and has stepped: measured there, and followed as its LMS goes on;
    * else (both planes pressed) one r for every pressed axis, adapted by each one's LMS step
      as bank_sync takes it per axis (on its own error: the contact path's −H on a touchdown
      tick, the levitated +H on the others) projected on the family,
      Δr = Σ conj(W₀)·ΔW / Σ|W₀|²: the per-axis step drove axes
      whose optimum is ~0 to the clamp and held the rotor pressed (measured: paper 90° at
      12,000 rpm with a late PC, bearing 2's weights 1.5 V for 0.1-0.2 s).
    Their own LMS is frozen meanwhile (bank_axis)."""
    anyp = False
    for a in range(n):
        if _pressed_axis(m, O_A + a * axl):
            anyp = True
    if not anyp:
        return                  # the common tick: nothing pressed, no plane's r to form
    rq0 = _plane_r(m, n, O_S, O_A, axl, taps, 0)
    rq1 = _plane_r(m, n, O_S, O_A, axl, taps, 1)
    rnum = 0j
    gnum = 0j
    den = 0.0
    for a in range(n):
        A = O_A + a * axl
        if not _pressed_axis(m, A):
            continue
        other = rq1 if _plane_of(a) == 0 else rq0
        if math.isfinite(other.real):
            continue
        S = O_S + a * N_SETTINGS
        so = A + _w_sync(taps)
        w0 = complex(m[A + _SH_W0R], m[A + _SH_W0I])
        rnum += w0.conjugate() * complex(m[so], m[so + 1])
        den += w0.real * w0.real + w0.imag * w0.imag
        e = m[A + _E]
        if math.isfinite(e):
            hr, hi = _phase_correction(m[A + ST_PATH_RE], m[A + ST_PATH_IM],
                                       m[S + SET_NORMALISE] > 0.5)
            g = m[A + ST_MU] * complex(hr, hi) * complex(2.0 * e * c, -2.0 * e * sn)
            if m[A + _TD_NOW] == 0.0:
                # not past disp_limit_v this tick: the levitated path's direction, as bank_sync
                # takes it per axis (measured: −H on every tick drove bearing 1's weights to the
                # clamp at 6,000 rpm while bearing 2 rode its backup bearing: displacement_limit)
                g = -g
            gnum += w0.conjugate() * g
    rg = (rnum + gnum) / den if den > 0.0 else complex(math.nan, math.nan)
    for a in range(n):
        A = O_A + a * axl
        if not _pressed_axis(m, A):
            continue
        r = rq1 if _plane_of(a) == 0 else rq0
        if not math.isfinite(r.real):
            r = rg
        if not (math.isfinite(r.real) and math.isfinite(r.imag)):
            continue
        so = A + _w_sync(taps)
        dw = r * complex(m[A + _SH_W0R], m[A + _SH_W0I]) - complex(m[so], m[so + 1])
        _shed_step(m, A, taps, m[O_S + a * N_SETTINGS + SET_CLAMP_V], dw.real, dw.imag)


@njit(cache=True)
def _shed_tick(m, n, O_S, O_A, axl, G, P, taps, tach_ok, c, sn, omega, dt):
    """Re-convergence after a sudden imbalance change (mass shed, tool change; RT-safe).

    Between the first pass (errors) and the second (updates): a per-sample innovation test on
    every armed axis (:func:`_shed_armed`): the error's AC part beyond SHED_K × its running rms
    and SHED_FLOOR_V on SHED_TICKS ticks in a row is an *event* (not a fault) on every armed
    axis at once: the state shows RECONVERGING for SHED_EVENT_S, the count goes up, the
    displacement guard widens (``bank_axis._over_limit``), adaptation freezes while the new 1× error
    phasor E = mean(2·e·e^{−jθ}) is measured over whole revolutions spanning SHED_BLOCK_S, and
    then the 1× weights take one full Newton step ΔW = −Ĝ⁻¹E: the plane's 2×2 inverse from the
    table where both axes of the plane measured, else −E/Ĝ_aa.  The LMS then goes on as before.
    With error = auto the block measures the error in use (its mode's table gives Ĝ); a block
    during which the mode changes (only the urgent force → limit change can: the others wait for
    the block, :func:`lms_core.bank_auto._auto_modes`) is dropped without a step.  A plane whose
    block rode the backup bearing gives no step (:func:`_shed_newton`; with the other plane
    levitated it takes that plane's change of imbalance, :func:`_shed_ratio`); the event then
    lasts on every axis while any touches
    (:func:`_shed_detect`) and a new block opens after lift-off (:func:`_shed_liftoff`); until
    then the pressed weights stay on W = r·W₀ (:func:`_shed_contact`), and a plane that touches
    down again after its step waits for a new lift-off so too (:func:`_shed_retouch`).
    """
    trigger = _shed_detect(m, n, O_S, O_A, axl, G, tach_ok, dt)
    if trigger and omega > 0.0:
        _shed_start(m, n, O_S, O_A, axl, G, taps, tach_ok, omega, dt)
    _shed_retouch(m, n, O_S, O_A, axl)
    if omega > 0.0:
        _shed_liftoff(m, n, O_S, O_A, axl, G, tach_ok, omega, dt)
    _shed_measure(m, n, O_S, O_A, axl, taps, c, sn)
    _shed_newton(m, n, O_S, O_A, axl, P, taps, omega)
    _shed_contact(m, n, O_S, O_A, axl, taps, c, sn)
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] == -2.0:
            m[A + _SH_K] = 0.0
