"""The bank's look-ahead (``Bank.ahead``) and link hold (``Bank.set_hold``).

Why it exists (docs/protocol.md, "Look-ahead"): when a command is late the board must apply
something over that period.  Holding the previous correction is a wrong output of up to
2·sin(ω·dt/2) of the correction amplitude, and with the paper imbalance (bearing-1 corrections
≈ 0.96 V at 200 Hz) that kicks the rotor past the displacement guard.  The bank predicts its own
next four outputs; these tests check the predictions against what the bank then really writes,
and the physical effect on the HIL plant.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import sample as S
from hil_sim.plant import Plant
from lms_core import bank as B
from lms_core.tach import TS_PULSE


def _bank(algo, ref=B.REF_SINE, mu=None, axes=4, harmonics=1.0):
    """A bank with ``axes`` axes to be enabled by :func:`_converge` (after the plant settled)."""
    b = B.Bank(fs=2000.0)
    s = b.settings.copy()
    b.enable_axes = axes
    s[:, B.SET_ALGORITHM] = algo
    s[:, B.SET_REFERENCE] = ref
    s[:, B.SET_HARMONICS] = harmonics
    if mu is not None:
        s[:, B.SET_MU] = mu
    b.apply(s)
    return b


def _enabled(algo):
    """A bank with every axis enabled at once (for runs that start from rest)."""
    bank = _bank(algo)
    s = bank.settings.copy()
    s[:, B.SET_ENABLE] = 1.0
    bank.apply(s)
    return bank


def _converge(bank, plant, ticks):
    """0.5 s of the plant alone (lift-off transient), then enable and run ``ticks``."""
    smp = S.new_sample()
    out = S.new_command()
    for _ in range(1000):
        plant.step(out, smp)
        bank.tick(smp, out)
    s = bank.settings.copy()
    s[:bank.enable_axes, B.SET_ENABLE] = 1.0
    bank.apply(s)
    for _ in range(ticks):
        plant.step(out, smp)
        bank.tick(smp, out)
    return smp, out


CASES = [
    ("sync", B.ALGO_SYNC, B.REF_SINE, None, 1.0),
    ("sync-1x2x3x", B.ALGO_SYNC, B.REF_SINE, None, 7.0),
    ("fxlms-sine", B.ALGO_FXLMS, B.REF_SINE, None, 1.0),
    ("paper-sine", B.ALGO_PAPER, B.REF_SINE, None, 1.0),
    ("paper-sine-1x2x", B.ALGO_PAPER, B.REF_SINE, None, 3.0),
]


@pytest.mark.parametrize("name,algo,ref,mu,harm", CASES, ids=[c[0] for c in CASES])
def test_predictions_equal_the_outputs_the_bank_then_writes(name, algo, ref, mu, harm):
    """With the weights frozen (μ = 0 after converging) the four predicted rows equal the next
    four outputs to within what the tach loop's phase corrections move (≪ 1 mV)."""
    plant = Plant(rpm=11873.0, imbalance="paper", seed=3)
    bank = _bank(algo, ref, mu, harmonics=harm)
    smp, out = _converge(bank, plant, 3000)
    s = bank.settings.copy()
    s[:, B.SET_MU] = 0.0
    bank.apply(s)
    n = 400
    outs = np.zeros((n, 4))
    preds = np.zeros((n, B.AHEAD, 4))
    for k in range(n):
        plant.step(out, smp)
        bank.tick(smp, out)
        outs[k] = out
        preds[k] = bank.ahead
    amp = np.abs(outs).max(axis=0)
    assert np.all(amp[:2] > 0.05), amp          # bearing 1 carries a real correction
    worst = 0.0
    for j in range(B.AHEAD):
        err = np.abs(preds[:n - 1 - j, j] - outs[1 + j:, :]).max()
        worst = max(worst, err)
    assert worst < 1e-3, f"{name}: prediction error {worst:.2e} V"
    # and a hold (what the board did without predictions) is far worse
    hold_err = np.abs(outs[1:] - outs[:-1]).max()
    assert hold_err > 100 * max(worst, 1e-6), (hold_err, worst)


