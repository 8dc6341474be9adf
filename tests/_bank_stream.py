"""A deterministic closed loop for the bank that needs nothing but numpy and lms_core.

Used by tests/unit/lms_core/test_bank_horizon.py to check that the four-row look-ahead at lead 1 (the default
horizon) still gives exactly what the bank gave before the configurable lead existed: the
outputs and rows the bank produced then are stored in ``tests/data/bank_lead1_golden.npz``,
written by ``python -m tests._bank_stream`` (run from the checkout) from the code of commit
"tests: golden outputs of the four-row look-ahead".  The plant here is a toy (a one-tick delay
and a two-tap path, runout at 1× and 2×, deterministic noise) so that changes to hil_sim do not
move the reference; the three runs cover every algorithm, reference, error mode, path model,
MIMO, clamp, slew, hold and fade path of ``_ahead``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

FS = 2000.0
GOLDEN = Path(__file__).resolve().parent / "data" / "bank_lead1_golden.npz"
H = (0.32, 0.05)          # the toy path after its one-tick delay
KC = 1.41                 # control voltage = KC·sensor + correction
TICKS = 3000
ON_AT = 300
HOLD_AT, HOLD_OFF = 2600, 2640
DISABLE_AT = 2800


def toy_path():
    from lms_core.path import SecondaryPath
    f = np.linspace(0.0, 1000.0, 201)
    z = np.exp(-2j * np.pi * f / FS)
    g1 = z * (H[0] + H[1] * z)
    g = np.zeros((2, f.size, 4), dtype=np.complex128)
    g[0] = g1[:, None]
    g[1] = g1[:, None]
    fir = np.zeros((2, 4, 3))
    fir[:, :, 1] = H[0]
    fir[:, :, 2] = H[1]
    return SecondaryPath(f, g, fir=fir, fs_hz=FS, provenance="tests/_bank_stream toy")


def runs():
    """``[(name, settings block float64[4, N_SETTINGS], timestamps, rpm)]`` (enable column = 1)."""
    from lms_core import bank as B
    out = []
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ENABLE] = 1.0
    s[0, [B.SET_ALGORITHM, B.SET_HARMONICS]] = (B.ALGO_SYNC, 1.0)
    s[1, [B.SET_ALGORITHM, B.SET_HARMONICS]] = (B.ALGO_SYNC, 7.0)
    s[2, [B.SET_ALGORITHM, B.SET_REFERENCE, B.SET_MU]] = (B.ALGO_FXLMS, B.REF_SINE, 0.01)
    s[3, [B.SET_ALGORITHM, B.SET_REFERENCE, B.SET_MU, B.SET_HARMONICS]] = (B.ALGO_PAPER, B.REF_SINE, 0.005, 3.0)
    out.append(("mixed-sine", s, False, 11873.0))
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ENABLE] = 1.0
    s[:, B.SET_MU] = 0.005
    s[0, [B.SET_ALGORITHM, B.SET_REFERENCE]] = (B.ALGO_PAPER, B.REF_PULSE)
    s[1, [B.SET_ALGORITHM, B.SET_REFERENCE]] = (B.ALGO_PAPER, B.REF_PULSE_ZERO_MEAN)
    s[2, [B.SET_ALGORITHM, B.SET_REFERENCE, B.SET_PATH_MODEL]] = (B.ALGO_FXLMS, B.REF_PULSE, B.PATH_FIR)
    s[3, [B.SET_ALGORITHM, B.SET_REFERENCE, B.SET_PATH_MODEL, B.SET_HARMONICS, B.SET_ERROR]] = (
        B.ALGO_FXLMS, B.REF_SINE, B.PATH_FIR, 3.0, B.ERR_FORCE)
    out.append(("pulse-fir", s, True, 9377.0))
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ENABLE] = 1.0
    s[:, B.SET_ALGORITHM] = B.ALGO_SYNC
    s[:, B.SET_MIMO] = 1.0
    s[:, B.SET_HARMONICS] = 3.0
    s[:, B.SET_ERROR] = B.ERR_FORCE
    s[1, B.SET_SLEW_V_PER_S] = 150.0      # 0.075 V per tick: the slew limit acts
    s[2, B.SET_CLAMP_V] = 0.12            # the clamp acts
    s[3, B.SET_FADE_S] = 0.02
    out.append(("sync-mimo-force", s, True, 14211.0))
    return out


def record_ticks():
    k = list(range(ON_AT, TICKS, 30)) + list(range(HOLD_AT - 5, HOLD_OFF + 20)) \
        + list(range(DISABLE_AT - 5, DISABLE_AT + 25))
    return np.array(sorted(set(k)))


def run_stream(bank, settings, timestamps, rpm, horizon=None, every=None):
    """Run the toy closed loop on ``bank``.  Enable at ON_AT, hold HOLD_AT..HOLD_OFF, disable
    axis 3 at DISABLE_AT.  Calls ``every(k, bank)`` after each tick when given.  Returns
    ``(out float64[T, 4], ahead float64[T, 4, 4])`` at :func:`record_ticks`."""
    from drivers.sample import CONTROL, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES, new_command, new_sample
    from lms_core import bank as B
    rng = np.random.default_rng(20240611)
    noise = 2e-3 * rng.standard_normal((TICKS, 4))
    f = rpm / 60.0
    ph = np.array([0.0, 1.0, 2.0, 3.0])
    smp = new_sample()
    out = new_command()
    prev = np.zeros((2, 4))           # out(n-1), out(n-2)
    s = settings.copy()
    en = s[:, B.SET_ENABLE].copy()
    s[:, B.SET_ENABLE] = 0.0
    bank.apply(s)
    keep = record_ticks()
    outs = np.zeros((keep.size, 4))
    aheads = np.zeros((keep.size, 4, 4))
    j = 0
    for k in range(TICKS):
        if k == ON_AT:
            s[:, B.SET_ENABLE] = en
            bank.apply(s)
        if k == HOLD_AT:
            bank.set_hold(True)
        if k == HOLD_OFF:
            bank.set_hold(False)
        if k == DISABLE_AT:
            s[3, B.SET_ENABLE] = 0.0
            bank.apply(s)
        theta = 2 * math.pi * f * k / FS + 0.3
        p = 0.35 * np.cos(theta + ph) + 0.06 * np.cos(2 * theta + 2 * ph)
        v = p + H[0] * prev[0] + H[1] * prev[1] + noise[k]
        smp[SENSOR:SENSOR + 4] = v
        smp[CONTROL:CONTROL + 4] = KC * v + prev[0]
        frac = (theta / (2 * math.pi)) % 1.0
        smp[TACH] = 5.0 if frac < 0.5 else 0.0
        if timestamps:
            smp[TACH_EDGES] = math.floor(theta / (2 * math.pi)) % 65536
            smp[TACH_EDGE_AGE] = frac / f
        bank.tick(smp, out)
        prev[1] = prev[0]
        prev[0] = out
        if every is not None:
            every(k, bank)
        if j < keep.size and keep[j] == k:
            outs[j] = out
            aheads[j] = bank.ahead
            j += 1
    return outs, aheads


def main() -> None:
    from lms_core import bank as B
    data = {"ticks": record_ticks()}
    for name, s, ts, rpm in runs():
        bank = B.Bank(fs=FS, path=toy_path())
        o, a = run_stream(bank, s, ts, rpm)
        data[name + "/out"] = o
        data[name + "/ahead"] = a
        print(f"{name}: |out| max per axis {np.abs(o).max(axis=0).round(3)}, "
              f"states {[bank.state_name(i) for i in range(4)]}")
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **data)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
