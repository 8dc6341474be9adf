"""The synchronous canceller's part of the axis pass: the convergence schedule, the speed-ramp
feed-forward of the 1× weight, and the per-harmonic update (docs/lms.md, "Synchronous
canceller", "Convergence schedule", "Harmonics", "Crossing the critical speeds").

Owns: :func:`schedule_mu` (also called off the loop by the sweep's design maps),
:func:`_scheduled_mu` (its per-axis cache ``_SC_*``), :func:`_ramp_feedforward`,
:func:`_sync_pass` and its parts; of the axis row, the sync weights (``_w_sync``).  RT-safe
jitted kernels on the bank's flat block, inlined into :func:`lms_core.bank_axis._axis_main`.

May import: numba, :mod:`lms_core.bank_layout`, :mod:`lms_core.bank_tuning`,
:mod:`lms_core.bank_auto` (``_force_error``), :mod:`lms_core.kernels`, :mod:`lms_core.path`,
:mod:`lms_core.tach`.
"""

from __future__ import annotations

import math

from numba import njit

from lms_core import kernels as K
from lms_core.bank_auto import _force_error
from lms_core.bank_layout import (_E, _LOCK_S, _SC_F, _SC_KEY, _SC_MIMO, _SC_MU, _TD_NOW, _w_sync,
                                  ALGO_SYNC, G_COS, G_PATHVER, G_SIN, MAX_HARMONICS, SET_ALGORITHM,
                                  SET_CONVERGE_S, SET_ENABLE, SET_FADE_S, SET_HARMONICS, SET_MIMO)
from lms_core.bank_tuning import (AXIS_LOOP_MAX, GAIN_REUSE_REL, HARMONIC_MAX_FRAC, LOCKED_MU,
                                  LOCK_HOLD_S, RAMP_FF_MAX_STEP, RHO_MIMO_MAX, SLOW_FLOOR)
from lms_core.kernels import _hyp
from lms_core.path import gain_at
from lms_core.tach import _ACCEL as _TACH_ACCEL


@njit(cache=True)
def schedule_mu(g11r, g11i, g12r, g12i, g21r, g21i, g22r, g22i, coupled, converge_s, fade_s, dt):
    """The convergence schedule (``converge_s`` > 0, sync): ``(μ, mimo)`` for an axis whose
    plane's gains at the running speed are ``G = [[g11, g12], [g21, g22]]`` (the axis is 1,
    its same-plane partner 2; ``coupled``: the partner runs sync on the same error too).

    μ_τ = 1 − exp(−ln 10·dt/(converge_s − fade_s)): a loop whose matrix is the identity
    (the plane's inverse, or an uncoupled axis) reaches 20 dB ``converge_s`` after enable (the
    fade first).  Coupled, the per-axis loop matrix ``G·diag(1/g11, 1/g22)`` has eigenvalues
    ``1 ± r``, r² = g12·g21/(g11·g22): the slow one (real part 0.15 at 4,200 rpm) sets the time.
    The plane inverse makes it the identity but multiplies the gain of the weak direction by
    ρ = max|g_aa|/σ_min(G); it is used where ρ ≤ RHO_MIMO_MAX, else the per-axis form with
    μ = μ_τ/Re(λ_slow), capped at AXIS_LOOP_MAX/|λ_fast| (docs/lms.md, "Convergence schedule").
    """
    t = converge_s - fade_s
    if t < 20.0 * dt:
        t = 20.0 * dt
    mu_t = 1.0 - math.exp(-math.log(10.0) * dt / t)
    if not coupled:
        return mu_t, False
    d1 = g11r * g11r + g11i * g11i
    d2 = g22r * g22r + g22i * g22i
    if not (d1 > 1e-30 and d2 > 1e-30):
        return mu_t, False
    # σ_min² of the 2×2 complex G: (F − sqrt(F² − 4|det|²))/2, F = ‖G‖²_F
    fro = d1 + d2 + g12r * g12r + g12i * g12i + g21r * g21r + g21i * g21i
    dr = g11r * g22r - g11i * g22i - (g12r * g21r - g12i * g21i)
    di = g11r * g22i + g11i * g22r - (g12r * g21i + g12i * g21r)
    det2 = dr * dr + di * di
    disc = fro * fro - 4.0 * det2
    smin2 = 0.5 * (fro - math.sqrt(disc if disc > 0.0 else 0.0))
    if smin2 > 1e-30:
        rho = math.sqrt(max(d1, d2) / smin2)
        if rho <= RHO_MIMO_MAX:
            return mu_t, True
    # r² = g12·g21/(g11·g22)
    nr = g12r * g21r - g12i * g21i
    ni = g12r * g21i + g12i * g21r
    qr = g11r * g22r - g11i * g22i
    qi = g11r * g22i + g11i * g22r
    q2 = qr * qr + qi * qi
    r2r = (nr * qr + ni * qi) / q2
    r2i = (ni * qr - nr * qi) / q2
    # principal square root of r²
    mod = math.sqrt(math.sqrt(r2r * r2r + r2i * r2i))
    ang = 0.5 * math.atan2(r2i, r2r)
    rr = mod * math.cos(ang)
    ri = mod * math.sin(ang)
    slow = 1.0 - abs(rr)
    fast = _hyp(1.0 + abs(rr), ri)
    mu = mu_t / max(slow, SLOW_FLOOR)
    cap = AXIS_LOOP_MAX / fast
    if mu > cap:
        mu = cap
    return mu, False


