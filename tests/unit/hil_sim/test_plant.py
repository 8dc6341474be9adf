"""hil_sim.plant: the physics against the paper's equations, measured on the running model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers import sample as S
from hil_sim import frf, simulate
from hil_sim.model import (IN_RES_V1, S_PID1, beam_mode_shape, discretise, expm, linear_frf,
                           pid_response, plane_matrices)
from hil_sim.params import load_params
from hil_sim.plant import AUX_CONTACT, AUX_CURRENT, AUX_DISP, AUX_FORCE, AUX_LEN, AUX_RPM, AUX_XB, Plant
from hil_sim.plant_kernels import _eq10
from lms_core.measure import sensor_volts_to_metres, sync_amplitude

P = load_params()
FS = 2000.0


def _run(plant: Plant, u: np.ndarray):
    n = u.shape[0]
    smp = np.zeros((n, S.SAMPLE_LEN))
    aux = np.zeros((n, AUX_LEN))
    plant.run(u, smp, aux)
    return smp, aux


def _sine(n, f, amp, axis, fs=FS):
    u = np.zeros((n, 4))
    u[:, axis] = amp * np.sin(2 * np.pi * f * np.arange(n) / fs)
    return u


# --- eq. 7: the sensor --------------------------------------------------------------------------
def test_sensor_curve_is_eq7_exactly_and_noise_is_as_configured():
    pl = Plant(noise=False)
    smp, aux = _run(pl, np.zeros((600, 4)))
    x = aux[:, AUX_DISP:AUX_DISP + 4]
    assert np.abs(x).max() > 50e-6          # large enough for the cubic term to matter
    v = smp[:, S.SENSOR:S.SENSOR + 4]
    np.testing.assert_allclose(v, 5000.0 * x + 24e9 * x ** 3, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sensor_volts_to_metres(v), x, rtol=0, atol=1e-15)
    # with noise: the same trajectory (noise is measurement noise) plus 2 mV rms white noise
    pl2 = Plant(noise=True, seed=3)
    smp2, aux2 = _run(pl2, np.zeros((4000, 4)))
    smp1, aux1 = _run(Plant(noise=False), np.zeros((4000, 4)))
    d = smp2[:, S.SENSOR:S.SENSOR + 4] - smp1[:, S.SENSOR:S.SENSOR + 4]
    assert d.std() == pytest.approx(P.sensor.noise_v_rms, rel=0.05)
    assert abs(np.corrcoef(d[1:, 0], d[:-1, 0])[0, 1]) < 0.05


# --- eq. 8: the controller ------------------------------------------------------------------------
def _pid_block(p):
    A, B, _ = plane_matrices(p, (True, True))
    s1 = S_PID1
    return A[s1:s1 + 2, s1:s1 + 2], B[s1:s1 + 2, IN_RES_V1]


def test_pid_realisation_frequency_response_is_eq8_up_to_5khz():
    a, b = _pid_block(P)
    f = np.geomspace(1, 5000, 60)
    h = np.array([np.array([0.0, 1.0]) @ np.linalg.solve(2j * np.pi * fi * np.eye(2) - a, b) for fi in f])
    ref = pid_response(P, f)
    # eq. 8 written out independently of hil_sim.model
    s = 2j * np.pi * f
    ref2 = 1.41 * (1 + 8.9e-4 * s) / ((1 + 3.3e-4 * s) * (1 + 2.2e-5 * s))
    np.testing.assert_allclose(ref, ref2, rtol=1e-14)
    np.testing.assert_allclose(np.abs(h), np.abs(ref2), rtol=1e-9)
    np.testing.assert_allclose(np.degrees(np.angle(h)), np.degrees(np.angle(ref2)), atol=1e-7)


def test_discretised_pid_matches_the_zoh_equivalent_of_eq8_up_to_5khz():
    """Drive the exactly discretised PID alone with a held sine; gain and phase against the
    ZOH equivalent of eq. 8 built independently from its partial fractions."""
    a, b = _pid_block(P)
    h = 1.0 / (FS * 16)             # Nyquist 16 kHz, well above 5 kHz
    phi, gam = discretise(a, b[:, None], h)
    # eq. 8 = sum r_i/(s - p_i): poles -1/T1, -1/T2; ZOH: G(z) = sum r_i (e^{p h}-1)/p / (z - e^{p h})
    K, Tz, T1, T2 = 1.41, 8.9e-4, 3.3e-4, 2.2e-5
    poles = np.array([-1 / T1, -1 / T2])
    res = np.array([K * (1 + Tz * pp) / (T1 * T2 * (pp - q)) for pp, q in ((poles[0], poles[1]), (poles[1], poles[0]))])
    for f in (10.0, 45.0, 200.0, 1000.0, 2500.0, 5000.0):
        z = np.exp(2j * np.pi * f * h)
        g_ref = np.sum(res * (np.exp(poles * h) - 1) / poles / (z - np.exp(poles * h)))
        # simulate: held sine in, state out, fit gain and phase on the last periods
        n = int(round(40 / f / h)) + 200
        k = np.arange(n)
        u = np.sin(2 * np.pi * f * k * h)
        x = np.zeros(2)
        y = np.empty(n)
        for i in range(n):
            x = phi @ x + gam[:, 0] * u[i]
            y[i] = x[1]                 # output sampled at the end of held interval i
        t_end = (k + 1) * h
        m = n // 2
        A_ = np.column_stack([np.cos(2 * np.pi * f * t_end[m:]), -np.sin(2 * np.pi * f * t_end[m:])])
        cy = complex(*np.linalg.lstsq(A_, y[m:], rcond=None)[0])
        A_ = np.column_stack([np.cos(2 * np.pi * f * k[m:] * h), -np.sin(2 * np.pi * f * k[m:] * h)])
        cu = complex(*np.linalg.lstsq(A_, u[m:], rcond=None)[0])
        g_sim = cy / cu                 # x_k = G(e^{jwh}) u_k
        assert abs(g_sim) == pytest.approx(abs(g_ref), rel=2e-3), f
        assert np.degrees(np.angle(g_sim / g_ref)) == pytest.approx(0.0, abs=0.2), f


def test_pid_in_the_running_plant_is_eq8_of_the_sensor_voltage():
    """CONTROL (no correction) against eq. 8 applied to SENSOR, from the plant's own samples."""
    pl = Plant(noise=False)
    smp, _ = _run(pl, np.zeros((2000, 4)))
    v = smp[-1000:, S.SENSOR]
    c = smp[-1000:, S.CONTROL]
    ang = 2 * np.pi * 200.0 * smp[-1000:, S.T]
    av, pv = sync_amplitude(v, ang)
    ac, pc = sync_amplitude(c, ang)
    g = pid_response(P, 200.0)
    assert ac / av == pytest.approx(abs(g), rel=5e-3)
    assert math.degrees(pc - pv) == pytest.approx(math.degrees(np.angle(g)), abs=0.5)


