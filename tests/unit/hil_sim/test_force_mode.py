"""The automatic displacement <-> force mode (``error = auto``, issue 12 item 1).

Unit parts (settings, config, command-line errors) run without the plant and under
NUMBA_DISABLE_JIT=1; the behaviour (switch, hysteresis, bumpless, limit state) and the physics
checks of the estimates run short closed loops on the HIL plant (paper imbalance).  The run-up
figures against PIDs only are the bench's (``python -m bench.run --only bench_envelope``).
"""

from __future__ import annotations

import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from hil_sim import closed_loop as CL
from lms_core import bank as B
from lms_core import bank_layout as L
from lms_core.measure import sync_amplitude

ROOT = pathlib.Path(__file__).resolve().parents[3]


# --- unit: settings, config, command line ---------------------------------------------------------

def test_auto_is_a_sync_only_error_mode_and_the_orbit_limit_must_be_positive():
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ERROR] = B.ERR_AUTO
    assert B.validate_settings(s) == []
    s[1, B.SET_ALGORITHM] = B.ALGO_PAPER
    s[2, B.SET_ORBIT_LIMIT_V] = 0.0
    probs = B.validate_settings(s)
    assert len(probs) == 2 and probs[0].startswith("axis 1") and "'error': 2.0" in probs[0]
    assert probs[1].startswith("axis 2") and "'orbit_limit_v': 0.0" in probs[1]
    assert B.ERROR_NAMES[B.ERR_AUTO] == "auto" and B.MODE_NAMES == ("displacement", "force", "limit")
    assert B.STATE_NAMES[B.STATE_ORBIT_LIMIT] == "orbit_limit"
    # the default orbit limit is 80 µm (0.4 of the 200 µm clearance) in sensor volts, eq. 7
    assert B.DEFAULT_SETTINGS[B.SET_ORBIT_LIMIT_V] == pytest.approx(CL.orbit_limit_v(80.0), rel=1e-4)


def test_config_error_auto_needs_sync_and_the_orbit_limit_is_inside_the_guard():
    from daemon.config import build_config
    from daemon.errors import ConfigError

    cfg = build_config({"axes": {"default": {"error": "auto"}}}, [])
    assert cfg.axes["1x"].error == "auto" and cfg.safety.orbit_limit_m == pytest.approx(80e-6)
    with pytest.raises(ConfigError) as ei:
        build_config({"axes": {"1y": {"error": "auto", "algorithm": "paper"}}}, [])
    assert "axes.1y.error" in str(ei.value) and "'auto'" in str(ei.value) and "sync" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        build_config({"axes": {"1x": {"error": "sideways"}}}, [])
    assert "axes.1x.error" in str(ei.value) and "'auto'" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        build_config({"safety": {"orbit_limit_m": 150e-6}}, [])
    assert "safety.orbit_limit_m" in str(ei.value) and "displacement_limit_m" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        build_config({"safety": {"orbit_limit_m": 250e-6}}, [])
    assert "safety.orbit_limit_m" in str(ei.value) and "0.00025" in str(ei.value)


def test_settings_block_carries_auto_and_the_orbit_limit_in_volts():
    from daemon.config import build_config
    from daemon.params import settings_block

    cfg = build_config({"axes": {"default": {"error": "auto"}}, "safety": {"orbit_limit_m": 60e-6}}, [])
    s = settings_block(cfg, {a: cfg.axes[a] for a in ("1x", "1y", "2x", "2y")},
                       {a: True for a in ("1x", "1y", "2x", "2y")})
    assert np.all(s[:, B.SET_ERROR] == B.ERR_AUTO)
    assert s[0, B.SET_ORBIT_LIMIT_V] == pytest.approx(5000 * 60e-6 + 24e9 * 60e-6 ** 3)


