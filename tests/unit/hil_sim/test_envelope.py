"""Issue 12 (the envelope), parts 2 and 3: one convergence time over speed (``converge_s``) and
recovery after a sudden imbalance change.

Why: with one μ the sync canceller reached 20 dB in 0.19-0.27 s from 6,000 to 40,000 rpm but in
0.53 s at 2,700 and 0.44 s at 4,200 rpm.  There the bearings' coupling sets the time: the
per-axis loop matrix of a plane, ``G·diag(1/G_aa)``, has eigenvalues ``1 ± r`` whose slow one
has a real part of 0.15 at 4,200 rpm, and at 2,700 rpm (45 Hz, next to the resonance where the
path's group delay is 18 ms) the per-axis loop rings.  The schedule (``bank.schedule_mu``)
uses the plane inverse there (loop matrix = I) and ``μ_τ/Re(λ_slow)`` capped by
``AXIS_LOOP_MAX/|λ_fast|`` elsewhere (docs/lms.md, "Convergence schedule").

The closed-loop runs need the JIT (7 × 2 s of plant time); the schedule, the settings and the
config tests do not.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench.bench_envelope import converge_case, shed_case
from hil_sim import closed_loop as CL
from hil_sim.plant import Plant
from lms_core import bank as B
from lms_core import bank_layout as L
from lms_core.path import SecondaryPath

DT = 1.0 / 2000.0
CONVERGE_S = 0.2
FADE_S = float(B.DEFAULT_SETTINGS[B.SET_FADE_S])


def _plane(rpm, a=0, pa=2):
    G = SecondaryPath.default().at(rpm / 60.0, 0)
    g = [G[a, a], G[a, pa], G[pa, a], G[pa, pa]]
    args = []
    for x in g:
        args += [float(x.real), float(x.imag)]
    return G, args


def _mu_tau(converge_s):
    return 1.0 - math.exp(-math.log(10.0) * DT / (converge_s - FADE_S))


def test_schedule_uncoupled_is_the_identity_loop_step():
    _, args = _plane(12000.0)
    mu, mimo = B.schedule_mu(*args, False, CONVERGE_S, FADE_S, DT)
    assert mu == pytest.approx(_mu_tau(CONVERGE_S), rel=1e-12)
    assert not mimo
    # a longer time is a smaller step
    assert B.schedule_mu(*args, False, 1.0, FADE_S, DT)[0] < mu


@pytest.mark.parametrize("rpm", [1000.0, 2700.0, 4200.0, 6000.0, 12000.0, 24000.0, 40000.0])
def test_schedule_from_the_table(rpm):
    """Plane inverse where the weak direction's gain ρ = max|G_aa|/σ_min ≤ RHO_MIMO_MAX; else
    the per-axis step μ_τ/Re(λ_slow), capped so that μ·|λ_fast| ≤ AXIS_LOOP_MAX (numpy's
    eigenvalues and singular values as the independent reference)."""
    G, args = _plane(rpm)
    mu, mimo = B.schedule_mu(*args, True, CONVERGE_S, FADE_S, DT)
    P = np.array([[G[0, 0], G[0, 2]], [G[2, 0], G[2, 2]]])
    rho = max(abs(P[0, 0]), abs(P[1, 1])) / np.linalg.svd(P, compute_uv=False)[-1]
    mt = _mu_tau(CONVERGE_S)
    if rho <= B.RHO_MIMO_MAX:
        assert mimo and mu == pytest.approx(mt, rel=1e-12)
    else:
        assert not mimo
        lam = np.linalg.eigvals(P @ np.diag([1.0 / P[0, 0], 1.0 / P[1, 1]]))
        slow, fast = min(lam.real), abs(lam[np.argmax(lam.real)])
        want = min(mt / max(slow, B.SLOW_FLOOR), B.AXIS_LOOP_MAX / fast)
        assert mu == pytest.approx(want, rel=1e-9)
    # the measured cases the bound sits between
    if rpm in (2700.0, 4200.0):
        assert mimo
    if rpm in (12000.0, 24000.0):
        assert not mimo


def test_converge_s_is_validated():
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    assert B.DEFAULT_SETTINGS[B.SET_CONVERGE_S] == 0.0
    assert B.SETTING_NAMES[B.SET_CONVERGE_S] == "converge_s"
    s[:, B.SET_CONVERGE_S] = 0.2
    assert B.validate_settings(s) == []
    for bad in (-0.1, math.nan, math.inf):
        s[1, B.SET_CONVERGE_S] = bad
        probs = B.validate_settings(s)
        assert len(probs) == 1 and probs[0].startswith("axis 1") and "converge_s" in probs[0]


def _short_run(converge_s, rpm=12000.0, seconds=0.7):
    cfg = CL.LmsConfig(on_at=0.5, converge_s=converge_s)
    res, bank, st = CL.run(Plant(rpm=rpm, imbalance="natural", seed=0), seconds, cfg, record_status=True)
    return bank, st


def test_raw_mu_mode_reports_set_mu_and_schedule_reports_its_step():
    """converge_s 0: ST_MU is SET_MU (the raw mode, as before); > 0: the schedule's step."""
    bank, st = _short_run(0.0)
    assert np.all(st[-1, :, B.ST_MU] == 0.01)
    bank, st = _short_run(CONVERGE_S)
    G, args = _plane(float(bank.tach_status[0]))
    # the bank evaluates the table at its tach estimate: within 0.1 % of the speed (the cache)
    want, _ = B.schedule_mu(*args, True, CONVERGE_S, FADE_S, DT)
    assert st[-1, 0, B.ST_MU] == pytest.approx(want, rel=1e-2)
    assert st[-1, 0, B.ST_MU] != 0.01