def test_expm_against_eigendecomposition():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6)) * 3
    w, v = np.linalg.eig(m)
    ref = (v @ np.diag(np.exp(w)) @ np.linalg.inv(v)).real
    np.testing.assert_allclose(expm(m), ref, rtol=1e-10, atol=1e-10)


# --- eq. 10: the actuator -------------------------------------------------------------------------
def _eq10_ref(x, i, k=P.actuator.k_n_m2_a2, i0=0.5, g0=4e-4):
    return k * (i0 + i) ** 2 / (g0 - x) ** 2 - k * (i0 - i) ** 2 / (g0 + x) ** 2


@settings(max_examples=200, deadline=None)
@given(st.floats(-2.9e-4, 2.9e-4), st.floats(-0.5, 0.5))
def test_force_map_is_eq10_with_the_destabilising_sign(x, i):
    a = P.actuator
    f = _eq10(x, i, a.k_n_m2_a2, a.bias_a, a.gap_m, a.gap_floor_m)
    assert f == pytest.approx(_eq10_ref(x, i), rel=1e-12, abs=1e-12)


def test_force_map_linearisation_and_limits():
    a = P.actuator
    k, i0, g0 = a.k_n_m2_a2, a.bias_a, a.gap_m
    f = lambda x, i: _eq10(x, i, k, i0, g0, a.gap_floor_m)
    d = 1e-9
    ks = (f(d, 0) - f(-d, 0)) / (2 * d)
    ki = (f(0, 1e-6) - f(0, -1e-6)) / 2e-6
    assert ks == pytest.approx(4 * k * i0 ** 2 / g0 ** 3, rel=1e-6)   # = k/g0^3 at 0.5 A: positive, destabilising
    assert ks > 0 and ki > 0
    assert ki == pytest.approx(4 * k * i0 / g0 ** 2, rel=1e-9)
    assert f(0, 0) == 0.0
    assert f(0, i0) == pytest.approx(a.force_max_n, rel=1e-12)
    # the paper's literal eq. 10 is the negative of this (positive toward the -x magnet)
    paper = lambda x, I: k * (I - 0.5) ** 2 / (x + 4e-4) ** 2 - k * (I + 0.5) ** 2 / (x - 4e-4) ** 2
    assert f(1e-4, 0.2) == pytest.approx(-paper(1e-4, 0.2), rel=1e-12)
    # finite always: beyond the pole faces the gap is floored
    for x in (-1.0, -4e-4, 4e-4, 1.0):
        assert math.isfinite(f(x, 0.5)) and math.isfinite(f(x, -0.5))