@pytest.mark.parametrize("argv, needle", [
    (["--lms", "paper", "--error", "auto"], "--error"),
    (["--lms", "sync", "--error", "auto", "--orbit-limit-um", "250"], "--orbit-limit-um"),
    (["--lms", "sync", "--orbit-limit-um", "50"], "--orbit-limit-um"),
    (["--orbit-limit-um", "50"], "--orbit-limit-um"),
])
def test_simulate_bad_auto_arguments_exit_2_naming_the_argument(argv, needle):
    r = subprocess.run([sys.executable, "-m", "hil_sim.cli", "simulate", *argv], cwd=ROOT,
                       capture_output=True, text=True, timeout=120, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1


# --- behaviour on the plant --------------------------------------------------------------------------

def _plant(**kw):
    from hil_sim.plant import Plant
    kw.setdefault("imbalance", "paper")
    return Plant(seed=0, **kw)


def _amp(res, x, t0, t1):
    i0, i1 = int(t0 * res.fs), int(t1 * res.fs)
    return np.array([sync_amplitude(x[i0:i1, a], res.angle[i0:i1], 1)[0] for a in range(4)])


def _auto(seconds, plant, extra=None):
    cfg = CL.LmsConfig(error="auto", on_at=0.3, extra=dict(extra or {}))
    return CL.run(plant, seconds, cfg, record_status=True)


@pytest.mark.needs_jit
def test_below_the_switch_over_auto_is_displacement_mode():
    """8,000 rpm, paper imbalance: the correction fits the clamp; auto never leaves
    displacement mode and cancels the displacement as `error = displacement` does."""
    res, bank, st = _auto(1.3, _plant(rpm=8000.0))
    assert np.all(st[:, :, B.ST_MODE] == B.MODE_DISPLACEMENT)
    assert res.meta["mode_changes"] == []
    before = _amp(res, res.disp_m, 0.1, 0.3)
    after = _amp(res, res.disp_m, 1.1, 1.3)
    assert np.all(before / after >= 10.0), before / after
    assert np.all(st[-1, :, B.ST_HEADROOM] > 1.0 - B.AUTO_ON_FRAC)
    assert all(bank.fault_name(a) is None for a in range(4))


@pytest.mark.needs_jit
def test_above_it_auto_goes_to_force_mode_per_bearing_without_saturating():
    """20,000 rpm, paper imbalance (displacement mode saturates bearing 1 there; with bearing 1
    in force mode bearing 2 would saturate too): both bearings go to force mode, each bearing's
    two axes at the same tick, nothing is `saturated`, and the synchronous control voltage
    falls by more than 20 dB on every axis."""
    res, bank, st = _auto(1.5, _plant(rpm=20000.0))
    k_on = int(0.3 * res.fs)
    assert np.all(st[-1, :, B.ST_MODE] == B.MODE_FORCE)
    ch = res.meta["mode_changes"]
    assert sorted(c[2] for c in ch) == ["1x", "1y", "2x", "2y"], ch
    t = {c[2]: c[0] for c in ch}
    assert t["1x"] == t["1y"] and t["2x"] == t["2y"]
    assert not np.any(st[k_on:, :, B.ST_STATE] == B.STATE_SATURATED)
    assert np.all(st[-1, :, B.ST_HEADROOM] < 1.0 - B.AUTO_OFF_FRAC)   # would not come back
    cb = _amp(res, res.control_v, 0.1, 0.3)
    ca = _amp(res, res.control_v, 1.3, 1.5)
    assert np.all(20 * np.log10(cb / ca) >= 20.0), 20 * np.log10(cb / ca)
    assert all(bank.fault_name(a) is None for a in range(4))


@pytest.mark.needs_jit
def test_the_switch_is_bumpless_and_hysteretic_over_a_fast_ramp_up_and_down():
    """6,000 → 20,000 rpm at 8,000 rpm/s, 0.5 s there, then back to 6,000 rpm: each bearing
    switches to force mode on the way up and back to displacement on the way down at a lower
    speed (hysteresis), two changes per bearing in all; at each change the correction carries on
    (no step more than 1.25× the largest of the 0.1 s before: the speed, and with it the
    sinusoid's step per tick, is still rising) and the 1× displacement overshoots
    its trend by less than the runout before the change."""
    pl = _plant(rpm=6000.0, rpm_ramp=8000.0, rpm_end=20000.0)

    def down(k, p):
        if k == int(2.25 * p.fs):
            p.set_speed(ramp=-8000.0, end=6000.0)

    cfg = CL.LmsConfig(error="auto", on_at=0.3)
    res, bank, st = CL.run(pl, 4.3, cfg, record_status=True, on_tick=down)
    ch = res.meta["mode_changes"]
    for b in (("1x", "1y"), ("2x", "2y")):
        mine = [c for c in ch if c[2] == b[0]]
        assert [(c[3], c[4]) for c in mine] == [("displacement", "force"), ("force", "displacement")], ch
        assert mine[1][1] < mine[0][1] / 1.05, mine          # back at a lower speed
        assert [c[0] for c in ch if c[2] == b[1]] == [c[0] for c in mine]
    w = int(0.2 * res.fs)
    for t_c, _, axis, _, _ in ch:
        k = int(round(t_c * res.fs))
        a = ("1x", "1y", "2x", "2y").index(axis)
        du = np.abs(np.diff(res.correction_v[:, a]))
        assert du[k - 5:k + 20].max() <= 1.25 * du[k - 200:k - 5].max()
        before = sync_amplitude(res.disp_m[k - w:k, a], res.angle[k - w:k], 1)[0]
        after = sync_amplitude(res.disp_m[k + 1000 - w:k + 1000, a], res.angle[k + 1000 - w:k + 1000], 1)[0] \
            if k + 1000 <= res.t.shape[0] else before
        peak = max(sync_amplitude(res.disp_m[i:i + 100, a], res.angle[i:i + 100], 1)[0]
                   for i in range(k, min(k + 1000, res.t.shape[0]) - 100, 20))
        assert peak - max(before, after) <= before, (axis, t_c, peak, before, after)
    assert all(bank.fault_name(a) is None for a in range(4))


@pytest.mark.needs_jit
def test_past_the_orbit_limit_the_bearing_holds_the_displacement_at_the_actuator_limit():
    """20,000 rpm, paper imbalance, orbit limit 20 µm (force mode's orbit there is ~45 µm at
    bearing 1): bearing 1 ends in mode `limit`, state `orbit_limit` (not a silent force mode),
    its displacement error at the clamp keeps the orbit below the limit; no fault."""
    lim = CL.orbit_limit_v(20.0)
    res, bank, st = _auto(1.8, _plant(rpm=20000.0), {B.SET_ORBIT_LIMIT_V: lim})
    for a in (0, 1):
        assert st[-1, a, B.ST_MODE] == B.MODE_LIMIT
        assert bank.state_name(a) == "orbit_limit"
        assert st[-1, a, B.ST_ORBIT_MARGIN] > 0.0
    orbit = _amp(res, res.disp_m, 1.6, 1.8) * 1e6
    assert np.all(orbit[:2] < 20.0), orbit
    assert all(bank.fault_name(a) is None for a in range(4))


@pytest.mark.needs_jit
def test_physics_the_estimates_match_what_each_mode_reaches_on_the_plant():
    """The switch rests on two estimates from the 1× demodulators and the table: the correction
    displacement mode needs (W·fade − D/Ĝ_d for an axis whose plane partner is off) and the
    orbit force mode leaves (|D − Ĝ_d·F/Ĝ_f|).  Taken before switch-on (W = 0) with bearing 1
    alone to be switched on, they must match, within 15 %, what the plant then reaches:
    displacement mode's converged correction at 8,000 rpm and force mode's converged orbit at
    20,000 rpm (paper imbalance, 1x and 1y on; the coupled two-row form is exercised by the
    switch tests and the run-up bench)."""
    k_on = int(0.3 * 2000) - 1
    for rpm, error in ((8000.0, "displacement"), (20000.0, "force")):
        cfg = CL.LmsConfig(error=error, axes=(0, 1), on_at=0.3)
        bank = CL.make_bank(cfg)
        seen = {}

        def grab(k, p):
            if k == k_on:
                seen["need"] = (1.0 - bank.status[:, B.ST_HEADROOM]) * bank.settings[:, B.SET_CLAMP_V]
                seen["orbf"] = bank._ax[:, L._AM_ORBF].copy()
        res, bank, st = CL.run(_plant(rpm=rpm), 1.5, cfg, bank=bank, on_tick=grab, record_status=True)
        if error == "displacement":
            got = _amp(res, res.correction_v, 1.3, 1.5)[:2]
            want = seen["need"][:2]
        else:
            got = _amp(res, res.sensor_v, 1.3, 1.5)[:2]
            want = seen["orbf"][:2]
        assert np.all(np.abs(got / want - 1.0) < 0.15), (rpm, got, want)
        assert all(bank.fault_name(a) is None for a in range(4))


def test_live_set_refuses_auto_without_sync_naming_the_value():
    """`ambctl set error auto` on a paper axis, and `set algorithm paper` on an auto axis, are
    refused before anything reaches the loop (the refusal is checked first, on the axes alone)."""
    import dataclasses

    from daemon.api import check_set
    from daemon.config import AxisConfig
    from daemon.errors import ControlError

    axes = {"1x": dataclasses.replace(AxisConfig(), algorithm="paper"),
            "1y": dataclasses.replace(AxisConfig(), error="auto")}
    with pytest.raises(ControlError, match=r"error 'auto' for 1x: needs algorithm sync \(it has 'paper'\)"):
        check_set("error", "auto", ["1x"], axes, fs=10000.0, rpm=0.0)
    with pytest.raises(ControlError, match=r"algorithm 'fxlms' for 1y: its error is 'auto'"):
        check_set("algorithm", "fxlms", ["1y"], axes, fs=10000.0, rpm=0.0)
    with pytest.raises(ControlError, match=r"error: .*'sideways'"):
        check_set("error", "sideways", ["1x"], axes, fs=10000.0, rpm=0.0)
