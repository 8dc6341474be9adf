"""The look-ahead: each tick, the output the bank would write over the next AHEAD (4) periods
(``Bank.ahead``), for a board whose command is late (docs/protocol.md, "Look-ahead"; the lead
and horizon: docs/lms.md, "Horizon").

Owns: :func:`_ahead` (one axis's four rows, called from the axis pass after the output stage),
the lead > 1 phase table (:func:`_lead_table`, once per tick) and the predicted-reference
scratch (``G_LCOS``, ``G_LSIN``, ``G_XKEY``, ``G_XS``), the rows ``G_AHEAD``.  RT-safe jitted
kernels on the bank's flat block; they read the weights and histories, never write them.

May import: numba, :mod:`lms_core.bank_layout`, :mod:`lms_core.kernels`, :mod:`lms_core.tach`
(the rotor angle column).
"""

from __future__ import annotations

import math

from numba import njit

from drivers.sample import N_AXES
from lms_core import kernels as K
from lms_core.bank_layout import (_POS, _W0, _w_sync, _w_xhist, AHEAD, ALGO_SYNC, G_AHEAD, G_COS,
                                  G_LCOS, G_LEAD, G_LSIN, G_RCOS, G_RSIN, G_XKEY, G_XS,
                                  MAX_HARMONICS, REF_PULSE, REF_PULSE_ZERO_MEAN, SET_REFERENCE)
from lms_core.tach import TS_ANGLE


@njit(cache=True)
def _rotated4(m, C, R, k):
    """cos/sin of harmonic k rotated 1..4 periods on from the phase in the table at ``C``
    (cos at ``m[C + k−1]``, sin at ``m[C + MAX_HARMONICS + k−1]``), by the per-period rotation
    in the table at ``R`` (same layout): ``C`` = G + G_COS (this tick's kθ: periods n+1..n+4) or
    G + G_LCOS (k(θ + (lead−1)·ω·dt): periods n+lead .. n+lead+3)."""
    c = m[C + k - 1]
    sn = m[C + MAX_HARMONICS + k - 1]
    rc = m[R + k - 1]
    rs = m[R + MAX_HARMONICS + k - 1]
    c0, s0 = c * rc - sn * rs, sn * rc + c * rs
    c1, s1 = c0 * rc - s0 * rs, s0 * rc + c0 * rs
    c2, s2 = c1 * rc - s1 * rs, s1 * rc + c1 * rs
    c3, s3 = c2 * rc - s2 * rs, s2 * rc + c2 * rs
    return c0, s0, c1, s1, c2, s2, c3, s3


@njit(cache=True)
def _lead_table(m, G, theta, omega, dt, lead):
    """Lead > 1 (RT-safe): cos/sin of k·(θ + (lead−1)·ω·dt), k = 1..MAX_HARMONICS, into G_LCOS /
    G_LSIN (once per tick for every axis: one cos and one sin, then the harmonics by the same
    recurrence as this tick's table), and mark the predicted-reference scratch empty."""
    ph = theta + (lead - 1) * (omega * dt)
    c1 = math.cos(ph)
    s1 = math.sin(ph)
    ck = c1
    sk = s1
    for k in range(MAX_HARMONICS):
        m[G + G_LCOS + k] = ck
        m[G + G_LSIN + k] = sk
        ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
    m[G + G_XKEY] = -1.0


@njit(cache=True, inline="always")
def _pulse_offset(ref, wd):
    """What the pulse reference ``ref`` subtracts from each pulse at ``wd`` = ω·dt rad per
    period: 1/samples per revolution for the zero-mean pulse (when a revolution spans more
    than one sample), else 0."""
    if ref != REF_PULSE_ZERO_MEAN:
        return 0.0
    spr = 2.0 * math.pi / wd if wd > 0.0 else 0.0
    return 1.0 / spr if spr > 1.0 else 0.0


