"""Secondary-path model: correction voltage → error signal, through the closed PID loop.

The filtered-x and synchronous algorithms need the complex gain ``Ĝ(f)`` of the path from an
axis's correction voltage to its error signal (sensor volts in displacement mode, control volts
in force mode) at the frequencies they cancel.  The model is a table over frequency, per error
mode, as a full 4×4 matrix (``gain[mode, f, out, in]``: correction on axis ``in`` → error on
axis ``out``; the single-axis algorithms use the diagonal), optionally with a short FIR per axis.

File format (JSON, ``lms_core/secondary_path.json`` is the shipped default)::

    {
      "format": "ambalance.secondary_path", "version": 1,
      "fs_hz": 2000.0,                       # sample rate it was identified at (ZOH delay included)
      "axes": ["1x", "1y", "2x", "2y"],
      "freq_hz": [f0, f1, ...],              # strictly increasing, Hz
      "paths": {
        "displacement": {"re": RE, "im": IM},   # V/V, RE[f][out][in] (or RE[f][axis]: diagonal only)
        "force":        {"re": RE, "im": IM}
      },
      "fir": {"displacement": [[h0, h1, ...] x4], "force": [...]},   # optional, V/V per tap at fs
      "provenance": "how it was obtained"
    }

Between grid points the gain is interpolated linearly in real and imaginary part; outside the
grid the end value is held.  Not real-time code except :func:`gain_at` (jitted, used by the bank).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from numba import njit

MODES = ("displacement", "force")
FORMAT = "ambalance.secondary_path"
DEFAULT_FILE = Path(__file__).resolve().parent / "secondary_path.json"
MAX_FIR = 64

# flat layout handed to the jitted bank: [F, M, 0..., freq(F) at HDR, gains, fir]
_HDR = 8


class PathError(ValueError):
    """A secondary-path file or table that cannot be used (the message names what is wrong)."""


class SecondaryPath:
    """A secondary-path table (set-up object, not RT).

    ``freq_hz`` float64[F]; ``gain`` complex128[2, F, 4, 4] (mode, frequency, out, in);
    ``fir`` float64[2, 4, M] or None.
    """

    def __init__(self, freq_hz, gain, fir=None, fs_hz: float | None = None, provenance: str = ""):
        f = np.asarray(freq_hz, dtype=np.float64)
        if f.ndim != 1 or f.size < 1 or not np.all(np.isfinite(f)) or np.any(f < 0):
            raise PathError(f"freq_hz must be a non-empty 1-D array of finite frequencies >= 0, got {freq_hz!r}")
        if f.size > 1 and np.any(np.diff(f) <= 0):
            raise PathError("freq_hz must be strictly increasing")
        g = np.asarray(gain, dtype=np.complex128)
        if g.shape == (2, f.size, 4):  # diagonal only
            full = np.zeros((2, f.size, 4, 4), dtype=np.complex128)
            for a in range(4):
                full[:, :, a, a] = g[:, :, a]
            g = full
        if g.shape != (2, f.size, 4, 4):
            raise PathError(f"gain must have shape (2, {f.size}, 4, 4) or (2, {f.size}, 4), got {g.shape}")
        if not np.all(np.isfinite(g)):
            raise PathError("gain contains non-finite values")
        if fir is not None:
            fir = np.asarray(fir, dtype=np.float64)
            if fir.ndim != 3 or fir.shape[:2] != (2, 4) or not (1 <= fir.shape[2] <= MAX_FIR):
                raise PathError(f"fir must have shape (2, 4, M) with 1 <= M <= {MAX_FIR}, got {fir.shape}")
            if not np.all(np.isfinite(fir)):
                raise PathError("fir contains non-finite values")
        self.freq_hz = f
        self.gain = g
        self.fir = fir
        self.fs_hz = fs_hz
        self.provenance = provenance

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> "SecondaryPath":
        """Unit gain on the diagonal at every frequency (what plain LMS assumes)."""
        g = np.zeros((2, 1, 4, 4), dtype=np.complex128)
        for a in range(4):
            g[:, 0, a, a] = 1.0
        return cls([0.0], g, provenance="identity (no model)")

    @classmethod
    def from_dict(cls, d: dict, where: str = "<dict>") -> "SecondaryPath":
        if not isinstance(d, dict):
            raise PathError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if d.get("format") != FORMAT:
            raise PathError(f"{where}: 'format' must be {FORMAT!r}, got {d.get('format')!r}")
        if d.get("version") != 1:
            raise PathError(f"{where}: 'version' must be 1, got {d.get('version')!r}")
        if "freq_hz" not in d or "paths" not in d:
            raise PathError(f"{where}: needs keys 'freq_hz' and 'paths'")
        try:
            f = np.asarray(d["freq_hz"], dtype=np.float64)
        except (TypeError, ValueError):
            raise PathError(f"{where}: 'freq_hz' must be a list of numbers") from None
        if not isinstance(d["paths"], dict):
            raise PathError(f"{where}: 'paths' must be an object with {list(MODES)}")
        gains = []
        for m in MODES:
            if m not in d["paths"]:
                raise PathError(f"{where}: paths.{m} missing (expected {list(MODES)})")
            p = d["paths"][m]
            if not isinstance(p, dict):
                raise PathError(f"{where}: paths.{m} must be an object with 're' and 'im'")
            try:
                re = np.asarray(p["re"], dtype=np.float64)
                im = np.asarray(p["im"], dtype=np.float64)
            except (KeyError, TypeError, ValueError) as exc:
                raise PathError(f"{where}: paths.{m} needs numeric 're' and 'im' arrays ({exc})") from None
            if re.shape != im.shape:
                raise PathError(f"{where}: paths.{m}.re {re.shape} and .im {im.shape} differ")
            if not (np.all(np.isfinite(re)) and np.all(np.isfinite(im))):
                raise PathError(f"{where}: paths.{m} holds non-finite values")
            gains.append(re + 1j * im)
        shapes = {g.shape for g in gains}
        if len(shapes) != 1:
            raise PathError(f"{where}: the two modes' tables have different shapes {shapes}")
        fir = None
        if d.get("fir") is not None:
            try:
                fir = np.asarray([d["fir"][m] for m in MODES], dtype=np.float64)
            except (KeyError, TypeError, ValueError) as exc:
                raise PathError(f"{where}: fir must hold 'displacement' and 'force' [4][M] arrays ({exc})") from None
        try:
            return cls(f, np.stack(gains), fir, d.get("fs_hz"), str(d.get("provenance", "")))
        except PathError as exc:
            raise PathError(f"{where}: {exc}") from None

    @classmethod
    def load(cls, path=None) -> "SecondaryPath":
        """Load a JSON file (default: the shipped ``secondary_path.json``)."""
        p = Path(path) if path is not None else DEFAULT_FILE
        try:
            d = json.loads(p.read_text())
        except OSError as exc:
            raise PathError(f"cannot read secondary-path file {p}: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise PathError(f"{p}: not valid JSON ({exc})") from None
        return cls.from_dict(d, str(p))

    @classmethod
    def default(cls) -> "SecondaryPath":
        """The shipped file if present, else :meth:`identity`."""
        if DEFAULT_FILE.exists():
            return cls.load(DEFAULT_FILE)
        return cls.identity()

    def to_dict(self) -> dict:
        d = {"format": FORMAT, "version": 1, "fs_hz": self.fs_hz, "axes": ["1x", "1y", "2x", "2y"],
             "freq_hz": self.freq_hz.tolist(), "paths": {}, "provenance": self.provenance}
        for i, m in enumerate(MODES):
            d["paths"][m] = {"re": self.gain[i].real.tolist(), "im": self.gain[i].imag.tolist()}
        d["fir"] = None if self.fir is None else {m: self.fir[i].tolist() for i, m in enumerate(MODES)}
        return d

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    def rotated(self, phase_deg: float) -> "SecondaryPath":
        """A copy whose complex gains (both modes, every out/in pair, every frequency) are
        multiplied by ``e^{j·phase_deg}``: a model with a phase error of ``phase_deg`` against
        this one (``amb-hil sweep`` maps the tolerance to identification error with it).

        Everything the bank reads for ``fxlms`` with a sine reference and for ``sync`` is that
        gain (fxlms realises it as the two-tap filter ``a + b·z^-q``); ``paper`` reads no model.
        The optional FIR (fxlms with a pulse reference only) has no exact constant-phase
        rotation, so the copy has none: a FIR-model run on it faults ``bad_settings`` instead of
        silently using the unrotated FIR.  ``phase_deg == 0`` returns ``self``."""
        phi = float(phase_deg)
        if not math.isfinite(phi):
            raise PathError(f"phase_deg must be a finite number of degrees, got {phase_deg!r}")
        if phi == 0.0:
            return self
        g = self.gain * np.exp(1j * math.radians(phi))
        prov = (self.provenance + "; " if self.provenance else "") + f"phase rotated by {phi:+g} deg"
        return SecondaryPath(self.freq_hz, g, None, self.fs_hz, prov)

    # -- evaluation ---------------------------------------------------------------------------
    def at(self, f_hz: float, mode: int = 0) -> np.ndarray:
        """Interpolated complex 4×4 gain at ``f_hz`` (offline helper)."""
        flat = self.to_flat()
        out = np.empty((4, 4), dtype=np.complex128)
        for o in range(4):
            for i in range(4):
                re, im = gain_at(flat, 0, mode, o, i, f_hz)
                out[o, i] = re + 1j * im
        return out

    def to_flat(self) -> np.ndarray:
        """The flat float64 array the jitted bank reads (allocates)."""
        nf = self.freq_hz.size
        m = 0 if self.fir is None else self.fir.shape[2]
        flat = np.zeros(flat_len(nf, m), dtype=np.float64)
        flat[0] = nf
        flat[1] = m
        flat[_HDR:_HDR + nf] = self.freq_hz
        base = _HDR + nf
        g = np.empty((2, nf, 4, 4, 2))
        g[..., 0] = self.gain.real
        g[..., 1] = self.gain.imag
        flat[base:base + g.size] = g.ravel()
        if self.fir is not None:
            fb = base + g.size
            flat[fb:fb + self.fir.size] = self.fir.ravel()
        return flat


def flat_len(nf: int, m: int) -> int:
    return _HDR + nf + 2 * nf * 16 * 2 + 2 * 4 * m


@njit(cache=True)
def gain_at(flat, base, mode, out_axis, in_axis, f_hz):
    """Complex gain ``(re, im)`` of the table at ``f_hz`` (linear interpolation, ends held)."""
    nf = int(flat[base + 0])
    gb = _HDR + nf
    lo = 0
    if nf > 1 and f_hz > flat[base + _HDR]:
        if f_hz >= flat[base + _HDR + nf - 1]:
            lo = nf - 1
        else:
            a = 0
            b = nf - 1
            while b - a > 1:
                c = (a + b) // 2
                if flat[base + _HDR + c] <= f_hz:
                    a = c
                else:
                    b = c
            lo = a
    k0 = gb + (((mode * nf + lo) * 4 + out_axis) * 4 + in_axis) * 2
    if lo >= nf - 1 or f_hz <= flat[base + _HDR]:
        return flat[base + k0], flat[base + k0 + 1]
    f0 = flat[base + _HDR + lo]
    f1 = flat[base + _HDR + lo + 1]
    u = (f_hz - f0) / (f1 - f0)
    k1 = k0 + 32
    return flat[base + k0] + u * (flat[base + k1] - flat[base + k0]), flat[base + k0 + 1] + u * (flat[base + k1 + 1] - flat[base + k0 + 1])


@njit(cache=True)
def fir_tap(flat, base, mode, axis, j):
    """Tap ``j`` of the FIR model (0 beyond its length)."""
    nf = int(flat[base + 0])
    m = int(flat[base + 1])
    if j >= m:
        return 0.0
    fb = _HDR + nf + 2 * nf * 32
    return flat[base + fb + (mode * 4 + axis) * m + j]

