"""Tach processing: speed and angle under jitter (level-sampled and time-stamped edges), loss
within 2 expected periods, implausible speed flagged, bad arguments refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lms_core import tach

FS = 2000.0


def tach_signal(rpm0, ramp_rpm_s, seconds, jitter_s, seed=0, duty=0.5, phase0=0.3, fs=FS):
    """Sampled once-per-rev square wave (edge = angle 0) with Gaussian edge jitter, plus the
    board fields a time-stamping driver gives (edge age, edge count)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    t = np.arange(n) / fs
    f0, fd = rpm0 / 60.0, ramp_rpm_s / 60.0
    ang = 2 * np.pi * (f0 * t + 0.5 * fd * t * t) + phase0
    ks = np.arange(1, math.floor(ang[-1] / (2 * np.pi)) + 1)
    r = ks - phase0 / (2 * np.pi)
    te = r / f0 if fd == 0 else (-f0 + np.sqrt(f0 * f0 + 2 * fd * r)) / fd
    te = te + rng.normal(0.0, jitter_s, te.size)
    level = np.where((ang / (2 * np.pi)) % 1.0 < duty, 5.0, 0.0)
    k = np.searchsorted(te, t, side="right")
    age = np.where(k > 0, t - te[np.maximum(k - 1, 0)], np.nan)
    return t, ang % (2 * np.pi), level, age, k.astype(float), 60.0 * (f0 + fd * t)


def angle_err_deg(est, true):
    return np.degrees(np.angle(np.exp(1j * (est - true))))


@pytest.mark.parametrize("rpm0, ramp", [(11873.0, 0.0), (2700.0, 0.0), (40000.0, 0.0), (6000.0, 1000.0)])
def test_time_stamped_edges_speed_and_angle(rpm0, ramp):
    t, ang, lev, age, cnt, rpm = tach_signal(rpm0, ramp, 3.0, 2e-6, seed=1)
    r = tach.track(lev, FS, edge_age=age, edge_count=cnt)
    s = slice(int(1.0 * FS), None)
    assert np.all(r["state"][s] == tach.TACH_LOCKED)
    assert np.max(np.abs(r["rpm"][s] - rpm[s])) < 1e-3 * rpm0
    assert np.max(np.abs(angle_err_deg(r["angle"][s], ang[s]))) < 1.0


@pytest.mark.parametrize("rpm0, ramp", [(11873.0, 0.0), (2700.0, 0.0), (6000.0, 1000.0)])
def test_level_sampled_edges_sub_sample_tracking(rpm0, ramp):
    """Only the 2 kHz level: edges are known to a sample; the loop smooths that to a few degrees
    (and to a steady speed), without bias, also through a 1000 rpm/s ramp."""
    t, ang, lev, age, cnt, rpm = tach_signal(rpm0, ramp, 3.0, 2e-6, seed=2)
    r = tach.track(lev, FS)
    s = slice(int(1.0 * FS), None)
    assert np.all(r["state"][s] == tach.TACH_LOCKED)
    assert np.max(np.abs(r["rpm"][s] - rpm[s])) < 2e-3 * rpm0
    err = angle_err_deg(r["angle"][s], ang[s])
    # a sample is 360*f/fs degrees: the raw edge is uncertain by +-half of that
    half_sample_deg = 180.0 * rpm0 / 60.0 / FS
    assert abs(np.mean(err)) < 0.3 * half_sample_deg + 0.2
    assert np.std(err) < 0.5 * half_sample_deg


def test_pulse_reference_is_one_on_the_sample_after_each_edge():
    t, ang, lev, age, cnt, rpm = tach_signal(3000.0, 0.0, 0.5, 0.0, seed=3)
    r = tach.track(lev, FS)
    rising = np.flatnonzero((lev[1:] >= 2.5) & (lev[:-1] < 2.5)) + 1
    assert np.array_equal(np.flatnonzero(r["pulse"] == 1.0), rising)
    assert set(np.unique(r["pulse"])) <= {0.0, 1.0}


