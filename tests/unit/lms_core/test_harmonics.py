"""The synchronous canceller with harmonics above 1× (issue 3: "at 1× and optionally chosen
harmonics (2×, 3×…)"), closed loop on the HIL plant.

Why these tests exist: with one μ for every harmonic and the ``1/Ĝ`` phase correction, the 2×
notch's correction gain ``μ/|Ĝ(2Ω)|`` is 6.6× the 1× notch's at 12,000 rpm (|Ĝ| 0.060 V/V at
396 Hz against 0.395 at 198 Hz).  Its out-of-band loop gain, through the bearings' in-phase
(bounce-like) motion where the path is large (1.6–2.4 V/V near 100–115 Hz), then reaches about
−1: with all four axes on, masks 3 (1×+2×) and 7 (1×+2×+3×) diverged at ~110 Hz within 0.15 s
(``error_growth``, ``displacement_limit``), while 2× alone was stable up to μ ≈ 0.01 and one
bearing per plane was stable at 0.02.  The model itself was right at 2× (table 0.0600 V/V
∠−78.0° at 396 Hz, re-identified 0.0598 ∠−77.8°).  A harmonic above 0.49·fs (3× at 24,000 rpm is
1200 Hz) aliases onto a lower frequency and was adapted with the table's end value: it diverged.
The fixes (docs/lms.md, "Harmonics"): the per-harmonic step ``μ_k = μ·min(1, |H_k1|/|H_k|)``
and no adaptation above ``HARMONIC_MAX_FRAC``·fs.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivers import sample as S
from hil_sim.plant import Plant
from lms_core import bank as B
from lms_core.measure import sync_amplitude

FS = 2000.0
SETTLE = 1000      # 0.5 s of the plant alone (lift-off transient)
BEFORE = 400       # the 0.2 s window before switching on
AFTER = 400        # the 0.2 s window at the end


def _run(rpm, imbalance, harmonics, ticks, seed=3, disturb_2x_v=0.0, mu=None):
    """Plant + bank (sync, default settings but the mask), all four axes switched on after
    ``SETTLE + BEFORE`` ticks and run ``ticks`` more.  ``disturb_2x_v``: a 2× voltage added to
    every axis's correction input (a twice-per-rev force, e.g. a magnetic anisotropy of the
    rotor), on the plant's true rotor angle.  Returns (bank, amplitude before [4, 3],
    amplitude after [4, 3] of 1×..3× in sensor volts, outputs [ticks, 4])."""
    plant = Plant(fs=FS, rpm=rpm, imbalance=imbalance, seed=seed)
    bank = B.Bank(fs=FS)
    s = bank.settings.copy()
    s[:, B.SET_ALGORITHM] = B.ALGO_SYNC
    s[:, B.SET_HARMONICS] = float(harmonics)
    if mu is not None:
        s[:, B.SET_MU] = mu
    bank.apply(s)
    smp = S.new_sample()
    out = S.new_command()
    u = S.new_command()
    n_all = SETTLE + BEFORE + ticks
    sens = np.zeros((n_all, 4))
    ang = np.zeros(n_all)
    outs = np.zeros((ticks, 4))
    phase = np.array([0.0, math.pi / 2, 0.7, 0.7 + math.pi / 2])    # x/y in quadrature
    for n in range(n_all):
        if n == SETTLE + BEFORE:
            s = bank.settings.copy()
            s[:, B.SET_ENABLE] = 1.0
            bank.apply(s)
        u[:] = out
        if disturb_2x_v:
            u += disturb_2x_v * np.cos(2.0 * plant.angle + phase)
        plant.step(u, smp)
        bank.tick(smp, out)
        sens[n] = smp[S.SENSOR:S.SENSOR + 4]
        ang[n] = plant.angle            # the true rotor angle at this sample
        if n >= SETTLE + BEFORE:
            outs[n - SETTLE - BEFORE] = out

    def amps(sl):
        return np.array([[sync_amplitude(sens[sl, a], ang[sl], k)[0] for k in (1, 2, 3)]
                         for a in range(4)])

    before = amps(slice(SETTLE, SETTLE + BEFORE))
    after = amps(slice(n_all - AFTER, n_all))
    return bank, before, after, outs


def _states(bank):
    return [(bank.state_name(a), bank.fault_name(a)) for a in range(4)]


@pytest.mark.parametrize("imbalance,mask", [("paper", 3), ("natural", 3), ("paper", 7), ("natural", 7)])
def test_1x2x_locks_on_all_four_axes_at_12000_rpm(imbalance, mask):
    """The brief's case: 11,873 rpm, sync on all four axes, 1×+2× (and 1×+2×+3×): no fault,
    every axis locked within 1 s, 1× cut as with 1× alone (≥ 100× paper, ≥ 30× natural), and
    the 2× content not raised (it is at the noise floor once 1× is gone)."""
    bank, before, after, _ = _run(11873.0, imbalance, mask, 2000)
    st = _states(bank)
    assert all(f is None for _, f in st), st
    assert all(s == "locked" for s, _ in st), st
    att1 = before[:, 0] / after[:, 0]
    assert np.all(att1 >= (100.0 if imbalance == "paper" else 30.0)), att1
    # 2x: never above what it was (or the ~0.2 mV projection noise of 2 mV rms over 0.2 s)
    assert np.all(after[:, 1] <= np.maximum(before[:, 1], 0.6e-3)), (before[:, 1], after[:, 1])


@pytest.mark.parametrize("rpm,volts", [(6000.0, 0.1), (11873.0, 0.1), (24000.0, 0.4)])
def test_2x_canceller_removes_a_2x_disturbance(rpm, volts):
    """A real 2× source (a voltage at twice the rotor angle into every axis; more at 24,000 rpm,
    where the path at 800 Hz is 5× weaker, so that it stands well above the sensor noise): with
    1× alone the 2× sensor content stays; with 1×+2× it is cut at least 10× in 1.5 s, at 6,000
    (2× at 200 Hz), 12,000 (396 Hz) and 24,000 rpm (800 Hz) — the canceller really adapts at 2×."""
    ticks = 3000
    b1, bef1, aft1, _ = _run(rpm, "natural", 1, ticks, disturb_2x_v=volts)
    b3, bef3, aft3, _ = _run(rpm, "natural", 3, ticks, disturb_2x_v=volts)
    assert all(f is None for _, f in _states(b3)), _states(b3)
    assert all(f is None for _, f in _states(b1)), _states(b1)
    # the disturbance is there (well above the noise floor) and 1x alone leaves it
    assert np.all(bef3[:, 1] > 4e-3), bef3[:, 1]
    assert np.all(aft1[:, 1] > 0.5 * bef1[:, 1]), (bef1[:, 1], aft1[:, 1])
    att2 = bef3[:, 1] / aft3[:, 1]
    assert np.all(att2 >= 10.0), att2
    # and 1x is not given up for it
    att1 = bef3[:, 0] / aft3[:, 0]
    assert np.all(att1 >= 10.0), att1


def test_harmonic_above_nyquist_is_not_adapted():
    """At 24,000 rpm 3× is 1200 Hz, above 0.49·fs: sampled it is the 800 Hz sequence (where 2×
    sits).  It must not be adapted: 1×+3× then writes exactly what 1× alone writes (before the
    fix it was adapted with the table's end value and every axis faulted)."""
    b1, _, _, o1 = _run(24000.0, "natural", 1, 2000)
    b5, _, _, o5 = _run(24000.0, "natural", 5, 2000)
    assert all(f is None for _, f in _states(b5)), _states(b5)
    np.testing.assert_array_equal(o5, o1)


def test_amb_hil_simulate_harmonics_1_2(capsys):
    """``amb-hil simulate --lms sync --harmonics 1,2`` at 12,000 rpm: all axes converge (≥ 100×
    with the paper imbalance), no fault."""
    from hil_sim import cli

    rc = cli.main(["simulate", "--lms", "sync", "--harmonics", "1,2", "--rpm", "12000",
                   "--seconds", "1.7", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    for name, ax in out["axes"].items():
        assert ax["lms_fault"] is None, (name, ax)
        assert ax["attenuation"] >= 100.0, (name, ax)


def test_shipped_table_follows_the_aliased_bending_mode():
    """The first bending mode (1150 Hz) appears at fs − 1150 = 850 Hz in the sampled path, a
    sharp peak the 48-point log grid stepped over (interpolated, 825 Hz read 0.0035 V/V ∠−70°
    against 0.0197 ∠174° measured).  The shipped table (refined 760–940 Hz every 2.5 Hz) must
    agree with a fresh identification on the plant there."""
    from hil_sim.identify import REFINE_SETTLE_S, identify_plant
    from lms_core.path import SecondaryPath

    f = np.array([790.0, 812.0, 826.0, 846.0, 861.0, 884.0])     # off the refinement grid
    fresh = identify_plant(Plant(fs=FS, rpm=0.0, imbalance="none", seed=11), freq_hz=f, axes=(0,),
                           settle_s=REFINE_SETTLE_S)
    table = SecondaryPath.default()
    for i, fi in enumerate(f):
        for o in (0, 2):                                   # direct and cross (1x -> 2x)
            g = fresh.gain[0, i, o, 0]
            t = table.at(fi)[o, 0]
            dphi = abs(math.degrees(np.angle(t / g)))
            assert dphi < 20.0, (fi, o, g, t)
            assert 0.7 < abs(t) / abs(g) < 1.4, (fi, o, g, t)


def test_merge_adds_frequencies_and_keeps_the_rest():
    from lms_core.identify import merge
    from lms_core.path import SecondaryPath

    g = np.zeros((2, 3, 4, 4), dtype=complex)
    g[..., 0, 0] = [[1, 2, 3], [4, 5, 6]]
    base = SecondaryPath([10.0, 20.0, 30.0], g, fir=np.ones((2, 4, 3)), fs_hz=FS, provenance="b")
    g2 = np.zeros((2, 2, 4, 4), dtype=complex)
    g2[..., 0, 0] = [[7, 8], [9, 10]]
    extra = SecondaryPath([15.0, 30.0], g2)
    m = merge(base, extra, "m")
    np.testing.assert_array_equal(m.freq_hz, [10.0, 15.0, 20.0, 30.0])
    np.testing.assert_array_equal(m.gain[0, :, 0, 0], [1, 7, 2, 8])   # extra wins at 30 Hz
    np.testing.assert_array_equal(m.gain[1, :, 0, 0], [4, 9, 5, 10])
    np.testing.assert_array_equal(m.fir, base.fir)
    assert m.provenance == "m" and m.fs_hz == FS


def test_2x_at_25000_rpm_locks():
    """2× at 833 Hz, on the flank of the aliased bending mode: with the 48-point table the model
    there was 90-170° off and 1×+2× faulted every axis; with the refined table it locks."""
    bank, _, _, _ = _run(25000.0, "natural", 3, 2000)
    st = _states(bank)
    assert all(f is None for _, f in st), st
    assert all(s == "locked" for s, _ in st), st


def test_2x_error_decays_at_the_per_harmonic_rate():
    """The rule itself, measured: one axis (1x) on, 1×+2×, a 2× disturbance on 1x only, so the
    2× error decays by ``(1 − μ_2)`` per sample with ``μ_2 = μ·|Ĝ(2Ω)|/|Ĝ(Ω)|`` (0.0015 at
    11,873 rpm, μ = 0.01), not by ``(1 − μ)`` as with one μ for every harmonic (6.6× faster)."""
    from lms_core.path import SecondaryPath

    rpm, mu = 11873.0, 0.01
    plant = Plant(fs=FS, rpm=rpm, imbalance="natural", seed=5)
    bank = B.Bank(fs=FS)
    s = bank.settings.copy()
    s[:, B.SET_HARMONICS] = 3.0
    s[:, B.SET_MU] = mu
    bank.apply(s)
    smp = S.new_sample()
    out = S.new_command()
    u = S.new_command()
    n_on, ticks, w = SETTLE + BEFORE, 2400, 100
    e = np.zeros(ticks)
    ang = np.zeros(ticks)
    for n in range(n_on + ticks):
        if n == n_on:
            s = bank.settings.copy()
            s[0, B.SET_ENABLE] = 1.0
            bank.apply(s)
        u[:] = out
        u[0] += 0.1 * math.cos(2.0 * plant.angle)
        plant.step(u, smp)
        bank.tick(smp, out)
        if n >= n_on:
            e[n - n_on] = smp[S.SENSOR]
            ang[n - n_on] = plant.angle
    amp = np.array([sync_amplitude(e[i:i + w], ang[i:i + w], 2)[0] for i in range(0, ticks - w, w)])
    t = np.arange(amp.size) * w + w / 2
    use = (t > 150) & (amp > 1.2e-3)          # after the fade-in; 4x the window's noise (0.3 mV)
    # (with one μ for all harmonics the 2x error is gone within ~3 windows: too few to fit)
    assert use.sum() >= 5, f"2x error fell below 1.2 mV within {use.sum()} windows: faster than μ_2: {amp}"
    rate = -np.polyfit(t[use], np.log(amp[use]), 1)[0]
    sp = SecondaryPath.default()
    f1 = rpm / 60.0
    want = mu * abs(sp.at(2 * f1)[0, 0]) / abs(sp.at(f1)[0, 0])
    assert 0.6 * want < rate < 1.4 * want, (rate, want, amp)
    assert bank.fault_name(0) is None