def test_plant_force_and_current_outputs_follow_eq10():
    pl = Plant(noise=False)
    smp, aux = _run(pl, np.zeros((400, 4)))
    # the recorded force equals eq. 10 at the recorded current and the bearing displacement
    rows = plane_matrices(P, (True, True))[2]
    st_x = pl.state_vector()[0]
    xb1 = rows["xb"][0] @ st_x
    i1 = aux[-1, AUX_CURRENT]
    assert aux[-1, AUX_FORCE] == pytest.approx(_eq10_ref(xb1, i1), rel=1e-9)
    assert np.all(np.abs(aux[:, AUX_CURRENT:AUX_CURRENT + 4]) <= P.actuator.current_limit_a)


# --- stability -------------------------------------------------------------------------------------
def test_open_loop_unstable_with_pids_off_and_closed_loop_stable():
    n = 200
    u = np.zeros((n, 4))
    u[0, 0] = 1e-3                       # a 1 mV, one-tick nudge on 1x
    # PIDs off: u is the whole control voltage; the nudge grows exponentially to touchdown
    pl = Plant(rpm=0, imbalance="none", noise=False, pid_enabled=(False,) * 4)
    _, aux = _run(pl, u)
    x = np.abs(aux[:, AUX_DISP])
    assert x[5] > 0
    k1 = int(np.argmax(x > 1e-6))                     # past the start-up transient ...
    k2 = int(np.argmax(x > 2e-5))                     # ... and before the nonlinearity
    assert 0 < k1 < k2
    rate = math.log(x[k2] / x[k1]) / ((k2 - k1) / FS)
    A, _, _ = plane_matrices(P, (False, False))
    lam = max(np.linalg.eigvals(A).real)
    assert lam > 0
    assert rate == pytest.approx(lam, rel=0.1)          # the model's own unstable pole
    assert x.max() > P.touchdown.clearance_m * 0.99      # ends on the backup bearing
    assert aux[:, AUX_CONTACT].max() == 1.0
    # PIDs on: the same nudge dies away
    pl = Plant(rpm=0, imbalance="none", noise=False)
    _, aux = _run(pl, u)
    x = np.abs(aux[:, AUX_DISP])
    assert x.max() < 1e-6 and x[-1] < 1e-3 * x.max()
    A, _, _ = plane_matrices(P, (True, True))
    assert max(np.linalg.eigvals(A).real) < 0