@njit(cache=True)
def _ramp_feedforward(m, so, omega, accel, dt):
    """Scale the 1× sync weight at ``so`` (re, im) by the speed change of this tick,
    ``1 + 2·accel·dt/omega``: the optimum displacement-mode weight is the bearing force that
    balances the imbalance force me·ω² (measured on the plant from 1,000 to 30,000 rpm: |W*|/ω²
    at bearing 1 within 15 % from 1,500 to 15,000 rpm, through both rigid-body criticals, while
    the path's phase turns by up to 100°/s there).  Returns the factor applied (1 if none)."""
    if not (omega > 0.0 and math.isfinite(accel)):
        return 1.0
    g = 2.0 * accel * dt / omega
    if abs(g) > RAMP_FF_MAX_STEP:
        return 1.0
    m[so] *= 1.0 + g
    m[so + 1] *= 1.0 + g
    return 1.0 + g


@njit(cache=True, inline="always")
def _scheduled_mu(m, a, pa, S, A, SP, AP, P, G, mode, force, hmask, fs1, dt):
    """Sync with converge_s > 0: the schedule's ``(μ, plane form)`` at the lowest cancelled
    harmonic ``fs1`` (cached while the speed stays within GAIN_REUSE_REL and the key — path
    version, coupling, error, converge_s, fade_s — is the same); a locked axis takes
    LOCKED_MU × that step."""
    coupled = m[SP + SET_ENABLE] > 0.5 and int(m[SP + SET_ALGORITHM]) == ALGO_SYNC \
        and _force_error(m, SP, AP) == force and int(m[SP + SET_HARMONICS]) == hmask
    key = m[G + G_PATHVER] * 4.0 + (2.0 if coupled else 0.0) + float(mode) \
        + m[S + SET_CONVERGE_S] * 1e6 + m[S + SET_FADE_S] * 1e3
    if abs(m[A + _SC_F] - fs1) > GAIN_REUSE_REL * fs1 or m[A + _SC_KEY] != key:
        s11r, s11i = gain_at(m, P, mode, a, a, fs1)
        s12r, s12i = gain_at(m, P, mode, a, pa, fs1)
        s21r, s21i = gain_at(m, P, mode, pa, a, fs1)
        s22r, s22i = gain_at(m, P, mode, pa, pa, fs1)
        smu, smimo = schedule_mu(s11r, s11i, s12r, s12i, s21r, s21i, s22r, s22i, coupled,
                                 m[S + SET_CONVERGE_S], m[S + SET_FADE_S], dt)
        m[A + _SC_F] = fs1
        m[A + _SC_KEY] = key
        m[A + _SC_MU] = smu
        m[A + _SC_MIMO] = 1.0 if smimo else 0.0
    mu = m[A + _SC_MU]
    if m[A + _LOCK_S] > LOCK_HOLD_S:
        mu *= LOCKED_MU     # converged: a quieter step (the ramp is fed forward)
    return mu, m[A + _SC_MIMO]


@njit(cache=True, inline="always")
def _harmonic_mu(mu, gr, gi, g_re, g_im, normalise):
    """Per-harmonic step: no harmonic's correction gain μ_k·|H_k| exceeds the lowest harmonic's
    μ·|H_k1| (with H = 1/Ĝ: μ_k = μ·|Ĝ(kΩ)|/|Ĝ(k1Ω)| where the path is weaker).  The notch's
    out-of-band loop gain grows with μ|H|; a 1/Ĝ step at 2× (|Ĝ| 6.6× below 1×'s at 12,000 rpm)
    drove the bearings' in-phase mode near 110 Hz unstable (docs/lms.md, "Harmonics")."""
    muk = mu
    hkr, hki = K._phase_correction(gr, gi, normalise)
    h1r_, h1i_ = K._phase_correction(g_re, g_im, normalise)
    nk = _hyp(hkr, hki)
    n1 = _hyp(h1r_, h1i_)
    if nk > n1:
        muk = mu * n1 / nk
    return muk


