"""Issue 3 "What it must achieve" on the default HIL plant (sensor noise and tach jitter on):
items 1 (paper Fig. 10), 3 (four axes, 100x within 1 s), 4 (natural imbalance at the rigid-mode
speeds, clean saturation with the paper imbalance at high speed), 6 (force mode), 7 (guard),
plus secondary-path identification and the ``amb-hil simulate --lms`` command line."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.sample import AXES, SENSOR
from hil_sim import closed_loop as CL
from hil_sim.identify import identify_plant
from hil_sim.plant import Plant
from lms_core import bank as B
from lms_core.identify import Identifier
from lms_core.measure import sync_amplitude
from lms_core.path import SecondaryPath

ROOT = Path(__file__).resolve().parents[3]


def truth_runout_um(res, t0, t1):
    """1x runout of the true displacement at the four sensors over [t0, t1) (µm)."""
    i0, i1 = int(round(t0 * res.fs)), int(round(t1 * res.fs))
    return np.array([sync_amplitude(res.disp_m[i0:i1, a], res.angle[i0:i1], 1)[0] * 1e6 for a in range(4)])


def test_item1_paper_fig10_reproduction_from_the_command_line(tmp_path):
    """amb-hil simulate --lms paper --axes 1x --taps 20 --fs 2000 --rpm 12000 --seconds 3.5
    --lms-on-at 0.5: 1x at least 10x down by the end, 1y changed by under 5%; plus a plot."""
    png = tmp_path / "fig10.png"
    cmd = [sys.executable, "-m", "hil_sim.cli", "simulate", "--lms", "paper", "--axes", "1x", "--taps", "20",
           "--fs", "2000", "--rpm", "12000", "--seconds", "3.5", "--lms-on-at", "0.5", "--json",
           "--plot", str(png)]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ax = out["axes"]
    assert ax["1x"]["runout_um_before"] == pytest.approx(75.0, rel=0.05)
    assert ax["1x"]["attenuation"] >= 10.0
    assert abs(ax["1y"]["runout_um"] / ax["1y"]["runout_um_before"] - 1.0) < 0.05
    assert ax["1y"]["lms_state"] == "idle" and not ax["1y"]["lms_enabled"]
    assert out["lms"]["algorithm"] == "paper" and out["lms"]["taps"] == 20
    assert out["tach"]["state"] == "locked" and abs(out["tach"]["rpm"] - 12000) < 5
    assert png.stat().st_size > 10000


def test_item1_with_the_mean_removed_tach_pulse_matches_the_papers_10x_in_3s():
    """The literal tach pulse train (mean removed, physics-notes) at μ 0.01: the paper's pace."""
    cfg = CL.LmsConfig(algorithm="paper", axes=(0,), mu=0.01, reference="pulse-zero-mean", on_at=0.5)
    res, bank, _ = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 3.5, cfg)
    add = CL.summary_additions(res, cfg, bank)
    assert add["axes"]["1x"]["attenuation"] >= 10.0
    assert add["axes"]["1x"]["lms_fault"] is None


def test_item1_raw_pulse_is_guarded_not_run_away():
    """physics-notes: the raw pulse drives the filter's DC part unstable at μ 0.01; the guard
    must catch it (fault, output faded), never a NaN or a rotor in touchdown."""
    cfg = CL.LmsConfig(algorithm="paper", axes=(0,), mu=0.01, reference="pulse", on_at=0.5)
    res, bank, _ = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 3.0, cfg)
    assert np.all(np.isfinite(res.correction_v))
    assert bank.fault_name(0) in ("error_growth", "weight_limit", "displacement_limit")
    assert np.max(np.abs(res.disp_m)) < 2e-4
    assert np.all(res.correction_v[-100:, 0] == 0.0)


def test_item3_all_four_axes_100x_within_one_second():
    cfg = CL.LmsConfig(algorithm="sync", axes=(0, 1, 2, 3), on_at=0.5)
    res, bank, _ = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 2.0, cfg)
    before = truth_runout_um(res, 0.3, 0.5)
    at_1s = truth_runout_um(res, 1.3, 1.5)         # the 0.2 s ending 1.0 s after switching on
    assert np.all(before / at_1s >= 100.0), before / at_1s
    add = CL.summary_additions(res, cfg, bank)
    for name in AXES:
        assert add["axes"][name]["attenuation"] >= 100.0
        assert add["axes"][name]["lms_state"] in ("locked", "converging")