def test_config_and_settable_accept_converge_s():
    from daemon.api import SETTABLE
    from daemon.config import build_config
    from daemon.errors import ConfigError
    from daemon.params import settings_block

    # the shipped default is the schedule (0.2 s); an axis given a mu and no converge_s runs
    # on that raw mu; an axis given both keeps both (the schedule then does not use mu)
    cfg = build_config({"axes": {"1x": {"converge_s": 0.5}, "1y": {"mu": 0.02},
                                 "2x": {"mu": 0.02, "converge_s": 0.3}}})
    assert [cfg.axes[a].converge_s for a in ("1x", "1y", "2x", "2y")] == [0.5, 0.0, 0.3, 0.2]
    s = settings_block(cfg, dict(cfg.axes.items()), {a: True for a in ("1x", "1y", "2x", "2y")})
    assert list(s[:, B.SET_CONVERGE_S]) == [0.5, 0.0, 0.3, 0.2]
    # axes.default's mu counts for every axis that gives no converge_s of its own
    cfg = build_config({"axes": {"default": {"mu": 0.005}, "2y": {"converge_s": 0.2}}})
    assert [cfg.axes[a].converge_s for a in ("1x", "1y", "2x", "2y")] == [0.0, 0.0, 0.0, 0.2]
    assert build_config({}).axes["1x"].converge_s == 0.2
    with pytest.raises(ConfigError, match=r"axes\.1x\.converge_s"):
        build_config({"axes": {"1x": {"converge_s": -1}}})
    assert SETTABLE["converge_s"] == "converge_s"


def _t20(rpm, converge_s):
    t, bank, _ = converge_case(rpm, converge_s)
    return t, [bank.fault_name(a) for a in range(4)]


@pytest.mark.needs_jit
@pytest.mark.slow
def test_uniform_convergence_across_speed():
    """converge_s 0.2 s: 2,700-40,000 rpm reach 20 dB within a factor 2 of each other, the
    slowest ≤ 0.3 s, no fault.  1,000 rpm is left out: there the runout (0.36/0.11 µm) is
    below the sensor noise (0.4 µm rms) and 20 dB is not reached with noise at any μ
    (docs/lms.md, "Convergence schedule")."""
    t = {}
    for rpm in (2700.0, 4200.0, 6000.0, 12000.0, 24000.0, 40000.0):
        t[rpm], faults = _t20(rpm, CONVERGE_S)
        assert faults == [None] * 4, (rpm, faults)
    assert max(t.values()) <= 0.3 + 1e-9, t
    assert max(t.values()) <= 2.0 * min(t.values()), t


def _shed(imbalance, factor, dphase_deg):
    """``bench_envelope.shed_case``: (time back to 20 dB of the new uncontrolled runout, the
    faults, the re-convergence events)."""
    r = shed_case(imbalance, factor, dphase_deg)
    return r["t20"], r["faults"], r["events"]


@pytest.mark.needs_jit
@pytest.mark.slow
@pytest.mark.parametrize("imbalance,factor,dphase", [
    ("natural", 0.3, 0.0), ("natural", 1.0, 90.0), ("natural", 0.3, 90.0),
    ("paper", 0.3, 0.0), ("paper", 0.3, 90.0)])