def test_levitation_under_gravity_and_lift_off_from_the_backup_bearing():
    pl = Plant(rpm=0, imbalance="none", noise=False, pid_enabled=(True, False, True, False))
    _, aux = _run(pl, np.zeros((400, 4)))
    y = aux[:, AUX_DISP + 1]
    # y PIDs off: the rotor goes to a backup bearing (it was balanced on a knife edge)
    assert np.abs(y[-1]) > P.touchdown.clearance_m * 0.95 or aux[-1, AUX_CONTACT] == 1.0
    pl.set_pid_enabled("1y", True)
    pl.set_pid_enabled(3, True)
    assert pl.pid_enabled == (True,) * 4
    _, aux = _run(pl, np.zeros((1000, 4)))
    y = aux[:, AUX_DISP + 1]
    assert np.abs(y[-200:]).max() < 2e-6           # lifted off and levitating, centred
    assert aux[-200:, AUX_CONTACT].max() == 0.0
    # the PIDs alone (no static offset current) hold the weight with the sag of their stiffness
    p0 = P.replace(**{"actuator.gravity_offset_fraction": 0.0})
    pl = Plant(p0, rpm=0, imbalance="none", noise=False)
    _, aux = _run(pl, np.zeros((2000, 4)))
    sag = aux[-1, AUX_DISP + 1]
    a = P.actuator
    # static balance of the rigid rotor: 2 F(x, i(x)) = m g, i = -ka * 1.41 * V(x) (DC gains)
    def excess(x):
        v = 5000.0 * x + 24e9 * x ** 3
        i = -a.amp_gain_a_per_v * P.controller.gain * v
        return 2 * _eq10_ref(x, i) - P.rotor.mass_kg * P.rotor.gravity_m_s2
    lo, hi = -P.touchdown.clearance_m, 0.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    assert sag < 0 and abs(sag) < P.touchdown.clearance_m / 2
    assert sag == pytest.approx(lo, rel=0.02)
    assert np.ptp(aux[-500:, AUX_DISP + 1]) < 1e-8              # at rest
    assert abs(aux[-1, AUX_DISP]) < 1e-12                       # x untouched by gravity


# --- the paper's closed-loop figures ---------------------------------------------------------------
def test_frf_peaks_pitch_45_and_bounce_70_measured_on_the_model():
    r = frf.measure(freqs=np.geomspace(20, 150, 40), noise=False)
    pk = r.peaks_hz()
    assert len(pk) == 2, pk
    assert pk[0] == pytest.approx(45, abs=8)
    assert pk[1] == pytest.approx(70, abs=8)
    # the peaks are the rigid modes: pitch (antisymmetric) below bounce (symmetric)
    A, _, _ = plane_matrices(P, (True, True))
    w = np.linalg.eigvals(A)
    modes = sorted(abs(x) / (2 * np.pi) for x in w if x.imag > 0)[:2]
    assert modes[0] < modes[1] < 100
    # at a tenth of the amplitude the nonlinear model's FRF is the linearised one
    f = np.array([20.0, 45.0, 70.0, 120.0])
    small = frf.measure(freqs=f, noise=False, amplitude=0.005)
    lin = linear_frf(P, f)
    assert np.max(np.abs(np.abs(small.h) / np.abs(lin) - 1)) < 0.03


def test_runout_at_12000_rpm_paper_and_natural_presets():
    out = {}
    for preset in ("paper", "natural"):
        res = simulate.run(Plant(imbalance=preset, seed=1), 0.6)
        out[preset] = simulate.runout(res)
    for ax in ("1x", "1y"):
        assert out["paper"][ax]["runout_um"] == pytest.approx(75, rel=0.10)
        assert out["natural"][ax]["runout_um"] == pytest.approx(5, rel=0.15)
    # X and Y alike (the paper: "equal sinusoidal runout")
    assert out["paper"]["1x"]["runout_um"] == pytest.approx(out["paper"]["1y"]["runout_um"], rel=0.02)


