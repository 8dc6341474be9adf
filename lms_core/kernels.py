"""Small pure numba kernels shared by the real-time bank and the offline API.

Every function here is ``@njit(cache=True)``, works on caller-owned preallocated arrays and
allocates nothing (real-time safe when called from jitted code).  They are also valid plain
Python, so ``NUMBA_DISABLE_JIT=1`` runs them unchanged (slowly).

Conventions
-----------
*Reference history* (``buf``, length ``2*N``): a "double-length" circular buffer.  ``pos`` is the
index of the newest sample; every value is written twice (at ``pos`` and ``pos + N``), so the
window ``buf[pos : pos + N]`` is always contiguous and holds ``x(n), x(n-1), …, x(n-N+1)``.
:func:`push` moves ``pos`` one step back and returns the new position.

*Paper LMS* (eq. 11–12 of the paper, Fig. 8):
``y(n) = Σ_i w_i(n)·x(n−i)``, ``e(n) = p(n) + y(n)``, ``w_i(n+1) = w_i(n) − μ·e(n)·x(n−i)``.
The output is computed with ``w(n)`` *before* the update that uses ``e(n)``: offline ``e(n)`` is
``p(n) + y(n)``; in the closed loop ``e(n)`` is the measured sensor voltage at tick ``n``.

*Synchronous canceller*: per harmonic ``k`` a complex weight ``W_k = a_k − j·b_k``, output
``y = Σ_k Re(W_k·e^{jkθ}) = Σ_k a_k cos kθ + b_k sin kθ``; update
``W_k ← W_k − μ·H_k·2e·e^{−jkθ}`` with ``H_k`` the *phase correction*: ``conj(Ĝ_k)`` (gradient
form) or ``1/Ĝ_k`` (normalised form, convergence rate independent of the path gain), where
``Ĝ_k`` is the secondary-path complex gain at ``k·Ω``.
"""

from __future__ import annotations

import math

from numba import njit

# The FIR sums may be reassociated (vectorised); no flag that lets LLVM assume finite values,
# so the guard's NaN checks elsewhere keep their meaning.
_FIR_FLAGS = {"reassoc", "contract"}

# ---------------------------------------------------------------------------------------------
# reference history
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def push(buf, base, pos, n, x):
    """Write ``x`` as the newest sample of the double-length buffer at ``buf[base:base+2n]``;
    return the new ``pos``.  Afterwards ``buf[base+pos : base+pos+n]`` = ``x(n), x(n-1), …``.
    """
    pos -= 1
    if pos < 0:
        pos = n - 1
    buf[base + pos] = x
    buf[base + pos + n] = x
    return pos


@njit(cache=True, fastmath=_FIR_FLAGS)
def fir_output(w, wo, buf, bo, n):
    """Eq. 11: ``Σ_{i<n} w[wo+i]·buf[bo+i]`` (``bo`` = buffer base + pos)."""
    acc = 0.0
    for i in range(n):
        acc += w[wo + i] * buf[bo + i]
    return acc


@njit(cache=True, fastmath=_FIR_FLAGS)
def window_power(buf, bo, n):
    """``Σ_{i<n} buf[bo+i]²`` (the reference vector's energy, for NLMS)."""
    acc = 0.0
    for i in range(n):
        v = buf[bo + i]
        acc += v * v
    return acc


@njit(cache=True, fastmath=_FIR_FLAGS)
def lms_update(w, wo, buf, bo, n, step_e, keep):
    """Eq. 12 with leakage: ``w[wo+i] ← keep·w[wo+i] − step_e·buf[bo+i]``; returns ``Σ w²`` after.

    ``step_e`` is ``μ·e(n)`` (or ``μ_NLMS·e(n)``), ``keep = 1 − leak`` (1 for the paper's form).
    """
    acc = 0.0
    for i in range(n):
        v = keep * w[wo + i] - step_e * buf[bo + i]
        w[wo + i] = v
        acc += v * v
    return acc


@njit(cache=True)
def lms_step(w, buf, pos, n, x, e_offset, mu, leak, normalise, eps, clamp):
    """One offline sample of the paper LMS (Fig. 8): push ``x``, ``y = eq.11``, ``e = p + y``, eq. 12.

    ``e_offset`` is the primary ``p(n)``; the error is ``e = p + clamp(y)``.  Returns
    ``(pos, y, e)``.  ``normalise`` divides μ by ``eps + Σ x(n−i)²`` (NLMS); ``clamp`` ≤ 0 means
    no output clamp; ``leak`` is the per-sample leakage fraction.
    """
    pos = push(buf, 0, pos, n, x)
    y = fir_output(w, 0, buf, pos, n)
    if clamp > 0.0:
        if y > clamp:
            y = clamp
        elif y < -clamp:
            y = -clamp
    e = e_offset + y
    step = mu
    if normalise:
        step = mu / (eps + window_power(buf, pos, n))
    lms_update(w, 0, buf, pos, n, step * e, 1.0 - leak)
    return pos, y, e