def test_mass_shed_reconverges_without_a_fault(imbalance, factor, dphase):
    """Issue 12 part 3: a sudden imbalance change at 12,000 rpm is one re-convergence event on
    every axis and back to 20 dB of the new runout within 0.3 s, with no fault and no guard
    trip.  On main before the detector: natural × 0.3 took 0.49 s, × 0.3 and 90° 0.38 s, and
    the paper imbalance tripped ``displacement_limit`` (docs/lms.md).  The paper 90° step alone
    is the next test: the rotor touches down 2 ms after it."""
    t, faults, events = _shed(imbalance, factor, dphase)
    assert faults == [None] * 4, (t, faults)
    assert events == [1] * 4, events
    assert t <= 0.3, t


@pytest.mark.needs_jit
@pytest.mark.slow
def test_mass_shed_touchdown_lifts_off_and_reconverges_without_a_fault():
    """The paper imbalance turned by 90° at 12,000 rpm touches down 2 ms after the change (before
    any measurement can end).  It is one event per axis, the state shows ``touchdown`` on every
    axis whose sensor went past ``disp_limit_v``, no guard latches a fault for the recognised
    change, the LMS in the contact path's direction lifts the rotor off, a new block measures
    the levitated error after lift-off and its Newton step takes it back to 20 dB of the new
    runout within the 0.3 s target.  Before the touchdown rule: 1,035 contact ticks to the end of
    the run, ``error_growth`` on all four axes, never back; with it but no block after lift-off
    (the LMS alone): 20 dB at +0.32 s; measured now: lift-off at +75.5 ms, 20 dB at +0.17 s
    (docs/lms.md, "After a mass shed")."""
    r = shed_case("paper", 1.0, 90.0)
    assert r["faults"] == [None] * 4, r
    assert r["events"] == [1] * 4, r
    assert r["contact"] > 0, r                     # the case still touches down: it tests the path
    assert all(n >= 1 for n in r["touchdowns"]), r
    assert r["touchdown_shown"] == [n >= 1 for n in r["touchdowns"]], r
    assert 0.0 < r["lift_s"] <= 0.1, r
    assert r["t20"] <= 0.3, r
    assert B.STATE_NAMES[B.STATE_TOUCHDOWN] == "touchdown"


@pytest.mark.needs_jit
def test_no_reconverge_event_without_a_change():
    """Converging from enable and holding at a constant speed is no event."""
    cfg = CL.LmsConfig(on_at=0.5, converge_s=CONVERGE_S)
    res, bank, _ = CL.run(Plant(rpm=12000.0, imbalance="paper", seed=0), 1.5, cfg)
    assert [bank.reconverge_count(a) for a in range(4)] == [0] * 4
    assert [bank.fault_name(a) for a in range(4)] == [None] * 4


#: the phasor plant's converged imbalance per axis (V at the sensor), for the shed tests
D0 = np.array([0.4, 0.4j, 0.27, 0.27j])


def _one_event_no_fault(bank):
    """One re-convergence event on every axis, and no axis faulted."""
    assert [bank.reconverge_count(a) for a in range(4)] == [1] * 4
    assert [bank.fault_name(a) for a in range(4)] == [None] * 4