def test_actuator_can_cancel_the_paper_runout():
    """m e w^2 at 200 Hz and the bearing-1 force that makes 1x concentric (linear model) are
    both well inside the largest differential force."""
    from hil_sim.model import IN_IMB, IN_U1
    w = 2 * np.pi * 200
    me = P.imbalance.paper_mass_ecc_kg_m
    A, B, rows = plane_matrices(P, (True, True))
    X = np.linalg.solve(1j * w * np.eye(A.shape[0]) - A, B[:, [IN_U1, IN_IMB]])
    a = P.actuator
    xs1 = rows["xs"][0] @ X
    fb1 = a.neg_stiffness_n_per_m * (rows["xb"][0] @ X) + a.current_gain_n_per_a * X[12]
    u1 = -xs1[1] / xs1[0]
    f_cancel = abs(fb1[1] + fb1[0] * u1) * me * w * w
    assert me * w * w < 0.5 * a.force_max_n
    assert f_cancel < 0.5 * a.force_max_n


# --- structure -------------------------------------------------------------------------------------
def test_no_cross_axis_coupling():
    pl = Plant(rpm=0, imbalance="none", noise=False)
    x0 = pl.state_vector()
    smp, aux = _run(pl, _sine(1000, 60.0, 0.5, axis=0))
    assert np.abs(aux[:, AUX_DISP]).max() > 10e-6          # x responds
    ref = Plant(rpm=0, imbalance="none", noise=False)
    smp0, aux0 = _run(ref, np.zeros((1000, 4)))
    np.testing.assert_array_equal(aux[:, AUX_DISP + 1], aux0[:, AUX_DISP + 1])   # 1y untouched
    np.testing.assert_array_equal(aux[:, AUX_DISP + 3], aux0[:, AUX_DISP + 3])   # 2y untouched
    np.testing.assert_array_equal(smp[:, S.CONTROL + 1], smp0[:, S.CONTROL + 1])
    np.testing.assert_array_equal(pl.state_vector()[1], ref.state_vector()[1])
    assert x0.shape == (2, 14)


def test_bending_mode_shapes_are_free_free():
    xi = np.linspace(0, 1, 20001)
    for j in range(2):
        ph = beam_mode_shape(j, xi)
        assert abs(np.trapezoid(ph, xi)) < 1e-6            # orthogonal to translation
        assert abs(np.trapezoid(ph * (xi - 0.5), xi)) < 1e-6  # and to tilt
        assert ph[0] == pytest.approx(1.0)