# ---------------------------------------------------------------------------------------------
# secondary path as a filter on the reference (filtered-x)
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def two_tap_from_gain(g_re, g_im, omega_t, q):
    """Coefficients ``(a, b)`` of ``h(z) = a + b·z^{-q}`` with ``h(e^{jωT}) = Ĝ`` exactly.

    ``omega_t`` = ω·T (rad per sample), ``q`` ≥ 1 samples (pick q ≈ a quarter period so that
    ``sin(q·ωT)`` is far from 0).  This turns a complex gain at the running speed into a
    causal filter for the filtered-x reference.  Returns ``(a, b)``.
    """
    s = math.sin(q * omega_t)
    if abs(s) < 1e-6:
        return g_re, 0.0
    b = -g_im / s
    a = g_re - b * math.cos(q * omega_t)
    return a, b


@njit(cache=True)
def quarter_period_delay(omega_t, qmax):
    """Integer delay q ∈ [1, qmax] nearest to a quarter period ``π/(2·ωT)`` samples."""
    if omega_t <= 0.0:
        return qmax
    q = int(math.floor(0.5 * math.pi / omega_t + 0.5))
    if q < 1:
        q = 1
    if q > qmax:
        q = qmax
    return q


# ---------------------------------------------------------------------------------------------
# synchronous (quadrature) canceller, one harmonic
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def sync_output(w_re, w_im, c, s):
    """``Re(W·e^{jkθ})`` with ``W = w_re + j·w_im``, ``c = cos kθ``, ``s = sin kθ``."""
    return w_re * c - w_im * s


@njit(cache=True)
def sync_update(w_re, w_im, e, c, s, h_re, h_im, mu, keep):
    """``W ← keep·W − μ·H·2e·e^{−jkθ}``; returns the new ``(w_re, w_im)``.

    ``H = h_re + j·h_im`` is the phase correction (``conj(Ĝ)`` or ``1/Ĝ``).
    """
    # E = 2 e (c - j s)
    er = 2.0 * e * c
    ei = -2.0 * e * s
    # H*E
    pr = h_re * er - h_im * ei
    pi_ = h_re * ei + h_im * er
    return keep * w_re - mu * pr, keep * w_im - mu * pi_


@njit(cache=True)
def phase_correction(g_re, g_im, normalise):
    """``H = 1/Ĝ`` (normalise) or ``conj(Ĝ)``; ``(0, 0)`` for a zero/non-finite gain."""
    m2 = g_re * g_re + g_im * g_im
    if not (m2 > 1e-30) or not math.isfinite(m2):
        return 0.0, 0.0
    if normalise:
        return g_re / m2, -g_im / m2
    return g_re, -g_im


# ---------------------------------------------------------------------------------------------
# output stage
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def clamp(v, lim):
    """``v`` limited to ``[-lim, lim]`` (NaN → 0)."""
    if not (v == v):
        return 0.0
    if v > lim:
        return lim
    if v < -lim:
        return -lim
    return v


@njit(cache=True)
def output_stage(target, prev, gain, clamp_v, slew_step):
    """Fade gain, clamp and slew limit: returns the next output volts (never NaN).

    ``out = prev + clip(gain·clamp(target) − prev, ±slew_step)``, then clamped again.
    """
    t = gain * clamp(target, clamp_v)
    if not (prev == prev):
        prev = 0.0
    d = t - prev
    if d > slew_step:
        d = slew_step
    elif d < -slew_step:
        d = -slew_step
    return clamp(prev + d, clamp_v)


@njit(cache=True)
def fade_gain(gain, on, step):
    """Move the fade gain one step (``step = dt/fade_time``) towards 1 (``on``) or 0."""
    if on:
        gain += step
        if gain > 1.0:
            gain = 1.0
    else:
        gain -= step
        if gain < 0.0:
            gain = 0.0
    return gain


@njit(cache=True)
def _hyp(x, y):
    """``sqrt(x² + y²)`` (the magnitude of ``x + j·y``; no overflow guard, as the bank needs)."""
    return math.sqrt(x * x + y * y)