def _phasor_plant_run(shed_at, ticks, d0, d1, rpm=12000.0, pressed=0):
    """The bank on a quasi-static phasor plant built from the shipped table itself: sensor
    a = Re((D_a + Σ_b Ĝ_ab(f) W_b) e^{jθ}) + noise, W the bank's 1× weights after each tick, so a
    Newton step with the right model cancels the new D exactly.  ``pressed`` ticks from the shed
    on (one number, or one per axis) the rotor rides the backup bearing: the sensor reads its
    offset (1 V, past ``disp_limit_v``) and a small 1× orbit (0.25·D) that the weights do not
    move.  Returns
    (bank, per-tick states, the residual |D + Ĝ W| per axis per tick, the 1× weights W per tick)."""
    from drivers.sample import SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES, new_command, new_sample
    fs = 2000.0
    f = rpm / 60.0
    G = SecondaryPath.default().at(f, 0)
    bank = B.Bank(fs=fs)
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_CONVERGE_S] = CONVERGE_S
    bank.apply(s)
    so = L._w_sync(bank.taps)
    rng = np.random.default_rng(3)
    smp, out = new_sample(), new_command()
    states = np.zeros((ticks, 4))
    resid = np.zeros((ticks, 4))
    weights = np.zeros((ticks, 4), complex)
    w = np.zeros(4, complex)
    for k in range(ticks):
        if k == 100:
            s[:, B.SET_ENABLE] = 1.0
            bank.apply(s)
        d = d1 if k >= shed_at else d0
        theta = 2 * math.pi * f * k / fs
        e = d + G @ w
        on = (shed_at <= k) & (k < shed_at + np.broadcast_to(pressed, (4,)))
        e = np.where(on, 0.25 * d, e)
        smp[SENSOR:SENSOR + 4] = (e * np.exp(1j * theta)).real + 2e-3 * rng.standard_normal(4) + on
        frac = (theta / (2 * math.pi)) % 1.0
        smp[TACH] = 5.0 if frac < 0.5 else 0.0
        smp[TACH_EDGES] = math.floor(theta / (2 * math.pi)) % 65536
        smp[TACH_EDGE_AGE] = frac / f
        bank.tick(smp, out)
        w = bank._ax[:, so] + 1j * bank._ax[:, so + 1]
        states[k] = bank.status[:, B.ST_STATE]
        resid[k] = np.abs(d + G @ w)
        weights[k] = w
    return bank, states, resid, weights


def _quarter_turn(pressed, ticks):
    """The phasor plant with every axis's imbalance turned by 90° at tick ``SHED_TICK``, the rotor
    pressed ``pressed`` ticks from then (``_phasor_plant_run``); one event per axis and no fault
    asserted.  Returns (per-tick states, the residual per axis per tick, |the change| per axis)."""
    d1 = D0 * np.exp(1j * math.pi / 2)
    bank, states, resid, _ = _phasor_plant_run(SHED_TICK, ticks, D0, d1, pressed=pressed)
    _one_event_no_fault(bank)
    return states, resid, np.abs(d1 - D0)


#: the tick of the change in the phasor-plant shed tests
SHED_TICK = 1200


def test_reconverge_newton_step_on_a_phasor_plant():
    """Unit level (runs without the JIT): the innovation detector fires once on every axis at
    the step of D, the state is ``reconverging``, and the plane-inverse step leaves a residual
    of a few % of the change right after the measuring block, where the LMS alone (frozen
    meanwhile) would still have all of it."""
    d0 = D0
    d1 = d0 * 0.3 * np.exp(1j * math.pi / 2)
    shed = 1200
    bank, states, resid, _ = _phasor_plant_run(shed, 1320, d0, d1)
    _one_event_no_fault(bank)
    assert np.all(states[shed - 50:shed] != B.STATE_RECONVERGING)
    assert np.all(states[shed + 5:shed + 60] == B.STATE_RECONVERGING)
    assert np.all(resid[shed - 10] < 0.01)                 # converged before
    change = np.abs(d1 - d0)
    # measuring: 4 revolutions (≥ SHED_BLOCK_S at 12,000 rpm) after the detection, weights frozen
    assert np.all(np.abs(resid[shed + 38] - resid[shed + 1]) < 1e-9)
    after = resid[shed + 60]
    assert np.all(after < 0.05 * change), (after, change)
    assert B.STATE_NAMES[B.STATE_RECONVERGING] == "reconverging"