@pytest.mark.parametrize("rpm", [2700.0, 4200.0, 12000.0, 40000.0])
def test_item4_natural_imbalance_20db_with_the_default_configuration(rpm):
    """One default configuration (sync, μ 0.01, shipped path table) at the rigid-mode speeds,
    where eq. 12 diverges (physics-notes), and at 12,000 and 40,000 rpm."""
    cfg = CL.LmsConfig(on_at=0.5)
    assert cfg.algorithm == "sync" and cfg.mu == CL.DEFAULT_MU
    res, bank, _ = CL.run(Plant(rpm=rpm, imbalance="natural", seed=0), 3.0, cfg)
    add = CL.summary_additions(res, cfg, bank)
    for name in AXES:
        assert add["axes"][name]["attenuation"] >= 10.0, (name, add["axes"][name])
        assert add["axes"][name]["lms_fault"] is None
    before = truth_runout_um(res, 0.0, 0.5)
    after = truth_runout_um(res, 2.0, 3.0)
    assert np.all(before / after >= 10.0), before / after


def test_item4_plain_eq12_diverges_at_the_pitch_mode_where_sync_does_not():
    """The contrast that makes item 4 'beyond': the paper's update at 2,700 rpm does not cancel."""
    cfg = CL.LmsConfig(algorithm="paper", reference="sine", mu=0.01, on_at=0.5)
    res, bank, _ = CL.run(Plant(rpm=2700.0, imbalance="natural", seed=0), 3.0, cfg)
    add = CL.summary_additions(res, cfg, bank)
    assert not all(add["axes"][n]["attenuation"] >= 10.0 for n in AXES)
    assert np.all(np.isfinite(res.correction_v))


@pytest.mark.parametrize("rpm", [24000.0, 40000.0])
def test_item4_paper_imbalance_beyond_actuator_saturates_cleanly(rpm):
    cfg = CL.LmsConfig(on_at=0.5)
    res, bank, st = CL.run(Plant(rpm=rpm, imbalance="paper", seed=0), 3.0, cfg, record_status=True)
    clamp = B.DEFAULT_SETTINGS[B.SET_CLAMP_V]
    assert np.all(np.isfinite(res.correction_v))
    assert np.max(np.abs(res.correction_v)) <= clamp + 1e-12
    before = truth_runout_um(res, 0.0, 0.5)
    after = truth_runout_um(res, 2.5, 3.0)
    assert np.all(after <= before * 1.02)                 # no divergence: never worse than without
    assert np.max(np.abs(res.disp_m)) < 2e-4              # never in touchdown
    for a in range(4):
        assert bank.state_name(a) == "saturated" and bank.fault_name(a) is None
    assert np.all(st[-1000:, :, B.ST_STATE] == B.STATE_SATURATED)


def test_item6_force_mode_cuts_the_synchronous_control_voltage_10x():
    cfg = CL.LmsConfig(error="force", on_at=0.5)
    res, bank, _ = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 3.0, cfg)
    add = CL.summary_additions(res, cfg, bank)
    for name in AXES:
        a = add["axes"][name]
        assert a["control_attenuation"] >= 10.0, (name, a)
        assert a["sync_control_v_before"] > 0.3
    # the rotor now spins about its inertia axis: the displacement runout does not vanish
    assert np.all(truth_runout_um(res, 2.8, 3.0) > 5.0)