@njit(cache=True)
def _future_reference(m, G, ref, hmask, qlo, qhi, lead, omega, dt):
    """Lead > 1, FIR modes (RT-safe): the reference the bank will push at ticks n+q,
    q = qlo .. qhi, into the scratch ``m[G + G_XS + q − qlo]``; kept for the other axes of this
    tick with the same reference and harmonics (``G_XKEY``).  Sine: Σ_k sin(k(θ + q·ω·dt)),
    walked back and forth from the lead table's phase (q = lead − 1) by the per-period
    rotation; pulse references: 1 where the angle wraps between q−1 and q (less 1/samples per
    revolution for the zero-mean pulse), as the L = 1 prediction does."""
    pulse = ref == REF_PULSE or ref == REF_PULSE_ZERO_MEAN
    key = ref * 256.0 + (0 if pulse else hmask)
    if m[G + G_XKEY] == key:
        return
    xs = G + G_XS - qlo
    if pulse:
        two_pi = 2.0 * math.pi
        wd = omega * dt
        off = _pulse_offset(ref, wd)
        th = m[G + TS_ANGLE]
        rp = math.floor((th + (qlo - 1) * wd) / two_pi)
        for q in range(qlo, qhi + 1):
            r = math.floor((th + q * wd) / two_pi)
            m[xs + q] = (1.0 if r > rp else 0.0) - off
            rp = r
    else:
        for q in range(qlo, qhi + 1):
            m[xs + q] = 0.0
        for k in range(1, MAX_HARMONICS + 1):
            if not ((hmask >> (k - 1)) & 1):
                continue
            rc = m[G + G_RCOS + k - 1]
            rs = m[G + G_RSIN + k - 1]
            c = m[G + G_LCOS + k - 1]
            sn = m[G + G_LSIN + k - 1]
            for q in range(lead - 1, qlo - 1, -1):       # q = lead−1 down to qlo
                m[xs + q] += sn
                c, sn = c * rc + sn * rs, sn * rc - c * rs
            c = m[G + G_LCOS + k - 1]
            sn = m[G + G_LSIN + k - 1]
            for q in range(lead, qhi + 1):               # q = lead .. lead+3
                c, sn = c * rc - sn * rs, sn * rc + c * rs
                m[xs + q] += sn
    m[G + G_XKEY] = key


@njit(cache=True)
def _fir_far(m, S, A, G, hmask, taps, lead, omega, dt):
    """Lead > 1, FIR modes (RT-safe): y(n+lead+j) = Σ_i w_i·x(n+lead+j−i), j = 0..3, with the
    history x(n−r) = m[xb + r] where n+lead+j−i ≤ n and the predicted reference where it is
    later (:func:`_future_reference`)."""
    qlo = lead - taps + 1 if lead - taps + 1 > 1 else 1
    _future_reference(m, G, int(m[S + SET_REFERENCE]), hmask, qlo, lead + AHEAD - 1, lead, omega, dt)
    xs = G + G_XS - qlo
    wo = A + _W0
    xb = A + _w_xhist(taps) + int(m[A + _POS])
    y0 = 0.0
    y1 = 0.0
    y2 = 0.0
    y3 = 0.0
    # taps i < lead reach no further back than n+1 in any row: predicted reference only
    nf = lead if lead < taps else taps
    for i in range(nf):
        w = m[wo + i]
        q = xs + lead - i
        y0 += w * m[q]
        y1 += w * m[q + 1]
        y2 += w * m[q + 2]
        y3 += w * m[q + 3]
    # taps i >= lead (lead < taps): row j reaches x(n+lead+j−i), the history where that is <= n
    for i in range(nf, taps):
        w = m[wo + i]
        r = i - lead                 # row 0: x(n − r)
        y0 += w * m[xb + r]
        y1 += w * (m[xb + r - 1] if r >= 1 else m[xs + 1 - r])
        y2 += w * (m[xb + r - 2] if r >= 2 else m[xs + 2 - r])
        y3 += w * (m[xb + r - 3] if r >= 3 else m[xs + 3 - r])
    return y0, y1, y2, y3