@pytest.mark.parametrize("pid", [(True,) * 4, (False,) * 4, (True, False, False, True)])
def test_touchdown_keeps_every_state_bounded_under_absurd_inputs(pid):
    rng = np.random.default_rng(7)
    n = 1200
    u = rng.choice([-1e6, 1e6], size=(n, 4)) * rng.random((n, 4))
    u[n // 2:n // 2 + 200] = 1e6                    # and a long hard push
    u[100, 2] = np.nan
    u[101, 3] = np.inf
    pl = Plant(pid_enabled=pid, seed=2)
    smp, aux = _run(pl, u)
    assert np.all(np.isfinite(smp)) and np.all(np.isfinite(aux))
    st_ = pl.state_vector()
    assert np.all(np.isfinite(st_))
    rows = plane_matrices(P, (True, True))[2]
    # every bearing displacement stays inside the magnetic gap: the rotor never reaches a pole
    xs = np.abs(aux[:, AUX_DISP:AUX_DISP + 4]).max()
    assert xs < P.actuator.gap_m
    xb = np.abs(aux[:, AUX_XB:AUX_XB + 4]).max()
    assert xb > P.touchdown.clearance_m                  # it did strike the backup bearings ...
    assert xb < P.touchdown.clearance_m + 60e-6          # ... and they held it, far from the poles
    assert aux[:, AUX_CONTACT].max() == 1.0
    assert np.abs(aux[:, AUX_FORCE:AUX_FORCE + 4]).max() < 2000.0
    assert np.abs(smp[:, S.CONTROL:S.CONTROL + 4]).max() < 100.0
    vel = np.abs(rows["vb"] @ st_[0]).max()
    assert vel < 10.0


# --- integration -----------------------------------------------------------------------------------
def test_integrator_accuracy_against_a_much_finer_reference():
    """The default substeps against 32x finer ones, rotating with the paper imbalance and a
    bounce-frequency excitation: the second-order scheme stays within 0.3 % of the peak."""
    n = 600
    u = _sine(n, 70.0, 0.05, axis=0)

    def sensors(sub):
        smp, _ = _run(Plant(noise=False, substeps=sub), u)
        return smp[:, S.SENSOR:S.SENSOR + 4]

    ref = sensors(128)
    v = sensors(P.integration.substeps)
    err = np.abs(v - ref).max() / np.abs(ref).max()
    assert err < 3e-3
    # and it converges (second order: 4x the substeps, well over 4x smaller error)
    v4 = sensors(4 * P.integration.substeps)
    err4 = np.abs(v4 - ref).max() / np.abs(ref).max()
    assert err4 < err / 6


def test_determinism_seed_and_step_equals_batch():
    n = 4500                                     # crosses a refill of the random buffers
    a = Plant(seed=5)
    b = Plant(seed=5)
    c = Plant(seed=6)
    sa, _ = _run(a, np.zeros((n, 4)))
    sc, _ = _run(c, np.zeros((n, 4)))
    sb = np.zeros((n, S.SAMPLE_LEN))
    u = S.new_command()
    for k in range(n):
        b.step(u, sb[k])
    np.testing.assert_array_equal(sa, sb)
    assert not np.array_equal(sa[:, S.SENSOR], sc[:, S.SENSOR])
    assert not np.array_equal(sa[:, S.TACH_EDGE_AGE], sc[:, S.TACH_EDGE_AGE])


# --- rotation, tach, set-points --------------------------------------------------------------------
def test_tach_pulse_edges_and_edge_age():
    pl = Plant(rpm=12000, noise=False)
    smp, aux = _run(pl, np.zeros((2000, 4)))          # 1 s = 200 revolutions
    assert smp[-1, S.TACH_EDGES] == 200
    lvl = smp[:, S.TACH]
    assert set(np.unique(lvl)) == {0.0, S.TACH_HIGH_V}
    assert lvl.mean() == pytest.approx(S.TACH_HIGH_V * P.tach.duty, rel=0.05)
    # jitter-free: the edge age is the time since the rotor passed angle 0
    age = smp[:, S.TACH_EDGE_AGE]
    ang = aux[:, 4]
    np.testing.assert_allclose(age, ang / (2 * np.pi * 200.0), atol=1e-9)
    # with jitter: edges move by about the configured rms
    pj = Plant(rpm=12000, noise=True, seed=4)
    sj, aj = _run(pj, np.zeros((2000, 4)))
    d = sj[:, S.TACH_EDGE_AGE] - aj[:, 4] / (2 * np.pi * 200.0)
    d = d[np.abs(d) < 1e-3]
    assert d.std() == pytest.approx(P.tach.jitter_s_rms, rel=0.25)
    assert np.all(np.diff(smp[:, S.SEQ]) == 1)
    np.testing.assert_allclose(np.diff(smp[:, S.T]), 1 / FS, rtol=1e-9)


def test_speed_ramp_angle_and_flags():
    pl = Plant(rpm=6000, rpm_ramp=6000, rpm_end=12000, imbalance="none", noise=False)
    _run(pl, np.zeros((1000, 4)))                     # 0.5 s
    assert pl.rpm == pytest.approx(9000, rel=1e-9)
    _run(pl, np.zeros((1200, 4)))
    assert pl.rpm == pytest.approx(12000, rel=1e-12)  # clamped at the end speed
    assert 0 <= pl.angle < 2 * np.pi
    assert pl.t == pytest.approx(2200 / FS)
    # revolutions: 6000->12000 in 1 s (9000 rpm mean = 150 rev) then 0.1 s at 200 rev/s
    s = S.new_sample()
    pl.step(S.new_command(), s)
    assert s[S.TACH_EDGES] in (170, 171)
    pl.set_pid_enabled("2y", False)
    pl.step(S.new_command(), s)
    assert int(s[S.FLAGS]) == S.FLAG_PID_OFF_1X << 3
    with pytest.raises(ValueError, match="axis"):
        pl.set_pid_enabled("3x", True)
    with pytest.raises(ValueError, match="rpm"):
        pl.set_speed(-1)
    with pytest.raises(ValueError, match="end"):
        pl.set_speed(1000, ramp=100, end=500)


# A speed ramp that stops (issue 12): the end speeds span the rig's range, across both rigid
# modes (45.7/74.3 Hz = 2,740/4,460 rpm) up to the 45,000 rpm where m e w^2 is largest; the
# end falls in each of the four substeps of a tick (mid-substep) and on a tick boundary (where
# float rounding of the ramp moves it into the next tick's first substep, the case).
RAMP_RPM_S = 1000.0
RAMP_END_RPM = (1000, 3000, 12000, 20000, 30000, 39000, 39500, 40000, 41000, 45000)
RAMP_END_IN_TICK = (0.0, 0.125, 0.375, 0.625, 0.875)   # fraction of a tick after a tick boundary


def _orbit_across_ramp_end(pl, end_rpm, direction, end_in_tick):
    """From the settled orbit at the start speed, a 0.3 s (+ ``end_in_tick`` of a tick) ramp
    at 1000 rpm/s that ends at ``end_rpm``; the peak |true sensor displacement| per axis in
    the 0.1 s before the end, the 0.1 s after it, and 0.3-0.4 s after it (settled)."""
    pl.set_speed(end_rpm - direction * RAMP_RPM_S * (0.3 + end_in_tick / FS))
    _run(pl, np.zeros((800, 4)))           # 0.4 s: > 10 time constants of the slower rigid mode
    pl.set_speed(None, ramp=direction * RAMP_RPM_S, end=end_rpm)
    _, aux = _run(pl, np.zeros((1400, 4)))
    disp = np.abs(aux[:, AUX_DISP:AUX_DISP + 4])
    k = int(np.argmax(np.abs(aux[:, AUX_RPM] - end_rpm) < 1e-6))   # the tick the ramp ends in
    assert 590 <= k <= 601 and pl.rpm == pytest.approx(end_rpm, rel=1e-12)
    return disp[k - 200:k].max(0), disp[k:k + 200].max(0), disp[k + 600:k + 800].max(0)


@pytest.mark.parametrize("direction", (1, -1), ids=("up", "down"))
def test_a_speed_ramp_that_stops_changes_the_orbit_only_by_its_slow_trend(direction):
    """The peak displacement in the 0.1 s after a ramp ends is within 1.2x of the larger of the
    0.1 s before and the settled value: the orbit follows the speed, which moves 100 rpm in
    the window, and the tangential m e alpha (1 % of m e w^2 at 1000 rpm, less above) switches
    off; a model measured up to 1.014x here.  The defect of issue 12 (the constant-speed
    rotation recurrence went on from a stale angle when the ramp ended inside a tick: up to
    0.6 rad of forcing phase for the rest of the tick) gave 1.7x at 20,000 rpm, 3.3x at
    30,000 and up to 8.1x from 39,000 rpm up (a touchdown); at 12,000 rpm and below its kick
    was under 1.07x, which the solve_ivp comparison below catches instead."""
    pl = Plant(noise=False)
    for end in RAMP_END_RPM:
        for frac in RAMP_END_IN_TICK:
            before, after, settled = _orbit_across_ramp_end(pl, end, direction, frac)
            ratio = after / np.maximum(before, settled)
            assert ratio.max() <= 1.2, (end, frac, after * 1e6, before * 1e6, settled * 1e6)


@pytest.mark.parametrize("direction", (1, -1), ids=("up", "down"))
def test_a_ramp_end_inside_a_tick_matches_solve_ivp(direction):
    """Across a ramp end (12,000 rpm, in the first substep of a tick) the plant follows the
    equations integrated by solve_ivp (hil_sim.reference with the ramp, its exact angle and
    the m e alpha term switched off at the end) as closely as at constant speed (0.5 % of
    the peak; 0.30 % measured).  With the stale rotation of issue 12: 11 %."""
    from scipy.integrate import solve_ivp

    from hil_sim.reference import make_rhs

    end = 12000.0
    pl = Plant(noise=False, rpm=end - direction * RAMP_RPM_S * (0.004 + 0.125 / FS),
               rpm_ramp=direction * RAMP_RPM_S, rpm_end=end)
    y0 = pl.state_vector().ravel().copy()
    rhs, sensors = make_rhs(P, pl.rpm, rpm_ramp=direction * RAMP_RPM_S, rpm_end=end, angle0=pl.angle)
    n = 24                                    # 4 ms of ramp, 8 ms at the end speed
    smp, aux = _run(pl, np.zeros((n, 4)))
    # the ramp is on until 4.06 ms (row 7 is the sample at 4 ms), then holds the end speed
    assert abs(aux[7, AUX_RPM] - end) > 0.05 and aux[8, AUX_RPM] == pytest.approx(end, rel=1e-12)
    t_eval = np.arange(1, n + 1) / FS
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), y0, method="RK45", t_eval=t_eval, rtol=1e-8, atol=1e-12)
    assert sol.success
    v = sensors(sol.y)
    assert np.abs(v - smp[:, S.SENSOR:S.SENSOR + 4]).max() < 5e-3 * np.abs(v).max()