def test_touchdown_block_is_measured_again_after_lift_off():
    """Unit level (runs without the JIT): the rotor rides the backup bearing for 60 ticks from the
    change, so the event's measuring block (40 ticks from the detection) is all touchdown and
    gives no step.  Once no axis has touched for a whole revolution (10 ticks at 12,000 rpm) a
    new block measures the levitated error on every axis, in the same event, while the LMS
    goes on (the block also sums the weights it measured with), and its plane-inverse step from
    their mean leaves 1-3 % of the change 30 ms after lift-off; before (no block after lift-off,
    the LMS alone) 27-45 % was still there then.

    Both planes pressed, no levitated plane measures the change: until the lift-off the weights
    stay on the family W = r·W₀ (one imbalance, one rotating vector; r adapted on the backup
    bearing, bank_shed._shed_contact).  Before, each axis's contact-direction LMS went its own
    way (on the plant, bearing 2's weights, whose optimum is ~0, to the 1.5 V clamp)."""
    d0 = D0
    d1 = d0 * np.exp(1j * math.pi / 2)
    shed, pressed = 1200, 60
    bank, states, resid, w = _phasor_plant_run(shed, 1500, d0, d1, pressed=pressed)
    assert [bank.reconverge_count(a) for a in range(4)] == [1] * 4
    assert [bank.touchdown_count(a) for a in range(4)] == [1] * 4
    assert [bank.fault_name(a) for a in range(4)] == [None] * 4
    assert np.all(states[shed + 5:shed + pressed] == B.STATE_TOUCHDOWN)
    change = np.abs(d1 - d0)
    lift = shed + pressed
    # no Newton step yet; the pressed weights moved (r from 0), all by one complex factor
    w0 = bank._ax[:, L._SH_W0R] + 1j * bank._ax[:, L._SH_W0I]      # the weights at the detection
    for k in (shed + 50, lift - 1, lift + 1):
        r = w[k] / w0
        assert np.all(np.abs(r - r.mean()) < 1e-9 * np.abs(w0).max()), (k, r)
    assert np.all(np.abs(w[lift + 1] - w0) > 0.1 * np.abs(w0)), (w[lift + 1], w0)
    # the LMS is not frozen while the new block measures, and the event lasts through it
    assert np.all(resid[lift + 48] < 0.9 * resid[lift + 11]), (resid[lift + 48], resid[lift + 11])
    assert np.all(np.isin(states[lift:lift + 60], (B.STATE_TOUCHDOWN, B.STATE_RECONVERGING)))
    after = resid[lift + 60]
    assert np.all(after < 0.05 * change), (after, change)
    assert np.all(resid[-1] < 0.05 * change)


def test_touchdown_at_one_bearing_holds_the_event_on_every_axis():
    """One rigid rotor: 2y stays pressed 250 ticks, past the event's own 0.1 s (200 ticks), the
    other three lift off at 60.  Their events last while 2y touches, and at 2y's lift-off all
    four measure again and step together: 30 ms later 1-3 % of the change is left on every
    axis.  Before (each axis's event its own), the three were back to plain LMS at +0.1 s and
    2y measured and stepped alone."""
    shed = SHED_TICK
    states, resid, change = _quarter_turn(np.array([60, 60, 60, 250]), 1700)
    assert np.all(states[shed + 210:shed + 250, :3] == B.STATE_RECONVERGING)
    assert np.all(states[shed + 210:shed + 250, 3] == B.STATE_TOUCHDOWN)
    lift = shed + 250
    after = resid[lift + 60]
    assert np.all(after < 0.05 * change), (after, change)


def test_one_plane_pressed_takes_the_other_planes_change_of_imbalance():
    """Unit level (runs without the JIT): the x plane (1x, 2x) rides the backup bearing for 120
    ticks from the change, the y plane stays levitated.  The planes are uncoupled, so the y
    plane's block is valid and steps; one imbalance, one rotating vector: the x plane's weights
    take the same complex change r = W_new/W_old, so its residual is small while it is still
    pressed, where before (a contact anywhere voided every step) the x plane kept all of the
    change until lift-off and the y plane most of it (frozen through the block)."""
    shed = SHED_TICK
    states, resid, change = _quarter_turn(np.array([120, 0, 120, 0]), 1500)
    assert np.all(states[shed + 5:shed + 100, [0, 2]] == B.STATE_TOUCHDOWN)
    # the first block ends 2 + 40 ticks after the change: both planes stepped, x still pressed
    # (measured: 2 % of the change left on 1y and 2y, 8 % and 12 % on 1x and 2x, whose weights
    # follow the y plane's r·W₀ while they are pressed (bank_shed._shed_contact; 6 % and 11 %
    # when the contact-direction LMS moved them from r·W₀ instead); before: 102 % and 103 % on
    # 1x and 2x, 83 % and 78 % on 1y and 2y)
    after = resid[shed + 60]
    assert np.all(after[[1, 3]] < 0.05 * change[[1, 3]]), (after, change)
    assert np.all(after[[0, 2]] < 0.2 * change[[0, 2]]), (after, change)
    assert np.all(resid[-1] < 0.05 * change)


