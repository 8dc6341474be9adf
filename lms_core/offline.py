"""Offline API for replaying recorded data: one class per algorithm, ``run(reference, primary)``.

The shape follows padasip (``y, e, w = f.run(...)``) without its pitfalls:

* inputs are validated (1-D, same length, finite) with errors that name the argument;
* ``run`` never mutates the object: it starts from ``w0`` every time and returns the final
  weights in the result (``res.w_final``), so two runs on the same data give the same answer;
* the weight history ``w[n]`` holds the weights *used for* ``y(n)`` (before the update that uses
  ``e(n)``), as in padasip, so ``y[n] == w[n] @ x_vector(n)`` exactly;
* the paper's sign convention (Fig. 8): ``e = p + y`` (the output is *added* to the primary),
  ``w ← w − μ·e·x``.  (padasip's ``FilterLMS`` uses ``e = d − y``, ``w ← w + μ·e·x``, the same
  filter with ``d = −p``.)

They call the very kernels the real-time bank uses (:mod:`lms_core.kernels`).  Not real-time
code (allocates the outputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from lms_core import kernels as K


@dataclass(frozen=True)
class Result:
    """``y`` output, ``e`` error, ``w`` weight history (n, n_weights), ``w_final``."""

    y: np.ndarray
    e: np.ndarray
    w: np.ndarray
    w_final: np.ndarray

    def __iter__(self):  # y, e, w = f.run(...)
        return iter((self.y, self.e, self.w))


def _vec(name, v, n=None):
    a = np.ascontiguousarray(v, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} has length {a.shape[0]}, expected {n} (same as reference)")
    if not np.all(np.isfinite(a)):
        k = int(np.flatnonzero(~np.isfinite(a))[0])
        raise ValueError(f"{name}[{k}] = {a[k]!r} is not finite")
    return a


def _pos(name, v, allow_zero=True):
    v = float(v)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>=' if allow_zero else '>'} 0, got {v!r}")
    return v


def _taps(taps):
    if not (isinstance(taps, (int, np.integer)) and 1 <= taps <= 4096):
        raise ValueError(f"taps must be an integer in 1..4096, got {taps!r}")
    return int(taps)


def _leak(leak):
    v = _pos("leak", leak)
    if v >= 1:
        raise ValueError(f"leak must be < 1, got {leak!r}")
    return v


def _fir_arg(name, h):
    h = _vec(name, h)
    if not (1 <= h.size <= 4096):
        raise ValueError(f"{name} must have 1..4096 taps, got {h.size}")
    return h


@njit(cache=True)
def _run_paper(x, p, w, buf, mu, leak, normalise, eps, clamp, y, e, wh):
    n = w.shape[0]
    pos = 0
    for k in range(x.shape[0]):
        for i in range(n):
            wh[k, i] = w[i]
        pos, yk, ek = K._lms_step(w, buf, pos, n, x[k], p[k], mu, leak, normalise, eps, clamp)
        y[k] = yk
        e[k] = ek


@njit(cache=True)
def _run_fx(x, p, w, buf, fbuf, hmodel, mbuf, htrue, tbuf, mu, leak, normalise, eps, y, e, wh):
    """Filtered-x over arrays: e = p + (s*y); update with x' = ŝ*x."""
    n = w.shape[0]
    nm = hmodel.shape[0]
    nt = htrue.shape[0]
    pos = 0
    fpos = 0
    mpos = 0
    tpos = 0
    for k in range(x.shape[0]):
        for i in range(n):
            wh[k, i] = w[i]
        pos = K._push(buf, 0, pos, n, x[k])
        yk = K._fir_output(w, 0, buf, pos, n)
        y[k] = yk
        tpos = K._push(tbuf, 0, tpos, nt, yk)
        ek = p[k] + K._fir_output(htrue, 0, tbuf, tpos, nt)
        e[k] = ek
        mpos = K._push(mbuf, 0, mpos, nm, x[k])
        xf = K._fir_output(hmodel, 0, mbuf, mpos, nm)
        fpos = K._push(fbuf, 0, fpos, n, xf)
        step = mu
        if normalise:
            step = mu / (eps + K._window_power(fbuf, fpos, n))
        K._lms_update(w, 0, fbuf, fpos, n, step * ek, 1.0 - leak)


@njit(cache=True)
def _run_sync(angle, p, harm, hre, him, w, htrue, tbuf, mu, leak, y, e, wh):
    nh = harm.shape[0]
    nt = htrue.shape[0]
    tpos = 0
    for k in range(angle.shape[0]):
        yk = 0.0
        for j in range(nh):
            wh[k, 2 * j] = w[2 * j]
            wh[k, 2 * j + 1] = w[2 * j + 1]
            c = np.cos(harm[j] * angle[k])
            s = np.sin(harm[j] * angle[k])
            yk += K._sync_output(w[2 * j], w[2 * j + 1], c, s)
        y[k] = yk
        tpos = K._push(tbuf, 0, tpos, nt, yk)
        ek = p[k] + K._fir_output(htrue, 0, tbuf, tpos, nt)
        e[k] = ek
        for j in range(nh):
            c = np.cos(harm[j] * angle[k])
            s = np.sin(harm[j] * angle[k])
            wr, wi = K._sync_update(w[2 * j], w[2 * j + 1], ek, c, s, hre[j], him[j], mu, 1.0 - leak)
            w[2 * j] = wr
            w[2 * j + 1] = wi


