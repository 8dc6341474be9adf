"""Stepped-sine FRF on the nonlinear time-domain model (paper Fig. 6/7 validation).

From the correction-voltage input of one axis to the sensor voltage of another, with all PIDs
closed, non-rotating, no imbalance, at a nominal operating amplitude.  Per frequency the plant
is driven by ``amplitude * sin(2 pi f t)`` (held per tick, as the DAQ does), left to settle, and
the response over whole periods is projected on sine and cosine (least squares) for input and
output alike: ``H = Y / U``.

Not real-time code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers import sample as S
from .params import Params
from .plant import AUX_LEN, Plant

DEFAULT_AMPLITUDE_V = 0.05
SETTLE_S = 0.15
SETTLE_CYCLES = 5
MEASURE_S = 0.3
MEASURE_CYCLES = 10
NYQUIST_MARGIN = 0.99  # points at the Nyquist frequency are measured at 0.99 fs/2


SNR_MIN = 3.0          # |H| below SNR_MIN x the noise floor: the phase is not drawn
# A resonance is listed only where |H| stands PEAK_SNR x above its noise floor and its dips on
# both sides are deeper than SNR_MIN x that floor.  The floor is the standard error of |H|; on
# an output the input does not reach, |H| is noise (Rayleigh-distributed with that scale), and
# the largest of 80 such points is about 3x the floor, so SNR_MIN alone would list noise.  A
# noise point reaches 10x with probability exp(-50).  The plant's real peaks stand ~1000x above.
PEAK_SNR = 10.0


@dataclass
class FRF:
    input: str
    output: str
    freq_hz: np.ndarray
    h: np.ndarray          # complex V/V
    amplitude_v: float
    fs: float
    noise_floor: np.ndarray | None = None   # V/V: standard error of |H| from the fit residual

    @property
    def mag(self) -> np.ndarray:
        return np.abs(self.h)

    @property
    def phase_deg(self) -> np.ndarray:
        return np.degrees(np.angle(self.h))

    def peaks_hz(self, min_rel: float = 0.05, min_prominence: float = 0.01) -> list[float]:
        """The resonances: local maxima of |H| that stand above the noise floor (PEAK_SNR)."""
        return find_peaks(self.freq_hz, self.mag, min_rel=min_rel, min_prominence=min_prominence,
                          noise_floor=self.noise_floor)

    def noise_maxima_hz(self, min_rel: float = 0.05, min_prominence: float = 0.01) -> list[float]:
        """Maxima that would be peaks but for the noise floor (not in peaks_hz): noise."""
        if self.noise_floor is None:
            return []
        real = self.peaks_hz(min_rel, min_prominence)
        every = find_peaks(self.freq_hz, self.mag, min_rel=min_rel, min_prominence=min_prominence)
        return [p for p in every if not any(abs(p - q) < 1e-9 for q in real)]

    @property
    def resolved(self) -> np.ndarray:
        """Points where |H| stands at least SNR_MIN x above its noise floor (all without one)."""
        if self.noise_floor is None:
            return np.ones(self.freq_hz.shape, dtype=bool)
        return self.mag >= SNR_MIN * self.noise_floor

    def as_json(self) -> dict:
        return {
            "input": self.input,
            "output": self.output,
            "freq_hz": [float(f) for f in self.freq_hz],
            "mag_v_per_v": [float(m) for m in self.mag],
            "phase_deg": [float(p) for p in self.phase_deg],
            "peaks_hz": self.peaks_hz(),
            "peak_snr_min": None if self.noise_floor is None else PEAK_SNR,
            "noise_maxima_hz": self.noise_maxima_hz(),
            "amplitude_v": self.amplitude_v,
            "fs_hz": self.fs,
            "noise_floor_v_per_v": None if self.noise_floor is None
            else [float(v) for v in self.noise_floor],
        }


def find_peaks(f: np.ndarray, mag: np.ndarray, min_rel: float = 0.05,
               min_prominence: float = 0.01, noise_floor: np.ndarray | None = None) -> list[float]:
    """Resonance peaks of a magnitude curve, ascending, refined by a parabola in log f.

    A peak is a strict local maximum at least ``min_rel`` of the global maximum that stands at
    least ``min_prominence`` (relative) above the lowest point between it and the next higher
    point on each side (or the end of the curve).  With ``noise_floor`` (the standard error
    of each point) it must also stand PEAK_SNR x above its floor, and that drop on both sides
    must exceed SNR_MIN x the floor: a maximum the noise explains is not a resonance.
    """
    f = np.asarray(f, dtype=np.float64)
    m = np.asarray(mag, dtype=np.float64)
    nf = None if noise_floor is None else np.asarray(noise_floor, dtype=np.float64)
    out = []
    if m.size < 3:
        return out
    top = m.max()
    for i in range(1, m.size - 1):
        if not (m[i] > m[i - 1] and m[i] >= m[i + 1]) or m[i] < min_rel * top:
            continue
        # prominence: lowest point before reaching a higher point, both sides
        left = m[:i][::-1]
        jl = np.argmax(left > m[i]) if np.any(left > m[i]) else left.size
        lmin = left[:jl].min() if jl > 0 else m[i]
        right = m[i + 1:]
        jr = np.argmax(right > m[i]) if np.any(right > m[i]) else right.size
        rmin = right[:jr].min() if jr > 0 else m[i]
        if m[i] - max(lmin, rmin) < min_prominence * m[i]:
            continue
        if nf is not None and (m[i] < PEAK_SNR * nf[i] or m[i] - max(lmin, rmin) < SNR_MIN * nf[i]):
            continue
        x = np.log(f[i - 1:i + 2])
        y = m[i - 1:i + 2]
        den = (x[0] - x[1]) * (x[0] - x[2]) * (x[1] - x[2])
        a = (x[2] * (y[1] - y[0]) + x[1] * (y[0] - y[2]) + x[0] * (y[2] - y[1])) / den
        b = (x[2] ** 2 * (y[0] - y[1]) + x[1] ** 2 * (y[2] - y[0]) + x[0] ** 2 * (y[1] - y[2])) / den
        xv = -b / (2 * a) if a < 0 else x[1]
        out.append(float(np.exp(np.clip(xv, x[0], x[2]))))
    return out


def _fit_sin(x: np.ndarray, t: np.ndarray, f: float) -> tuple[complex, float]:
    """Complex amplitude c with x ~ Re(c e^{j 2 pi f t}) + const (least squares), and the
    standard error of |c| from the residual (rms residual x sqrt(2/N) over whole periods)."""
    w = 2 * np.pi * f * t
    A = np.column_stack([np.cos(w), -np.sin(w), np.ones_like(t)])
    sol, *_ = np.linalg.lstsq(A, x, rcond=None)
    resid = x - A @ sol
    dof = max(1, x.size - 3)
    return complex(sol[0], sol[1]), float(np.sqrt(resid @ resid / dof) * math.sqrt(2.0 / x.size))


def measure(params: Params | None = None, *, input: str = "1x", output: str = "1x",
            fmin: float = 5.0, fmax: float = 1000.0, points: int = 80, fs: float = 2000.0,
            amplitude: float = DEFAULT_AMPLITUDE_V, seed: int = 0, noise: bool = True,
            freqs: np.ndarray | None = None, progress=None) -> FRF:
    """Stepped-sine FRF ``input`` correction voltage -> ``output`` sensor voltage (V/V).

    ``progress(done, total)``, if given, is called with 0 once the plant model is compiled and
    warmed up, then after each frequency."""
    if input not in S.AXES:
        raise ValueError(f"input: got {input!r}; expected one of {S.AXES}")
    if output not in S.AXES:
        raise ValueError(f"output: got {output!r}; expected one of {S.AXES}")
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs: got {fs!r}; expected > 0 Hz")
    if freqs is None:
        if not (math.isfinite(fmin) and fmin > 0):
            raise ValueError(f"fmin: got {fmin!r}; expected > 0 Hz")
        if not (math.isfinite(fmax) and fmax > fmin):
            raise ValueError(f"fmax: got {fmax!r}; expected above fmin = {fmin!r} Hz")
        if fmax > fs / 2:
            raise ValueError(f"fmax: got {fmax!r} Hz; expected at most the Nyquist frequency {fs / 2:g} Hz (fs/2)")
        if int(points) < 3:
            raise ValueError(f"points: got {points!r}; expected at least 3")
        freqs = np.geomspace(fmin, fmax, int(points))
    freqs = np.asarray(freqs, dtype=np.float64).copy()
    # a sine at exactly fs/2 is sampled at its zeros: the top point is measured just below
    freqs = np.minimum(freqs, NYQUIST_MARGIN * fs / 2)
    if not (math.isfinite(amplitude) and amplitude > 0):
        raise ValueError(f"amplitude: got {amplitude!r}; expected > 0 V")
    ai = S.AXES.index(input)
    ao = S.AXES.index(output)
    plant = Plant(params, fs=fs, rpm=0.0, imbalance="none", seed=seed, noise=noise)
    plant.warmup()
    h = np.empty(freqs.size, dtype=np.complex128)
    floor = np.empty(freqs.size)
    tick = 0
    if progress is not None:
        progress(0, freqs.size)
    for j, f in enumerate(freqs):
        n_settle = int(math.ceil(max(SETTLE_S, SETTLE_CYCLES / f) * fs))
        cycles = max(MEASURE_CYCLES, math.ceil(MEASURE_S * f))
        n_meas = int(round(cycles / f * fs))
        n = n_settle + n_meas
        tk = (tick + np.arange(n)) / fs       # time at the start of each held tick
        u = np.zeros((n, 4))
        u[:, ai] = amplitude * np.sin(2 * np.pi * f * tk)
        smp = np.zeros((n, S.SAMPLE_LEN))
        plant.run(u, smp, np.zeros((n, AUX_LEN)))
        # sample k is taken at the end of tick k: t = (tick + k + 1)/fs
        ts = smp[n_settle:, S.T]
        y, y_err = _fit_sin(smp[n_settle:, S.SENSOR + ao], ts, f)
        uin, _ = _fit_sin(u[n_settle:, ai], tk[n_settle:], f)
        h[j] = y / uin
        floor[j] = y_err / abs(uin)
        tick += n
        if progress is not None:
            progress(j + 1, freqs.size)
    return FRF(input, output, freqs, h, float(amplitude), float(fs), floor)


def plot(frf: FRF, path) -> dict:
    """Magnitude and phase against frequency (paper Fig. 6 style), PNG.  The noise floor of
    |H| is drawn; the phase is blanked where |H| is below SNR_MIN x that floor; each resolved
    peak is labelled beside its point, inside the axes (never on the frame or on another
    label).  Returns the panels' description (:func:`hil_sim.plotdesc.figure`) with the
    labels' pixel boxes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .plotdesc import figure

    ok = frf.resolved
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 6.5), sharex=True, dpi=100)
    a1.loglog(frf.freq_hz, frf.mag, ".-", lw=1, label="|H|")
    if frf.noise_floor is not None:
        a1.loglog(frf.freq_hz, frf.noise_floor, "-", color="0.6", lw=1,
                  label="noise floor (fit residual)")
    peaks = [p for p in frf.peaks_hz() if ok[int(np.argmin(np.abs(frf.freq_hz - p)))]]
    top = float(np.nanmax(frf.mag))
    lo = float(np.nanmin(np.concatenate([frf.mag[frf.mag > 0], [top]])))
    if frf.noise_floor is not None:
        lo = min(lo, float(np.nanmin(frf.noise_floor[frf.noise_floor > 0]))) if \
            np.any(frf.noise_floor > 0) else lo
    a1.set_ylim(lo / 2, top * 6)         # head room: the peak labels sit above the curve
    labels = []
    for k, p in enumerate(peaks):
        m = float(np.interp(np.log(p), np.log(frf.freq_hz), frf.mag))
        a1.axvline(p, color="r", lw=0.6, ls="--")
        labels.append(a1.annotate(f"{p:.1f} Hz", (p, m), xytext=(3, 6 + 11 * (k % 2)),
                                  textcoords="offset points", fontsize=8, color="r",
                                  bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none",
                                            alpha=0.85)))
    a1.set_ylabel("|H| (V/V)")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, fontsize=8, frameon=False,
              borderaxespad=0.2)          # above the axes, off the data
    ph = np.where(ok, frf.phase_deg, np.nan)
    wrap = np.flatnonzero(np.abs(np.diff(ph)) > 180.0) + 1     # no line across a ±180° wrap
    a2.semilogx(np.insert(frf.freq_hz, wrap, np.nan), np.insert(ph, wrap, np.nan), ".-", lw=1)
    a2.set_ylim(-190, 190)
    a2.set_yticks([-180, -90, 0, 90, 180])
    if not ok.all():
        a2.set_title(f"phase blanked where |H| < {SNR_MIN:g}x the noise floor "
                     f"({int((~ok).sum())} of {ok.size} points)", fontsize=8)
    a2.set_ylabel("phase (deg)")
    a2.set_xlabel("frequency (Hz)")
    a2.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"FRF correction {frf.input} -> sensor {frf.output} (stepped sine, {frf.amplitude_v:g} V, PIDs closed)")
    fig.tight_layout()
    # a label that would leave the axes or touch another moves left of its line / down
    fig.canvas.draw()
    box = a1.get_window_extent()
    placed = []
    for lab in labels:
        for dx, dy in ((3, 6), (3, 17), (-40, 6), (-40, 17), (3, -14), (-40, -14)):
            lab.set_position((dx, dy))
            bb = lab.get_window_extent()
            inside = bb.x0 > box.x0 + 1 and bb.x1 < box.x1 - 1 and bb.y0 > box.y0 + 1 \
                and bb.y1 < box.y1 - 1
            if inside and not any(bb.overlaps(o) for o in placed):
                break
        placed.append(lab.get_window_extent())
    desc = figure(fig, {"magnitude": a1, "phase": a2})
    h = fig.bbox.height
    desc["peak_labels"] = [{"text": lab.get_text(),
                            "bbox_px": [bb.x0, h - bb.y1, bb.x1, h - bb.y0]}
                           for lab, bb in ((lab, lab.get_window_extent()) for lab in labels)]
    desc["phase_blanked"] = int((~ok).sum())
    fig.savefig(path, dpi=fig.dpi)
    plt.close(fig)
    return desc