def test_set_imbalance_mass_shed_changes_runout_and_phase():
    from lms_core.measure import sensor_volts_to_metres as v2m
    pl = Plant(noise=False)
    r1 = simulate.run(pl, 0.4)
    pl.set_imbalance(1.1 * pl.mass_ecc_kg_m, 0.3)        # a mass shed: 10 % more, 0.3 rad on
    r2 = simulate.run(pl, 1.0)                  # the rigid-body transient settles in ~0.5 s
    w = slice(-400, None)
    a1, p1 = sync_amplitude(v2m(r1.sensor_v[w, 0]), r1.angle[w])
    a2, p2 = sync_amplitude(v2m(r2.sensor_v[w, 0]), r2.angle[w])
    assert r2.aux[:, AUX_CONTACT].max() == 0.0
    assert a2 / a1 == pytest.approx(1.1, rel=0.03)
    assert (p2 - p1 + np.pi) % (2 * np.pi) - np.pi == pytest.approx(0.3, abs=0.03)
    with pytest.raises(ValueError):
        pl.set_imbalance(-1.0)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="imbalance"):
        Plant(imbalance="huge")
    with pytest.raises(ValueError, match="fs"):
        Plant(fs=0)
    with pytest.raises(ValueError, match="pid_enabled"):
        Plant(pid_enabled=(True,))


