"""The plant's numerical core: the packed state layout and the jitted kernels that step it.

Owns everything that runs per tick (docs/plant.md, "Integration"): the flat parameter vector
(``G_*``), the misc state (``M_*``), the truth row (``AUX_*``), the one float64 blob holding
them with the state, the exact-discretisation matrices and the seeded random buffers
(``OFF_*``, :data:`BLOB_LEN`), and the ``@njit(cache=True, error_model="numpy")`` kernels on it:
:func:`step_kernel` (one tick), :func:`run_kernel` (many, with truth rows) and
:func:`aux_row_kernel`.  The kernels check nothing: :class:`hil_sim.plant.Plant` builds the
blob, validates every argument and is their only caller.  The layout lives here, beside the
kernels that compile it in, because numba's ``cache=True`` watches only the defining file.
Imports ``numpy``, ``numba``, ``drivers.sample``, ``lms_core.kernels`` (the clamp of the input
stage), ``lms_core.numba_cache`` (the cache guard of the kernels) and ``hil_sim.model``.

The physics per substep (exact linear part, Adams-Bashforth-2 residuals, micro-steps at the
backup bearing) is described once, in :mod:`hil_sim.plant`'s docstring and docs/plant.md.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers import sample as S
from lms_core.kernels import _clamp
from lms_core.numba_cache import guard_frozen

from .model import IN_GRAV, IN_IMB, IN_RES_F1, IN_RES_V1, IN_U1, N_IN, N_STATE, S_AMP1, S_PID1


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


@njit(cache=True, error_model="numpy", inline="always")
def _bearing_force(geo, xb, ist):
    """``(eq. 10 force, N; current after the limit, A)`` at bearing displacement ``xb``, amplifier
    current ``ist`` (written out in :func:`_advance`: there a helper rounds differently)."""
    ilim = geo[G_ILIM]
    ic = min(max(ist, -ilim), ilim)
    return _eq10(xb, ic, geo[G_K], geo[G_I0], geo[G_G0], geo[G_GFLOOR]), ic


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _sincs(om, h, nmic):
    """The held midpoint value of a rotating force, scaled so its impulse over the step is the
    true one (the mean of cos over it is sinc(w h / 2) times its midpoint value): substep, micro."""
    hw = 0.5 * om * h
    sinc_c = 1.0 if hw < 1e-8 else math.sin(hw) / hw
    hwm = hw / nmic
    sinc_m = 1.0 if hwm < 1e-8 else math.sin(hwm) / hwm
    return sinc_c, sinc_m


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _constant_part(c, mat, q, m, key, cfg):
    """One plane's part of the inputs constant over the tick (u1, u2, g: ``q[NVAR:]``) through
    ``mat`` into ``c``; recomputed only when ``m[key]`` says it was made for another ``cfg``."""
    if m[key] != cfg:
        for r_ in range(NP):
            c[r_] = (mat[NVAR, r_] * q[NVAR] + mat[NVAR + 1, r_] * q[NVAR + 1]
                     + mat[NVAR + 2, r_] * q[NVAR + 2])
        m[key] = cfg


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
    _constant_part(c0, mat0, q0, m, M_CCFG, i0m)
    _constant_part(c1, mat1, q1, m, M_CCFG + 1, i1m)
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


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _hold_inputs(w0, w1, geo, u):
    """The inputs held over the tick: the corrections through the input stage (per plane:
    bearing 1, bearing 2: the bank's clamp, NaN reads as 0 V) and gravity (y plane only).
    Returns the four clipped corrections."""
    ulim = geo[G_ULIM]
    uc0 = _clamp(u[0], ulim)
    uc1 = _clamp(u[1], ulim)
    uc2 = _clamp(u[2], ulim)
    uc3 = _clamp(u[3], ulim)
    w0[IN_U1] = uc0
    w0[IN_U1 + 1] = uc2
    w0[IN_GRAV] = 0.0
    w1[IN_U1] = uc1
    w1[IN_U1 + 1] = uc3
    w1[IN_GRAV] = geo[G_GRAV]
    return uc0, uc1, uc2, uc3


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _micro_steps(q0, q1, w0, w1, xn0, xn1, mats, geo, m, h, mask, phi, om, al_eff, me, ph,
                 sinc_m, pid0, pid1):
    """Redo the substep of length h just predicted in ``nmic`` micro-steps, for the planes in
    ``mask`` (a bearing strikes or leaves the backup bearing there); the planes are independent:
    a plane that does not need micro-steps keeps its normal step exactly (saved here, restored
    after the micro-steps).  Returns 1.0 if in contact during any micro-step."""
    nmic = int(geo[G_MICRO])
    hm = h / nmic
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
    return c


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _write_sample(xs, geo, m, sample, noise, t, uc0, uc1, uc2, uc3):
    """The sample at the end of the tick (time t, inputs uc* as clipped): sensors with their
    cubic term and noise, control voltages, tach, flags; the truth (displacements, currents,
    forces) into m for the aux row."""
    cub = geo[G_CUB]
    two_pi = 2.0 * math.pi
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
            f, ic = _bearing_force(geo, xb, q[S_AMP1 + k])
            m[M_CURR + ax] = ic
            m[M_FORCE + ax] = f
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


@njit(cache=True, error_model="numpy", fastmath=_FASTMATH)
def _tick(xs, mats, geo, m, u, sample, noise, jit):
    """Advance one tick (1/fs) with u held; write the sample at the end. RT-safe, no allocation.

    Per substep: the residuals and contact states, the exact discretisation of that
    piecewise-linear configuration (PID switches x contact states), ``x <- Phi x + Gamma w``;
    a substep in which a bearing strikes or leaves the backup bearing is redone in micro-steps
    (:func:`_micro_steps`); the inputs (:func:`_hold_inputs`) and the sample
    (:func:`_write_sample`) are helpers too, inlined into this kernel at numba IR level.  The
    rotor angle and tach edges stay written out here: as a helper their rounding under the
    fast-math flags differs (a speed ramp's samples were no longer bit-identical).
    """
    fs = geo[G_FS]
    nsub = int(geo[G_SUB])
    nmic = int(geo[G_MICRO])
    h = 1.0 / (fs * nsub)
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
    uc0, uc1, uc2, uc3 = _hold_inputs(w0, w1, geo, u)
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
    sinc_c, sinc_m = _sincs(om, h, nmic)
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
                    sinc_c, sinc_m = _sincs(om, h, nmic)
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
            c = _micro_steps(q0, q1, w0, w1, xn0, xn1, mats, geo, m, h, mask, phi, om, al_eff,
                             me, ph, sinc_m, pid0, pid1)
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
    m[M_T] = t
    _write_sample(xs, geo, m, sample, noise, t, uc0, uc1, uc2, uc3)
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
def step_kernel(blob, u, sample):
    """One tick on the packed state; returns True when the random buffers need a refill."""
    xs, mats, geo, m, noise, jit = _views(blob)
    _tick(xs, mats, geo, m, u, sample, noise, jit)
    return _needs_refill(m)


@njit(cache=True, error_model="numpy")
def run_kernel(n, blob, u_seq, samples, aux):
    """Advance up to n ticks with u_seq[k] held over tick k; record samples and aux rows.

    Stops early (returns the ticks done) when a random buffer needs a refill. RT-safe.
    """
    xs, mats, geo, m, noise, jit = _views(blob)
    done = 0
    for k in range(n):
        if _needs_refill(m):
            break
        _tick(xs, mats, geo, m, u_seq[k], samples[k], noise, jit)
        aux_row_kernel(m, aux[k])
        done += 1
    return done


@njit(cache=True, error_model="numpy")
def aux_row_kernel(m, row):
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



# the entries freeze lms_core.kernels._clamp, drivers.sample, hil_sim.model: recompile on a change
guard_frozen(_tick)
guard_frozen(step_kernel)
guard_frozen(run_kernel)
