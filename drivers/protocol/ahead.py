"""Look-ahead values between volts and their int16 wire form (command frames v3/v2).

Owns the conversion rules of docs/protocol.md, "Look-ahead": 0.5 mV per step, NaN/inf ->
:data:`~drivers.protocol.layout.AHEAD_NONE` (no prediction), clamped to +-10 V; the per-value
reference :func:`ahead_to_raw`, the jitted whole-block forms the drivers' hot path calls
(:func:`ahead_to_raw_into`, :func:`ahead_clean_into`; private kernels behind thin wrappers,
the kernels take every limit as an argument so that their numba cache cannot hold a stale
constant of another module) and :func:`warmup` to compile them.  Imports ``numpy``, ``numba``,
``drivers.sample`` and ``drivers.protocol.layout``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers import sample as S

from .layout import AHEAD_LSB_V, AHEAD_NONE, AHEAD_RAW_LIMIT, COMMAND_VOLT_LIMIT, N_AHEAD

_AHEAD_SCALE = 1.0 / AHEAD_LSB_V      # 2000 steps per volt (exactly 2000.0)


def ahead_to_raw(v: float) -> int:
    """One look-ahead value in volts -> its int16 wire value: NaN/inf -> :data:`AHEAD_NONE`
    (no prediction), beyond +-10 V clamped to +-10 V (+-20000), else round(v / 0.5 mV).  RT-safe."""
    if v != v or v == math.inf or v == -math.inf:
        return AHEAD_NONE
    r = int(round(v * _AHEAD_SCALE))
    if r > AHEAD_RAW_LIMIT:
        return AHEAD_RAW_LIMIT
    if r < -AHEAD_RAW_LIMIT:
        return -AHEAD_RAW_LIMIT
    return r


# the kernels take every limit as an argument: numba's cache=True watches this file only, so a
# constant of .layout compiled in would go stale when layout.py alone changes
@njit(cache=True)
def _ahead_raw_kernel(src, raw, vlim, rlim, none, scale):  # pragma: no cover - jitted
    """src float64[AHEAD, N_AXES] volts -> raw int16[AHEAD * N_AXES] wire values (row-major):
    non-finite -> ``none``, at or beyond +-vlim -> +-rlim, else rint(v * scale)."""
    nax = src.shape[1]
    for j in range(src.shape[0]):
        for i in range(nax):
            v = src[j, i]
            k = j * nax + i
            if v != v or v == np.inf or v == -np.inf:
                raw[k] = none
            elif v >= vlim:
                raw[k] = rlim
            elif v <= -vlim:
                raw[k] = -rlim
            else:
                raw[k] = np.int16(np.rint(v * scale))


@njit(cache=True)
def _ahead_clean_kernel(src, lim, dst, counts):  # pragma: no cover - jitted
    """Sanitise src float64[AHEAD, N_AXES] into dst: NaN stays NaN (no prediction), +-inf ->
    NaN (counts[0] += 1 each), beyond +-lim clamped (counts[1] += 1 each)."""
    for j in range(src.shape[0]):
        for i in range(src.shape[1]):
            v = src[j, i]                # NaN fails every test below and stays NaN
            if v == np.inf or v == -np.inf:
                v = np.nan
                counts[0] += 1
            elif v > lim:
                v = lim
                counts[1] += 1
            elif v < -lim:
                v = -lim
                counts[1] += 1
            dst[j, i] = v


def ahead_to_raw_into(ahead, raw) -> None:
    """Convert a look-ahead ``float64[AHEAD, N_AXES]`` (volts, NaN = no prediction) into its
    16 int16 wire values in ``raw`` (``np.empty(N_AHEAD, np.int16)``), as :func:`ahead_to_raw`
    does per value.  RT-safe (one jitted call, no allocation); the caller keeps both arrays
    (no checks here: :meth:`drivers.base.Driver.write` has validated the shape)."""
    _ahead_raw_kernel(ahead, raw, COMMAND_VOLT_LIMIT, AHEAD_RAW_LIMIT, AHEAD_NONE, _AHEAD_SCALE)


def ahead_clean_into(ahead, dst, counts) -> None:
    """Copy ``ahead`` (float64[AHEAD, N_AXES]) into ``dst`` sanitised for sending: NaN kept
    (no prediction), +-inf -> NaN (``counts[0]`` += 1 each), beyond +-10 V clamped (``counts[1]``
    += 1 each).  ``counts`` is an int64[2].  RT-safe (one jitted call, no allocation)."""
    _ahead_clean_kernel(ahead, COMMAND_VOLT_LIMIT, dst, counts)


def warmup() -> None:
    """Compile (or load from the numba cache) the look-ahead kernels.  Not RT-safe; the
    drivers call it at construction so that the first write in the loop does not compile."""
    a = S.new_ahead()
    a[0, 0] = 1.0
    a[0, 1] = 11.0
    a[0, 2] = math.inf
    strided = np.full((S.AHEAD, 2 * S.N_AXES), np.nan)[:, ::2]   # a non-contiguous view too
    for src in (a, strided):
        ahead_to_raw_into(src, np.empty(N_AHEAD, np.int16))
        ahead_clean_into(src, S.new_ahead(), np.zeros(2, np.int64))

