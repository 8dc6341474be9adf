"""The simulated MBC500: two bearings, four axes, four analog PIDs, rotation, tach, imbalance.

Physics per plane (x and y, identical; gravity on y only), see docs/plant.md:

* rigid body (paper eq. 1-3) plus the first two free-free bending modes (eq. 4-6, outputs summed);
* eddy-current sensors at X1/X2 (eq. 7); actuators at x1/x2 (eq. 10 with the sign that makes the
  bearing open-loop unstable: ``F = k (I0+i)^2/(g0-x)^2 - k (I0-i)^2/(g0+x)^2`` along +x);
* a first-order voltage-to-current amplifier with a current limit (coil currents in [0, 2 I0]);
* the four analog PIDs (eq. 8), each switchable off (then ``u`` is that axis's control voltage);
* a backup-bearing contact at the touchdown clearance (finite force always);
* rotation (constant speed or a ramp), rotor angle, a once-per-rev tach with seeded jitter;
  imbalance as a rotating force ``m e w^2`` at bearing 1 (X: cos, Y: sin of angle + phase).

Integration: per substep, the linear part (mechanics with the linearised actuator, PIDs,
amplifiers, and the backup-bearing springs while pressed) is advanced by its exact matrix
exponential (one per PID-switch x contact configuration, computed at construction); the
nonlinear residuals (eq. 10 minus its linearisation, the cubic term of eq. 7) are held at
their Adams-Bashforth-2 midpoint value (second order), the rotating imbalance at the
substep's midpoint angle; a substep in which a bearing strikes or leaves the backup bearing
is redone in micro-steps.  One ``@njit(cache=True, error_model="numpy")`` kernel per tick on one preallocated
buffer (docs/plant.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers import sample as S
from .model import (IN_GRAV, IN_IMB, IN_RES_F1, IN_RES_V1, IN_U1, N_IN, N_STATE, S_AMP1, S_PID1,
                    discretise, plane_matrices)
from .params import Params, load_params

IMBALANCE_PRESETS = ("paper", "natural", "none")

# --- flat parameter vector (geo) ---------------------------------------------------------------
G_RB = 0        # 0..7   bearing rows over q (2 x 4)
G_RS = 8        # 8..15  sensor rows over q (2 x 4)
G_KS = 20
G_KI = 21
G_K = 22
G_I0 = 23
G_G0 = 24
G_ILIM = 25
G_ULIM = 26
G_GFLOOR = 27
G_TD_C = 28
G_TD_K = 29
G_TD_D = 30
G_LIN = 31
G_CUB = 32
G_NOISE = 33
G_DUTY = 34
G_JIT = 35
G_GRAV = 36
G_FS = 37
G_SUB = 38
G_MICRO = 39     # micro-steps per substep while striking the backup bearing
G_LEN = 40

# --- misc state vector -------------------------------------------------------------------------
M_T = 0          # time of the last sample, s
M_SEQ = 1        # sample counter
M_OMEGA = 2      # rotor speed, rad/s
M_ALPHA = 3      # ramp, rad/s^2 (0 = constant)
M_OMEGA_END = 4  # end speed of the ramp, rad/s
M_PHI = 5        # rotor angle relative to the last nominal tach edge, rad
M_NEXT_EDGE = 6  # angle (same reference) at which the next rising edge fires, rad
M_EDGE_PHI = 7   # angle at which the last edge fired (jitter offset), rad
M_EDGE_T = 8     # time of the last rising edge, s
M_EDGES = 9      # rising edges counted
M_ME = 10        # imbalance mass x eccentricity, kg m
M_IMB_PHASE = 11  # imbalance phase, rad
M_CFG_X = 12     # PID switch configuration of the x plane (bit0 bearing 1, bit1 bearing 2)
M_CFG_Y = 13
M_NOISE_IDX = 14  # next row of the noise buffer
M_JIT_IDX = 15    # next entry of the jitter buffer
M_DISP = 16       # 16..19 true displacement at the four sensors (1x, 1y, 2x, 2y), m
M_FORCE = 20      # 20..23 actuator force at the four bearing axes, N
M_CURR = 24       # 24..27 control current i (clipped), A
M_CONTACT = 28    # 1.0 if any bearing touched down during the last tick
M_PREV_OK = 29    # 1.0 once M_PREV holds the previous substep's residuals
M_PREV = 32       # 32..39 previous substep residuals (plane, bearing, force/voltage)
M_XB = 40         # 40..43 true displacement at the four bearings, m
M_CUR = 44        # 44..51 this step's residuals (committed to M_PREV when the step is taken)
M_HPREV = 52      # 52, 53 length of the previous step per plane, s
M_SAVE = 56       # 56..87 scratch: a plane's normal-step result kept while the other micro-steps
M_CCFG = 88       # 88, 89 matrix index the constant-input contribution of each plane was made for
M_LEN = 90

# --- aux row recorded per tick by Plant.run (truth the board cannot see) ---------------------
AUX_DISP = 0      # 0..3 true displacement at the sensors 1x, 1y, 2x, 2y, m
AUX_ANGLE = 4     # rotor angle at the sample, rad in [0, 2 pi)
AUX_RPM = 5       # rotor speed, rpm
AUX_FORCE = 6     # 6..9 actuator force (eq. 10) per axis, N
AUX_CURRENT = 10  # 10..13 control current per axis (after the limit), A
AUX_CONTACT = 14  # 1.0 if a bearing touched down during the tick
AUX_XB = 16       # 16..19 true displacement at the bearings (actuators) 1x, 1y, 2x, 2y, m
AUX_LEN = 20

NOISE_BLOCK = 4096
JIT_BLOCK = 4096
JIT_MARGIN = 256

# --- the packed state (one float64 blob: three arguments per kernel call) --------------------
NP = 16                 # states padded to 16 for SIMD (14 used)
NCOL = N_STATE + N_IN   # [Phi | Gamma] stored transposed: mats[cfg, col, row]; rows 14, 15 zero
ZW = N_STATE            # per plane the state and its held inputs are one vector z = [x, w]
NVAR = N_STATE + 5      # z[:NVAR] changes every step; w's last three (u1, u2, g) are constant
                        # over a tick, their contribution is computed once per tick and matrix
# configurations: cfg = pid + 4 * (c1 + 3 * c2); pid bit0/bit1 = PID of bearing 1/2 on;
# c = 0 free, 1 pressed on the backup bearing at +clearance, 2 at -clearance
N_CFG = 36
M_SIZE = M_LEN + 2 * N_IN + 4 * NP
OFF_GEO = 0
OFF_M = OFF_GEO + G_LEN
OFF_X = OFF_M + M_SIZE
OFF_MAT = OFF_X + 2 * NCOL
OFF_NOISE = OFF_MAT + 2 * N_CFG * NCOL * NP  # substep matrices, then micro-step ones
OFF_JIT = OFF_NOISE + NOISE_BLOCK * 4
BLOB_LEN = OFF_JIT + JIT_BLOCK

@njit(cache=True, error_model="numpy", inline="always")
def _eq10(x, i, k, i0, g0, gfloor):
    """Eq. 10 along +x with the destabilising sign, gap floored (finite always)."""
    g1 = g0 - x
    g2 = g0 + x
    if g1 < gfloor:
        g1 = gfloor
    if g2 < gfloor:
        g2 = gfloor
    a = i0 + i
    b = i0 - i
    return k * a * a / (g1 * g1) - k * b * b / (g2 * g2)


# error_model="numpy": no Python zero-division checks in the kernels (every division in them is
# by a quantity kept > 0: the floored gaps, the step lengths, dphi > 0); 18 % less CPU per tick.
# fast-math without nnan/ninf: NaN inputs must stay detectable (a NaN correction reads as 0 V)
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@njit(cache=True, error_model="numpy")
def _clip_input(v, lim):
    """The correction input stage: +-lim V; a non-finite value reads as 0 V (safe)."""
    if v != v:
        return 0.0
    if v > lim:
        return lim
    if v < -lim:
        return -lim
    return v


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _advance(q0, q1, w0, w1, xn0, xn1, mats, cfg_base, geo, m, hh, pid0, pid1):
    """One step of length hh into xn0/xn1 (q0/q1 untouched): residuals, contact states,
    matrices ``mats[cfg_base + cfg]``, ``x <- Phi x + Gamma w``.  Returns 1.0 if in contact.
    The residuals are written to M_CUR (committed to M_PREV by the caller on acceptance)."""
    ilim = geo[G_ILIM]
    ks = geo[G_KS]
    ki = geo[G_KI]
    kk = geo[G_K]
    i0 = geo[G_I0]
    g0 = geo[G_G0]
    gfloor = geo[G_GFLOOR]
    tdc = geo[G_TD_C]
    tdk = geo[G_TD_K]
    tdd = geo[G_TD_D]
    cub = geo[G_CUB]
    contact = 0.0
    have_prev = m[M_PREV_OK] != 0.0
    cfg0 = pid0
    cfg1 = pid1
    for p in range(2):
        q = q0 if p == 0 else q1
        w = w0 if p == 0 else w1
        ab = 0.5 * hh / m[M_HPREV + p] if have_prev else 0.0
        cstate = 0
        for k in range(2):
            xb = 0.0
            vb = 0.0
            xsn = 0.0
            for j in range(4):
                r = geo[G_RB + 4 * k + j]
                xb += r * q[j]
                vb += r * q[4 + j]
                xsn += geo[G_RS + 4 * k + j] * q[j]
            ist = q[S_AMP1 + k]
            ic = min(max(ist, -ilim), ilim)
            # smooth residuals (eq. 10 minus its linearisation, cubic of eq. 7) extrapolated to
            # the step's midpoint from this and the previous step (Adams-Bashforth 2, variable
            # step: second order)
            rf = _eq10(xb, ic, kk, i0, g0, gfloor) - ks * xb - ki * ist
            rv = cub * xsn * xsn * xsn
            jp = M_PREV + 4 * p + 2 * k
            jc = M_CUR + 4 * p + 2 * k
            if have_prev:
                fres = rf + ab * (rf - m[jp])
                w[IN_RES_V1 + k] = rv + ab * (rv - m[jp + 1])
            else:
                fres = rf
                w[IN_RES_V1 + k] = rv
            m[jc] = rf
            m[jc + 1] = rv
            # backup bearing: a spring-damper inside the exact linear part while pressed
            # (force -tdk (x - c) - tdd v; the constant tdk c is held as an input)
            if xb > tdc and tdk * (xb - tdc) + tdd * vb > 0.0:
                cstate += (1 if k == 0 else 3)
                fres += tdk * tdc
                contact = 1.0
            elif xb < -tdc and tdk * (-xb - tdc) - tdd * vb > 0.0:
                cstate += (2 if k == 0 else 6)
                fres -= tdk * tdc
                contact = 1.0
            w[IN_RES_F1 + k] = fres
        if p == 0:
            cfg0 = pid0 + 4 * cstate
        else:
            cfg1 = pid1 + 4 * cstate
    i0m = cfg_base + cfg0
    i1m = cfg_base + cfg1
    mat0 = mats[i0m]
    mat1 = mats[i1m]
    o = M_LEN + 2 * N_IN + 2 * NP
    c0 = m[o:o + NP]
    c1 = m[o + NP:o + 2 * NP]
    if m[M_CCFG] != i0m:
        for r_ in range(NP):
            c0[r_] = (mat0[NVAR, r_] * q0[NVAR] + mat0[NVAR + 1, r_] * q0[NVAR + 1]
                      + mat0[NVAR + 2, r_] * q0[NVAR + 2])
        m[M_CCFG] = i0m
    if m[M_CCFG + 1] != i1m:
        for r_ in range(NP):
            c1[r_] = (mat1[NVAR, r_] * q1[NVAR] + mat1[NVAR + 1, r_] * q1[NVAR + 1]
                      + mat1[NVAR + 2, r_] * q1[NVAR + 2])
        m[M_CCFG + 1] = i1m
    # x_{n+1} = [Phi | Gamma] z_n, stored transposed (column-major): blocks of four rows held
    # in registers, one column at a time (SIMD over rows)
    for rb in range(0, NP, 4):
        a00 = c0[rb]
        a01 = c0[rb + 1]
        a02 = c0[rb + 2]
        a03 = c0[rb + 3]
        a10 = c1[rb]
        a11 = c1[rb + 1]
        a12 = c1[rb + 2]
        a13 = c1[rb + 3]
        for c_ in range(NVAR):
            col0 = mat0[c_]
            col1 = mat1[c_]
            z0 = q0[c_]
            z1 = q1[c_]
            a00 += col0[rb] * z0
            a01 += col0[rb + 1] * z0
            a02 += col0[rb + 2] * z0
            a03 += col0[rb + 3] * z0
            a10 += col1[rb] * z1
            a11 += col1[rb + 1] * z1
            a12 += col1[rb + 2] * z1
            a13 += col1[rb + 3] * z1
        xn0[rb] = a00
        xn0[rb + 1] = a01
        xn0[rb + 2] = a02
        xn0[rb + 3] = a03
        xn1[rb] = a10
        xn1[rb + 1] = a11
        xn1[rb + 2] = a12
        xn1[rb + 3] = a13
    return contact


@njit(cache=True, error_model="numpy", inline="always")
def _commit(q0, q1, xn0, xn1, m, hh):
    for r_ in range(N_STATE):
        q0[r_] = xn0[r_]
        q1[r_] = xn1[r_]
    for j in range(8):
        m[M_PREV + j] = m[M_CUR + j]
    m[M_PREV_OK] = 1.0
    m[M_HPREV] = hh
    m[M_HPREV + 1] = hh


@njit(cache=True, error_model="numpy", inline="always")
def _needs_micro(q0, q1, xn0, xn1, geo):
    """Bit mask of the planes (1 = x, 2 = y) in which a bearing strikes, leaves or moves on
    the backup bearing during the step just predicted: those planes redo the step in
    micro-steps, so the contact starts and ends within a micro-step of where it really does."""
    tdc = geo[G_TD_C]
    mask = 0
    for p in range(2):
        q = q0 if p == 0 else q1
        xn = xn0 if p == 0 else xn1
        for k in range(2):
            xa = 0.0
            xe = 0.0
            for j in range(4):
                r = geo[G_RB + 4 * k + j]
                xa += r * q[j]
                xe += r * xn[j]
            if abs(xe) > tdc or abs(xa) > tdc:
                if abs(xe - xa) > 1e-6:
                    mask |= 1 << p
    return mask


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _tick(xs, mats, geo, m, u, sample, noise, jit):
    """Advance one tick (1/fs) with u held; write the sample at the end. RT-safe, no allocation.

    Per substep: the residuals and contact states, the exact discretisation of that
    piecewise-linear configuration (PID switches x contact states), ``x <- Phi x + Gamma w``;
    a substep in which a bearing strikes or leaves the backup bearing is redone in micro-steps.
    """
    fs = geo[G_FS]
    nsub = int(geo[G_SUB])
    nmic = int(geo[G_MICRO])
    h = 1.0 / (fs * nsub)
    hm = h / nmic
    ulim = geo[G_ULIM]
    cub = geo[G_CUB]
    kk = geo[G_K]
    i0 = geo[G_I0]
    g0 = geo[G_G0]
    gfloor = geo[G_GFLOOR]
    ilim = geo[G_ILIM]
    me = m[M_ME]
    ph = m[M_IMB_PHASE]
    two_pi = 2.0 * math.pi
    nj = jit.shape[0]
    # scratch inside m (no allocation): w[plane, 8], xn[plane, NP]
    w0 = xs[0, ZW:]
    w1 = xs[1, ZW:]
    o = M_LEN + 2 * N_IN
    xn0 = m[o:o + NP]
    xn1 = m[o + NP:o + 2 * NP]
    contact = 0.0
    uc0 = _clip_input(u[0], ulim)
    uc1 = _clip_input(u[1], ulim)
    uc2 = _clip_input(u[2], ulim)
    uc3 = _clip_input(u[3], ulim)
    w0[IN_U1] = uc0
    w0[IN_U1 + 1] = uc2
    w0[IN_GRAV] = 0.0
    w1[IN_U1] = uc1
    w1[IN_U1 + 1] = uc3
    w1[IN_GRAV] = geo[G_GRAV]
    pid0 = int(m[M_CFG_X])
    pid1 = int(m[M_CFG_Y])
    q0 = xs[0]
    q1 = xs[1]
    m[M_CCFG] = -1.0       # u changed: the constant-input contributions are stale
    m[M_CCFG + 1] = -1.0
    t = m[M_T]
    # rotating imbalance at constant speed: the midpoint angle's cos/sin, advanced by one
    # rotation per substep.  The recurrence starts from the true angle at the first substep run
    # at constant speed: the tick's first, or the one after a ramp ended inside the tick (issue
    # 12: it used to go on from the ramp substep's midpoint value, one substep, w h = 0.52 rad
    # at 40,000 rpm, behind: a 180 N force error for the rest of the tick).
    om = m[M_OMEGA]
    om_tick = om
    # the held midpoint value of a rotating force, scaled so its impulse over the step is the
    # true one: the mean of cos over the step is sinc(w h / 2) times its midpoint value
    hw = 0.5 * om * h
    sinc_c = 1.0 if hw < 1e-8 else math.sin(hw) / hw
    hwm = hw / nmic
    sinc_m = 1.0 if hwm < 1e-8 else math.sin(hwm) / hwm
    restart = True
    cs = 0.0
    sn = 0.0
    crot = 1.0
    srot = 0.0
    for _s in range(nsub):
        om = m[M_OMEGA]
        al = m[M_ALPHA]
        phi = m[M_PHI]
        # rotor speed over the substep (ramp clamped at its end speed)
        if al != 0.0:
            om_new = om + al * h
            if (al > 0.0 and om_new >= m[M_OMEGA_END]) or (al < 0.0 and om_new <= m[M_OMEGA_END]):
                om_new = m[M_OMEGA_END]
                m[M_ALPHA] = 0.0
            al_eff = (om_new - om) / h
            # imbalance force at the substep midpoint (second order in h)
            phim = phi + 0.5 * om * h + 0.125 * al_eff * h * h + ph
            cs = math.cos(phim)
            sn = math.sin(phim)
            restart = True
        else:
            om_new = om
            al_eff = 0.0
            if restart:
                cs = math.cos(phi + 0.5 * om * h + ph)
                sn = math.sin(phi + 0.5 * om * h + ph)
                crot = math.cos(om * h)
                srot = math.sin(om * h)
                if om != om_tick:          # the ramp ended inside this tick
                    hw = 0.5 * om * h
                    sinc_c = 1.0 if hw < 1e-8 else math.sin(hw) / hw
                    hwm = hw / nmic
                    sinc_m = 1.0 if hwm < 1e-8 else math.sin(hwm) / hwm
                restart = False
        omm = om + 0.5 * al_eff * h
        w0[IN_IMB] = me * (omm * omm * cs + al_eff * sn) * sinc_c
        w1[IN_IMB] = me * (omm * omm * sn - al_eff * cs) * sinc_c
        if al == 0.0:
            cn = cs * crot - sn * srot
            sn = sn * crot + cs * srot
            cs = cn
        c = _advance(q0, q1, w0, w1, xn0, xn1, mats, 0, geo, m, h, pid0, pid1)
        mask = _needs_micro(q0, q1, xn0, xn1, geo) if nmic > 1 else 0
        if mask:
            # the planes are independent: a plane that does not need micro-steps keeps its
            # normal step exactly (saved here, restored after the micro-steps)
            for p in range(2):
                if not (mask >> p) & 1:
                    xn = xn0 if p == 0 else xn1
                    for r_ in range(N_STATE):
                        m[M_SAVE + 16 * p + r_] = xn[r_]
            c_keep = (m[M_CUR + 0], m[M_CUR + 1], m[M_CUR + 2], m[M_CUR + 3],
                      m[M_CUR + 4], m[M_CUR + 5], m[M_CUR + 6], m[M_CUR + 7])
            c = 0.0
            for jm in range(nmic):
                tm = (jm + 0.5) * hm
                pm = phi + om * tm + 0.5 * al_eff * tm * tm + ph
                omt = om + al_eff * tm
                cm = math.cos(pm)
                sm = math.sin(pm)
                w0[IN_IMB] = me * (omt * omt * cm + al_eff * sm) * sinc_m
                w1[IN_IMB] = me * (omt * omt * sm - al_eff * cm) * sinc_m
                cc = _advance(q0, q1, w0, w1, xn0, xn1, mats, N_CFG, geo, m, hm, pid0, pid1)
                _commit(q0, q1, xn0, xn1, m, hm)
                if cc > c:
                    c = cc
            for p in range(2):
                if not (mask >> p) & 1:
                    q = q0 if p == 0 else q1
                    for r_ in range(N_STATE):
                        q[r_] = m[M_SAVE + 16 * p + r_]
                    for j in range(4):
                        m[M_PREV + 4 * p + j] = c_keep[4 * p + j]
                    m[M_HPREV + p] = h
            if c > contact:
                contact = c
        else:
            _commit(q0, q1, xn0, xn1, m, h)
            if c > contact:
                contact = c
        # rotor angle and tach edges
        phi_new = phi + om * h + 0.5 * al_eff * h * h
        m[M_OMEGA] = om_new
        while phi_new >= m[M_NEXT_EDGE]:
            ne = m[M_NEXT_EDGE]
            dphi = phi_new - phi
            frac = (ne - phi) / dphi if dphi > 0.0 else 1.0
            if frac < 0.0:
                frac = 0.0
            m[M_EDGE_T] = t + frac * h
            m[M_EDGES] += 1.0
            phi_new -= two_pi
            phi -= two_pi
            m[M_EDGE_PHI] = ne - two_pi
            jj = int(m[M_JIT_IDX])
            m[M_JIT_IDX] = jj + 1
            jv = jit[jj % nj] * geo[G_JIT] * om_new
            m[M_NEXT_EDGE] = two_pi + jv
        m[M_PHI] = phi_new
        t += h
    # --- the sample at the end of the tick ---
    m[M_T] = t
    ni = int(m[M_NOISE_IDX])
    sig = geo[G_NOISE]
    lin = geo[G_LIN]
    for p in range(2):
        q = xs[p]
        pid_cfg = int(m[M_CFG_X + p])
        for k in range(2):
            ax = _AXIS_TAB[p * 2 + k]
            xsn = 0.0
            xb = 0.0
            for j in range(4):
                xsn += geo[G_RS + 4 * k + j] * q[j]
                xb += geo[G_RB + 4 * k + j] * q[j]
            m[M_DISP + ax] = xsn
            m[M_XB + ax] = xb
            sample[S.SENSOR + ax] = lin * xsn + cub * xsn * xsn * xsn + sig * noise[ni, ax]
            uc = uc0 if ax == 0 else (uc1 if ax == 1 else (uc2 if ax == 2 else uc3))
            if (pid_cfg >> k) & 1:
                sample[S.CONTROL + ax] = q[S_PID1 + 2 * k + 1] + uc
            else:
                sample[S.CONTROL + ax] = uc
            ic = min(max(q[S_AMP1 + k], -ilim), ilim)
            m[M_CURR + ax] = ic
            m[M_FORCE + ax] = _eq10(xb, ic, kk, i0, g0, gfloor)
    m[M_NOISE_IDX] = ni + 1
    sample[S.SEQ] = m[M_SEQ] % 4294967296.0
    m[M_SEQ] += 1.0
    sample[S.T] = t
    dphi = m[M_PHI] - m[M_EDGE_PHI]
    sample[S.TACH] = S.TACH_HIGH_V if (dphi >= 0.0 and dphi < two_pi * geo[G_DUTY]) else 0.0
    sample[S.TACH_EDGE_AGE] = t - m[M_EDGE_T]
    sample[S.TACH_EDGES] = m[M_EDGES] % 65536.0
    flags = 0
    for p in range(2):
        cfg = int(m[M_CFG_X + p])
        for k in range(2):
            if not (cfg >> k) & 1:
                flags |= S.FLAG_PID_OFF_1X << _AXIS_TAB[p * 2 + k]
    sample[S.FLAGS] = float(flags)
    m[M_CONTACT] = contact


_AXIS_TAB = np.array([0, 2, 1, 3], dtype=np.int64)  # (plane, bearing) -> axis


@njit(cache=True, error_model="numpy")
def _views(blob):
    xs = blob[OFF_X:OFF_X + 2 * NCOL].reshape((2, NCOL))
    mats = blob[OFF_MAT:OFF_MAT + 2 * N_CFG * NCOL * NP].reshape((2 * N_CFG, NCOL, NP))
    geo = blob[OFF_GEO:OFF_GEO + G_LEN]
    m = blob[OFF_M:OFF_M + M_SIZE]
    noise = blob[OFF_NOISE:OFF_NOISE + NOISE_BLOCK * 4].reshape((NOISE_BLOCK, 4))
    jit = blob[OFF_JIT:OFF_JIT + JIT_BLOCK]
    return xs, mats, geo, m, noise, jit


@njit(cache=True, error_model="numpy")
def _needs_refill(m):
    return int(m[M_NOISE_IDX]) >= NOISE_BLOCK or int(m[M_JIT_IDX]) > JIT_BLOCK - JIT_MARGIN


@njit(cache=True, error_model="numpy")
def _step(blob, u, sample):
    """One tick on the packed state; returns True when the random buffers need a refill."""
    xs, mats, geo, m, noise, jit = _views(blob)
    _tick(xs, mats, geo, m, u, sample, noise, jit)
    return _needs_refill(m)


@njit(cache=True, error_model="numpy")
def _run(n, blob, u_seq, samples, aux):
    """Advance up to n ticks with u_seq[k] held over tick k; record samples and aux rows.

    Stops early (returns the ticks done) when a random buffer needs a refill. RT-safe.
    """
    xs, mats, geo, m, noise, jit = _views(blob)
    done = 0
    for k in range(n):
        if _needs_refill(m):
            break
        _tick(xs, mats, geo, m, u_seq[k], samples[k], noise, jit)
        _aux_row(m, aux[k])
        done += 1
    return done


@njit(cache=True, error_model="numpy")
def _aux_row(m, row):
    for a in range(4):
        row[AUX_DISP + a] = m[M_DISP + a]
    row[AUX_ANGLE] = m[M_PHI] % (2.0 * math.pi)
    row[AUX_RPM] = m[M_OMEGA] * 60.0 / (2.0 * math.pi)
    for a in range(4):
        row[AUX_FORCE + a] = m[M_FORCE + a]
        row[AUX_CURRENT + a] = m[M_CURR + a]
    row[AUX_CONTACT] = m[M_CONTACT]
    for a in range(4):
        row[AUX_XB + a] = m[M_XB + a]


class Plant:
    """The MBC500 model behind the sampled BNC interface (see docs/architecture.md).

    ``Plant(params=None, *, fs=2000.0, rpm=12000.0, rpm_ramp=0.0, rpm_end=None,
    imbalance="paper", seed=0, noise=True, pid_enabled=(True,)*4)``.  Construction is not
    RT-safe (builds and exponentiates the matrices, compiles the kernel on first use).
    """

    def __init__(self, params: Params | None = None, *, fs: float = 2000.0, rpm: float = 12000.0,
                 rpm_ramp: float = 0.0, rpm_end: float | None = None, imbalance: str = "paper",
                 seed: int = 0, noise: bool = True, pid_enabled=(True, True, True, True),
                 substeps: int | None = None):
        self.params = params if params is not None else load_params()
        p = self.params
        fs = float(fs)
        if not (math.isfinite(fs) and fs > 0):
            raise ValueError(f"fs: got {fs!r}; expected a sampling rate > 0 Hz")
        if imbalance not in IMBALANCE_PRESETS:
            raise ValueError(f"imbalance: got {imbalance!r}; expected one of {IMBALANCE_PRESETS}")
        pid_enabled = tuple(bool(x) for x in pid_enabled)
        if len(pid_enabled) != 4:
            raise ValueError(f"pid_enabled: got {pid_enabled!r}; expected four booleans (1x, 1y, 2x, 2y)")
        nsub = int(substeps if substeps is not None else p.integration.substeps)
        if nsub < 1:
            raise ValueError(f"substeps: got {nsub!r}; expected >= 1")
        self.fs = fs
        self.substeps = nsub
        self.noise = bool(noise)
        self.seed = seed
        h = 1.0 / (fs * nsub)

        self._blob = np.zeros(BLOB_LEN)
        b = self._blob
        mats = b[OFF_MAT:OFF_MAT + 2 * N_CFG * NCOL * NP].reshape((2 * N_CFG, NCOL, NP))
        nmic = p.integration.contact_microsteps
        rows = None
        for cfg in range(N_CFG):
            pid, cst = cfg % 4, cfg // 4
            A, B, rows_c = plane_matrices(p, (bool(pid & 1), bool(pid & 2)),
                                          contact=(cst % 3 != 0, cst // 3 != 0))
            for level, hh in ((0, h), (1, h / nmic)):
                Phi, Gam = discretise(A, B, hh)
                mats[level * N_CFG + cfg, :N_STATE, :N_STATE] = Phi.T
                mats[level * N_CFG + cfg, ZW:, :N_STATE] = Gam.T
            rows = rows_c
        self._mats = mats
        self._rows = rows
        geo = b[OFF_GEO:OFF_GEO + G_LEN]
        geo[G_RB:G_RB + 8] = rows["xb"][:, :4].ravel()
        geo[G_RS:G_RS + 8] = rows["xs"][:, :4].ravel()
        a = p.actuator
        geo[G_KS] = a.neg_stiffness_n_per_m
        geo[G_KI] = a.current_gain_n_per_a
        geo[G_K] = a.k_n_m2_a2
        geo[G_I0] = a.bias_a
        geo[G_G0] = a.gap_m
        geo[G_ILIM] = a.current_limit_a
        geo[G_ULIM] = a.input_limit_v
        geo[G_GFLOOR] = a.gap_floor_m
        geo[G_TD_C] = p.touchdown.clearance_m
        geo[G_TD_K] = p.touchdown.stiffness_n_per_m
        geo[G_TD_D] = p.touchdown.damping_n_s_per_m
        geo[G_LIN] = p.sensor.lin_v_per_m
        geo[G_CUB] = p.sensor.cubic_v_per_m3
        geo[G_NOISE] = p.sensor.noise_v_rms if self.noise else 0.0
        geo[G_DUTY] = p.tach.duty
        geo[G_JIT] = p.tach.jitter_s_rms if self.noise else 0.0
        geo[G_GRAV] = p.rotor.gravity_m_s2
        geo[G_FS] = fs
        geo[G_SUB] = nsub
        geo[G_MICRO] = nmic
        self._geo = geo

        self._x = b[OFF_X:OFF_X + 2 * NCOL].reshape((2, NCOL))
        self._m = b[OFF_M:OFF_M + M_SIZE]
        m = self._m
        m[M_NEXT_EDGE] = 2 * math.pi
        for ax, on in enumerate(pid_enabled):
            self._set_cfg_bit(ax, on)
        ss = np.random.SeedSequence(seed)
        s_noise, s_jit = ss.spawn(2)
        self._rng_noise = np.random.Generator(np.random.PCG64(s_noise))
        self._rng_jit = np.random.Generator(np.random.PCG64(s_jit))
        self._noise = b[OFF_NOISE:OFF_NOISE + NOISE_BLOCK * 4].reshape((NOISE_BLOCK, 4))
        self._jit = b[OFF_JIT:OFF_JIT + JIT_BLOCK]
        self._rng_noise.standard_normal(out=self._noise)
        self._rng_jit.standard_normal(out=self._jit)
        m[M_JIT_IDX] = 0.0
        self.set_speed(rpm, rpm_ramp, rpm_end)
        if imbalance == "paper":
            me = p.imbalance.paper_mass_ecc_kg_m
        elif imbalance == "natural":
            me = p.imbalance.natural_mass_ecc_kg_m
        else:
            me = 0.0
        self.imbalance = imbalance
        self.set_imbalance(me, p.imbalance.phase_rad)
        self._settle()
        self._sample_scratch = S.new_sample()
        self._u_scratch = S.new_command()

    # --- set-up helpers --------------------------------------------------------------------------
    def _settle(self) -> None:
        """Start on the linear part's steady state: static equilibrium under gravity plus the
        synchronous orbit of the imbalance at the initial speed (planes with both PIDs on; a
        plane with a PID off has no equilibrium and starts centred at rest)."""
        A, B, _ = plane_matrices(self.params, (True, True))
        om = float(self._m[M_OMEGA])
        me = float(self._m[M_ME])
        ph = float(self._m[M_IMB_PHASE])
        orbit = np.zeros(N_STATE, dtype=np.complex128)
        if om > 0 and me > 0:
            orbit = np.linalg.solve(1j * om * np.eye(N_STATE) - A, B[:, IN_IMB] * me * om * om * np.exp(1j * ph))
        for p in range(2):
            if int(self._m[M_CFG_X + p]) != 3:
                continue
            g = self.params.rotor.gravity_m_s2 if p == 1 else 0.0
            x_eq = np.linalg.solve(A, -B[:, IN_GRAV] * g)
            # x plane: force ~ cos(angle + phase) = Re(e^{j..}); y plane: sin = Re(-j e^{j..})
            self._x[p, :N_STATE] = x_eq + (orbit.real if p == 0 else (-1j * orbit).real)

    def _set_cfg_bit(self, axis: int, on: bool) -> None:
        plane = axis % 2
        bearing = axis // 2
        cfg = int(self._m[M_CFG_X + plane])
        cfg = (cfg | (1 << bearing)) if on else (cfg & ~(1 << bearing))
        self._m[M_CFG_X + plane] = cfg

    def _refill(self) -> None:
        m = self._m
        if int(m[M_NOISE_IDX]) >= NOISE_BLOCK:
            self._rng_noise.standard_normal(out=self._noise)
            m[M_NOISE_IDX] = 0.0
        j = int(m[M_JIT_IDX])
        if j > JIT_BLOCK - JIT_MARGIN:
            self._rng_jit.standard_normal(out=self._jit)
            m[M_JIT_IDX] = 0.0

    # --- the real-time interface ----------------------------------------------------------------
    def step(self, u: np.ndarray, sample: np.ndarray) -> None:
        """Advance one period 1/fs with ``u`` (float64[4], V) held; fill ``sample`` at t_{n+1}.

        RT-safe: one jitted call on preallocated arrays (a block refill of the seeded random
        buffers every 4096 ticks fills them in place).
        """
        if _step(self._blob, u, sample):
            self._refill()

    def run(self, u_seq: np.ndarray, samples: np.ndarray, aux: np.ndarray | None = None) -> None:
        """Advance ``len(u_seq)`` ticks in one call (``u_seq[k]`` held over tick k), writing
        every sample into ``samples[k]`` and, if given, the truth row ``aux[k]`` (float64
        [n, AUX_LEN]: see ``AUX_*``: displacement, angle, rpm, force, current, contact).

        Same results as :meth:`step` in a loop (same random streams); no allocation except a
        scratch aux block when ``aux`` is None.  For offline simulation (the open-loop part of
        ``simulate.run`` and the FRF), not for the hard loop.
        """
        n = u_seq.shape[0]
        if samples.shape[0] < n or samples.shape[1] != S.SAMPLE_LEN:
            raise ValueError(f"samples: got shape {samples.shape}; expected ({n}, {S.SAMPLE_LEN})")
        if aux is None:
            aux = np.empty((n, AUX_LEN))
        elif aux.shape[0] < n or aux.shape[1] != AUX_LEN:
            raise ValueError(f"aux: got shape {aux.shape}; expected ({n}, {AUX_LEN})")
        k = 0
        while k < n:
            self._refill()
            k += _run(n - k, self._blob, u_seq[k:], samples[k:], aux[k:])

    def aux_row(self, row: np.ndarray) -> None:
        """Write the truth row of the last sample (see ``AUX_*``) into ``row``. RT-safe."""
        _aux_row(self._m, row)

    def warmup(self) -> None:
        """Compile the kernels (first call of each) without changing this plant's state.

        Not RT-safe (compiles or loads the numba cache, copies the state): call before ready."""
        saved = self.snapshot()
        self.step(self._u_scratch, self._sample_scratch)
        u = np.zeros((1, 4))
        self.run(u, np.zeros((1, S.SAMPLE_LEN)), np.zeros((1, AUX_LEN)))
        self.aux_row(np.zeros(AUX_LEN))
        self.restore(saved)

    def snapshot(self) -> tuple:
        """The plant's whole mutable state: a copy of its one state block (integrator state,
        speed, imbalance, noise buffers ...) and both random generators' states.  Not RT-safe
        (allocates).  ``restore(snapshot())`` later puts the plant back exactly: a run from
        there gives the same samples, bit for bit, as one from a plant built anew with the same
        arguments (``amb-hil sweep`` reuses one plant per operating point that way instead of
        rebuilding its matrices, ~0.17 s, for every case)."""
        return (self._blob.copy(), self._rng_noise.bit_generator.state, self._rng_jit.bit_generator.state)

    def restore(self, snap: tuple) -> None:
        """Put back a state taken by :meth:`snapshot` of this plant.  Not RT-safe."""
        blob, rng_noise, rng_jit = snap
        if blob.shape != self._blob.shape:
            raise ValueError(f"Plant.restore: a snapshot of {blob.shape[0]} values, expected {self._blob.shape[0]}")
        self._blob[:] = blob
        self._rng_noise.bit_generator.state = rng_noise
        self._rng_jit.bit_generator.state = rng_jit

    # --- state ----------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Time of the last sample, s. RT-safe."""
        return float(self._m[M_T])

    @property
    def rpm(self) -> float:
        """Rotor speed, rpm. RT-safe."""
        return float(self._m[M_OMEGA] * 60.0 / (2 * math.pi))

    @property
    def angle(self) -> float:
        """Rotor angle in [0, 2 pi), rad; 0 at the (jitter-free) tach edge. RT-safe."""
        return float(self._m[M_PHI] % (2 * math.pi))

    def displacement_m(self) -> np.ndarray:
        """True displacement at the four sensors (1x, 1y, 2x, 2y), m. Allocates (a copy)."""
        return self._m[M_DISP:M_DISP + 4].copy()

    def bearing_force_n(self) -> np.ndarray:
        """Actuator force (eq. 10) at the four bearing axes at the last sample, N. Allocates."""
        return self._m[M_FORCE:M_FORCE + 4].copy()

    def coil_current_a(self) -> np.ndarray:
        """Control current i (after the limit) per axis at the last sample, A. Allocates."""
        return self._m[M_CURR:M_CURR + 4].copy()

    @property
    def touched_down(self) -> bool:
        """True if a bearing was in backup-bearing contact during the last tick. RT-safe."""
        return bool(self._m[M_CONTACT])

    def state_vector(self) -> np.ndarray:
        """A copy of the 2 x 14 continuous state (see hil_sim.model). Allocates."""
        return self._x[:, :N_STATE].copy()

    @property
    def pid_enabled(self) -> tuple[bool, bool, bool, bool]:
        """The four front-panel PID switches (1x, 1y, 2x, 2y). Allocates a tuple."""
        out = []
        for ax in range(4):
            cfg = int(self._m[M_CFG_X + ax % 2])
            out.append(bool(cfg & (1 << (ax // 2))))
        return tuple(out)

    # --- set-points (RT-safe, take effect at the next tick) -----------------------------------
    def set_pid_enabled(self, axis: int | str, on: bool) -> None:
        """Switch one axis's analog PID on or off (front-panel switch). RT-safe."""
        if isinstance(axis, str):
            if axis not in S.AXES:
                raise ValueError(f"axis: got {axis!r}; expected one of {S.AXES}")
            axis = S.AXES.index(axis)
        if not (0 <= int(axis) < 4):
            raise ValueError(f"axis: got {axis!r}; expected 0..3 or one of {S.AXES}")
        self._set_cfg_bit(int(axis), bool(on))

    def set_speed(self, rpm: float | None = None, ramp: float = 0.0, end: float | None = None) -> None:
        """Set the speed (rpm; None keeps it) and an optional ramp (rpm/s) toward ``end`` rpm.

        ``ramp`` 0 holds the speed constant.  A ramp without ``end`` runs toward 0 rpm (down) or
        without limit (up).  RT-safe.
        """
        m = self._m
        if rpm is not None:
            rpm = float(rpm)
            if not (math.isfinite(rpm) and rpm >= 0):
                raise ValueError(f"rpm: got {rpm!r}; expected a speed >= 0")
            m[M_OMEGA] = rpm * 2 * math.pi / 60.0
        ramp = float(ramp)
        if not math.isfinite(ramp):
            raise ValueError(f"ramp: got {ramp!r}; expected a finite rpm/s")
        if end is None:
            end = 0.0 if ramp < 0 else 1e12
        end = float(end)
        if not (math.isfinite(end) and end >= 0):
            raise ValueError(f"end: got {end!r}; expected a speed >= 0 rpm")
        om_end = end * 2 * math.pi / 60.0
        if ramp != 0.0 and (om_end - m[M_OMEGA]) * ramp < 0:
            raise ValueError(f"end: got {end!r} rpm; a ramp of {ramp!r} rpm/s from {self.rpm:.1f} rpm never reaches it")
        m[M_ALPHA] = ramp * 2 * math.pi / 60.0 if m[M_OMEGA] != om_end else 0.0
        m[M_OMEGA_END] = om_end

    def set_imbalance(self, mass_ecc_kg_m: float, phase_rad: float = 0.0) -> None:
        """Set the imbalance (mass x eccentricity, kg m, at its axial position) and phase. RT-safe."""
        me = float(mass_ecc_kg_m)
        if not (math.isfinite(me) and me >= 0):
            raise ValueError(f"mass_ecc_kg_m: got {mass_ecc_kg_m!r}; expected a finite value >= 0")
        ph = float(phase_rad)
        if not math.isfinite(ph):
            raise ValueError(f"phase_rad: got {phase_rad!r}; expected a finite angle")
        self._m[M_ME] = me
        self._m[M_IMB_PHASE] = ph

    @property
    def mass_ecc_kg_m(self) -> float:
        """The imbalance, mass x eccentricity, kg m. RT-safe."""
        return float(self._m[M_ME])

    @property
    def imbalance_phase_rad(self) -> float:
        """The imbalance phase, rad. RT-safe."""
        return float(self._m[M_IMB_PHASE])