@pytest.mark.parametrize("timestamps", [False, True])
def test_loss_detected_within_two_periods(timestamps):
    t, ang, lev, age, cnt, rpm = tach_signal(6000.0, 0.0, 1.0, 2e-6, seed=4)
    cut = int(0.6 * FS)
    lev[cut:] = 0.0
    cnt[cut:] = cnt[cut - 1]
    age[cut:] = age[cut - 1] + (np.arange(lev.size - cut) + 1) / FS
    r = tach.track(lev, FS, edge_age=age if timestamps else None, edge_count=cnt if timestamps else None)
    assert r["state"][cut - 1] == tach.TACH_LOCKED
    lost = np.flatnonzero(r["state"] == tach.TACH_LOST)
    assert lost.size and lost[0] >= cut - 1
    # last edge before the cut, then 2 expected periods (10 ms each) at most
    last_edge = np.flatnonzero(r["pulse"][:cut])[-1]
    assert (lost[0] - last_edge) / FS <= 2 * 0.010 + 1.5 / FS
    assert r["rpm"][-1] == 0.0


def test_reacquires_after_loss():
    t, ang, lev, age, cnt, rpm = tach_signal(6000.0, 0.0, 1.5, 2e-6, seed=5)
    lev[int(0.5 * FS):int(0.7 * FS)] = 0.0
    r = tach.track(lev, FS)
    assert tach.TACH_LOST in r["state"]
    assert r["state"][-1] == tach.TACH_LOCKED
    assert abs(r["rpm"][-1] - 6000.0) < 10.0


def test_implausible_speed_flagged_and_rejected():
    # above rpm_max: every edge rejected
    t, ang, lev, age, cnt, rpm = tach_signal(12000.0, 0.0, 0.5, 0.0, seed=6)
    r = tach.track(lev, FS, rpm_max=9000.0)
    assert r["state"][-1] == tach.TACH_IMPLAUSIBLE
    assert np.all(r["rpm"] == 0.0)
    # a spurious extra edge (glitch) mid-revolution is rejected; lock and speed survive
    t, ang, lev, age, cnt, rpm = tach_signal(3000.0, 0.0, 1.0, 0.0, seed=7, duty=0.3)
    k = int(0.6 * FS)
    while not (lev[k] == 0.0 and lev[k + 1] == 0.0 and lev[k - 1] == 0.0):
        k += 1
    lev[k] = 5.0
    r = tach.track(lev, FS)
    assert tach.TACH_IMPLAUSIBLE in r["state"][k:k + 30]
    assert r["state"][-1] == tach.TACH_LOCKED
    assert abs(r["rpm"][-1] - 3000.0) < 5.0


def test_speed_step_reacquires():
    a = tach_signal(6000.0, 0.0, 0.5, 0.0, seed=8)[2]
    b = tach_signal(9000.0, 0.0, 0.5, 0.0, seed=8)[2]
    r = tach.track(np.concatenate([a, b]), FS)
    assert r["state"][-1] == tach.TACH_LOCKED
    assert abs(r["rpm"][-1] - 9000.0) < 10.0


def test_bad_arguments_named():
    with pytest.raises(ValueError, match="fs"):
        tach.new_tach_state(0.0)
    with pytest.raises(ValueError, match="rpm_max"):
        tach.new_tach_state(2000.0, rpm_min=1000.0, rpm_max=500.0)
    with pytest.raises(ValueError, match="edge_age"):
        tach.track(np.zeros(10), FS, edge_age=np.zeros(3), edge_count=np.zeros(10))


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=25, deadline=None)
@given(rpm=st.floats(600.0, 50000.0), phase=st.floats(0.0, 2 * math.pi), seed=st.integers(0, 2**31 - 1),
       timestamps=st.booleans())