def test_pulse_reference_predictions_follow_the_tach_angle():
    """The raw pulse train is predicted from where the tach angle wraps; with edge time stamps
    at a speed whose edges do not sit on sample instants the predicted pulse lands on the sample
    the tracker then flags, nearly always."""
    plant = Plant(rpm=11873.0, imbalance="paper", seed=4)
    bank = _bank(B.ALGO_PAPER, B.REF_PULSE, mu=0.002, axes=1)
    smp, out = _converge(bank, plant, 4000)
    s = bank.settings.copy()
    s[:, B.SET_MU] = 0.0
    bank.apply(s)
    n = 2000
    outs = np.zeros(n)
    pred1 = np.zeros(n)
    pulses = np.zeros(n)
    for k in range(n):
        plant.step(out, smp)
        bank.tick(smp, out)
        outs[k] = out[0]
        pred1[k] = bank.ahead[0, 0]
        pulses[k] = bank.tach_status[TS_PULSE]
    assert pulses.sum() > 150
    err = np.abs(pred1[:-1] - outs[1:])
    scale = np.abs(outs).max()
    good = np.mean(err < 1e-3 * scale + 1e-9)
    assert good > 0.97, f"only {good:.3f} of the one-step pulse predictions matched"


def test_predictions_follow_a_fade_out():
    plant = Plant(rpm=12000.0, imbalance="paper", seed=5)
    bank = _bank(B.ALGO_SYNC)
    smp, out = _converge(bank, plant, 3000)
    s = bank.settings.copy()
    s[:, B.SET_ENABLE] = 0.0              # disable: fade to zero over fade_s (50 ms)
    bank.apply(s)
    plant.step(out, smp)
    bank.tick(smp, out)
    seq = []
    pred = bank.ahead.copy()
    for _ in range(B.AHEAD):
        plant.step(out, smp)
        bank.tick(smp, out)
        seq.append(out.copy())
    seq = np.array(seq)
    np.testing.assert_allclose(pred, seq, atol=2e-4)
    assert np.all(np.abs(seq[-1, :2]) < np.abs(pred[0, :2]) + 0.5)


def test_lookahead_off_gives_no_prediction_rows():
    plant = Plant(rpm=12000.0, imbalance="paper", seed=6)
    bank = _bank(B.ALGO_SYNC)
    assert bank.lookahead
    bank.set_lookahead(False)
    assert not bank.lookahead
    _converge(bank, plant, 500)
    assert np.all(np.isnan(bank.ahead))
    bank.set_lookahead(True)
    _converge(bank, plant, 10)
    assert np.all(np.isfinite(bank.ahead))


def test_a_bank_with_fewer_axes_marks_the_missing_ones_as_no_prediction():
    b = B.Bank(fs=2000.0, n_axes=2)
    b.enable_axes = 2
    plant = Plant(rpm=12000.0, imbalance="paper", seed=7)
    _converge(b, plant, 400)
    assert np.all(np.isfinite(b.ahead[:, :2]))
    assert np.all(np.isnan(b.ahead[:, 2:]))


def test_hold_fades_the_correction_out_without_a_fault_and_back_in_with_the_weights_kept():
    plant = Plant(rpm=12000.0, imbalance="paper", seed=8)
    bank = _bank(B.ALGO_SYNC)
    smp, out = _converge(bank, plant, 3000)
    a_before = 0.0
    for _ in range(20):                        # two revolutions: the correction amplitude
        plant.step(out, smp)
        bank.tick(smp, out)
        a_before = max(a_before, np.abs(out).max())
    w_before = bank.status[:, B.ST_WEIGHT_NORM].copy()
    assert a_before > 0.3
    bank.set_hold(True)
    assert bank.holding
    amps = []
    fades = []
    for k in range(200):                      # 100 ms: the 50 ms fade, then zero
        plant.step(out, smp)
        bank.tick(smp, out)
        amps.append(np.abs(out).max())
        fades.append(bank.status[0, B.ST_FADE])
        assert np.all(bank.status[:, B.ST_FAULT] == B.FAULT_NONE)
        assert np.all(bank.status[:, B.ST_ADAPTING] == 0.0)
    amps = np.array(amps)
    fades = np.array(fades)
    assert np.all(amps[110:] == 0.0)          # faded out by 55 ms
    # a ramp, not a step: the fade gain falls by dt/fade_s (0.01) per tick, the output with it
    np.testing.assert_allclose(np.diff(fades[:99]), -0.01, atol=1e-9)
    assert np.all(amps <= 1.2 * a_before * np.maximum(fades, 0.0) + 1e-12)
    np.testing.assert_allclose(bank.status[:, B.ST_WEIGHT_NORM], w_before, rtol=1e-12)
    bank.set_hold(False)
    for _ in range(300):
        plant.step(out, smp)
        bank.tick(smp, out)
    assert np.abs(out[:2]).max() > 0.5 * a_before
    assert np.all(bank.status[:, B.ST_ADAPTING] == 1.0)


