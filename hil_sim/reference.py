"""The model's equations as a plain numpy right-hand side, for cross-checks (not the plant).

``make_rhs(params, rpm)`` returns ``(rhs, sensors)``: ``rhs(t, y)`` for
``scipy.integrate.solve_ivp`` over the plant's 28 states (``Plant.state_vector().ravel()``
layout: per plane x0, theta, a1, a2, their rates, PID 1, PID 2, amplifier 1, 2), corrections
zero, the paper imbalance, constant speed or (``rpm_ramp``, ``rpm_end``) a ramp from ``rpm`` at
t = 0 that stops at ``rpm_end``; ``sensors(y)`` maps solution columns to the four sensor
voltages.  Written from the equations independently of ``hil_sim.model``'s matrices:
the test suite and ``bench/bench_plant.py`` integrate it with solve_ivp and compare with the
plant.  Not real-time code (slow on purpose: the code a user would write).
"""

from __future__ import annotations

import numpy as np

from drivers import sample as S
from .model import PlaneGeometry, S_AMP1, S_PID1


def make_rhs(p, rpm: float = 12000.0, *, rpm_ramp: float = 0.0, rpm_end: float | None = None,
             angle0: float = 0.0):
    """The model's equations as a Python right-hand side for solve_ivp (28 states).

    Speed ``rpm`` at t = 0 (rotor angle ``angle0``), ramped at ``rpm_ramp`` rpm/s until it
    reaches ``rpm_end`` (then constant): ``w(t)`` linear then constant, ``angle(t)`` its exact
    integral, and during the ramp the tangential imbalance force ``m e alpha`` beside
    ``m e w^2``.
    """
    g = PlaneGeometry(p)
    r, a, c, s, td = p.rotor, p.actuator, p.controller, p.sensor, p.touchdown
    M = np.array([r.mass_kg, r.inertia_kg_m2, g.modal_mass[0], g.modal_mass[1]])
    wn = 2 * np.pi * np.array(p.bending.freq_hz)
    zeta = np.array(p.bending.damping_ratio)
    Kd = np.array([0.0, 0.0, g.modal_mass[0] * wn[0] ** 2, g.modal_mass[1] * wn[1] ** 2])
    Cd = np.array([0.0, 0.0, 2 * zeta[0] * wn[0] * g.modal_mass[0], 2 * zeta[1] * wn[1] * g.modal_mass[1]])
    rb = [g.row(z) for z in g.z_bearing]
    rs = [g.row(z) for z in g.z_sensor]
    ri = g.row(g.z_imb)
    k, i0, g0 = a.k_n_m2_a2, a.bias_a, a.gap_m
    ki = 4 * k * i0 / g0 ** 2
    wa = 2 * np.pi * a.amp_bandwidth_hz
    me = p.imbalance.paper_mass_ecc_kg_m
    om0 = rpm * 2 * np.pi / 60
    alpha = rpm_ramp * 2 * np.pi / 60
    t_end = 0.0 if alpha == 0.0 or rpm_end is None else (rpm_end - rpm) / rpm_ramp
    if t_end < 0.0:
        raise ValueError(f"rpm_end: got {rpm_end!r}; a ramp of {rpm_ramp!r} rpm/s from {rpm!r} rpm never reaches it")
    ph = p.imbalance.phase_rad
    grav = r.gravity_m_s2
    i_off = a.gravity_offset_fraction * r.mass_kg * grav / (2 * ki)

    def eq10(x, i):
        g1 = max(g0 - x, a.gap_floor_m)
        g2 = max(g0 + x, a.gap_floor_m)
        return k * (i0 + i) ** 2 / g1 ** 2 - k * (i0 - i) ** 2 / g2 ** 2

    def rotation(t):
        """(angle, speed, acceleration) at t: exact for the piecewise-linear speed."""
        if alpha == 0.0:
            return angle0 + om0 * t, om0, 0.0
        if rpm_end is None or t < t_end:
            return angle0 + om0 * t + 0.5 * alpha * t * t, om0 + alpha * t, alpha
        om1 = om0 + alpha * t_end
        return angle0 + om0 * t_end + 0.5 * alpha * t_end * t_end + om1 * (t - t_end), om1, 0.0

    def rhs(t, y):
        dy = np.empty_like(y)
        ang, om, al = rotation(t)
        c_, s_ = np.cos(ang + ph), np.sin(ang + ph)
        for plane in range(2):
            o = 14 * plane
            q, dq = y[o:o + 4], y[o + 4:o + 8]
            Q = -Kd * q - Cd * dq
            # m e w^2 along the imbalance, m e alpha tangential (the reaction to the mass's
            # acceleration): X = w^2 cos + alpha sin, Y = w^2 sin - alpha cos
            fimb = me * (om * om * c_ + al * s_ if plane == 0 else om * om * s_ - al * c_)
            Q = Q + ri * fimb
            if plane == 1:
                Q[0] -= r.mass_kg * grav
            for b in range(2):
                xb, vb = rb[b] @ q, rb[b] @ dq
                i = y[o + S_AMP1 + b]
                f = eq10(xb, min(max(i, -a.current_limit_a), a.current_limit_a))
                if xb > td.clearance_m and td.stiffness_n_per_m * (xb - td.clearance_m) + td.damping_n_s_per_m * vb > 0:
                    f -= td.stiffness_n_per_m * (xb - td.clearance_m) + td.damping_n_s_per_m * vb
                elif xb < -td.clearance_m and td.stiffness_n_per_m * (-xb - td.clearance_m) - td.damping_n_s_per_m * vb > 0:
                    f -= td.stiffness_n_per_m * (xb + td.clearance_m) + td.damping_n_s_per_m * vb
                Q = Q + rb[b] * f
                X = rs[b] @ q
                V = s.lin_v_per_m * X + s.cubic_v_per_m3 * X ** 3
                w1, w2 = y[o + S_PID1 + 2 * b], y[o + S_PID1 + 2 * b + 1]
                dy[o + S_PID1 + 2 * b] = (V - w1) / c.pole1_s
                lead = c.gain * (c.zero_s / c.pole1_s * V + (1 - c.zero_s / c.pole1_s) * w1)
                dy[o + S_PID1 + 2 * b + 1] = (lead - w2) / c.pole2_s
                vc = w2  # + correction (zero here)
                dy[o + S_AMP1 + b] = wa * (-a.amp_gain_a_per_v * vc + (i_off if plane == 1 else 0.0) - i)
            dy[o:o + 4] = dq
            dy[o + 4:o + 8] = Q / M
        return dy

    def sensors(y):
        out = np.empty((y.shape[1], 4))
        for plane in range(2):
            for b in range(2):
                X = rs[b] @ y[14 * plane:14 * plane + 4]
                out[:, S.AXES.index(f"{b + 1}{'xy'[plane]}")] = s.lin_v_per_m * X + s.cubic_v_per_m3 * X ** 3
        return out

    return rhs, sensors