def test_tracker_locks_to_any_plausible_speed(rpm, phase, seed, timestamps):
    """Any speed up to 50,000 rpm with time-stamped edges; up to 40,000 rpm (3 samples per
    revolution at 2 kHz) from the sampled level alone."""
    if not timestamps and rpm > 40000.0:
        rpm = 40000.0
    t, ang, lev, age, cnt, rpm_true = tach_signal(rpm, 0.0, 1.5, 2e-6, seed=seed, phase0=phase)
    r = tach.track(lev, FS, edge_age=age if timestamps else None, edge_count=cnt if timestamps else None)
    s = slice(int(1.0 * FS), None)
    assert np.all(r["state"][s] == tach.TACH_LOCKED)
    err = angle_err_deg(r["angle"][s], ang[s])
    half_sample_deg = 180.0 * rpm / 60.0 / FS
    if timestamps:
        assert np.max(np.abs(r["rpm"][s] - rpm)) < 3e-3 * rpm + 2.0
        assert np.max(np.abs(err)) < 1.0
    else:
        # edges known to a sample; near a speed commensurate with fs the sampling error beats
        # slowly and the loop follows part of it
        assert np.max(np.abs(r["rpm"][s] - rpm)) < 1e-2 * rpm + 2.0
        # when the beat is slower than 10 loop memories (1 s) the loop follows the sampling
        # sawtooth (each period exactly whole samples, then a one-sample slip), and an edge on
        # a sample instant (10,000 rpm = 12 samples per revolution at phase 0) is decided by
        # rounding: then only the raw worst case, half a sample, holds
        spr = FS * 60.0 / rpm
        slow_beat = abs(spr - round(spr)) * rpm / 60.0 < 1.0
        assert np.std(err) < (half_sample_deg if slow_beat else 0.7 * half_sample_deg + 0.5)


@settings(max_examples=200, deadline=None)
@given(level=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 5.0])),
                      min_size=1, max_size=300),
       age=st.one_of(st.none(), st.floats(allow_nan=True, allow_infinity=True)))
def test_tracker_survives_any_input(level, age):
    """Garbage in (NaN, inf, random levels and edge ages): never a crash or a non-finite speed."""
    lev = np.array(level)
    n = lev.size
    if age is None:
        r = tach.track(lev, FS)
    else:
        r = tach.track(lev, FS, edge_age=np.full(n, age), edge_count=np.arange(n, dtype=float))
    assert np.all(np.isfinite(r["rpm"])) and np.all(r["rpm"] >= 0)
    assert np.all(np.isin(r["state"], [0, 1, 2, 3, 4]))


# --- speed steps (the fault matrix's speed_step: the plant's speed set at once) ----------------

def step_signal(rpm0, rpm1, t_step, seconds, phase0=0.3, duty=0.5, fs=FS):
    """Like :func:`tach_signal` for a sudden speed step rpm0 -> rpm1 at ``t_step`` (the angle
    continuous, its slope changing at once)."""
    n = int(seconds * fs)
    t = np.arange(n) / fs
    f0, f1 = rpm0 / 60.0, rpm1 / 60.0
    r0 = f0 * t_step + phase0 / (2 * np.pi)                       # revolutions at the step
    rev = np.where(t < t_step, f0 * t + phase0 / (2 * np.pi), r0 + f1 * (t - t_step))
    ks = np.arange(1, math.floor(rev[-1]) + 1)
    te = np.where(ks <= r0, (ks - phase0 / (2 * np.pi)) / f0, t_step + (ks - r0) / f1)
    level = np.where(rev % 1.0 < duty, 5.0, 0.0)
    k = np.searchsorted(te, t, side="right")
    age = np.where(k > 0, t - te[np.maximum(k - 1, 0)], np.nan)
    return t, (2 * np.pi * rev) % (2 * np.pi), level, age, k.astype(float), np.where(t < t_step, rpm0, rpm1)