def _late_periods(miss, use_ahead, ticks=5000):
    """Closed loop on the HIL plant (paper imbalance, sync on all axes, 12,000 rpm) in which
    the commands of the ticks in ``miss`` never reach the board: it applies the prediction
    (``use_ahead``) or holds the last command.  Returns the largest sensor deviation from the
    undisturbed run over the 100 ms after the first miss, V."""
    def one(miss_set):
        plant = Plant(rpm=12000.0, imbalance="paper", seed=1)
        bank = _enabled(B.ALGO_SYNC)
        smp = S.new_sample()
        u = S.new_command()
        out = S.new_command()
        pred = np.zeros((B.AHEAD, 4))
        age = 0
        vs = np.zeros((ticks, 4))
        for k in range(ticks):
            plant.step(u, smp)
            vs[k] = smp[S.SENSOR:S.SENSOR + 4]
            bank.tick(smp, out)
            if k in miss_set:
                if use_ahead:
                    u[:] = pred[min(age, B.AHEAD - 1)]
                age += 1
            else:
                u[:] = out
                pred[:] = bank.ahead
                age = 0
        return vs
    base = one(set())
    hit = one(set(miss))
    k0 = min(miss) - 5
    return float(np.abs(hit[k0:k0 + 200] - base[k0:k0 + 200]).max())


def test_late_commands_do_not_kick_the_rotor_when_the_board_uses_the_predictions():
    """Physics on the HIL plant: two late periods in a row with a hold kick the sensor past
    the 0.8 V displacement guard; with the predictions the rotor does not notice (< 5 mV),
    up to the four periods of the look-ahead."""
    held = _late_periods([4000, 4001], use_ahead=False)
    assert held > 0.5, held
    for miss in ([4000], [4000, 4001], [4000, 4001, 4002, 4003]):
        dev = _late_periods(miss, use_ahead=True)
        assert dev < 5e-3, (miss, dev)


def test_rot_is_the_one_period_rotation_of_the_1x_tone_while_the_tach_is_locked():
    """``bank.rot`` = cos(2π f_rot / fs) from the tach (what the board needs to continue the
    correction past the look-ahead); NaN before the tach locks and with the look-ahead off."""
    plant = Plant(rpm=11873.0, imbalance="paper", seed=9)
    bank = _bank(B.ALGO_SYNC)
    smp = S.new_sample()
    out = S.new_command()
    plant.step(out, smp)
    bank.tick(smp, out)
    assert math.isnan(bank.rot[0])              # no edge yet
    _converge(bank, plant, 400)
    want = math.cos(2 * math.pi * 11873.0 / 60.0 / 2000.0)
    assert bank.rot[0] == pytest.approx(want, abs=2e-4)
    # and it is the rotation the predictions follow: a[j+1] + a[j-1] = 2·rot·a[j] (1× only)
    a = bank.ahead[:, 0]
    np.testing.assert_allclose(a[2] + a[0], 2 * bank.rot[0] * a[1], atol=1e-9)
    bank.set_lookahead(False)
    _converge(bank, plant, 10)
    assert math.isnan(bank.rot[0])


def test_step_on_the_in_block_buffers_equals_tick():
    """``bank.step()`` (the hard loop's one-argument form) is ``tick(bank.sample, bank.out)``."""
    plant_a = Plant(rpm=12000.0, imbalance="paper", seed=11)
    plant_b = Plant(rpm=12000.0, imbalance="paper", seed=11)
    a = _enabled(B.ALGO_SYNC)
    b = _enabled(B.ALGO_SYNC)
    smp = S.new_sample()
    out = S.new_command()
    u = S.new_command()
    for _ in range(1500):
        plant_a.step(out, smp)
        a.tick(smp, out)
        plant_b.step(u, b.sample)
        b.step()
        u[:] = b.out
        np.testing.assert_array_equal(out, b.out)
        np.testing.assert_array_equal(a.ahead, b.ahead)
    assert np.abs(out).max() > 0.1