def test_a_plane_lifting_off_first_steps_while_the_other_is_still_pressed():
    """Unit level (runs without the JIT): both planes ride the backup bearing through the
    event's first block (no step anywhere); the y plane lifts off at 60 ticks, the x plane stays
    pressed until 250.  The planes are uncoupled, so the y plane measures at its own lift-off and
    steps, and the pressed x plane takes its change of imbalance from the weights it had at the
    detection (r·W₀; what the contact path's LMS did to them since is dropped); at the x plane's
    lift-off it measures and steps too.  Before (a lift-off only once no axis touched), the y
    plane waited for the x plane: in the plant, paper 90° shed 2.5-6 s after the enable, the x
    plane then sat at the clamp (1x 1.5 V, 2x −1.5 V) for 0.22-0.45 s, 20 dB at 0.29-0.56 s."""
    shed = SHED_TICK
    states, resid, change = _quarter_turn(np.array([250, 60, 250, 60]), 1600)
    assert np.all(states[shed + 100:shed + 250, [0, 2]] == B.STATE_TOUCHDOWN)
    # y: lift-off at +60, a revolution clear (10 ticks), a 40-tick block: stepped by +115
    y_after = resid[shed + 120, [1, 3]]
    assert np.all(y_after < 0.05 * change[[1, 3]]), (y_after, change)
    # x, still pressed: the y plane's change applied to its weights at the detection (measured:
    # 7 % and 8 % of the change left on 1x and 2x at +118, 19 % and 26 % at +130 as the contact
    # path's LMS on the pressed sensors moves them; before: 111 % and 116 %, no step until +250)
    x_pressed = resid[shed + 130, [0, 2]]
    assert np.all(x_pressed < 0.4 * change[[0, 2]]), (x_pressed, change)
    assert np.all(resid[-1] < 0.05 * change)


@pytest.mark.needs_jit
@pytest.mark.slow
@pytest.mark.parametrize("k", [4, 17])
def test_mass_shed_one_plane_pressed_lifts_off_in_time(k):
    """The paper 90° step at 12,000 rpm, 2 and 8.5 ms later than the bench's instant: only one
    plane stays pressed (x at k = 4, y at k = 17; the other touches in the first swing only).
    Before, the pressed plane's block voided every step and the contact-direction LMS held the
    pressed plane's weights at the clamp (1x and 2x at 1.5 V at k = 4, the optimum 0.96 V and
    ~0): pressed 292 and 411 ms, 20 dB at 0.38 and 0.49 s.  Now the levitated plane steps and
    the pressed plane takes its change of imbalance: lift-off at +28.5 and +29 ms, 20 dB at
    0.08 and 0.09 s (docs/lms.md, "After a mass shed")."""
    r = shed_case("paper", 1.0, 90.0, t_shed=1.5 + k / 2000.0)
    assert r["faults"] == [None] * 4, r
    assert r["events"] == [1] * 4, r
    assert r["contact"] > 0, r
    assert 0.0 < r["lift_s"] <= 0.1, r
    assert r["t20"] <= 0.3, r


@pytest.mark.needs_jit
@pytest.mark.slow
@pytest.mark.parametrize("t_shed", [2.5, 4.81])
def test_mass_shed_long_after_the_enable_lifts_off_plane_by_plane(t_shed):
    """The paper 90° step at 12,000 rpm 2.0 and 4.3 s after the enable (the daemon's shed comes
    tens of seconds after it): both planes ride the backup bearing through the first block, the
    y plane lifts off first.  Before, its new block waited for the x plane, whose weights the
    contact path's LMS held at the clamp: pressed 447 and 287 ms, 20 dB at 0.56 and 0.40 s.
    Now the y plane measures and steps at its own lift-off and the x plane takes its change of
    imbalance: lift-off at +136 and +104 ms, 20 dB at 0.20 and 0.18 s."""
    r = shed_case("paper", 1.0, 90.0, t_shed=t_shed, seconds=t_shed + 0.8)
    assert r["faults"] == [None] * 4, r
    assert r["events"] == [1] * 4, r
    assert 0.0 < r["lift_s"] <= 0.2, r
    assert r["t20"] <= 0.3, r


@pytest.mark.needs_jit
@pytest.mark.parametrize("dphase", [90.0, 180.0])
def test_mass_shed_at_6000_rpm_recovers_both_planes_pressed(dphase):
    """The paper imbalance turned at 6,000 rpm (above both rigid-body criticals): bearing 2
    rides its backup bearing, where the weights at the detection are ~0, and bearing 1's sensors
    are not past the limit.  Before, the pressed weights' step took the contact direction on
    every tick, drove bearing 1's weights to the clamp 50-60° off the new optimum and ended in
    ``displacement_limit`` on all four axes (90°: 508 contact ticks, 180°: 598).  Each axis's
    step now takes the direction bank_sync takes (contact only on its touchdown ticks): 20 dB
    after 0.14 and 0.17 s."""
    r = shed_case("paper", 1.0, dphase, rpm=6000.0)
    assert r["faults"] == [None] * 4, r
    assert r["events"] == [1] * 4, r
    assert r["t20"] <= 0.25, r