@pytest.mark.parametrize("algo", ["paper", "sync"])
@pytest.mark.parametrize("when", ["at_enable", "while_locked"])
def test_item7_mu_ten_times_the_stability_limit_trips_within_50ms(algo, when):
    """The closed-loop limit at 12,000 rpm, 1x, is about μ 0.04 for both (μ 0.03 converges,
    0.045 does not: measured with the guard off); μ 0.4 must trip the guard within 50 ms of
    acting, and nothing non-finite may reach the output."""
    mu_bad = 0.4
    ref = "sine" if algo == "paper" else "sync"
    fade = B.DEFAULT_SETTINGS[B.SET_FADE_S]
    if when == "at_enable":
        cfg = CL.LmsConfig(algorithm=algo, reference=ref, axes=(0,), mu=mu_bad, on_at=0.5)
        start = 0.5 + fade
        hook = None
    else:
        cfg = CL.LmsConfig(algorithm=algo, reference=ref, axes=(0,), mu=0.01, on_at=0.5)
        start = 1.5
        bad = cfg.settings()
        bad[:, B.SET_MU] = mu_bad
        holder = {}

        def hook(k, pl):
            if k == int(start * pl.fs):
                holder["bank"].apply(bad)
    bank = CL.make_bank(cfg)
    if hook is not None:
        holder = {"bank": bank}
    res, bank, st = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 2.5, cfg, bank=bank,
                           on_tick=hook, record_status=True)
    assert np.all(np.isfinite(res.correction_v))
    f = np.flatnonzero(st[:, 0, B.ST_FAULT] != 0)
    assert f.size, "guard never tripped"
    t_fault = (f[0] + 1) / res.fs
    assert t_fault - start <= 0.050, t_fault - start
    assert st[f[0], 0, B.ST_FAULT] in (B.FAULT_ERROR_GROWTH, B.FAULT_WEIGHT_LIMIT, B.FAULT_NONFINITE_STATE,
                                       B.FAULT_DISPLACEMENT_LIMIT)
    assert np.all(res.correction_v[-100:, 0] == 0.0)
    assert bank.state_name(0) == "faulted"
    # (the excursion before the trip may reach the backup bearing: 1.5 V of correction at the
    # rigid modes is ~1 mm of free motion; the touchdown model stops it at 0.2 mm)
    print(f"{algo} {when}: fault {B.FAULT_NAMES[int(st[f[0], 0, B.ST_FAULT])]} "
          f"{(t_fault - start) * 1e3:.1f} ms after the bad mu acted; peak {np.max(np.abs(res.disp_m)) * 1e6:.0f} um")


def test_item7_nan_in_the_input_freezes_within_50ms():
    cfg = CL.LmsConfig(axes=(0, 1, 2, 3), on_at=0.5)
    k_nan = 2000

    class NaNSensor:
        """Wraps the plant step: one NaN on the 2x sensor at tick k_nan."""

    plant = Plant(rpm=12000.0, imbalance="paper", seed=0)
    step = plant.step

    def nan_step(u, sample, _k=[0]):
        step(u, sample)
        if _k[0] == k_nan:
            sample[SENSOR + 2] = np.nan
        _k[0] += 1

    plant.step = nan_step
    res, bank, st = CL.run(plant, 2.0, cfg, record_status=True)
    assert np.all(np.isfinite(res.correction_v))
    f = np.flatnonzero(st[:, 2, B.ST_FAULT] == B.FAULT_NONFINITE_INPUT)
    assert f.size and (f[0] - k_nan) / res.fs <= 0.050
    assert bank.state_name(2) == "faulted"
    assert np.all(res.correction_v[-100:, 2] == 0.0)
    assert all(bank.fault_name(a) is None for a in (0, 1, 3))