class PaperLMS:
    """The paper's LMS, eq. 11–12: ``y = Σ w_i x(n−i)``, ``e = p + y``, ``w_i −= μ e x(n−i)``.

    ``taps`` N; ``mu`` μ; ``leak`` per-sample leakage (``w ← (1−leak)w − …``); ``normalise``
    NLMS (μ/(eps+‖x‖²)); ``clamp`` output clamp (None: none); ``w0`` initial weights.
    """

    def __init__(self, taps: int = 20, mu: float = 0.01, leak: float = 0.0, normalise: bool = False,
                 eps: float = 1e-6, clamp: float | None = None, w0=None):
        self.taps = _taps(taps)
        self.mu = _pos("mu", mu)
        self.leak = _leak(leak)
        self.normalise = bool(normalise)
        self.eps = _pos("eps", eps, allow_zero=False)
        self.clamp = 0.0 if clamp is None else _pos("clamp", clamp, allow_zero=False)
        self.w0 = np.zeros(self.taps) if w0 is None else _vec("w0", w0, self.taps)

    def run(self, reference, primary) -> Result:
        """Run over arrays: ``reference`` x(n), ``primary`` p(n) (same length)."""
        x = _vec("reference", reference)
        p = _vec("primary", primary, x.size)
        w = self.w0.copy()
        buf = np.zeros(2 * self.taps)
        y = np.empty(x.size)
        e = np.empty(x.size)
        wh = np.empty((x.size, self.taps))
        _run_paper(x, p, w, buf, self.mu, self.leak, self.normalise, self.eps, self.clamp, y, e, wh)
        return Result(y, e, wh, w)


class FxLMS:
    """Filtered-x LMS: the update uses the reference filtered by the secondary-path model ŝ.

    ``path_model`` ŝ (FIR taps); the error is ``e = p + s*y`` where ``s`` is ``true_path``
    (default: the model itself; pass the measured/simulated path to study model error).
    """

    def __init__(self, taps: int = 20, mu: float = 0.01, path_model=(1.0,), true_path=None,
                 leak: float = 0.0, normalise: bool = False, eps: float = 1e-6, w0=None):
        self.taps = _taps(taps)
        self.mu = _pos("mu", mu)
        self.leak = _leak(leak)
        self.path_model = _fir_arg("path_model", path_model)
        self.true_path = self.path_model.copy() if true_path is None else _fir_arg("true_path", true_path)
        self.normalise = bool(normalise)
        self.eps = _pos("eps", eps, allow_zero=False)
        self.w0 = np.zeros(self.taps) if w0 is None else _vec("w0", w0, self.taps)

    def run(self, reference, primary) -> Result:
        x = _vec("reference", reference)
        p = _vec("primary", primary, x.size)
        w = self.w0.copy()
        n = self.taps
        y = np.empty(x.size)
        e = np.empty(x.size)
        wh = np.empty((x.size, n))
        _run_fx(x, p, w, np.zeros(2 * n), np.zeros(2 * n), self.path_model,
                np.zeros(2 * self.path_model.size), self.true_path, np.zeros(2 * self.true_path.size),
                self.mu, self.leak, self.normalise, self.eps, y, e, wh)
        return Result(y, e, wh, w)


class SyncCanceller:
    """Synchronous (quadrature) canceller: two weights per harmonic on cos/sin of the angle.

    ``harmonics`` e.g. ``(1,)`` or ``(1, 2, 3)``; ``path_gain`` the secondary-path complex gain
    at each harmonic (a complex or a sequence, one per harmonic; 1 = none); ``normalise`` uses
    ``1/Ĝ`` (else ``conj(Ĝ)``) as the phase correction.  ``run(angle, primary)``: the reference
    is the rotor angle (rad) per sample; the error is ``e = p + s*y`` with ``true_path`` FIR
    ``s`` (default ``(1,)``: the output adds directly).  Weights ``w = [Re W_1, Im W_1, …]`` with
    ``y = Σ Re(W_k e^{jkθ})``.
    """

    def __init__(self, harmonics=(1,), mu: float = 0.01, path_gain=1.0, normalise: bool = True,
                 leak: float = 0.0, true_path=(1.0,), w0=None):
        h = np.asarray(harmonics, dtype=np.float64).ravel()
        if h.size < 1 or np.any(h < 1) or np.any(h != np.round(h)):
            raise ValueError(f"harmonics must be positive integers, got {harmonics!r}")
        self.harmonics = h
        self.mu = _pos("mu", mu)
        self.leak = _leak(leak)
        g = np.broadcast_to(np.asarray(path_gain, dtype=np.complex128), h.shape).copy()
        if not np.all(np.isfinite(g)) or np.any(g == 0):
            raise ValueError(f"path_gain must be finite and non-zero per harmonic, got {path_gain!r}")
        self.path_gain = g
        self.normalise = bool(normalise)
        corr = (1.0 / g) if self.normalise else np.conj(g)
        self._hre = np.ascontiguousarray(corr.real)
        self._him = np.ascontiguousarray(corr.imag)
        self.true_path = _fir_arg("true_path", true_path)
        self.w0 = np.zeros(2 * h.size) if w0 is None else _vec("w0", w0, 2 * h.size)

    def run(self, reference, primary) -> Result:
        th = _vec("reference", reference)
        p = _vec("primary", primary, th.size)
        w = self.w0.copy()
        y = np.empty(th.size)
        e = np.empty(th.size)
        wh = np.empty((th.size, w.size))
        _run_sync(th, p, self.harmonics, self._hre, self._him, w, self.true_path,
                  np.zeros(2 * self.true_path.size), self.mu, self.leak, y, e, wh)
        return Result(y, e, wh, w)
