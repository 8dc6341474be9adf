"""The four-axis Bank on a toy closed loop (known secondary path): convergence per algorithm,
guard (NaN input, μ ten times the stability limit, divergence), tach loss, saturation, bad
settings, reset, warmup, path files, and NUMBA_DISABLE_JIT=1."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.sample import CONTROL, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES, new_command, new_sample
from lms_core import bank as B
from lms_core.path import PathError, SecondaryPath

FS = 2000.0
ROOT = Path(__file__).resolve().parents[1]


def path_table(g_disp, g_force=None, cross=0.0):
    """A frequency-flat table: complex gain g on the diagonal (cross on same-plane pairs)."""
    g = np.zeros((2, 2, 4, 4), dtype=np.complex128)
    for m, gm in enumerate((g_disp, g_disp if g_force is None else g_force)):
        for a in range(4):
            g[m, :, a, a] = gm
            g[m, :, a, (a + 2) % 4] = cross * gm
    return SecondaryPath([0.0, 1000.0], g)


class ToyPlant:
    """sensor(n) = p(n) + Σ_j h_j·out(n−1−j): a FIR path after one tick of ZOH delay.

    ``p`` is a synchronous runout ``amp·cos(k·θ + φ_axis)`` per harmonic; control voltage is
    ``kc·sensor + out`` (the PID's proportional part plus the correction).  Tach: square wave,
    rising edge at θ = 0, optionally time-stamped.
    """

    def __init__(self, rpm=11873.0, amp=0.375, h=(0.32,), harmonics=((1, 1.0),), noise=0.0,
                 timestamps=False, kc=1.41, seed=0):
        self.f = rpm / 60.0
        self.amp = amp
        self.h = np.asarray(h, dtype=float)
        self.harm = harmonics
        self.noise = noise
        self.ts = timestamps
        self.kc = kc
        self.n = 0
        self.hist = np.zeros((4, len(self.h) + 1))
        self.rng = np.random.default_rng(seed)
        self.sample = new_sample()
        self.edges = 0
        self.tach_on = True
        self.nan_at = None

    def primary(self, theta):
        ph = np.array([0.0, 1.0, 2.0, 3.0])
        return sum(a * self.amp * np.cos(k * theta + ph) for k, a in self.harm)

    def step(self, out):
        """Produce the sample of tick n (the plant has held ``out`` of tick n−1)."""
        self.hist = np.roll(self.hist, 1, axis=1)
        self.hist[:, 0] = out
        t = self.n / FS
        theta = 2 * np.pi * self.f * t + 0.3
        y = self.hist[:, :len(self.h)] @ self.h       # hist[:, 0] = out(n-1)
        s = self.sample
        s[SENSOR:SENSOR + 4] = self.primary(theta) + y + self.noise * self.rng.normal(size=4)
        s[CONTROL:CONTROL + 4] = self.kc * s[SENSOR:SENSOR + 4] + out
        frac = (theta / (2 * np.pi)) % 1.0
        if self.tach_on:
            s[TACH] = 5.0 if frac < 0.5 else 0.0
            revs = math.floor(theta / (2 * np.pi))
            if self.ts:
                s[TACH_EDGES] = revs % 65536
                s[TACH_EDGE_AGE] = frac / self.f
        else:
            s[TACH] = 0.0
            if self.ts:
                s[TACH_EDGE_AGE] += 1 / FS
        self.n += 1
        return s


def run(bank, plant, seconds, settings=None, on_at=0.2, hook=None):
    """Closed loop for ``seconds``; returns arrays (n, 4) of sensor, out, status rows."""
    out = new_command()
    n = int(seconds * FS)
    sens = np.zeros((n, 4))
    outs = np.zeros((n, 4))
    stat = np.zeros((n, 4, B.N_STATUS))
    s = bank.settings.copy() if settings is None else settings.copy()
    en = s[:, B.SET_ENABLE].copy()
    s[:, B.SET_ENABLE] = 0.0
    bank.apply(s)
    for k in range(n):
        if k == int(on_at * FS):
            s[:, B.SET_ENABLE] = en
            bank.apply(s)
        smp = plant.step(out)
        if hook is not None:
            hook(k, smp, bank, s)
        bank.tick(smp, out)
        sens[k] = smp[SENSOR:SENSOR + 4]
        outs[k] = out
        stat[k] = bank.status
    return sens, outs, stat


def block(algo=B.ALGO_SYNC, mu=0.01, ref=B.REF_SINE, axes=(0, 1, 2, 3), **cols):
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ALGORITHM] = algo
    s[:, B.SET_MU] = mu
    s[:, B.SET_REFERENCE] = ref
    for a in axes:
        s[a, B.SET_ENABLE] = 1.0
    for k, v in cols.items():
        s[:, getattr(B, "SET_" + k.upper())] = v
    return s


def runout(x, f, fs=FS):
    """1× amplitude of each column over whole revolutions at the end of x (least squares)."""
    n = x.shape[0]
    t = np.arange(n) / fs
    a = np.column_stack([np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t), np.ones(n)])
    coef, *_ = np.linalg.lstsq(a, x, rcond=None)
    return np.hypot(coef[0], coef[1])


def test_private_axis_state_columns_tile_the_row_without_overlap():
    """The private per-axis columns (lms_core/bank.py, between "private per-axis state" and
    _W0) start right after the status, one each (the 1× gain row _AM_G: 8), none shared, no
    gap before the FIR weights: two branches adding columns cannot land on one offset."""
    import re
    src = Path(B.__file__).read_text()
    blk = src[src.index("# --- private per-axis state"):src.index("UPOW_EXACT_TICKS")]
    names = [n for n in re.findall(r"^(_[A-Z0-9_]+) = ", blk, re.M) if n != "_W0"]
    width = {"_AM_G": 8}
    offs = sorted((getattr(B, n), n) for n in names)
    assert offs[0][0] == B.N_STATUS
    nxt = B.N_STATUS
    for off, name in offs:
        assert off == nxt, f"{name} at {off}, expected {nxt} (overlap or gap)"
        nxt = off + width.get(name, 1)
    assert B._W0 == nxt


def test_codes_and_columns_are_documented_and_distinct():
    assert B.STATE_NAMES == ("idle", "converging", "locked", "saturated", "faulted", "reconverging",
                             "orbit_limit")
    assert len(B.SETTING_NAMES) == B.N_SETTINGS == len(B.DEFAULT_SETTINGS)
    assert len(set(B.FAULT_NAMES)) == len(B.FAULT_NAMES)
    assert B.validate_settings(np.tile(B.DEFAULT_SETTINGS, (4, 1))) == []
    doc = (ROOT / "docs" / "lms.md").read_text()
    for name in list(B.STATE_NAMES) + [f for f in B.FAULT_NAMES if f] + list(B.SETTING_NAMES):
        assert name in doc, f"docs/lms.md does not mention {name}"


def test_apply_copies_in_place_and_refuses_bad_shapes():
    bank = B.Bank(path=path_table(0.32))
    ref = bank.settings
    s = block(mu=0.02)
    bank.apply(s)
    assert bank.settings is ref and np.array_equal(bank.settings, s)
    with pytest.raises(ValueError, match="shape"):
        bank.apply(np.zeros((4, 3)))
    bad = s.copy()
    bad[2, B.SET_MU] = np.nan
    problems = B.validate_settings(bad)
    assert len(problems) == 1 and "axis 2" in problems[0]


def test_constructor_errors_name_the_argument():
    with pytest.raises(ValueError, match="fs"):
        B.Bank(fs=-1.0)
    with pytest.raises(ValueError, match="taps"):
        B.Bank(taps=0)
    with pytest.raises(ValueError, match="n_axes"):
        B.Bank(n_axes=7)


@pytest.mark.parametrize("algo, ref, mu, h, model, want", [
    (B.ALGO_SYNC, B.REF_SYNC, 0.01, (0.32,), 0.32, 100.0),
    # three ticks of delay: path phase -107 deg at 1x, where the plain eq. 12 diverges;
    # fx/sync with the model converge
    (B.ALGO_SYNC, B.REF_SYNC, 0.01, (0.0, 0.0, 0.32), 0.32 * np.exp(-3j * 2 * np.pi * 197.9 / FS), 100.0),
    (B.ALGO_FXLMS, B.REF_SINE, 0.01, (0.0, 0.0, 0.32), 0.32 * np.exp(-3j * 2 * np.pi * 197.9 / FS), 100.0),
    (B.ALGO_PAPER, B.REF_SINE, 0.01, (0.32,), 1.0, 20.0),
    # the mean-removed pulse is slow with eq. 12 (physics-notes: 25x in 3 s at mu 0.01 on its model)
    (B.ALGO_PAPER, B.REF_PULSE_ZERO_MEAN, 0.01, (0.32,), 1.0, 2.0),
])
def test_each_algorithm_converges_on_all_four_axes(algo, ref, mu, h, model, want):
    bank = B.Bank(path=path_table(model))
    plant = ToyPlant(h=h, noise=1e-3, timestamps=True)
    sens, outs, stat = run(bank, plant, 2.5, block(algo, mu, ref, normalise=0.0 if algo == B.ALGO_PAPER else 1.0))
    before = runout(sens[int(0.0 * FS):int(0.2 * FS)], plant.f)
    after = runout(sens[-int(0.2 * FS):], plant.f)
    assert np.all(before / after > want), (before, after)
    assert np.all(stat[-1, :, B.ST_FAULT] == 0)
    assert np.all(np.isin(stat[-1, :, B.ST_STATE], [B.STATE_CONVERGING, B.STATE_LOCKED]))
    # the bank's own running demodulator agrees with the offline fit
    np.testing.assert_allclose(stat[-1, :, B.ST_DISP_RUNOUT_V], after, rtol=0.5, atol=2e-3)


def test_sync_locks_and_reports_runout_and_baseline():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(noise=1e-3, timestamps=True)
    sens, outs, stat = run(bank, plant, 2.0, block(), on_at=0.5)
    assert np.all(stat[-1, :, B.ST_STATE] == B.STATE_LOCKED)
    np.testing.assert_allclose(stat[-1, :, B.ST_BASELINE_RUNOUT_V], 0.375, rtol=0.05)
    assert np.all(stat[-1, :, B.ST_RUNOUT_V] < 0.01)
    assert np.all(stat[-1, :, B.ST_WEIGHT_NORM] > 0.5)


def test_harmonics_cancelled_by_the_mask():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(harmonics=((1, 1.0), (2, 0.3)), noise=0.0, timestamps=True)
    sens, _, stat = run(bank, plant, 2.0, block(harmonics=3.0), on_at=0.5)
    assert np.all(stat[-1, :, B.ST_FAULT] == 0)
    t = np.arange(400) / FS
    x = sens[-400:]
    for k in (1, 2):
        assert np.all(runout(x, k * plant.f) < 0.01 * 0.3 * 0.375 * 10)


def test_only_enabled_axes_output_anything():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(timestamps=True)
    sens, outs, stat = run(bank, plant, 1.0, block(axes=(0,)))
    assert np.any(outs[:, 0] != 0)
    assert np.all(outs[:, 1:] == 0)
    assert np.all(stat[-1, 1:, B.ST_STATE] == B.STATE_IDLE)


def test_force_mode_cancels_the_sync_control_voltage():
    # control = 1.41*sensor + out: path correction -> control is 1.41*h + 1 (plus delay)
    gd = 0.32
    gf = 1.41 * 0.32 + 1.0
    bank = B.Bank(path=path_table(gd, gf))
    plant = ToyPlant(h=(0.32,), timestamps=True)
    sens, outs, stat = run(bank, plant, 2.0, block(error=B.ERR_FORCE))
    assert np.all(stat[-1, :, B.ST_FORCE_RUNOUT_V] < 0.01 * stat[-1, :, B.ST_BASELINE_RUNOUT_V])


def test_nan_input_freezes_within_50ms_and_never_reaches_the_output():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(timestamps=True)
    k_nan = int(1.0 * FS)

    def hook(k, smp, bank, s):
        if k_nan <= k < k_nan + 3:
            smp[SENSOR + 1] = np.nan

    sens, outs, stat = run(bank, plant, 1.5, block(), hook=hook)
    assert np.all(np.isfinite(outs))
    faulted = np.flatnonzero(stat[:, 1, B.ST_FAULT] == B.FAULT_NONFINITE_INPUT)
    assert faulted.size and faulted[0] - k_nan <= 0.05 * FS
    assert stat[-1, 1, B.ST_STATE] == B.STATE_FAULTED
    # weights frozen, output faded to exactly zero; the other axes carry on
    assert stat[-1, 1, B.ST_WEIGHT_NORM] == stat[k_nan + 5, 1, B.ST_WEIGHT_NORM]
    assert np.all(outs[-100:, 1] == 0.0)
    assert np.all(stat[-1, [0, 2, 3], B.ST_FAULT] == 0)
    # re-enable clears it
    s = bank.settings.copy()
    s[1, B.SET_ENABLE] = 0
    bank.apply(s)
    out = new_command()
    bank.tick(plant.step(out), out)
    s[1, B.SET_ENABLE] = 1
    bank.apply(s)
    bank.tick(plant.step(out), out)
    assert bank.status[1, B.ST_FAULT] == 0


@pytest.mark.parametrize("when", ["at_enable", "while_locked"])
def test_mu_ten_times_the_stability_limit_trips_the_guard_within_50ms(when):
    """Paper LMS, sine reference, unit path: bound 2/(N·Px) = 2/(20·0.5) = 0.2."""
    taps = 20
    mu_limit = 2.0 / (taps * 0.5)
    bank = B.Bank(taps=taps, path=path_table(1.0))
    plant = ToyPlant(h=(1.0,), timestamps=True)
    s_ok = block(B.ALGO_PAPER, 0.05 * mu_limit, B.REF_SINE, normalise=0.0)
    s_bad = s_ok.copy()
    s_bad[:, B.SET_MU] = 10 * mu_limit
    k_bad = int(1.0 * FS) if when == "while_locked" else None

    def hook(k, smp, bank, s):
        if k == k_bad:
            bank.apply(s_bad)

    sens, outs, stat = run(bank, plant, 1.5, s_ok if k_bad else s_bad, hook=hook, on_at=0.5)
    assert np.all(np.isfinite(outs))
    assert np.all(np.abs(outs) <= B.DEFAULT_SETTINGS[B.SET_CLAMP_V])
    # divergence starts when the bad μ first acts on the weights
    fade = int(B.DEFAULT_SETTINGS[B.SET_FADE_S] * FS)
    start = k_bad if k_bad else int(0.5 * FS) + fade   # enable tick + the fade-in
    for a in range(4):
        f = np.flatnonzero(stat[:, a, B.ST_FAULT] != 0)
        assert f.size, f"axis {a} never faulted"
        assert (f[0] - start) / FS <= 0.050
        assert stat[f[0], a, B.ST_FAULT] in (B.FAULT_ERROR_GROWTH, B.FAULT_WEIGHT_LIMIT, B.FAULT_NONFINITE_STATE,
                                             B.FAULT_DISPLACEMENT_LIMIT)
        assert stat[-1, a, B.ST_STATE] == B.STATE_FAULTED
    assert np.all(outs[-50:] == 0.0)


def test_mu_below_the_limit_converges_on_the_same_toy():
    taps = 20
    bank = B.Bank(taps=taps, path=path_table(1.0))
    plant = ToyPlant(h=(1.0,), timestamps=True)
    sens, outs, stat = run(bank, plant, 2.0, block(B.ALGO_PAPER, 0.05 * 0.2, B.REF_SINE, normalise=0.0))
    assert np.all(stat[-1, :, B.ST_FAULT] == 0)
    assert np.all(runout(sens[-400:], plant.f) < 0.01 * 0.375)


def test_tach_loss_fades_out_and_resumes():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(rpm=6000.0, timestamps=False)
    k0, k1 = int(1.0 * FS), int(1.4 * FS)

    def hook(k, smp, bank, s):
        plant.tach_on = not (k0 <= k < k1)

    sens, outs, stat = run(bank, plant, 2.5, block(), hook=hook)
    lost = np.flatnonzero(stat[:, 0, B.ST_FAULT] == B.FAULT_TACH_LOST)
    assert lost.size and (lost[0] - k0) / FS <= 2 * 0.010 + 0.011
    assert np.all(outs[lost[0] + int(0.06 * FS):k1] == 0.0)
    assert np.all(np.isfinite(outs))
    assert np.all(stat[-1, :, B.ST_FAULT] == 0)
    assert np.all(runout(sens[-400:], plant.f) < 0.02 * 0.375)


def test_saturation_is_clean_and_optionally_a_fault():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(timestamps=True)
    sens, outs, stat = run(bank, plant, 1.5, block(clamp_v=0.3))
    assert np.all(np.abs(outs) <= 0.3 + 1e-12)
    assert np.all(stat[-1, :, B.ST_STATE] == B.STATE_SATURATED)
    assert np.all(stat[-1, :, B.ST_FAULT] == 0)
    assert np.all(stat[-1, :, B.ST_WEIGHT_NORM] <= 0.3 + 1e-9)
    bank = B.Bank(path=path_table(0.32))
    sens, outs, stat = run(bank, ToyPlant(timestamps=True), 1.5, block(clamp_v=0.3, sat_fault_s=0.3))
    assert np.all(np.abs(outs) <= 0.3 + 1e-12)
    assert np.all(stat[-1, :, B.ST_FAULT] == B.FAULT_SATURATION_TIMEOUT)
    assert np.all(outs[-10:] == 0.0)


def test_bad_settings_fault_until_fixed():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(timestamps=True)
    s = block()
    s[3, B.SET_MU] = np.nan
    sens, outs, stat = run(bank, plant, 0.6, s)
    assert stat[-1, 3, B.ST_FAULT] == B.FAULT_BAD_SETTINGS
    assert np.all(outs[:, 3] == 0.0)
    s[3, B.SET_MU] = 0.01
    bank.apply(s)
    out = new_command()
    for _ in range(10):
        bank.tick(plant.step(out), out)
    assert bank.status[3, B.ST_FAULT] == 0


def test_reset_zeroes_weights_and_clears_latched_faults():
    bank = B.Bank(path=path_table(0.32))
    plant = ToyPlant(timestamps=True)
    run(bank, plant, 1.0, block())
    assert np.all(bank.status[:, B.ST_WEIGHT_NORM] > 0)
    bank.reset(2)
    assert bank.status[2, B.ST_WEIGHT_NORM] == 0 and bank.status[0, B.ST_WEIGHT_NORM] > 0
    bank.reset()
    assert np.all(bank.status[:, B.ST_WEIGHT_NORM] == 0)
    with pytest.raises(ValueError, match="axis"):
        bank.reset(9)


def test_warmup_compiles_and_leaves_a_fresh_bank():
    bank = B.Bank(path=path_table(0.32))
    s = block(mu=0.02)
    bank.apply(s)
    bank.warmup()
    assert np.array_equal(bank.settings, s)
    assert np.all(bank.status == 0)
    assert bank.tach_status[0] == 0


def test_path_file_roundtrip_and_errors(tmp_path):
    p = path_table(0.3 - 0.1j, 1.2 + 0.2j, cross=0.4)
    f = tmp_path / "sp.json"
    p.save(f)
    q = SecondaryPath.load(f)
    np.testing.assert_allclose(q.gain, p.gain)
    np.testing.assert_allclose(q.at(500.0)[0, 0], 0.3 - 0.1j)
    np.testing.assert_allclose(q.at(500.0, 1)[2, 0], 0.4 * (1.2 + 0.2j))
    d = json.loads(f.read_text())
    d["format"] = "x"
    f.write_text(json.dumps(d))
    with pytest.raises(PathError, match="format"):
        SecondaryPath.load(f)
    d["format"] = "ambalance.secondary_path"
    d["freq_hz"] = [10.0, 5.0]
    f.write_text(json.dumps(d))
    with pytest.raises(PathError, match="increasing"):
        SecondaryPath.load(f)
    with pytest.raises(PathError, match="cannot read"):
        SecondaryPath.load(tmp_path / "missing.json")
    bank = B.Bank(path=p)
    bank.load_path(q)


def test_path_interpolation_between_grid_points():
    g = np.zeros((2, 3, 4), dtype=complex)
    g[:, :, :] = np.array([1.0, 2.0 + 2.0j, 0.0])[None, :, None]
    p = SecondaryPath([100.0, 200.0, 300.0], g)
    assert p.at(150.0)[1, 1] == pytest.approx(1.5 + 1.0j)
    assert p.at(50.0)[3, 3] == pytest.approx(1.0)
    assert p.at(1000.0)[0, 0] == pytest.approx(0.0)


def test_mimo_sync_converges_on_a_strongly_coupled_plane():
    """Cross gain 1.5× the direct one with opposite sign: one eigenvalue of diag(Ĝ)⁻¹·G is
    negative, so the per-axis update diverges; the plane's 2×2 inverse converges."""
    bank = B.Bank(path=path_table(0.32, cross=-1.5))
    plant = CoupledToy(cross=-1.5)
    sens, outs, stat = run(bank, plant, 2.0, block(mimo=1.0, clamp_v=5.0), on_at=0.5)
    assert np.all(runout(sens[-400:], plant.f) < 0.01 * 0.375)
    assert np.all(stat[-1, :, B.ST_FAULT] == 0)
    bank = B.Bank(path=path_table(0.32, cross=-1.5))
    plant = CoupledToy(cross=-1.5)
    sens, outs, stat = run(bank, plant, 2.0, block(mimo=0.0, clamp_v=5.0), on_at=0.5)
    assert not np.all(runout(sens[-400:], plant.f) < 0.1 * 0.375)


class CoupledToy(ToyPlant):
    def __init__(self, cross, **kw):
        super().__init__(timestamps=True, **kw)
        self.cross = cross

    def step(self, out):
        mixed = out + self.cross * out[[2, 3, 0, 1]]
        return super().step(mixed)


def test_runs_without_jit_in_a_subprocess():
    code = r"""
import numpy as np
from lms_core.bank import Bank, SET_ENABLE, ST_WEIGHT_NORM
from lms_core.offline import PaperLMS
from drivers.sample import new_sample, new_command, SENSOR, TACH
b = Bank(taps=8)
s = b.settings.copy(); s[:, SET_ENABLE] = 1; b.apply(s)
smp = new_sample(); out = new_command()
for n in range(300):
    smp[TACH] = 5.0 if n % 10 < 5 else 0.0
    smp[SENSOR:SENSOR + 4] = 0.1 * np.cos(2 * np.pi * n / 10) + 0.3 * out
    b.tick(smp, out)
assert np.all(np.isfinite(out)) and b.status[0, ST_WEIGHT_NORM] > 0
r = PaperLMS(4, 0.05).run(np.sin(np.arange(50.0)), np.cos(np.arange(50.0)))
print(repr(out.tolist()), repr(r.w_final.tolist()))
"""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", PYTHONPATH=str(ROOT))
    nojit = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                           timeout=240, cwd=ROOT)
    assert nojit.returncode == 0, nojit.stderr
    env.pop("NUMBA_DISABLE_JIT")
    jit = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=240, cwd=ROOT)
    assert jit.returncode == 0, jit.stderr
    a = [float(v) for v in nojit.stdout.replace("[", " ").replace("]", " ").replace(",", " ").split()]
    b = [float(v) for v in jit.stdout.replace("[", " ").replace("]", " ").replace(",", " ").split()]
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_fir_path_model_without_a_fir_in_the_table_is_a_settings_fault():
    bank = B.Bank(path=path_table(0.32))           # gain table only, no FIR
    plant = ToyPlant(timestamps=True)
    sens, outs, stat = run(bank, plant, 0.5, block(B.ALGO_FXLMS, path_model=B.PATH_FIR))
    assert np.all(stat[-1, :, B.ST_FAULT] == B.FAULT_BAD_SETTINGS)
    assert np.all(outs == 0.0)


from hypothesis import given, settings, strategies as st  # noqa: E402

_json = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
                     lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=8), c, max_size=5),
                     max_leaves=30)


@settings(max_examples=300, deadline=None)
@given(doc=st.one_of(_json, st.fixed_dictionaries({
    "format": st.sampled_from(["ambalance.secondary_path", "x"]), "version": st.sampled_from([1, 2, "1"]),
    "freq_hz": st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    "paths": st.dictionaries(st.sampled_from(["displacement", "force", "other"]),
                             st.dictionaries(st.sampled_from(["re", "im"]), _json, max_size=2), max_size=3)})))
def test_path_parser_refuses_garbage_with_a_path_error(doc):
    """Any JSON value: either a valid table or a PathError naming what is wrong, nothing else."""
    try:
        p = SecondaryPath.from_dict(doc, "doc")
    except PathError as exc:
        assert str(exc)
    else:
        assert np.all(np.isfinite(p.gain)) and p.freq_hz.ndim == 1