def test_identification_recovers_the_path_and_drives_the_canceller(tmp_path):
    """Identify on the running plant (12,000 rpm, paper imbalance: the probe must see through
    75 µm of runout) on a coarse grid; agrees with the shipped table identified at rest, and a
    bank loading it cancels."""
    grid = np.array([30.0, 45.0, 70.0, 150.0, 190.0, 200.0, 210.0, 300.0, 550.0, 600.0, 650.0])
    shipped = SecondaryPath.default()
    # natural imbalance (5 µm, the linear regime): the whole grid agrees with the table at rest
    # (within 15%; the largest differences are at the 45 Hz pitch peak)
    ident = Identifier(2000.0, freq_hz=grid, axes=(0, 2))
    from hil_sim import simulate
    simulate.run(Plant(rpm=12000.0, imbalance="natural", seed=3), ident.seconds, ident)
    sp = ident.result()
    assert ident.interpolated == {"1x": [200.0, 600.0], "2x": [200.0, 600.0]}   # on 1x and 3x
    for f in grid:
        for o, i, tol in ((0, 0, 0.15), (2, 2, 0.15), (2, 0, 0.3)):   # cross gain: within 30%
            if f in (200.0, 600.0):
                tol = 0.25                                  # interpolated from 10% / 8% away
            g, h = sp.at(f)[o, i], shipped.at(f)[o, i]
            assert abs(g - h) <= tol * abs(h) + 0.01, (f, o, i, g, h)
    # paper imbalance (75 µm): the probe sees through the runout at and above the running
    # speed; below it the large orbit changes the actuator's small-signal gain (eq. 10)
    sp = identify_plant(Plant(rpm=12000.0, imbalance="paper", seed=3), freq_hz=grid, axes=(0, 2))
    for f in grid[grid >= 150.0]:
        g, h = sp.at(f)[0, 0], shipped.at(f)[0, 0]
        assert abs(g - h) <= (0.25 if f in (200.0, 600.0) else 0.15) * abs(h), (f, g, h)
    f = tmp_path / "sp.json"
    sp.save(f)
    cfg = CL.LmsConfig(axes=(0,), on_at=0.5)
    bank = CL.make_bank(cfg, path=str(f))
    res, bank, _ = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 2.0, cfg, bank=bank)
    assert CL.summary_additions(res, cfg, bank)["axes"]["1x"]["attenuation"] >= 100.0


def test_identifier_argument_errors():
    with pytest.raises(ValueError, match="freq_hz"):
        Identifier(2000.0, freq_hz=[10.0, 1500.0])
    with pytest.raises(ValueError, match="axes"):
        Identifier(2000.0, axes=(5,))
    with pytest.raises(ValueError, match="amplitude"):
        Identifier(2000.0, amplitude=-1.0)
    ident = Identifier(2000.0, freq_hz=[100.0])
    with pytest.raises(RuntimeError, match="not finished"):
        ident.result()


@pytest.mark.parametrize("argv, needle", [
    (["--lms", "sync", "--axes", "3x"], "--axes"),
    (["--lms", "sync", "--mu", "-1"], "--mu"),
    (["--lms", "sync", "--harmonics", "0"], "--harmonics"),
    (["--lms", "sync", "--lms-on-at", "5", "--seconds", "3"], "--lms-on-at"),
    (["--lms", "sync", "--reference", "pulse"], "--reference"),
    (["--error", "force"], "--error"),
    (["--lms", "paper", "--taps", "0"], "--taps"),
])
def test_simulate_lms_bad_arguments_exit_2_naming_the_argument(argv, needle):
    r = subprocess.run([sys.executable, "-m", "hil_sim.cli", "simulate", *argv], cwd=ROOT,
                       capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 2
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_item5_run_up_keeps_20db_once_converged():
    """Natural imbalance, 6,000 → 12,000 rpm at 1,000 rpm/s (the first quarter of the issue's
    6,000 → 30,000 run-up; the whole one is in bench/bench_lms.py): at least 20 dB on every axis
    in every 0.2 s window from 1 s after switching on, against the same run without LMS."""
    worst, per = CL.runup_attenuation(6000.0, 12000.0, 1000.0)
    assert worst >= 10.0, per


@pytest.mark.parametrize("rpm", [2700.0, 4200.0])
def test_fxlms_with_the_fir_path_model_runs_the_tach_pulse_through_the_rigid_modes(rpm):
    """Filtered-x with the identified FIR model (path_model = fir) and the mean-removed tach
    pulse, a broadband reference, converges at the rigid-mode speeds on all four axes."""
    cfg = CL.LmsConfig(algorithm="fxlms", reference="pulse-zero-mean", on_at=0.5)
    assert cfg.as_json()["path_model"] == "fir"
    res, bank, _ = CL.run(Plant(rpm=rpm, imbalance="natural", seed=0), 3.0, cfg)
    add = CL.summary_additions(res, cfg, bank)
    for name in AXES:
        assert add["axes"][name]["attenuation"] >= 10.0, (name, add["axes"][name])