@njit(cache=True, inline="always")
def _sync_rows(m, A, G, hmask, taps, lead):
    """Sync: ``y(n+lead+j) = Σ_k Re(W_k·e^{jk(θ + (lead+j)·ω·dt)})``, j = 0..3 (the phase from
    this tick's table at lead 1, from the lead table above it)."""
    y0 = 0.0
    y1 = 0.0
    y2 = 0.0
    y3 = 0.0
    so = A + _w_sync(taps)
    cb = G + G_COS if lead <= 1 else G + G_LCOS
    for k in range(1, MAX_HARMONICS + 1):
        if not ((hmask >> (k - 1)) & 1):
            continue
        wr = m[so + 2 * (k - 1)]
        wi = m[so + 2 * (k - 1) + 1]
        c0, s0, c1, s1, c2, s2, c3, s3 = _rotated4(m, cb, G + G_RCOS, k)
        y0 += wr * c0 - wi * s0
        y1 += wr * c1 - wi * s1
        y2 += wr * c2 - wi * s2
        y3 += wr * c3 - wi * s3
    return y0, y1, y2, y3


@njit(cache=True, inline="always")
def _near_reference(m, S, G, hmask, omega, dt):
    """FIR modes, lead 1: the reference the bank will push at ticks n+1 .. n+4 (the pulse train
    from where the angle wraps, or Σ_k sin of the rotated phase)."""
    x0 = 0.0
    x1 = 0.0
    x2 = 0.0
    x3 = 0.0
    ref = int(m[S + SET_REFERENCE])
    if ref == REF_PULSE or ref == REF_PULSE_ZERO_MEAN:
        two_pi = 2.0 * math.pi
        wd = omega * dt
        off = _pulse_offset(ref, wd)
        r0 = math.floor(m[G + TS_ANGLE] / two_pi)
        r1 = math.floor((m[G + TS_ANGLE] + wd) / two_pi)
        r2 = math.floor((m[G + TS_ANGLE] + 2.0 * wd) / two_pi)
        r3 = math.floor((m[G + TS_ANGLE] + 3.0 * wd) / two_pi)
        r4 = math.floor((m[G + TS_ANGLE] + 4.0 * wd) / two_pi)
        x0 = (1.0 if r1 > r0 else 0.0) - off
        x1 = (1.0 if r2 > r1 else 0.0) - off
        x2 = (1.0 if r3 > r2 else 0.0) - off
        x3 = (1.0 if r4 > r3 else 0.0) - off
    else:
        for k in range(1, MAX_HARMONICS + 1):
            if not ((hmask >> (k - 1)) & 1):
                continue
            c0, s0, c1, s1, c2, s2, c3, s3 = _rotated4(m, G + G_COS, G + G_RCOS, k)
            x0 += s0
            x1 += s1
            x2 += s2
            x3 += s3
    return x0, x1, x2, x3


@njit(cache=True, inline="always")
def _fir_near(m, S, A, G, hmask, taps, omega, dt):
    """FIR modes, lead 1: ``y(n+1+j) = Σ_i w_i·x(n+1+j−i)``, j = 0..3, from the history and the
    predicted reference (:func:`_near_reference`)."""
    y0 = 0.0
    y1 = 0.0
    y2 = 0.0
    y3 = 0.0
    x0, x1, x2, x3 = _near_reference(m, S, G, hmask, omega, dt)
    # y(n+1+j) = Σ_i w_i x(n+1+j-i): the history x(n-r) = m[xb + r] carries w_{r+1+j}
    wo = A + _W0
    xb = A + _w_xhist(taps) + int(m[A + _POS])
    stop = taps - 4 if taps > 4 else 0
    for r in range(stop):
        x = m[xb + r]
        y0 += m[wo + r + 1] * x
        y1 += m[wo + r + 2] * x
        y2 += m[wo + r + 3] * x
        y3 += m[wo + r + 4] * x
    for r in range(stop, taps - 1):
        x = m[xb + r]
        y0 += m[wo + r + 1] * x
        if r + 2 < taps:
            y1 += m[wo + r + 2] * x
        if r + 3 < taps:
            y2 += m[wo + r + 3] * x
        if r + 4 < taps:
            y3 += m[wo + r + 4] * x
    w0 = m[wo]
    w1 = m[wo + 1] if taps > 1 else 0.0
    w2 = m[wo + 2] if taps > 2 else 0.0
    w3 = m[wo + 3] if taps > 3 else 0.0
    y0 += w0 * x0
    y1 += w0 * x1 + w1 * x0
    y2 += w0 * x2 + w1 * x1 + w2 * x0
    y3 += w0 * x3 + w1 * x2 + w2 * x1 + w3 * x0
    return y0, y1, y2, y3