def step_figures(r, t, ang, rpm, t_step, rpm1):
    """Relock time (from the step to the last sample with the speed more than 1 % off or the
    state not locked), the worst speed error after it, the time the tracker went on reporting
    the old speed (> 2 % off) as locked before it flagged the step, and the worst angle error
    after relock."""
    after = t >= t_step
    err = np.abs(r["rpm"] - rpm)
    bad = after & ((err > 0.01 * rpm1) | (r["state"] != tach.TACH_LOCKED))
    i_ok = np.flatnonzero(bad)[-1] + 1 if bad.any() else np.flatnonzero(after)[0]
    relock_s = t[i_ok] - t_step
    flagged = after & (r["state"] != tach.TACH_LOCKED)
    i_flag = np.flatnonzero(flagged)[0] if flagged.any() else t.size
    silent_s = np.sum((after & (r["state"] == tach.TACH_LOCKED) & (err > 0.02 * rpm1))[:i_flag]) / FS
    ang_err = np.max(np.abs(angle_err_deg(r["angle"][i_ok:], ang[i_ok:])))
    return relock_s, np.max(err[i_ok:]), silent_s, ang_err


@pytest.mark.parametrize("timestamps", [False, True])
@pytest.mark.parametrize("rpm0, rpm1", [(12000.0, 9000.0), (9000.0, 12000.0), (12000.0, 11400.0),
                                        (12000.0, 12600.0)])
def test_speed_step_relocks_within_a_few_revolutions(rpm0, rpm1, timestamps):
    """A sudden step (25 %, 33 %, 5 %) is never a silent wrong speed: within 6 revolutions the
    tracker flags it (tach_implausible; 3 edges the loop did not predict), then re-locks at the
    new speed within 15 revolutions, the angle following the real edges."""
    t_step = 0.6
    t, ang, lev, age, cnt, rpm = step_signal(rpm0, rpm1, t_step, 1.2)
    r = tach.track(lev, FS, edge_age=age if timestamps else None, edge_count=cnt if timestamps else None)
    before = (t > 0.4) & (t < t_step)
    assert np.all(r["state"][before] == tach.TACH_LOCKED)
    relock_s, rpm_err, silent_s, ang_err = step_figures(r, t, ang, rpm, t_step, rpm1)
    print(f"{rpm0:.0f} -> {rpm1:.0f} rpm ({'time stamps' if timestamps else 'level'}): relocked "
          f"{relock_s * 1e3:.1f} ms after the step, then speed error <= {rpm_err:.2f} rpm, angle "
          f"error <= {ang_err:.2f} deg; locked at a wrong speed for {silent_s * 1e3:.1f} ms")
    period1 = 60.0 / rpm1
    assert relock_s <= 15 * period1
    # the old speed is reported as locked at most until the edges show the step
    assert silent_s <= 6 * 60.0 / min(rpm0, rpm1)
    assert tach.TACH_IMPLAUSIBLE in r["state"][t >= t_step]
    if timestamps:
        assert rpm_err < 1e-3 * rpm1 and ang_err < 1.0
    else:
        assert rpm_err < 1e-2 * rpm1
        assert ang_err < 180.0 * rpm1 / 60.0 / FS + 10.0   # a half sample plus the loop's settling


def test_steady_speed_with_jitter_never_taken_for_a_step():
    """The step detector must not fire on the bench's worst tach (20 µs edge jitter, level-only
    or time-stamped) at a steady speed or on a 1000 rpm/s ramp."""
    for rpm0, ramp in ((12000.0, 0.0), (40000.0, 0.0), (6000.0, 1000.0)):
        t, ang, lev, age, cnt, rpm = tach_signal(rpm0, ramp, 3.0, 20e-6, seed=11)
        for ts in (False, True):
            r = tach.track(lev, FS, edge_age=age if ts else None, edge_count=cnt if ts else None)
            assert np.all(r["state"][int(0.5 * FS):] == tach.TACH_LOCKED), (rpm0, ramp, ts)