@njit(cache=True, inline="always")
def _plane_row(m, P, mode, a, pa, fk, gr, gi, normalise):
    """MIMO: row ``a`` of the plane's phase correction at ``fk``, on this axis's error (h1) and
    the partner's (h2): H = Ĝ⁻¹ (normalise) or Ĝᴴ of the plane's 2×2 matrix."""
    g12r, g12i = gain_at(m, P, mode, a, pa, fk)
    g21r, g21i = gain_at(m, P, mode, pa, a, fk)
    g22r, g22i = gain_at(m, P, mode, pa, pa, fk)
    if normalise:
        dr = gr * g22r - gi * g22i - (g12r * g21r - g12i * g21i)
        di = gr * g22i + gi * g22r - (g12r * g21i + g12i * g21r)
        d2 = dr * dr + di * di
        if d2 > 1e-30:
            # row a of the inverse: [g22, -g12] / det
            h1r = (g22r * dr + g22i * di) / d2
            h1i = (g22i * dr - g22r * di) / d2
            h2r = (-g12r * dr - g12i * di) / d2
            h2i = (-g12i * dr + g12r * di) / d2
        else:
            h1r, h1i = K._phase_correction(gr, gi, True)
            h2r, h2i = 0.0, 0.0
    else:
        # row a of Ĝᴴ: conj(G_aa), conj(G_pa)
        h1r, h1i = gr, -gi
        h2r, h2i = g21r, -g21i
    return h1r, h1i, h2r, h2i


@njit(cache=True, inline="always")
def _sync_pass(m, a, pa, S, A, SP, AP, P, G, mode, force, hmask, taps, omega, dt, k1, g_re, g_im,
               clamp_v, mu, keep, normalise, adapting, e, sched_mimo):
    """The synchronous canceller: y = Σ_k Re(W_k·e^{jkθ}); per harmonic the update
    W_k ← keep·W_k − μ_k·H_k·2e·e^{−jkθ} (MIMO: both errors of the plane), a harmonic above
    HARMONIC_MAX_FRAC·fs decays instead; the weights are projected into the clamp.  Returns
    ``(y, Σ|W|², at the clamp)``."""
    y = 0.0
    wn2 = 0.0
    sat_now = False
    f1 = omega / (2.0 * math.pi)
    so = A + _w_sync(taps)
    mimo = (m[S + SET_MIMO] == 1.0 if sched_mimo < 0.0 else sched_mimo == 1.0) and m[SP + SET_ENABLE] > 0.5 and int(m[SP + SET_ALGORITHM]) == ALGO_SYNC \
        and _force_error(m, SP, AP) == force and int(m[SP + SET_HARMONICS]) == hmask
    ep = m[AP + _E]
    # touchdown in an event (bank_shed._shed_touchdown): the rotor is pressed on the backup
    # bearing, a stiff spring, so the sensor follows the net rotating force in phase, where the
    # levitated path above the rigid-body criticals (the mass line) has it opposite: the step
    # takes the contact path's direction, −H, on this axis's own error (docs/lms.md)
    contact = m[A + _TD_NOW] > 0.0
    if not math.isfinite(ep) or contact:
        mimo = False
    if adapting and (hmask & 1) and not force and m[S + SET_CONVERGE_S] > 0.0:
        # the optimum 1× weight grows as ω² along a speed ramp: carry it forward
        _ramp_feedforward(m, so, omega, m[G + _TACH_ACCEL], dt)
    amp = 0.0
    for k in range(1, MAX_HARMONICS + 1):
        if not ((hmask >> (k - 1)) & 1):
            continue
        c = m[G + G_COS + k - 1]
        sn = m[G + G_SIN + k - 1]
        wr = m[so + 2 * (k - 1)]
        wi = m[so + 2 * (k - 1) + 1]
        y += K._sync_output(wr, wi, c, sn)
        if adapting:
            fk = k * f1
            if k == k1:
                gr, gi = g_re, g_im
            else:
                gr, gi = gain_at(m, P, mode, a, a, fk)
            muk = mu
            if k != k1:
                muk = _harmonic_mu(mu, gr, gi, g_re, g_im, normalise)
            above = fk > HARMONIC_MAX_FRAC / dt
            if mimo:
                # ΔW = -μ [H E]_a with H = Ĝ⁻¹ (normalise) or Ĝᴴ over the plane's 2×2 matrix
                h1r, h1i, h2r, h2i = _plane_row(m, P, mode, a, pa, fk, gr, gi, normalise)
                wr, wi = K._sync_update(wr, wi, e, c, sn, h1r, h1i, muk, keep)
                wr, wi = K._sync_update(wr, wi, ep, c, sn, h2r, h2i, muk, 1.0)
            else:
                hr, hi = K._phase_correction(gr, gi, normalise)
                if contact:
                    hr, hi = -hr, -hi
                wr, wi = K._sync_update(wr, wi, e, c, sn, hr, hi, muk, keep)
            if above:
                # above HARMONIC_MAX_FRAC·fs: not adapted, the weight decays (no aliased output)
                wr = m[so + 2 * (k - 1)] * (1.0 - mu)
                wi = m[so + 2 * (k - 1) + 1] * (1.0 - mu)
            m[so + 2 * (k - 1)] = wr
            m[so + 2 * (k - 1) + 1] = wi
        amp += _hyp(wr, wi)
    # saturation: project the weights so the output amplitude stays within the clamp
    if amp >= clamp_v * (1.0 - 1e-3) and math.isfinite(amp):
        sat_now = True
        if adapting and amp > clamp_v:
            sc = clamp_v / amp
            for i in range(2 * MAX_HARMONICS):
                m[so + i] *= sc
    for i in range(2 * MAX_HARMONICS):
        wn2 += m[so + i] * m[so + i]
    return y, wn2, sat_now