def test_plant_matches_the_plain_equations_integrated_by_solve_ivp():
    """The plant's matrix formulation against the equations written out in numpy
    (hil_sim.reference) and integrated by scipy's RK45: same trajectory within the plant's
    integration error. A sign or coupling error in the matrices would show up here."""
    from scipy.integrate import solve_ivp

    from hil_sim.reference import make_rhs

    n = 30
    pl = Plant(noise=False)
    y0 = pl.state_vector().ravel().copy()
    smp, _ = _run(pl, np.zeros((n, 4)))
    rhs, sensors = make_rhs(P, 12000.0)
    t_eval = np.arange(1, n + 1) / FS
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), y0, method="RK45", t_eval=t_eval, rtol=1e-8, atol=1e-12)
    assert sol.success
    v = sensors(sol.y)
    vp = smp[:, S.SENSOR:S.SENSOR + 4]
    assert np.abs(v - vp).max() < 5e-3 * np.abs(v).max()
    # and the finer the plant's substeps, the closer (second order)
    pl16 = Plant(noise=False, substeps=4 * P.integration.substeps)
    s16, _ = _run(pl16, np.zeros((n, 4)))
    assert np.abs(v - s16[:, S.SENSOR:S.SENSOR + 4]).max() < np.abs(v - vp).max() / 8