def test_mass_shed_inject_phase_and_simulate_option(capsys):
    from hil_sim.cli import main
    from hil_sim.inject import InjectError, parse_spec

    f = parse_spec("mass_shed@1.5:factor=0.3,phase_deg=90")
    assert f.params == {"factor": 0.3, "phase_deg": 90.0}
    with pytest.raises(InjectError, match=r"phase_deg=400.0; expected -360 \.\. 360"):
        parse_spec("mass_shed@1:phase_deg=400")
    code = main(["simulate", "--inject", "drop@1", "--seconds", "0.1"])
    err = capsys.readouterr().err
    assert code == 2 and "'drop'" in err and "mass_shed and speed_step" in err
    assert err.count("--inject") == 1 and "'drop@1'" in err, err
    # a bad spec: the option named once, with the spec and what was expected
    code = main(["simulate", "--inject", "mass_shed@1:phase_deg=400", "--seconds", "0.1"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("--inject") == 1, err
    assert "'mass_shed@1:phase_deg=400'" in err and "expected -360 .. 360" in err, err


@pytest.mark.needs_jit
@pytest.mark.slow
def test_simulate_converge_s_option(capsys):
    """``amb-hil simulate --converge-s``: sync only (a one-line error naming it otherwise)."""
    from hil_sim.cli import main

    code = main(["simulate", "--lms", "paper", "--converge-s", "0.2", "--seconds", "1"])
    err = capsys.readouterr().err
    assert code != 0 and "--converge-s" in err and "--lms sync" in err


@pytest.mark.needs_jit
def test_simulate_converge_s_json(capsys):
    from hil_sim.cli import main

    code = main(["simulate", "--lms", "sync", "--converge-s", "0.2", "--seconds", "0.8", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert json.loads(out)["lms"]["converge_s"] == 0.2


def test_sim_driver_rehearses_a_mass_shed_without_a_bench():
    """``driver.sim.inject``: the embedded rig applies a plant event at its board time, as
    ``amb-hil serve --inject`` does (the same ``hil_sim.inject.Injector`` in the same board
    model); anything but a plant event is refused by the driver and by the config, naming the
    spec and what was expected."""
    import drivers
    from _fakes import FakePlant
    from daemon.config import build_config
    from daemon.errors import ConfigError
    from drivers.base import DriverConfigError
    from drivers.sample import new_sample

    class Plant(FakePlant):
        mass_ecc_kg_m = 1e-5
        imbalance_phase_rad = 0.0

        def set_imbalance(self, me, phase):
            self.mass_ecc_kg_m, self.imbalance_phase_rad = me, phase
            self.shed_at = self.n

    plant = Plant()
    smp = new_sample()
    with drivers.open_driver("sim", plant=plant, mode="lockstep", fs=2000.0,
                             inject=("mass_shed@0.05:factor=0.3,phase_deg=90",)) as drv:
        for _ in range(200):
            assert drv.read(smp, 0.0)
    assert plant.mass_ecc_kg_m == pytest.approx(3e-6) and plant.imbalance_phase_rad == pytest.approx(math.pi / 2)
    assert plant.shed_at == 100                    # the step that starts at t = 0.05 s
    for bad, want in (("die@1", "'die' is not a plant event"), ("drop@1", "'drop' is not a plant event"),
                      ("mass_shed@1:phase_deg=400", "expected -360 .. 360")):
        with pytest.raises(DriverConfigError, match=f"inject\\[0\\]={bad!r}: .*{want}"):
            drivers.make_driver("sim", plant=Plant(), inject=(bad,))
        with pytest.raises(ConfigError, match=rf"driver\.sim\.inject: got \('{bad}',\); the sim driver says: "
                                              rf"inject\[0\]={bad!r}: .*{want}"):
            build_config({"driver": {"sim": {"inject": [bad]}}})
    cfg = build_config({"driver": {"sim": {"inject": ["mass_shed@3:factor=0.3"]}}})
    assert cfg.driver_kwargs()["inject"] == ("mass_shed@3:factor=0.3",)