@pytest.mark.parametrize("rpm0, rpm1", [(12000.0, 9000.0), (9000.0, 12000.0), (12000.0, 11400.0)])
def test_speed_step_on_the_hil_plant_with_the_bank_ticking(rpm0, rpm1):
    """hil_sim.plant.Plant(...).set_speed(...) mid-run (what the bench's speed_step does), the
    bank ticking on its samples (all axes enabled, natural imbalance): the bank's speed and
    angle follow the plant's within a few revolutions and any tach fault clears by itself."""
    from hil_sim.plant import AUX_ANGLE, AUX_LEN, AUX_RPM, Plant
    from lms_core import bank as B
    from drivers.sample import SAMPLE_LEN

    plant = Plant(rpm=rpm0, imbalance="natural", seed=0)
    bank = B.Bank(fs=FS)
    s = np.tile(B.DEFAULT_SETTINGS, (bank.n_axes, 1))
    s[:, B.SET_ENABLE] = 1.0
    bank.apply(s)
    t_step, seconds = 1.0, 2.0
    n = int(seconds * FS)
    u = np.zeros((1, 4))
    sample = np.zeros((1, SAMPLE_LEN))
    aux = np.zeros((1, AUX_LEN))
    out = np.zeros(4)
    rec = np.zeros((n, 4))                # bank rpm, bank angle, plant rpm, plant angle
    fault = np.zeros((n, bank.n_axes))
    tstate = np.zeros(n)
    for k in range(n):
        if k == int(t_step * FS):
            plant.set_speed(rpm1)
        plant.run(u, sample, aux)
        bank.tick(sample[0], out)
        u[0, :] = out
        rec[k] = (bank.tach_status[tach.TS_RPM], bank.tach_status[tach.TS_ANGLE], aux[0, AUX_RPM], aux[0, AUX_ANGLE])
        fault[k] = bank.status[:, B.ST_FAULT]
        tstate[k] = bank.tach_status[tach.TS_STATE]
    t = np.arange(n) / FS
    assert np.all(np.abs(rec[int(0.5 * FS):int(t_step * FS), 2] - rpm0) < 1e-6)   # the plant stepped
    assert np.all(np.abs(rec[int(t_step * FS) + 1:, 2] - rpm1) < 1e-6)
    r = {"rpm": rec[:, 0], "angle": rec[:, 1], "state": tstate}
    relock_s, rpm_err, silent_s, ang_err = step_figures(r, t, rec[:, 3], rec[:, 2], t_step, rpm1)
    off0 = np.median(angle_err_deg(rec[int(0.5 * FS):int(t_step * FS), 1], rec[int(0.5 * FS):int(t_step * FS), 3]))
    print(f"plant {rpm0:.0f} -> {rpm1:.0f} rpm: relocked {relock_s * 1e3:.1f} ms after the step, then "
          f"speed error <= {rpm_err:.2f} rpm, angle error <= {ang_err:.2f} deg (before the step "
          f"median {off0:.2f} deg); locked at a wrong speed for {silent_s * 1e3:.1f} ms")
    assert relock_s <= 15 * 60.0 / rpm1
    assert silent_s <= 6 * 60.0 / min(rpm0, rpm1)
    assert rpm_err < 1e-2 * rpm1 and ang_err < 5.0
    f = fault[t >= t_step]
    assert set(np.unique(f)) <= {0, B.FAULT_TACH_LOST, B.FAULT_TACH_IMPLAUSIBLE}, np.unique(f)
    assert np.all(fault[t >= t_step + 0.2] == 0)


def test_edges_on_the_sample_instants_stay_within_the_raw_sampling_error():
    """The corner hypothesis found: 10,000 rpm at 2 kHz (12 samples per revolution) with the
    edge on a sample instant.  The level there is decided by rounding, the raw edge is half a
    sample early or late; the loop is never worse than that, and the speed stays right."""
    t, ang, lev, age, cnt, rpm = tach_signal(10000.0, 0.0, 1.5, 2e-6, seed=0, phase0=0.0)
    r = tach.track(lev, FS)
    s = slice(int(1.0 * FS), None)
    assert np.all(r["state"][s] == tach.TACH_LOCKED)
    err = angle_err_deg(r["angle"][s], ang[s])
    half_sample_deg = 180.0 * 10000.0 / 60.0 / FS
    print(f"10,000 rpm, edges on the samples: angle error {np.std(err):.2f} deg rms "
          f"(half a sample {half_sample_deg:.1f} deg), speed {r['rpm'][-1]:.1f} rpm")
    assert np.std(err) < half_sample_deg
    assert np.max(np.abs(r["rpm"][s] - 10000.0)) < 1e-2 * 10000.0
