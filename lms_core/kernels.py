"""Small pure numba kernels shared by the real-time bank and the offline API.

Two layers, in the manner of stumpy: each kernel is a private ``@njit(cache=True)`` function
(``_push``, ``_fir_output`` ...) that works on caller-owned preallocated arrays, allocates
nothing and checks nothing (real-time safe when called from jitted code: the bank's tick and
:mod:`lms_core.offline`'s loops call these, and the plant's input stage ``hil_sim.plant_kernels``
calls :func:`_clamp`, guarded by :func:`lms_core.numba_cache.guard_frozen`); each has a public wrapper of the same name without
the underscore (``push``, ``fir_output`` ...) for Python callers, which checks the arguments
first — arrays 1-D float64 and long enough for the offsets given, indices integers in range,
scalars finite — and raises ``ValueError`` naming the argument, its value and what was
expected, then calls the kernel.  The wrappers are not for the loop (they allocate on the
error path and cost a Python call).  The kernels are also valid plain Python, so
``NUMBA_DISABLE_JIT=1`` runs them unchanged (slowly).

Owns: the FIR history, eq. 11-12, the filtered-x two-tap filter, the synchronous canceller's
output and update, the output stage, the zeroing of a reset's fields.  May import: numpy, numba (nothing of ours).

Conventions
-----------
*Reference history* (``buf``, length ``2*N``): a "double-length" circular buffer.  ``pos`` is the
index of the newest sample; every value is written twice (at ``pos`` and ``pos + N``), so the
window ``buf[pos : pos + N]`` is always contiguous and holds ``x(n), x(n-1), …, x(n-N+1)``.
:func:`_push` moves ``pos`` one step back and returns the new position.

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

import numpy as np
from numba import njit

# The FIR sums may be reassociated (vectorised); no flag that lets LLVM assume finite values,
# so the guard's NaN checks elsewhere keep their meaning.
_FIR_FLAGS = {"reassoc", "contract"}

# ---------------------------------------------------------------------------------------------
# reference history
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def _push(buf, base, pos, n, x):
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
def _fir_output(w, wo, buf, bo, n):
    """Eq. 11: ``Σ_{i<n} w[wo+i]·buf[bo+i]`` (``bo`` = buffer base + pos)."""
    acc = 0.0
    for i in range(n):
        acc += w[wo + i] * buf[bo + i]
    return acc


@njit(cache=True, fastmath=_FIR_FLAGS)
def _window_power(buf, bo, n):
    """``Σ_{i<n} buf[bo+i]²`` (the reference vector's energy, for NLMS)."""
    acc = 0.0
    for i in range(n):
        v = buf[bo + i]
        acc += v * v
    return acc


@njit(cache=True, fastmath=_FIR_FLAGS)
def _lms_update(w, wo, buf, bo, n, step_e, keep):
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
def _lms_step(w, buf, pos, n, x, e_offset, mu, leak, normalise, eps, clamp):
    """One offline sample of the paper LMS (Fig. 8): push ``x``, ``y = eq.11``, ``e = p + y``, eq. 12.

    ``e_offset`` is the primary ``p(n)``; the error is ``e = p + clamp(y)``.  Returns
    ``(pos, y, e)``.  ``normalise`` divides μ by ``eps + Σ x(n−i)²`` (NLMS); ``clamp`` ≤ 0 means
    no output clamp; ``leak`` is the per-sample leakage fraction.
    """
    pos = _push(buf, 0, pos, n, x)
    y = _fir_output(w, 0, buf, pos, n)
    if clamp > 0.0:
        if y > clamp:
            y = clamp
        elif y < -clamp:
            y = -clamp
    e = e_offset + y
    step = mu
    if normalise:
        step = mu / (eps + _window_power(buf, pos, n))
    _lms_update(w, 0, buf, pos, n, step * e, 1.0 - leak)
    return pos, y, e


# ---------------------------------------------------------------------------------------------
# secondary path as a filter on the reference (filtered-x)
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def _two_tap_from_gain(g_re, g_im, omega_t, q):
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
def _quarter_period_delay(omega_t, qmax):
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
def _sync_output(w_re, w_im, c, s):
    """``Re(W·e^{jkθ})`` with ``W = w_re + j·w_im``, ``c = cos kθ``, ``s = sin kθ``."""
    return w_re * c - w_im * s


@njit(cache=True)
def _sync_update(w_re, w_im, e, c, s, h_re, h_im, mu, keep):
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
def _phase_correction(g_re, g_im, normalise):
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
def _clamp(v, lim):
    """``v`` limited to ``[-lim, lim]`` (NaN → 0)."""
    if not (v == v):
        return 0.0
    if v > lim:
        return lim
    if v < -lim:
        return -lim
    return v


@njit(cache=True)
def _output_stage(target, prev, gain, clamp_v, slew_step):
    """Fade gain, clamp and slew limit: returns the next output volts (never NaN).

    ``out = prev + clip(gain·clamp(target) − prev, ±slew_step)``, then clamped again.
    """
    t = gain * _clamp(target, clamp_v)
    if not (prev == prev):
        prev = 0.0
    d = t - prev
    if d > slew_step:
        d = slew_step
    elif d < -slew_step:
        d = -slew_step
    return _clamp(prev + d, clamp_v)


@njit(cache=True)
def _fade_gain(gain, on, step):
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


@njit(cache=True, inline="always")
def _zero_fields(m, base, fields):
    """``m[base + f] = 0`` for every offset ``f`` in the tuple ``fields``: the state a reset
    forgets (the tach's, an axis of the bank's).  RT-safe."""
    for f in fields:
        m[base + f] = 0.0


@njit(cache=True)
def _hyp(x, y):
    """``sqrt(x² + y²)`` (the magnitude of ``x + j·y``; no overflow guard, as the bank needs)."""
    return math.sqrt(x * x + y * y)



# ---------------------------------------------------------------------------------------------
# validating public wrappers (Python callers; not for the loop)
# ---------------------------------------------------------------------------------------------


def _int(fn, name, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not (lo <= v <= hi):
        raise ValueError(f"kernels.{fn}: {name} must be an integer in {lo}..{hi}, got {v!r}")
    return int(v)


def _real(fn, name, v, lo=-math.inf, hi=math.inf, finite=True):
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
    if ok:
        f = float(v)
        ok = (math.isfinite(f) or not finite) and (math.isnan(f) or lo <= f <= hi)
    if not ok:
        what = "a finite number" if finite else "a number"
        rng = "" if (lo == -math.inf and hi == math.inf) else f" in [{lo}, {hi}]"
        raise ValueError(f"kernels.{fn}: {name} must be {what}{rng}, got {v!r}")
    return float(v)


def _array(fn, name, a, writable=False):
    if not (isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1):
        desc = f"{a.dtype} array of shape {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"kernels.{fn}: {name} must be a 1-D float64 array, got {desc}")
    if writable and not a.flags.writeable:
        raise ValueError(f"kernels.{fn}: {name} must be writable (it is updated in place)")
    return a


def _window(fn, name, a, off, n, offname):
    """``a[off:off+n]`` must lie inside ``a`` and be finite."""
    _int(fn, offname, off, 0, max(a.size - n, 0) if a.size >= n else -1)
    win = a[off:off + n]
    bad = np.flatnonzero(~np.isfinite(win))
    if bad.size:
        k = off + int(bad[0])
        raise ValueError(f"kernels.{fn}: {name}[{k}] = {float(a[k])!r} is not finite")


def push(buf, base, pos, n, x):
    """Checked :func:`_push`: ``buf`` 1-D float64 with ``buf[base:base+2n]`` inside it, ``pos``
    in 0..n−1, ``x`` finite.  Returns the new ``pos``."""
    _array("push", "buf", buf, writable=True)
    n = _int("push", "n", n, 1, max(buf.size // 2, 1))
    base = _int("push", "base", base, 0, buf.size - 2 * n)
    pos = _int("push", "pos", pos, 0, n - 1)
    return _push(buf, base, pos, n, _real("push", "x", x))


def fir_output(w, wo, buf, bo, n):
    """Checked :func:`_fir_output` (eq. 11): ``Σ_{i<n} w[wo+i]·buf[bo+i]`` over finite windows."""
    _array("fir_output", "w", w)
    _array("fir_output", "buf", buf)
    n = _int("fir_output", "n", n, 1, max(min(w.size, buf.size), 1))
    _window("fir_output", "w", w, wo, n, "wo")
    _window("fir_output", "buf", buf, bo, n, "bo")
    return _fir_output(w, int(wo), buf, int(bo), n)


def window_power(buf, bo, n):
    """Checked :func:`_window_power`: ``Σ_{i<n} buf[bo+i]²`` over a finite window."""
    _array("window_power", "buf", buf)
    n = _int("window_power", "n", n, 1, max(buf.size, 1))
    _window("window_power", "buf", buf, bo, n, "bo")
    return _window_power(buf, int(bo), n)


def lms_update(w, wo, buf, bo, n, step_e, keep):
    """Checked :func:`_lms_update` (eq. 12 with leakage): ``keep`` in [0, 1], ``step_e`` finite;
    updates ``w[wo:wo+n]`` in place and returns ``Σ w²`` after."""
    _array("lms_update", "w", w, writable=True)
    _array("lms_update", "buf", buf)
    n = _int("lms_update", "n", n, 1, max(min(w.size, buf.size), 1))
    _window("lms_update", "w", w, wo, n, "wo")
    _window("lms_update", "buf", buf, bo, n, "bo")
    return _lms_update(w, int(wo), buf, int(bo), n, _real("lms_update", "step_e", step_e),
                       _real("lms_update", "keep", keep, 0.0, 1.0))


def lms_step(w, buf, pos, n, x, e_offset, mu, leak, normalise, eps, clamp):
    """Checked :func:`_lms_step` (one offline sample of the paper LMS): ``w`` of length ``n``,
    ``buf`` of length 2n, ``pos`` in 0..n−1, ``mu`` >= 0, ``leak`` in [0, 1), ``eps`` > 0,
    ``clamp`` finite (≤ 0: no clamp).  Returns ``(pos, y, e)``."""
    fn = "lms_step"
    _array(fn, "w", w, writable=True)
    _array(fn, "buf", buf, writable=True)
    n = _int(fn, "n", n, 1, 4096)
    if w.size != n or buf.size != 2 * n:
        raise ValueError(f"kernels.{fn}: w must have n = {n} weights and buf 2n = {2 * n} values, "
                         f"got {w.size} and {buf.size}")
    _window(fn, "w", w, 0, n, "w offset")
    _window(fn, "buf", buf, 0, 2 * n, "buf offset")
    pos = _int(fn, "pos", pos, 0, n - 1)
    leak = _real(fn, "leak", leak, 0.0, 1.0)
    if leak >= 1.0:
        raise ValueError(f"kernels.{fn}: leak must be in [0, 1), got {leak!r}")
    eps = _real(fn, "eps", eps, 0.0)
    if eps <= 0.0:
        raise ValueError(f"kernels.{fn}: eps must be a finite number > 0, got {eps!r}")
    return _lms_step(w, buf, pos, n, _real(fn, "x", x), _real(fn, "e_offset", e_offset),
                     _real(fn, "mu", mu, 0.0), leak, bool(normalise), eps, _real(fn, "clamp", clamp))


def two_tap_from_gain(g_re, g_im, omega_t, q):
    """Checked :func:`_two_tap_from_gain`: finite gain, ``omega_t`` in (0, π], ``q`` >= 1."""
    fn = "two_tap_from_gain"
    wt = _real(fn, "omega_t", omega_t, 0.0, math.pi)
    if wt <= 0.0:
        raise ValueError(f"kernels.{fn}: omega_t must be in (0, π] rad per sample, got {omega_t!r}")
    return _two_tap_from_gain(_real(fn, "g_re", g_re), _real(fn, "g_im", g_im), wt,
                              _int(fn, "q", q, 1, 1 << 20))


def quarter_period_delay(omega_t, qmax):
    """Checked :func:`_quarter_period_delay`: ``omega_t`` finite (≤ 0 gives ``qmax``), ``qmax``
    >= 1."""
    return _quarter_period_delay(_real("quarter_period_delay", "omega_t", omega_t),
                                 _int("quarter_period_delay", "qmax", qmax, 1, 1 << 20))


def sync_output(w_re, w_im, c, s):
    """Checked :func:`_sync_output`: ``Re(W·e^{jkθ})`` for finite arguments."""
    fn = "sync_output"
    return _sync_output(_real(fn, "w_re", w_re), _real(fn, "w_im", w_im), _real(fn, "c", c, -1.0, 1.0),
                        _real(fn, "s", s, -1.0, 1.0))


def sync_update(w_re, w_im, e, c, s, h_re, h_im, mu, keep):
    """Checked :func:`_sync_update`: finite arguments, ``mu`` >= 0, ``keep`` in [0, 1]."""
    fn = "sync_update"
    return _sync_update(_real(fn, "w_re", w_re), _real(fn, "w_im", w_im), _real(fn, "e", e),
                        _real(fn, "c", c, -1.0, 1.0), _real(fn, "s", s, -1.0, 1.0),
                        _real(fn, "h_re", h_re), _real(fn, "h_im", h_im), _real(fn, "mu", mu, 0.0),
                        _real(fn, "keep", keep, 0.0, 1.0))


def phase_correction(g_re, g_im, normalise):
    """Checked :func:`_phase_correction`: ``1/Ĝ`` or ``conj(Ĝ)`` of a finite gain (``(0, 0)``
    for a gain too small to invert)."""
    return _phase_correction(_real("phase_correction", "g_re", g_re),
                             _real("phase_correction", "g_im", g_im), bool(normalise))


def clamp(v, lim):
    """Checked :func:`_clamp`: ``v`` any number (NaN gives 0, as in the output stage), ``lim``
    finite >= 0."""
    return _clamp(_real("clamp", "v", v, finite=False), _real("clamp", "lim", lim, 0.0))


def output_stage(target, prev, gain, clamp_v, slew_step):
    """Checked :func:`_output_stage`: ``target`` any number (non-finite is the case the stage
    exists for), ``prev`` finite, ``gain`` in [0, 1], ``clamp_v`` > 0, ``slew_step`` >= 0."""
    fn = "output_stage"
    cv = _real(fn, "clamp_v", clamp_v, 0.0)
    if cv <= 0.0:
        raise ValueError(f"kernels.{fn}: clamp_v must be a finite number > 0, got {clamp_v!r}")
    return _output_stage(_real(fn, "target", target, finite=False), _real(fn, "prev", prev),
                         _real(fn, "gain", gain, 0.0, 1.0), cv, _real(fn, "slew_step", slew_step, 0.0))


def fade_gain(gain, on, step):
    """Checked :func:`_fade_gain`: ``gain`` in [0, 1], ``step`` finite >= 0."""
    return _fade_gain(_real("fade_gain", "gain", gain, 0.0, 1.0), bool(on),
                      _real("fade_gain", "step", step, 0.0))
