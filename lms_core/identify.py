"""Secondary-path identification: a small stepped-sine probe on the running rig.

The path the filtered-x and synchronous algorithms need is correction voltage → error signal
(sensor volts, and control volts for force mode) through the closed PID loop, *as the bank sees
it*: the correction written after sample ``n`` is held over the next tick, so the gain includes
the loop's one-tick delay and the ZOH.  :class:`Identifier` is a controller (``tick(sample,
out)``, like :class:`lms_core.bank.Bank`) that drives one axis at a time with
``amplitude·sin(2πf·n/fs)`` over a frequency grid and records every sample; :meth:`result`
fits, per window, input and each of the eight outputs by least squares on
``[cos, sin]`` of the probe, a constant, and cos/sin of 1×, 2×, 3× of the rotor angle from the
tach (so a spinning, unbalanced rotor's synchronous runout does not leak into the estimate; a
grid point on a running harmonic cannot be separated from the runout and is interpolated from
its neighbours, listed in ``interpolated``),
and returns a :class:`~lms_core.path.SecondaryPath` with the full 4×4 matrix per frequency.

``merge(base, extra)`` adds a refined grid to a table.  Running the probe on the simulated plant
(``identify_plant``, and ``python -m hil_sim.identify``, which writes the shipped default
``lms_core/secondary_path.json``) is the plant's side and lives in ``hil_sim.identify``: this
module is the DSP only (estimating the path from recorded data) and imports ``lms_core`` and
``drivers.sample``.

Real-time: ``tick`` is one jitted call writing one row of the preallocated record (no
allocation after construction; the record may be a caller's buffer, e.g. shared memory, see
``buffer``); :meth:`restart` re-arms it without allocating.  :meth:`result` allocates (not RT).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers.sample import CONTROL, N_AXES, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES
from lms_core.path import SecondaryPath
from lms_core.tach import TACH_LOCKED, TS_ANGLE, TS_STATE, new_tach_state, tach_tick

DEFAULT_AMPLITUDE_V = 0.05
#: columns of the per-tick record: probe phase, probe V, tach angle, 4 sensor V, 4 control V
REC_WIDTH = 3 + 2 * N_AXES


def _schedule(f, fs, axes, settle_s, settle_cycles, measure_s, measure_cycles):
    """(schedule int64[P, 5] of (axis, frequency index, start, measure start, end), ticks)."""
    sched = []
    t = 0
    for a in axes:
        for i, fi in enumerate(f):
            settle = int(math.ceil(max(settle_s, settle_cycles / fi) * fs))
            meas = int(math.ceil(max(measure_s, measure_cycles / fi) * fs))
            # whole probe periods in the measurement window where possible
            per = fs / fi
            meas = max(meas, int(round(round(meas / per) * per)))
            sched.append((a, i, t, t + settle, t + settle + meas))
            t += settle + meas
    return np.array(sched, dtype=np.int64).reshape(-1, 5), int(t)


@njit(cache=True)
def _ident_tick(sched, freq_hz, probe_v, rec, tach, sample, out, k, seg, fs):
    """One probe tick: tach, schedule segment, probe value into ``out``, record row ``k``.
    Returns the segment index.  RT-safe (no allocation)."""
    for i in range(out.shape[0]):
        out[i] = 0.0
    tach_tick(tach, 0, sample[TACH], sample[TACH_EDGE_AGE], sample[TACH_EDGES])
    while seg + 1 < sched.shape[0] and k >= sched[seg, 4]:
        seg += 1
    a = sched[seg, 0]
    fi = sched[seg, 1]
    arg = 2.0 * math.pi * freq_hz[fi] * (k - sched[seg, 2]) / fs
    u = probe_v[fi] * math.sin(arg)
    r = rec[k]
    r[0] = arg
    r[1] = u
    r[2] = tach[TS_ANGLE] if tach[TS_STATE] == TACH_LOCKED else math.nan
    for i in range(N_AXES):
        r[3 + i] = sample[SENSOR + i]
        r[3 + N_AXES + i] = sample[CONTROL + i]
    out[a] = u
    return seg


def default_grid(fs: float = 2000.0, n: int = 48, fmin: float = 5.0) -> np.ndarray:
    """Log-spaced probe frequencies from ``fmin`` to 0.98·Nyquist (Hz)."""
    return np.geomspace(fmin, 0.49 * fs, n)


class Identifier:
    """Stepped-sine identification controller.

    ``fs`` sample rate; ``freq_hz`` grid (default :func:`default_grid`); ``amplitude`` probe V
    at and below ``knee_hz``; above it the probe grows as ``(f/knee_hz)²`` up to
    ``max_amplitude`` (the path falls as 1/f² above the rigid modes, so the response stays above
    the sensor noise); ``axes`` input axes to probe (default all four); ``settle_s`` /
    ``settle_cycles`` and ``measure_s`` / ``measure_cycles``: per point, the longer is used;
    ``buffer`` an optional preallocated ``float64[>= n_ticks, REC_WIDTH]`` record (e.g. a
    shared-memory view: the daemon's hard loop records into it and the supervisor fits it).
    """

    def __init__(self, fs: float = 2000.0, freq_hz=None, amplitude: float = DEFAULT_AMPLITUDE_V,
                 axes=(0, 1, 2, 3), settle_s: float = 0.08, settle_cycles: float = 4.0,
                 measure_s: float = 0.15, measure_cycles: float = 8.0, knee_hz: float = 100.0,
                 max_amplitude: float = 1.0, buffer=None):
        if not (math.isfinite(fs) and fs > 0):
            raise ValueError(f"fs must be > 0 Hz, got {fs!r}")
        f = default_grid(fs) if freq_hz is None else np.asarray(freq_hz, dtype=np.float64)
        if f.ndim != 1 or f.size < 1 or np.any(~np.isfinite(f)) or np.any(f <= 0) or np.any(f >= fs / 2):
            raise ValueError(f"freq_hz must be frequencies in (0, fs/2) = (0, {fs / 2:g}) Hz")
        if np.any(np.diff(f) <= 0):
            raise ValueError("freq_hz must be strictly increasing")
        if not (math.isfinite(amplitude) and amplitude > 0):
            raise ValueError(f"amplitude must be > 0 V, got {amplitude!r}")
        axes = tuple(int(a) for a in axes)
        if not axes or any(not 0 <= a < N_AXES for a in axes) or len(set(axes)) != len(axes):
            raise ValueError(f"axes must be distinct axis indices in 0..3, got {axes!r}")
        self.fs = float(fs)
        self.freq_hz = f
        self.amplitude = float(amplitude)
        if not (math.isfinite(knee_hz) and knee_hz > 0 and math.isfinite(max_amplitude)
                and max_amplitude >= amplitude):
            raise ValueError(f"knee_hz must be > 0 and max_amplitude >= amplitude, got {knee_hz!r}, {max_amplitude!r}")
        self.probe_v = np.minimum(max_amplitude, amplitude * np.maximum(1.0, (f / knee_hz) ** 2))
        self.axes = axes
        self._sched, self.n_ticks = _schedule(f, self.fs, axes, settle_s, settle_cycles,
                                              measure_s, measure_cycles)
        # recorded: probe phase argument, probe value, tach angle (NaN if unlocked), 4 sensor, 4 control
        if buffer is None:
            self._rec = np.full((self.n_ticks, REC_WIDTH), np.nan)
        else:
            if not (isinstance(buffer, np.ndarray) and buffer.dtype == np.float64
                    and buffer.ndim == 2 and buffer.shape[1] == REC_WIDTH
                    and buffer.shape[0] >= self.n_ticks):
                raise ValueError(f"buffer must be float64[>= {self.n_ticks}, {REC_WIDTH}], got "
                                 f"{getattr(buffer, 'dtype', type(buffer).__name__)}"
                                 f"{getattr(buffer, 'shape', '')}")
            self._rec = buffer[:self.n_ticks]
        self._tach = new_tach_state(fs)
        self._tach0 = self._tach.copy()
        self._k = 0
        self._seg = 0

    @staticmethod
    def ticks_for(fs: float = 2000.0, freq_hz=None, axes=(0, 1, 2, 3), settle_s: float = 0.08,
                  settle_cycles: float = 4.0, measure_s: float = 0.15,
                  measure_cycles: float = 8.0) -> int:
        """Length of the probe schedule in ticks (to size a record buffer; not RT)."""
        f = default_grid(fs) if freq_hz is None else np.asarray(freq_hz, dtype=np.float64)
        return _schedule(f, float(fs), tuple(axes), settle_s, settle_cycles, measure_s,
                         measure_cycles)[1]

    @property
    def ticks_done(self) -> int:
        """Ticks recorded so far in this run."""
        return self._k

    def restart(self) -> None:
        """Start the schedule again from its first point (RT-safe: no allocation; the record
        buffer is overwritten as the run goes, the tach tracker re-acquires)."""
        self._tach[:] = self._tach0
        self._k = 0
        self._seg = 0

    def finish_from(self, record) -> None:
        """Take a complete record made by another Identifier with the same settings (e.g. the
        hard loop's, through shared memory) so :meth:`result` can fit it here (not RT)."""
        rec = np.asarray(record, dtype=np.float64)
        if rec.shape[0] < self.n_ticks or rec.shape[1:] != (REC_WIDTH,):
            raise ValueError(f"record must be float64[>= {self.n_ticks}, {REC_WIDTH}], got {rec.shape}")
        self._rec[:] = rec[:self.n_ticks]
        self._k = self.n_ticks

    @property
    def seconds(self) -> float:
        """Duration of the whole probe schedule, s."""
        return self.n_ticks / self.fs

    @property
    def done(self) -> bool:
        return self._k >= self.n_ticks

    def tick(self, sample, out) -> None:
        """Record this sample and write the probe for the next tick (zeros when done).
        RT-safe: one jitted call on the preallocated record, no allocation."""
        if self._k >= self.n_ticks:
            out[:] = 0.0
            return
        self._seg = _ident_tick(self._sched, self.freq_hz, self.probe_v, self._rec, self._tach,
                                sample, out, self._k, self._seg, self.fs)
        self._k += 1

    def result(self, provenance: str = "") -> SecondaryPath:
        """Fit the recorded windows; returns the 4×4 table per frequency (allocates)."""
        if not self.done:
            raise RuntimeError(f"identification not finished: {self._k} of {self.n_ticks} ticks")
        nf = self.freq_hz.size
        gain = np.zeros((2, nf, N_AXES, N_AXES), dtype=np.complex128)
        bad = np.zeros((N_AXES, nf), dtype=bool)
        for a, i, n0, m0, m1 in self._sched:
            w = self._rec[m0:m1]
            arg = w[:, 0]
            cols = [np.cos(arg), np.sin(arg), np.ones(arg.size)]
            th = w[:, 2]
            if np.all(np.isfinite(th)):
                f_rot = np.unwrap(th)[-1] - np.unwrap(th)[0]
                f_rot = f_rot / (2 * np.pi) * self.fs / max(1, th.size - 1)
                # a probe on a running harmonic cannot be told from the runout: interpolate it
                resolution = 1.2 * self.fs / th.size
                if any(abs(self.freq_hz[i] - h * f_rot) < resolution for h in (1, 2, 3)):
                    bad[a, i] = True
                for h in (1, 2, 3):
                    cols += [np.cos(h * th), np.sin(h * th)]
            X = np.column_stack(cols)
            Y = np.column_stack([w[:, 1], w[:, 3:]])
            coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
            z = coef[0] - 1j * coef[1]           # complex amplitude, y = Re(z e^{j arg})
            g = z[1:] / z[0]
            gain[0, i, :, a] = g[:N_AXES]
            gain[1, i, :, a] = g[N_AXES:]
        for a in self.axes:
            good = ~bad[a]
            if bad[a].any() and good.sum() >= 2:
                for m in range(2):
                    for o in range(N_AXES):
                        g = gain[m, :, o, a]
                        g[bad[a]] = (np.interp(self.freq_hz[bad[a]], self.freq_hz[good], g[good].real)
                                     + 1j * np.interp(self.freq_hz[bad[a]], self.freq_hz[good], g[good].imag))
        self.interpolated = {("1x", "1y", "2x", "2y")[a]: self.freq_hz[bad[a]].tolist() for a in self.axes}
        missing = [a for a in range(N_AXES) if a not in self.axes]
        for a in missing:  # not probed: keep the diagonal from a probed axis of the same kind
            src = self.axes[0]
            gain[:, :, a, a] = gain[:, :, src, src]
        fir = fit_fir(self.freq_hz, gain, self.fs)
        prov = provenance or (f"lms_core.identify: stepped sine {self.amplitude:g} V (x (f/knee)^2 above the knee, "
                              f"at most {self.probe_v.max():g} V), {nf} frequencies "
                              f"{self.freq_hz[0]:.3g}-{self.freq_hz[-1]:.4g} Hz, inputs "
                              f"{[('1x', '1y', '2x', '2y')[a] for a in self.axes]}")
        return SecondaryPath(self.freq_hz.copy(), gain, fir=fir, fs_hz=self.fs, provenance=prov)


def fit_fir(freq_hz, gain, fs: float, taps: int = 64, ridge: float = 1e-4) -> np.ndarray:
    """Per axis and mode, the real FIR ``h[0..taps)`` at ``fs`` whose response best matches the
    diagonal of ``gain`` (complex [2, F, 4, 4]) interpolated on a dense grid up to 0.49·fs, in
    relative terms (weights 1/max(|G|, 0.1% of the largest)), with a small ridge; for ``path_model = fir`` (filtered-x
    with broadband references).  Returns float64[2, 4, taps]."""
    fg = np.asarray(freq_hz, dtype=np.float64)
    f = np.linspace(0.0, min(fg[-1], 0.49 * fs), 8 * taps)    # dense: the table interpolated
    wT = 2.0 * np.pi * f / fs
    A = np.exp(-1j * np.outer(wT, np.arange(taps)))
    out = np.zeros((2, N_AXES, taps))
    for m in range(2):
        for a in range(N_AXES):
            gg = gain[m, :, a, a]
            g = np.interp(f, fg, gg.real) + 1j * np.interp(f, fg, gg.imag)
            w = 1.0 / np.maximum(np.abs(g), 1e-3 * np.max(np.abs(g)) + 1e-12)
            M = np.vstack([(A * w[:, None]).real, (A * w[:, None]).imag,
                           math.sqrt(ridge) * np.eye(taps)])
            rhs = np.concatenate([(g * w).real, (g * w).imag, np.zeros(taps)])
            out[m, a], *_ = np.linalg.lstsq(M, rhs, rcond=None)
    return out


def merge(base: SecondaryPath, extra: SecondaryPath, provenance: str = "") -> SecondaryPath:
    """``base`` with the frequencies of ``extra`` added (``extra`` wins where both have one);
    the FIR of ``base`` is kept (it was fitted to ``base``'s grid).  Not RT."""
    f = np.concatenate([base.freq_hz, extra.freq_hz])
    g = np.concatenate([base.gain, extra.gain], axis=1)
    src = np.concatenate([np.zeros(base.freq_hz.size), np.ones(extra.freq_hz.size)])
    order = np.lexsort((-src, f))            # by frequency, extra first on a tie
    f, g = f[order], g[:, order]
    keep = np.concatenate([[True], np.diff(f) > 0])
    return SecondaryPath(f[keep], g[:, keep], fir=base.fir, fs_hz=base.fs_hz,
                         provenance=provenance or base.provenance)