@njit(cache=True, inline="always")
def _next_gain(g, on, fade_step, cap):
    """The fade gain one period on: one step of the fade, never above that period's cap."""
    g = K._fade_gain(g, on, fade_step)
    return cap if g > cap else g


@njit(cache=True, inline="always")
def _stage_rows(m, base, y0, y1, y2, y3, lead, on, gain, fade_step, cap, cap_step, clamp_v,
                slew_step, o):
    """The output stage over the four rows: the fade L steps on (a ramp in progress; at 0 or 1
    it stays), under the fade cap as it rises ``cap_step`` per period (Bank.cap_fade: the
    board plays the row in a later period, when the cap is higher but not yet 1), the first
    row's slew over L periods from this tick's output ``o``, each next row one period's slew
    from the row before."""
    cap += cap_step
    g = _next_gain(gain, on, fade_step, cap)
    if lead > 1:
        for _ in range(lead - 1):
            if (on and g >= 1.0) or (not on and g <= 0.0):
                break
            cap += cap_step
            g = _next_gain(g, on, fade_step, cap)
    p = K._output_stage(y0, o, g, clamp_v, lead * slew_step) if math.isfinite(y0) else math.nan
    m[base] = p
    cap += cap_step
    g = _next_gain(g, on, fade_step, cap)
    p = K._output_stage(y1, p, g, clamp_v, slew_step) if math.isfinite(y1) else math.nan
    m[base + N_AXES] = p
    cap += cap_step
    g = _next_gain(g, on, fade_step, cap)
    p = K._output_stage(y2, p, g, clamp_v, slew_step) if math.isfinite(y2) else math.nan
    m[base + 2 * N_AXES] = p
    cap += cap_step
    g = _next_gain(g, on, fade_step, cap)
    p = K._output_stage(y3, p, g, clamp_v, slew_step) if math.isfinite(y3) else math.nan
    m[base + 3 * N_AXES] = p


@njit(cache=True)
def _ahead(m, a, S, A, G, algo, hmask, taps, on, gain, fade_step, cap, cap_step, clamp_v, slew_step,
           o, omega, dt):
    """Predict this axis's output for the AHEAD (= 4) periods n+L .. n+L+3 (L = the lead,
    ``m[G + G_LEAD]``) into ``m[G + G_AHEAD + j*4 + a]``, j = 0..3 (RT-safe).

    The weights just updated are the ones the next ticks start from; the reference is carried
    forward on the tach's rotor angle (``θ + q·ω·dt`` at period n+q): sin/cos of kθ rotated by
    the per-period rotation (sync and sine references; from k(θ + (L−1)·ω·dt) when L > 1), the
    pulse train from where the angle wraps (pulse references).  FIR modes sum the history where
    the tap reaches back to sample n or before and the predicted reference after it.  The fade
    continues as it is going (``on``) for L+j steps, then clamp and slew as in the output stage
    under the fade cap as it rises (``cap``, ``cap_step``: Bank.cap_fade), then clamp and slew
    as in the output stage (the first row may move L·slew from this tick's output, each next
    row one slew).  Exact for a
    constant speed and unchanged weights — what the board needs for a period whose command is
    late (docs/protocol.md, "Look-ahead").  L = 1 is the unrolled four-row form.
    """
    base = G + G_AHEAD + a
    if gain <= 0.0 and not on:
        m[base] = 0.0
        m[base + N_AXES] = 0.0
        m[base + 2 * N_AXES] = 0.0
        m[base + 3 * N_AXES] = 0.0
        return
    lead = int(m[G + G_LEAD])
    if algo == ALGO_SYNC:
        y0, y1, y2, y3 = _sync_rows(m, A, G, hmask, taps, lead)
    elif lead > 1:
        y0, y1, y2, y3 = _fir_far(m, S, A, G, hmask, taps, lead, omega, dt)
    else:
        y0, y1, y2, y3 = _fir_near(m, S, A, G, hmask, taps, omega, dt)
    _stage_rows(m, base, y0, y1, y2, y3, lead, on, gain, fade_step, cap, cap_step, clamp_v,
                slew_step, o)
