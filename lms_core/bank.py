"""The four-axis balancing bank: tach processing, reference, LMS per axis, guard, output stage.

One object per daemon; one jitted call per tick::

    from lms_core.bank import Bank, SET_ENABLE, SET_MU, ALGO_SYNC
    bank = Bank(fs=2000.0, taps=20)           # allocates every state array once (not RT)
    s = bank.settings.copy(); s[0, SET_ENABLE] = 1; s[0, SET_MU] = 0.01
    bank.apply(s)                             # RT-safe: copies the block in place
    bank.tick(sample, out)                    # RT-safe: reads drivers.sample layout, writes out[4] V
    bank.status[0, ST_STATE]                  # STATE_* code; bank.tach_status[TS_RPM]

Axis order ``("1x", "1y", "2x", "2y")`` (``drivers.sample.AXES``).  Every code and column is a
module constant documented below (and in ``docs/lms.md``).

Settings (``bank.settings``, float64[4, N_SETTINGS], one row per axis)
---------------------------------------------------------------------
=====================  =====================================================================
column                 meaning (default)
=====================  =====================================================================
SET_ENABLE             0/1; a 0→1 transition clears latched faults and takes the baseline (0)
SET_ALGORITHM          ALGO_PAPER (eq. 11–12), ALGO_FXLMS, ALGO_SYNC (ALGO_SYNC)
SET_MU                 step size μ (0.01); must be finite and >= 0
SET_LEAK               leakage per sample, w ← (1−leak)·w − …, in [0, 1) (0)
SET_NORMALISE          0/1: NLMS μ/(eps+‖x‖²) for FIR modes; 1/Ĝ instead of conj(Ĝ) for sync (1)
SET_CLAMP_V            output clamp, V > 0 (always on) (1.5)
SET_SLEW_V_PER_S       output slew limit, V/s > 0 (always on) (50000)
SET_REFERENCE          REF_PULSE, REF_PULSE_ZERO_MEAN, REF_SINE, REF_SYNC (REF_SINE); FIR modes
SET_HARMONICS          bit mask of harmonics, bit k-1 = k× (1 = 1× only); 1..255
SET_ERROR              ERR_DISPLACEMENT (sensor V), ERR_FORCE (sync part of control V) or
                       ERR_AUTO (sync only: per bearing, displacement while the 1× correction
                       fits the clamp, force above; see _auto_modes) (0)
SET_FADE_S             bumpless fade time on enable/disable/fault, s >= 0 (0.05)
SET_GROWTH_LIMIT       guard: fault when the error rms exceeds this × its value at enable (3)
SET_WEIGHT_LIMIT       guard: fault when the weight norm exceeds this (1e4)
SET_SAT_FAULT_S        fault after this long saturated; 0 = never (stay SATURATED) (0)
SET_NLMS_EPS           NLMS regulariser (1e-6)
SET_PATH_MODEL         PATH_GAIN (complex gain table at the running speed) or PATH_FIR (0)
SET_ERROR_SCALE        error scaling factor applied before the update (1)
SET_MIMO               0/1: sync only; use the bearing-to-bearing cross gains of the same
                       plane (1x↔2x, 1y↔2y) when both axes run sync (0)
SET_MU_PER_REV         fxlms/sync: μ is capped at this × f_rot/fs, i.e. at most this step per
                       revolution (time constant ≥ 1/this revolutions); 0 = no cap (0)
SET_DISP_LIMIT_V       guard: fault when the sensor leaves its value at enable by more than this
                       for 3 ticks, V (0.8 V ≈ 145 µm by eq. 7; touchdown at 200 µm) (0.8)
SET_CONVERGE_S         sync: the time to 20 dB the operator asks for, s; μ and the plane form
                       (per-axis or mimo) are then scheduled over speed from the path table and
                       SET_MU / SET_MIMO are ignored (docs/lms.md, "Convergence schedule");
                       0 = raw μ as set (0)
SET_ORBIT_LIMIT_V      error = auto: the 1× sensor runout force mode may reach, V (0.4123 V =
                       80 µm by eq. 7, 0.4 of the 200 µm touchdown clearance); past it the
                       bearing goes to MODE_LIMIT, state STATE_ORBIT_LIMIT
=====================  =====================================================================

Status (``bank.status``, float64[4, N_STATUS])
----------------------------------------------
ST_STATE (STATE_*), ST_FAULT (FAULT_*), ST_WEIGHT_NORM, ST_RUNOUT_V (synchronous 1× amplitude of
the error signal in use, V zero-to-peak, running demodulator τ = 0.1 s), ST_CORRECTION_V (output
this tick), ST_DISP_RUNOUT_V, ST_FORCE_RUNOUT_V (1× amplitude of sensor and of control voltage),
ST_BASELINE_RUNOUT_V (ST_RUNOUT_V when the axis was enabled), ST_ERROR_RMS_V (fast, DC removed),
ST_FADE (fade gain 0..1), ST_SAT_S (time continuously saturated), ST_ON_S (time since enable),
ST_PATH_RE / ST_PATH_IM (model gain in use at 1×), ST_ADAPTING (1 while weights are updated),
ST_MU (the step size in use: SET_MU, or the schedule's when SET_CONVERGE_S > 0), ST_MODE (the
error in use, MODE_*), ST_HEADROOM (sync: 1 − the 1× correction displacement mode needs over
the clamp), ST_ORBIT_MARGIN (1 − the 1× sensor runout over SET_ORBIT_LIMIT_V).

State codes: STATE_IDLE (disabled), STATE_CONVERGING, STATE_LOCKED (runout steady), STATE_SATURATED
(output held at the clamp), STATE_FAULTED (see ST_FAULT), STATE_RECONVERGING (5: for SHED_EVENT_S
after a sudden imbalance change, _shed_tick), STATE_ORBIT_LIMIT (6, error = auto: the orbit
reached SET_ORBIT_LIMIT_V with the actuator at its limit; RECONVERGING shows over it while an
event lasts).  ``STATE_NAMES`` gives the strings.

Fault codes (ST_FAULT): FAULT_NONE; latched until ``reset`` or a re-enable —
FAULT_NONFINITE_INPUT (NaN/inf error signal), FAULT_NONFINITE_STATE (weights or output),
FAULT_ERROR_GROWTH, FAULT_WEIGHT_LIMIT, FAULT_SATURATION_TIMEOUT, FAULT_DISPLACEMENT_LIMIT,
FAULT_SENSOR_STUCK (the same sensor reading, bit for bit, for STUCK_S = 50 ms while the tach
runs); cleared by themselves when the
cause goes — FAULT_TACH_LOST, FAULT_TACH_IMPLAUSIBLE, FAULT_BAD_SETTINGS.  On any fault the
weights freeze and the output fades to zero over SET_FADE_S; nothing non-finite reaches ``out``.

Tach: ``bank.tach_status`` (float64[N_TACH_STATUS], columns TS_* from :mod:`lms_core.tach`).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from drivers.sample import CONTROL, N_AXES, SAMPLE_LEN, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES, new_sample
from lms_core import kernels as K
from lms_core.path import MAX_FIR, SecondaryPath, fir_tap, flat_len, gain_at
from lms_core.tach import _ACCEL as _TACH_ACCEL
from lms_core.tach import (C_DT, N_TACH_STATUS, TACH_ACQUIRING, TACH_IMPLAUSIBLE, TACH_LEN, TACH_LOCKED,
                           TACH_STATE_NAMES, TS_ANGLE, TS_OMEGA, TS_PULSE, TS_STATE, new_tach_state,
                           tach_reset, tach_tick)


# --- settings columns ---------------------------------------------------------------------------
SET_ENABLE = 0
SET_ALGORITHM = 1
SET_MU = 2
SET_LEAK = 3
SET_NORMALISE = 4
SET_CLAMP_V = 5
SET_SLEW_V_PER_S = 6
SET_REFERENCE = 7
SET_HARMONICS = 8
SET_ERROR = 9
SET_FADE_S = 10
SET_GROWTH_LIMIT = 11
SET_WEIGHT_LIMIT = 12
SET_SAT_FAULT_S = 13
SET_NLMS_EPS = 14
SET_PATH_MODEL = 15
SET_ERROR_SCALE = 16
SET_MIMO = 17
SET_MU_PER_REV = 18
SET_DISP_LIMIT_V = 19
SET_CONVERGE_S = 20
SET_ORBIT_LIMIT_V = 21
N_SETTINGS = 22
SETTING_NAMES = ("enable", "algorithm", "mu", "leak", "normalise", "clamp_v", "slew_v_per_s",
                 "reference", "harmonics", "error", "fade_s", "growth_limit", "weight_limit",
                 "sat_fault_s", "nlms_eps", "path_model", "error_scale", "mimo", "mu_per_rev", "disp_limit_v",
                 "converge_s", "orbit_limit_v")

ALGO_PAPER = 0
ALGO_FXLMS = 1
ALGO_SYNC = 2
ALGORITHM_NAMES = ("paper", "fxlms", "sync")

REF_PULSE = 0
REF_PULSE_ZERO_MEAN = 1
REF_SINE = 2
REF_SYNC = 3
REFERENCE_NAMES = ("pulse", "pulse-zero-mean", "sine", "sync")

ERR_DISPLACEMENT = 0
ERR_FORCE = 1
ERR_AUTO = 2          # sync only: displacement while the correction fits the clamp, else force
ERROR_NAMES = ("displacement", "force", "auto")

PATH_GAIN = 0
PATH_FIR = 1

MAX_HARMONICS = 8
#: sync: a harmonic above this fraction of fs is not adapted (its weight decays at the rate μ):
#: sampled, k·f and fs − k·f are the same sequence (two harmonics can alias onto one frequency
#: and fight), and the identified table ends at 0.49·fs (docs/lms.md, "Harmonics")
HARMONIC_MAX_FRAC = 0.49

#: look-ahead depth: each tick the bank predicts its output for the next AHEAD periods
#: (``Bank.ahead``); the daemon sends them with the command so that the board has the right
#: correction for a period whose command is late (docs/protocol.md, "Look-ahead")
AHEAD = 4                 # the prediction code (_ahead) is unrolled for exactly four rows
#: the horizon (``Bank.set_horizon``): periods after this tick's that the rows of two
#: consecutive ticks cover.  AHEAD (the default): every tick's rows are for n+1 .. n+4 (lead 1).
#: Above AHEAD the lead alternates by tick parity: lead 1 on even ticks, lead H − 3 on odd ticks
#: (rows for n+H−3 .. n+H), so that a board keeping the newest prediction per sample index has
#: one for each of about the next H periods (docs/lms.md, "Horizon").  MAX_HORIZON: the wire's
#: lead is 1..252 (protocol v3)
MAX_HORIZON = 255
MAX_LEAD = MAX_HORIZON - AHEAD + 1

DEFAULT_SETTINGS = np.array([
    0.0,        # enable
    ALGO_SYNC,  # algorithm
    0.01,       # mu
    0.0,        # leak
    1.0,        # normalise
    1.5,        # clamp_v: MBC500 amplifier saturates at 0.5 A / 0.2036 A/V = 2.46 V of control
                #   voltage (hil_sim/params.yaml); 1.5 V leaves the PID about 1 V of headroom
    50000.0,    # slew_v_per_s
    REF_SINE,   # reference
    1.0,        # harmonics
    ERR_DISPLACEMENT,
    0.05,       # fade_s
    3.0,        # growth_limit
    1e4,        # weight_limit
    0.0,        # sat_fault_s
    1e-6,       # nlms_eps
    PATH_GAIN,  # path_model
    1.0,        # error_scale
    0.0,        # mimo
    0.0,        # mu_per_rev: off (a cap did not help at 1,000 rpm and slowed 2,700-6,000 rpm)
    0.8,        # disp_limit_v: sensor excursion from its value at enable that faults (0.8 V = 145 um
                #   by eq. 7; the backup bearing is at 200 um, hil_sim/params.yaml touchdown)
    0.0,        # converge_s: 0 = raw mu (the paper mode and experts); > 0 = the schedule
    0.4123,     # orbit_limit_v: error = auto bounds force mode's orbit at 80 um = 0.4 of the 200 um
                #   touchdown clearance (eq. 7: 5000*80e-6 + 24e9*(80e-6)**3 V; daemon
                #   safety.orbit_limit_m, systemd/ambd-sim.yaml gives the provenance)
])

_DEF_CLAMP = float(DEFAULT_SETTINGS[SET_CLAMP_V])
_DEF_SLEW = float(DEFAULT_SETTINGS[SET_SLEW_V_PER_S])
_DEF_FADE = float(DEFAULT_SETTINGS[SET_FADE_S])

# --- status columns ----------------------------------------------------------------------------
ST_STATE = 0
ST_FAULT = 1
ST_WEIGHT_NORM = 2
ST_RUNOUT_V = 3
ST_CORRECTION_V = 4
ST_DISP_RUNOUT_V = 5
ST_FORCE_RUNOUT_V = 6
ST_BASELINE_RUNOUT_V = 7
ST_ERROR_RMS_V = 8
ST_FADE = 9
ST_SAT_S = 10
ST_ON_S = 11
ST_PATH_RE = 12
ST_PATH_IM = 13
ST_ADAPTING = 14
ST_MU = 15            # the step size in use (the schedule's when converge_s > 0; 0 while the settings are bad)
ST_MODE = 16          # the error in use: MODE_DISPLACEMENT, MODE_FORCE, MODE_LIMIT (error = auto)
ST_HEADROOM = 17      # sync: 1 − (the 1× correction displacement mode needs)/clamp_v; < 0: it would saturate
ST_ORBIT_MARGIN = 18  # 1 − (1× sensor runout)/orbit_limit_v; < 0: the orbit is past the limit
N_STATUS = 19

MODE_DISPLACEMENT = 0
MODE_FORCE = 1
MODE_LIMIT = 2        # auto: force mode would pass the orbit limit; displacement error at the clamp
MODE_NAMES = ("displacement", "force", "limit")

STATE_IDLE = 0
STATE_CONVERGING = 1
STATE_LOCKED = 2
STATE_SATURATED = 3
STATE_FAULTED = 4
STATE_RECONVERGING = 5  # a sudden imbalance change is being re-converged (_shed_tick)
STATE_ORBIT_LIMIT = 6  # error = auto: the orbit reached orbit_limit_v with the actuator at its limit
STATE_NAMES = ("idle", "converging", "locked", "saturated", "faulted", "reconverging", "orbit_limit")

FAULT_NONE = 0
FAULT_NONFINITE_INPUT = 1
FAULT_NONFINITE_STATE = 2
FAULT_ERROR_GROWTH = 3
FAULT_WEIGHT_LIMIT = 4
FAULT_SATURATION_TIMEOUT = 5
FAULT_TACH_LOST = 6
FAULT_TACH_IMPLAUSIBLE = 7
FAULT_BAD_SETTINGS = 8
FAULT_DISPLACEMENT_LIMIT = 9
FAULT_SENSOR_STUCK = 10
FAULT_NAMES = (None, "nonfinite_input", "nonfinite_state", "error_growth", "weight_limit",
               "saturation_timeout", "tach_lost", "tach_implausible", "bad_settings",
               "displacement_limit", "sensor_stuck")

# --- time constants of the monitors (s) -----------------------------------------------------------
TAU_DEMOD_S = 0.1       # synchronous runout demodulator
TAU_DC_S = 0.5          # DC tracker (removed from the force error and the guard's power)
TAU_FAST_S = 0.01       # guard's fast error power
TAU_SLOW_S = 0.2        # error power baseline (taken at enable)
TAU_LOCK_S = 0.3        # slow runout average for the lock test
LOCK_TOL = 0.1          # runout within ±10% of its slow average (or under LOCK_FLOOR_V) ...
LOCK_FLOOR_V = 2e-3
LOCK_HOLD_S = 0.2       # ... for this long -> LOCKED
GROWTH_FLOOR_V = 0.02   # guard: error rms floor for the growth test (sensor noise level)
STUCK_S = 0.05          # guard: a bit-identical sensor reading this long while running = stuck
#: convergence schedule (schedule_mu): the plane inverse is used while ρ stays within
#: RHO_MIMO_MAX (measured, natural imbalance, mimo at μ 0.01: ρ 2.15 at 4,200 rpm converged in
#: 0.19 s, ρ 3.10 at 12,000 rpm did not (25×, still converging at 2 s); docs/lms.md: mimo
#: diverges at 12,000 and 24,000 rpm (ρ 2.8)); the bound lies between the two measured cases;
#: per-axis, μ·|λ_fast| stays within AXIS_LOOP_MAX (0.01·1.68 at 12,000 rpm converges;
#: 0.0178·1.65 at 24,000 rpm trips, the sweep's design map), Re(λ_slow) is floored at SLOW_FLOOR
RHO_MIMO_MAX = 2.5
AXIS_LOOP_MAX = 0.017
SLOW_FLOOR = 0.1
#: speed-change feed-forward of the 1× weight (converge_s > 0, displacement error;
#: _ramp_feedforward, docs/lms.md "Crossing the critical speeds"): the correction that holds the
#: rotor still at the sensors balances the imbalance force, me·ω², whatever the rotor dynamics
#: (the critical speeds included), so the optimum weight grows as ω² along a ramp; each tick the
#: weight is scaled by 1 + 2·α·dt/ω (α the tach's acceleration estimate).  A factor outside
#: 1 ± RAMP_FF_MAX_STEP (a speed change of more than 0.5 % per tick: no real spindle, a tach
#: transient) is not applied
RAMP_FF_MAX_STEP = 0.01
#: with converge_s > 0, a locked axis (runout steady, STATE_LOCKED) adapts at LOCKED_MU × the
#: schedule's step: the weights' noise from the sensor (0.4 µm rms) goes as √μ, and at the
#: schedule's μ it left ~0.05 µm of 1× in the true displacement (27-28 dB of a 1.2-1.3 µm
#: runout on the coast-down); a change (a mass shed, a mode change) unlocks the axis at once
#: and the full step comes back
LOCKED_MU = 0.25
#: automatic force mode (error = auto, docs/lms.md "Force mode, automatic"): a bearing goes to
#: force mode when the 1× correction displacement mode needs reaches AUTO_ON_FRAC of the clamp
#: (a 15 % margin before the clamp's projection saturates it), back below AUTO_OFF_FRAC (the
#: correction grows as ω², so the pair is a speed hysteresis of sqrt(0.85/0.6) = 1.19×), at
#: most one change per AUTO_DWELL_S (the demodulator's τ is 0.1 s: the estimates settle first);
#: from force to limit at once when the orbit reaches orbit_limit_v, back to force when the
#: orbit force mode would leave is below LIMIT_BACK_FRAC of it
AUTO_ON_FRAC = 0.85
AUTO_OFF_FRAC = 0.6
AUTO_DWELL_S = 0.5
LIMIT_BACK_FRAC = 0.85
#: a change to displacement or force needs its condition to hold this long without a break
#: (two demodulator time constants: while a canceller converges the demodulated error lags the
#: weights and the need is overestimated for a moment; natural imbalance at 40,000 rpm switched
#: bearing 1 to force mode at switch-on without it)
AUTO_CONFIRM_S = 0.2
#: for AUTO_SOFT_S after a change to displacement or force the bearing adapts at AUTO_SOFT_MU·μ:
#: its correction then moves to the new optimum over ~0.6 s instead of ~0.1 s, slowly enough for
#: the other bearing's canceller to follow the coupling (measured, paper imbalance run-up 6k → 40k
#: rpm at 1,000 rpm/s: with the full μ bearing 2 kept 18.1 dB in the 0.2 s after bearing 1's
#: change; docs/lms.md "Force mode, automatic").  A change to limit keeps the full μ
AUTO_SOFT_S = 0.5
AUTO_SOFT_MU = 0.25
#: re-convergence after a sudden imbalance change (_shed_tick; docs/lms.md "After a mass shed"):
#: armed SHED_ARM_S after enable (the slow error power has settled), an event when the error's AC
#: part exceeds SHED_K × its running rms (τ TAU_SLOW_S) and SHED_FLOOR_V on SHED_TICKS ticks in
#: a row; the error's 1× phasor is then measured over whole revolutions spanning at least
#: SHED_BLOCK_S (adaptation frozen) and the weights take one full plane-inverse step
#: ΔW = −Ĝ⁻¹E; for SHED_EVENT_S from the detection the state is RECONVERGING and the
#: displacement guard's limit is SHED_DISP_FACTOR × disp_limit_v (0.8 → 1.2 V ≈ 200 µm, the
#: touchdown clearance): the first revolutions' excursion after a shed is the plant's response
#: to the force step, not the balancer's (docs/lms.md)
SHED_ARM_S = 0.4
SHED_K = 5.0
SHED_FLOOR_V = 0.01
SHED_TICKS = 2
SHED_BLOCK_S = 0.02
SHED_EVENT_S = 0.1
SHED_DISP_FACTOR = 1.5
SAT_FRAC = 0.1          # fraction of recent ticks (τ 50 ms) at the clamp (FIR: output; sync: weight
                        # amplitude) that counts as saturated

# --- private per-axis state (columns after the status) --------------------------------------------
_POS = N_STATUS + 0
_FPOS = N_STATUS + 1
_RPOS = N_STATUS + 2
_DCS = N_STATUS + 3
_DCF = N_STATUS + 4
_PFAST = N_STATUS + 5
_PSLOW = N_STATUS + 6
_PBASE = N_STATUS + 7
_DSRE = N_STATUS + 8
_DSIM = N_STATUS + 9
_DFRE = N_STATUS + 10
_DFIM = N_STATUS + 11
_ASLOW = N_STATUS + 12
_LOCK_S = N_STATUS + 13
_EN_PREV = N_STATUS + 14
#: relative speed change below which the cached path gain and filtered-x two-tap filter are reused
GAIN_REUSE_REL = 1e-3

_LATCH = N_STATUS + 15
_CLAMPFRAC = N_STATUS + 16
_YHOLD = N_STATUS + 17
_OUT = N_STATUS + 18
_SATNOW = N_STATUS + 19
_E = N_STATUS + 20               # error used by the update at this tick (for MIMO second pass)
_SEEN_S = N_STATUS + 21          # time the input monitors have run (baseline settled after 2·TAU_SLOW_S)
_BASE_OK = N_STATUS + 22         # 1 when the growth baseline is valid
_SET_OK = N_STATUS + 23          # 1 when the settings row passed _settings_ok at the last apply
_DC0 = N_STATUS + 24             # sensor DC at enable (centre of the displacement limit)
_OVER = N_STATUS + 25            # consecutive ticks beyond the displacement limit
_VS = N_STATUS + 26              # sensor volts this tick
_FX_WT = N_STATUS + 27           # filtered-x two-tap filter cache: ωT, model gain, q, a, b
_FX_GR = N_STATUS + 28
_FX_GI = N_STATUS + 29
_FX_Q = N_STATUS + 30
_FX_A = N_STATUS + 31
_FX_B = N_STATUS + 32
_GC_F = N_STATUS + 33             # cache of the model gain at the lowest harmonic: frequency, mode,
_GC_MODE = N_STATUS + 34          # path version, value
_GC_VER = N_STATUS + 35
_GC_RE = N_STATUS + 36
_GC_IM = N_STATUS + 37
_VPREV = N_STATUS + 38           # sensor volts at the previous tick (stuck-sensor test)
_STUCK = N_STATUS + 39           # consecutive ticks with a bit-identical sensor reading
_UPOW = N_STATUS + 40            # NLMS: running Σu² over the update's reference window (FIR modes)
_UPOW_K = N_STATUS + 41          # ticks since it was last summed exactly
_UPOW_ALGO = N_STATUS + 42       # the algorithm whose buffer it tracks (+1; 0 = none yet)
_SC_F = N_STATUS + 43            # convergence schedule cache: frequency, key (path version, converge_s,
_SC_KEY = N_STATUS + 44          #   coupled), scheduled μ, 1 = plane inverse (mimo)
_SC_MU = N_STATUS + 45
_SC_MIMO = N_STATUS + 46
_AM_F = N_STATUS + 47            # automatic force mode: the 1× frequency of the cached gains,
_AM_VER = N_STATUS + 48          #   the path version they came from,
_MODE_T = N_STATUS + 49          #   time since the last mode change, s,
_AM_ORBF = N_STATUS + 50         #   the displacement orbit force mode would leave (sensor V),
_AM_PSD = N_STATUS + 51          #   slow power of the sensor's and the control voltage's AC part
_AM_PSF = N_STATUS + 52          #   (the guard's baseline when the error signal changes),
_AM_NEED = N_STATUS + 53         #   the 1× correction displacement mode needs / clamp_v,
_AM_G = N_STATUS + 54            #   8: this axis's row of its plane's table at 1×, displacement
                                 #   (own, partner) then force (own, partner), re/im each,
_AM_CONF = N_STATUS + 62         #   how long the bearing's change condition has held, s
_SH_OVER = N_STATUS + 63         # re-convergence (_shed_tick): consecutive ticks of innovation over threshold,
_SH_K = N_STATUS + 64            #   block ticks left (0 = none), block length, block sums of 2e·e^{−jθ},
_SH_N = N_STATUS + 65            #   event time left (s; state RECONVERGING, widened displacement guard),
_SH_ER = N_STATUS + 66           #   events counted since construction or reset (Bank.reconverge_count),
_SH_EI = N_STATUS + 67           #   the error's AC part this tick, the error signal the block measures
_SH_T = N_STATUS + 68            #   (1 = control voltage: a block that sees an error = auto mode
_SH_COUNT = N_STATUS + 69        #   change is dropped, its two signals are not one phasor)
_EAC = N_STATUS + 70
_SH_MODE = N_STATUS + 71
_W0 = N_STATUS + 72              # FIR weights start here
UPOW_EXACT_TICKS = 32  # the running power is re-summed exactly this often (no drift)
RH_N = 64             # raw reference history for the filtered-x path filter

# --- bank globals (after the tach state in the shared ``g`` array) -----------------------------------
G_TAPS = TACH_LEN + 0
G_TICKS = TACH_LEN + 1
G_PATHVER = TACH_LEN + 2       # incremented by load_path (invalidates the gain caches)
G_HOLD = TACH_LEN + 3          # 1 while the daemon holds the link (fade out, weights frozen)
G_LOOKAHEAD = TACH_LEN + 4     # 1: compute Bank.ahead every tick (the default); 0: rows stay NaN
G_ROT = TACH_LEN + 5           # cos(ω·dt) while the tach is locked (look-ahead on), else NaN
G_HORIZON = TACH_LEN + 6       # Bank.set_horizon (AHEAD .. MAX_HORIZON)
G_LEAD = TACH_LEN + 7          # the lead of the rows now in G_AHEAD (row j = period n+lead+j)
G_COS = TACH_LEN + 8          # cos(kθ), k = 1..MAX_HARMONICS, this tick
G_SIN = G_COS + MAX_HARMONICS  # sin(kθ)
G_RCOS = G_SIN + MAX_HARMONICS     # cos(k·ω·dt): the rotation of harmonic k over one period
G_RSIN = G_RCOS + MAX_HARMONICS    # sin(k·ω·dt)
G_AHEAD = G_RSIN + MAX_HARMONICS   # predicted outputs, row j = period n+lead+j, column = axis (4)
G_LCOS = G_AHEAD + AHEAD * N_AXES  # lead > 1: cos(k·(θ + (lead−1)·ω·dt)), k = 1..MAX_HARMONICS
G_LSIN = G_LCOS + MAX_HARMONICS    # and its sin
G_XKEY = G_LSIN + MAX_HARMONICS    # what G_XS holds this tick (reference·256 + harmonics; −1 none)
G_XS = G_XKEY + 1                  # lead > 1, FIR modes: the predicted reference x(n+q) for
XS_LEN = MAX_LEAD + AHEAD - 1      #   q = q_lo .. lead+3 at G_XS + q − q_lo (scratch, one tick)
G_LEN = G_XS + XS_LEN

# --- one flat memory block: header, settings, per-axis state, g, path (fixed capacity) ------------
MAX_PATH_FREQS = 512
_M_N = 0
_M_AXLEN = 1
_M_OSET = 2
_M_OAX = 3
_M_OG = 4
_M_OPATH = 5
_M_PLEN = 6
_M_OIO = 7            # the in-block sample buffer and output (Bank.sample, Bank.out, Bank.step)
_M_HDR = 8


def ax_len(taps: int) -> int:
    return _W0 + taps + 2 * taps + 2 * taps + 2 * RH_N + 2 * MAX_HARMONICS


@njit(cache=True)
def _settings_ok(m, S):
    """True when the settings row at ``m[S:S+N_SETTINGS]`` is usable."""
    mu = m[S + SET_MU]
    if not (mu >= 0.0 and mu < 1e12):
        return False
    if not (m[S + SET_LEAK] >= 0.0 and m[S + SET_LEAK] < 1.0):
        return False
    if not (m[S + SET_CLAMP_V] > 0.0 and m[S + SET_CLAMP_V] < 1e6):
        return False
    if not (m[S + SET_SLEW_V_PER_S] > 0.0 and m[S + SET_SLEW_V_PER_S] < 1e12):
        return False
    if not (m[S + SET_FADE_S] >= 0.0 and m[S + SET_FADE_S] < 1e6):
        return False
    a = m[S + SET_ALGORITHM]
    if not (a == 0.0 or a == 1.0 or a == 2.0):
        return False
    r = m[S + SET_REFERENCE]
    if not (r == 0.0 or r == 1.0 or r == 2.0 or r == 3.0):
        return False
    er = m[S + SET_ERROR]
    if not (er == 0.0 or er == 1.0 or (er == 2.0 and a == 2.0)):
        return False          # auto needs the sync canceller (its weight is the 1× correction)
    if not (m[S + SET_ORBIT_LIMIT_V] > 0.0 and m[S + SET_ORBIT_LIMIT_V] < 1e6):
        return False
    h = m[S + SET_HARMONICS]
    if not (h >= 1.0 and h <= 255.0 and h == math.floor(h)):
        return False
    if not (m[S + SET_GROWTH_LIMIT] > 1.0 and m[S + SET_GROWTH_LIMIT] < 1e12):
        return False
    if not (m[S + SET_WEIGHT_LIMIT] > 0.0 and m[S + SET_WEIGHT_LIMIT] < 1e300):
        return False
    if not (m[S + SET_SAT_FAULT_S] >= 0.0 and m[S + SET_SAT_FAULT_S] < 1e12):
        return False
    if not (m[S + SET_NLMS_EPS] > 0.0 and m[S + SET_NLMS_EPS] < 1e12):
        return False
    if not (m[S + SET_PATH_MODEL] == 0.0 or m[S + SET_PATH_MODEL] == 1.0):
        return False
    if not (m[S + SET_ERROR_SCALE] > 0.0 and m[S + SET_ERROR_SCALE] < 1e12):
        return False
    if not (m[S + SET_MIMO] == 0.0 or m[S + SET_MIMO] == 1.0):
        return False
    if not (m[S + SET_MU_PER_REV] >= 0.0 and m[S + SET_MU_PER_REV] < 1e12):
        return False
    if not (m[S + SET_DISP_LIMIT_V] > 0.0 and m[S + SET_DISP_LIMIT_V] < 1e12):
        return False
    if not (m[S + SET_CONVERGE_S] >= 0.0 and m[S + SET_CONVERGE_S] < 1e6):
        return False
    return True


@njit(cache=True)
def _axis_reset(m, A, axl):
    """Zero the weights and reference histories, clear latched faults (RT-safe)."""
    for i in range(_W0, axl):
        m[A + i] = 0.0
    m[A + _POS] = 0.0
    m[A + _FPOS] = 0.0
    m[A + _RPOS] = 0.0
    m[A + _LATCH] = 0.0
    m[A + ST_FAULT] = 0.0
    m[A + ST_WEIGHT_NORM] = 0.0
    m[A + _YHOLD] = 0.0
    m[A + _CLAMPFRAC] = 0.0
    m[A + ST_SAT_S] = 0.0
    m[A + _LOCK_S] = 0.0
    m[A + _UPOW] = 0.0
    m[A + _UPOW_ALGO] = 0.0
    m[A + _SH_OVER] = 0.0
    m[A + _SH_K] = 0.0
    m[A + _SH_T] = 0.0
    m[A + _SH_COUNT] = 0.0


@njit(cache=True)
def _push_pow(m, A, base, pos, n, x):
    """:func:`lms_core.kernels.push` that also keeps ``m[A + _UPOW]`` = Σx² over the window:
    + the newest², − the one that drops out (the slot the push overwrites holds it)."""
    p = pos - 1
    if p < 0:
        p = n - 1
    old = m[base + p]
    m[A + _UPOW] += x * x - old * old
    return K.push(m, base, pos, n, x)


@njit(cache=True)
def _over_limit(m, S, A):
    """Sensor beyond ``disp_limit_v`` from its value at enable for 3 ticks in a row."""
    v = m[A + _VS]
    lim = m[S + SET_DISP_LIMIT_V] * (SHED_DISP_FACTOR if m[A + _SH_T] > 0.0 else 1.0)
    if math.isfinite(v) and abs(v - m[A + _DC0]) > lim:
        m[A + _OVER] += 1.0
    else:
        m[A + _OVER] = 0.0
    return m[A + _OVER] >= 3.0


@njit(cache=True)
def _lowest_harmonic(mask):
    m = int(mask)
    for k in range(1, MAX_HARMONICS + 1):
        if (m >> (k - 1)) & 1:
            return k
    return 1


# --- automatic force mode (error = auto) -------------------------------------------------------

@njit(cache=True)
def _force_error(m, S, A):
    """True when the axis's error is the control voltage: error = force, or auto in force mode."""
    er = m[S + SET_ERROR]
    return er == 1.0 or (er == 2.0 and m[A + ST_MODE] == MODE_FORCE)


@njit(cache=True)
def _auto_power(m, A, vs, vc, dt):
    """The slow power of the sensor's and the control voltage's AC parts (both, whatever the
    error in use): the growth guard's baseline is re-taken from them at a mode change."""
    b = dt / TAU_SLOW_S
    if math.isfinite(vs):
        d = vs - m[A + _DCS]
        m[A + _AM_PSD] += b * (d * d - m[A + _AM_PSD])
    if math.isfinite(vc):
        d = vc - m[A + _DCF]
        m[A + _AM_PSF] += b * (d * d - m[A + _AM_PSF])


@njit(cache=True)
def _auto_row(m, A, a, pa, P, G, f1):
    """This axis's row of its plane's 1× table, both modes (cached while the speed stays within
    GAIN_REUSE_REL and the table is the same)."""
    if abs(m[A + _AM_F] - f1) > GAIN_REUSE_REL * f1 or m[A + _AM_VER] != m[G + G_PATHVER]:
        for mode in range(2):
            r, i = gain_at(m, P, mode, a, a, f1)
            m[A + _AM_G + 4 * mode] = r
            m[A + _AM_G + 4 * mode + 1] = i
            r, i = gain_at(m, P, mode, a, pa, f1)
            m[A + _AM_G + 4 * mode + 2] = r
            m[A + _AM_G + 4 * mode + 3] = i
        m[A + _AM_F] = f1
        m[A + _AM_VER] = m[G + G_PATHVER]


@njit(cache=True)
def _settle2(a11, a12, b1, a21, a22, b2, two):
    """The correction change ``Δu`` that zeroes the two error phasors ``b + A·Δu`` (``two``:
    both rows; else the first row alone with Δu₂ = 0, or both per axis when A is nearly
    singular)."""
    if two:
        det = a11 * a22 - a12 * a21
        if abs(det) > 1e-6 * abs(a11 * a22):
            return (a12 * b2 - a22 * b1) / det, (a21 * b1 - a11 * b2) / det
    return (-b1 / a11 if abs(a11) > 1e-15 else 0j), 0j


@njit(cache=True)
def _auto_axis(m, S, A, Sp, Ap, taps, partner):
    """The estimates of one axis against its same-plane partner (1x with 2x, 1y with 2y: the
    bearings are coupled, an imbalance at bearing 1 moves bearing 2 too), from the 1×
    demodulators (phasors D of the sensor, F of the control voltage, the sync weight's
    convention x = Re(X·e^{jθ})) and the plane's table at 1×.  The partner (``partner``: it runs
    sync and is on) keeps its own error at zero in its present mode; this axis:

    - in displacement mode would need the correction ``W·fade + Δu`` with ``D + Ĝ_d·Δu = 0``
      (exact once converged: D → 0), over ``clamp_v`` → ``_AM_NEED``, ``ST_HEADROOM`` = 1 − that;
    - in force mode (``F + Ĝ_f·Δu = 0``) would leave the orbit ``|D + Ĝ_d·Δu|`` → ``_AM_ORBF``.
    RT-safe."""
    g = A + _AM_G
    gp = Ap + _AM_G
    dO = complex(m[g], m[g + 1])          # displacement row: own, partner's correction
    dP = complex(m[g + 2], m[g + 3])
    fO = complex(m[g + 4], m[g + 5])
    fP = complex(m[g + 6], m[g + 7])
    force_p = _force_error(m, Sp, Ap)
    k = 4 if force_p else 0               # the partner's row in its present mode
    pO = complex(m[gp + k], m[gp + k + 1])        # partner's own correction
    pP = complex(m[gp + k + 2], m[gp + k + 3])    # this axis's correction
    if force_p:
        ep = complex(m[Ap + _DFRE], m[Ap + _DFIM])
    else:
        ep = complex(m[Ap + _DSRE], m[Ap + _DSIM])
    D = complex(m[A + _DSRE], m[A + _DSIM])
    F = complex(m[A + _DFRE], m[A + _DFIM])
    so = A + _W0 + 5 * taps + 2 * RH_N
    W = complex(m[so], m[so + 1]) * m[A + ST_FADE]
    # rows: (this axis's error, coefficients of (Δu_this, Δu_partner)), (partner's error ...)
    u1, u2 = _settle2(dO, dP, D, pP, pO, ep, partner)
    clamp = m[S + SET_CLAMP_V]
    r = abs(W + u1) / clamp if clamp > 0.0 else math.nan
    m[A + _AM_NEED] = r
    m[A + ST_HEADROOM] = 1.0 - r
    u1, u2 = _settle2(fO, fP, F, pP, pO, ep, partner)
    m[A + _AM_ORBF] = abs(D + dO * u1 + dP * u2)


@njit(cache=True)
def _auto_estimates(m, O_S, O_A, axl, i, j, P, G, taps, f1, tach_ok):
    """The estimates of the plane of axes ``i`` and ``j`` (``j`` < 0: no partner), see
    :func:`_auto_axis`; ``ST_ORBIT_MARGIN`` = 1 − |D|/orbit_limit_v on every axis (RT-safe)."""
    Si = O_S + i * N_SETTINGS
    Ai = O_A + i * axl
    have_j = j >= 0
    Sj = O_S + (j if have_j else i) * N_SETTINGS
    Aj = O_A + (j if have_j else i) * axl
    for S, A in ((Si, Ai), (Sj, Aj)):
        lim = m[S + SET_ORBIT_LIMIT_V]
        d = _hyp(m[A + _DSRE], m[A + _DSIM])
        m[A + ST_ORBIT_MARGIN] = 1.0 - d / lim if lim > 0.0 else math.nan
        m[A + ST_HEADROOM] = math.nan
        m[A + _AM_NEED] = math.nan
        m[A + _AM_ORBF] = math.nan
    if not (tach_ok and f1 > 0.0):
        return
    sync_i = int(m[Si + SET_ALGORITHM]) == ALGO_SYNC
    sync_j = have_j and int(m[Sj + SET_ALGORITHM]) == ALGO_SYNC
    _auto_row(m, Ai, i, j if have_j else i, P, G, f1)
    if have_j:
        _auto_row(m, Aj, j, i, P, G, f1)
    # a partner takes part when it adapts (or is about to: enabled) a synchronous correction
    on_i = sync_i and m[Si + SET_ENABLE] > 0.5
    on_j = sync_j and m[Sj + SET_ENABLE] > 0.5
    if sync_i:
        _auto_axis(m, Si, Ai, Sj, Aj, taps, have_j and on_j)
    if sync_j:
        _auto_axis(m, Sj, Aj, Si, Ai, taps, on_i)


@njit(cache=True)
def _auto_switch(m, S, A, mode):
    """Change an axis's mode.  The weights carry on (the correction is continuous: bumpless);
    the growth guard's baseline is re-taken from the new error signal's power, the lock test
    restarts."""
    m[A + ST_MODE] = mode
    m[A + _MODE_T] = 0.0
    m[A + _AM_CONF] = 0.0
    p = m[A + _AM_PSF] if mode == MODE_FORCE else m[A + _AM_PSD]
    m[A + _PFAST] = p
    m[A + _PSLOW] = p
    m[A + _PBASE] = p
    m[A + _LOCK_S] = 0.0


@njit(cache=True)
def _auto_modes(m, n, axl, O_S, O_A, P, G, taps, omega, tach_ok, dt):
    """Once per tick, before the error is formed: the estimates of every axis, then per bearing
    (1x with 1y, 2x with 2y) the mode of its axes with error = auto (RT-safe)."""
    f1 = omega / (2.0 * math.pi)
    for i in range(2 if n > 2 else n):
        _auto_estimates(m, O_S, O_A, axl, i, i + 2 if i + 2 < n else -1, P, G, taps, f1, tach_ok)
    for b in range(0, n, 2):
        need = -1.0
        orb = -1.0
        orbf = -1.0
        cur = -1.0
        t = 0.0
        for a in range(b, min(b + 2, n)):
            S = O_S + a * N_SETTINGS
            A = O_A + a * axl
            lim = m[S + SET_ORBIT_LIMIT_V]
            rn = m[A + _AM_NEED]
            ro = 1.0 - m[A + ST_ORBIT_MARGIN]
            rf = m[A + _AM_ORBF] / lim if lim > 0.0 else math.nan
            auto = m[S + SET_ERROR] == 2.0 and m[A + _SET_OK] != 0.0
            if not auto:
                er = m[S + SET_ERROR]
                m[A + ST_MODE] = er if (er == 0.0 or er == 1.0) else 0.0
                continue
            m[A + _MODE_T] += dt
            if cur < 0.0:
                cur = m[A + ST_MODE]
                t = m[A + _MODE_T]
            if math.isfinite(rn) and rn > need:
                need = rn
            if math.isfinite(ro) and ro > orb:
                orb = ro
            if math.isfinite(rf) and rf > orbf:
                orbf = rf
        if cur < 0.0 or not tach_ok or need < 0.0:
            continue          # no auto axis here, or no estimate (tach not locked): hold the mode
        # the condition for a (non-urgent) change, and how long it has held
        if cur == MODE_DISPLACEMENT:
            want = need >= AUTO_ON_FRAC
        elif cur == MODE_FORCE:
            want = need <= AUTO_OFF_FRAC
        else:
            want = need <= AUTO_OFF_FRAC or (orbf >= 0.0 and orbf <= LIMIT_BACK_FRAC)
        conf = 0.0
        block = False
        for a in range(b, min(b + 2, n)):
            A = O_A + a * axl
            m[A + _AM_CONF] = m[A + _AM_CONF] + dt if want else 0.0
            conf = m[A + _AM_CONF]
            block = block or m[A + _SH_K] > 0.0
        # a non-urgent change waits while a re-convergence block measures this bearing's error
        # (_shed_tick: a block that sees the error signal change is dropped, its step lost)
        ok = want and conf >= AUTO_CONFIRM_S and t >= AUTO_DWELL_S and not block
        new = cur
        if cur == MODE_DISPLACEMENT:
            if ok:
                new = MODE_LIMIT if orbf >= 1.0 else MODE_FORCE
        elif cur == MODE_FORCE:
            if orb >= 1.0:
                new = MODE_LIMIT                  # at once: the orbit is the touchdown margin
            elif ok:
                new = MODE_DISPLACEMENT
        elif ok:
            new = MODE_DISPLACEMENT if need <= AUTO_OFF_FRAC else MODE_FORCE
        if new != cur:
            for a in range(b, min(b + 2, n)):
                S = O_S + a * N_SETTINGS
                A = O_A + a * axl
                if m[S + SET_ERROR] == 2.0 and m[A + _SET_OK] != 0.0:
                    _auto_switch(m, S, A, new)
        else:
            # keep the bearing's axes on one mode (an axis just set to auto joins its partner)
            for a in range(b, min(b + 2, n)):
                S = O_S + a * N_SETTINGS
                A = O_A + a * axl
                if m[S + SET_ERROR] == 2.0 and m[A + _SET_OK] != 0.0 and m[A + ST_MODE] != cur:
                    _auto_switch(m, S, A, cur)


@njit(cache=True)
def _axis_pre(m, S, A, vs, vc, c, sn, tach_ok, dt):
    """First pass for one axis: input checks, DC trackers, demodulators, error (RT-safe).

    Returns the error for the update (NaN when the input is not finite).
    """
    en = m[S + SET_ENABLE] > 0.5
    if en and m[A + _EN_PREV] < 0.5:
        # enable transition: clear latched faults, take the baselines
        m[A + _LATCH] = 0.0
        m[A + ST_FAULT] = 0.0
        m[A + _PBASE] = max(m[A + _PSLOW], m[A + _PFAST])
        m[A + _DC0] = m[A + _DCS]
        m[A + _OVER] = 0.0
        m[A + _BASE_OK] = 1.0 if m[A + _SEEN_S] >= 2.0 * TAU_SLOW_S else 0.0
        m[A + ST_ON_S] = 0.0
        m[A + _LOCK_S] = 0.0
        m[A + ST_SAT_S] = 0.0
        m[A + ST_BASELINE_RUNOUT_V] = m[A + ST_RUNOUT_V]
        m[A + _SH_OVER] = 0.0
        m[A + _SH_K] = 0.0
        m[A + _SH_T] = 0.0
    m[A + _EN_PREV] = 1.0 if en else 0.0
    force = _force_error(m, S, A)
    raw = vc if force else vs
    if not (math.isfinite(vs) and math.isfinite(vc)):
        if not math.isfinite(raw) and en and m[A + _LATCH] == 0.0:
            m[A + _LATCH] = FAULT_NONFINITE_INPUT
        if not math.isfinite(raw):
            m[A + _E] = math.nan
            return math.nan
    m[A + _VS] = vs
    # a live sensor on a turning rotor never repeats its reading bit for bit for long (1×
    # runout, noise); a stuck one (frozen ADC, broken cable held at a rail) does
    if vs == m[A + _VPREV]:
        m[A + _STUCK] += 1.0
    else:
        m[A + _STUCK] = 0.0
    m[A + _VPREV] = vs
    b_dc = dt / TAU_DC_S
    if math.isfinite(vs):
        m[A + _DCS] += b_dc * (vs - m[A + _DCS])
    if math.isfinite(vc):
        m[A + _DCF] += b_dc * (vc - m[A + _DCF])
    if tach_ok:
        bd = dt / TAU_DEMOD_S
        if math.isfinite(vs):
            v = 2.0 * (vs - m[A + _DCS])
            m[A + _DSRE] += bd * (v * c - m[A + _DSRE])
            m[A + _DSIM] += bd * (-v * sn - m[A + _DSIM])
        if math.isfinite(vc):
            v = 2.0 * (vc - m[A + _DCF])
            m[A + _DFRE] += bd * (v * c - m[A + _DFRE])
            m[A + _DFIM] += bd * (-v * sn - m[A + _DFIM])
    m[A + ST_DISP_RUNOUT_V] = _hyp(m[A + _DSRE], m[A + _DSIM])
    m[A + ST_FORCE_RUNOUT_V] = _hyp(m[A + _DFRE], m[A + _DFIM])
    m[A + ST_RUNOUT_V] = m[A + ST_FORCE_RUNOUT_V] if force else m[A + ST_DISP_RUNOUT_V]
    dc = m[A + _DCF] if force else m[A + _DCS]
    e_ac = raw - dc
    m[A + _EAC] = e_ac
    p = e_ac * e_ac
    _auto_power(m, A, vs, vc, dt)
    m[A + _PFAST] += (dt / TAU_FAST_S) * (p - m[A + _PFAST])
    m[A + _PSLOW] += (dt / TAU_SLOW_S) * (p - m[A + _PSLOW])
    if m[A + _SEEN_S] < 2.0 * TAU_SLOW_S:
        m[A + _SEEN_S] += dt
    if en and m[A + _BASE_OK] == 0.0:
        # enabled before the baseline had settled: let it settle first (the growth test
        # waits for it; NaN and weight checks run from the start)
        if m[A + _PSLOW] > m[A + _PBASE]:
            m[A + _PBASE] = m[A + _PSLOW]
        if m[A + ST_ON_S] >= 2.0 * TAU_SLOW_S:
            m[A + _BASE_OK] = 1.0
    m[A + ST_ERROR_RMS_V] = math.sqrt(m[A + _PFAST])
    e = (e_ac if force else raw) * m[S + SET_ERROR_SCALE]
    m[A + _E] = e
    return e


@njit(cache=True)
def _rotated4(m, C, R, k):
    """cos/sin of harmonic k rotated 1..4 periods on from the phase in the table at ``C``
    (cos at ``m[C + k−1]``, sin at ``m[C + MAX_HARMONICS + k−1]``), by the per-period rotation
    in the table at ``R`` (same layout): ``C`` = G + G_COS (this tick's kθ: periods n+1..n+4) or
    G + G_LCOS (k(θ + (lead−1)·ω·dt): periods n+lead .. n+lead+3)."""
    c = m[C + k - 1]
    sn = m[C + MAX_HARMONICS + k - 1]
    rc = m[R + k - 1]
    rs = m[R + MAX_HARMONICS + k - 1]
    c0, s0 = c * rc - sn * rs, sn * rc + c * rs
    c1, s1 = c0 * rc - s0 * rs, s0 * rc + c0 * rs
    c2, s2 = c1 * rc - s1 * rs, s1 * rc + c1 * rs
    c3, s3 = c2 * rc - s2 * rs, s2 * rc + c2 * rs
    return c0, s0, c1, s1, c2, s2, c3, s3


@njit(cache=True)
def _lead_table(m, G, theta, omega, dt, lead):
    """Lead > 1 (RT-safe): cos/sin of k·(θ + (lead−1)·ω·dt), k = 1..MAX_HARMONICS, into G_LCOS /
    G_LSIN (once per tick for every axis: one cos and one sin, then the harmonics by the same
    recurrence as this tick's table), and mark the predicted-reference scratch empty."""
    ph = theta + (lead - 1) * (omega * dt)
    c1 = math.cos(ph)
    s1 = math.sin(ph)
    ck = c1
    sk = s1
    for k in range(MAX_HARMONICS):
        m[G + G_LCOS + k] = ck
        m[G + G_LSIN + k] = sk
        ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
    m[G + G_XKEY] = -1.0


@njit(cache=True)
def _future_reference(m, G, ref, hmask, qlo, qhi, lead, omega, dt):
    """Lead > 1, FIR modes (RT-safe): the reference the bank will push at ticks n+q,
    q = qlo .. qhi, into the scratch ``m[G + G_XS + q − qlo]``; kept for the other axes of this
    tick with the same reference and harmonics (``G_XKEY``).  Sine: Σ_k sin(k(θ + q·ω·dt)),
    walked back and forth from the lead table's phase (q = lead − 1) by the per-period
    rotation; pulse references: 1 where the angle wraps between q−1 and q (less 1/samples per
    revolution for the zero-mean pulse), as the L = 1 prediction does."""
    pulse = ref == REF_PULSE or ref == REF_PULSE_ZERO_MEAN
    key = ref * 256.0 + (0 if pulse else hmask)
    if m[G + G_XKEY] == key:
        return
    xs = G + G_XS - qlo
    if pulse:
        two_pi = 2.0 * math.pi
        wd = omega * dt
        off = 0.0
        if ref == REF_PULSE_ZERO_MEAN:
            spr = two_pi / wd if wd > 0.0 else 0.0
            off = 1.0 / spr if spr > 1.0 else 0.0
        th = m[G + TS_ANGLE]
        rp = math.floor((th + (qlo - 1) * wd) / two_pi)
        for q in range(qlo, qhi + 1):
            r = math.floor((th + q * wd) / two_pi)
            m[xs + q] = (1.0 if r > rp else 0.0) - off
            rp = r
    else:
        for q in range(qlo, qhi + 1):
            m[xs + q] = 0.0
        for k in range(1, MAX_HARMONICS + 1):
            if not ((hmask >> (k - 1)) & 1):
                continue
            rc = m[G + G_RCOS + k - 1]
            rs = m[G + G_RSIN + k - 1]
            c = m[G + G_LCOS + k - 1]
            sn = m[G + G_LSIN + k - 1]
            for q in range(lead - 1, qlo - 1, -1):       # q = lead−1 down to qlo
                m[xs + q] += sn
                c, sn = c * rc + sn * rs, sn * rc - c * rs
            c = m[G + G_LCOS + k - 1]
            sn = m[G + G_LSIN + k - 1]
            for q in range(lead, qhi + 1):               # q = lead .. lead+3
                c, sn = c * rc - sn * rs, sn * rc + c * rs
                m[xs + q] += sn
    m[G + G_XKEY] = key


@njit(cache=True)
def _fir_far(m, S, A, G, hmask, taps, lead, omega, dt):
    """Lead > 1, FIR modes (RT-safe): y(n+lead+j) = Σ_i w_i·x(n+lead+j−i), j = 0..3, with the
    history x(n−r) = m[xb + r] where n+lead+j−i ≤ n and the predicted reference where it is
    later (:func:`_future_reference`)."""
    qlo = lead - taps + 1 if lead - taps + 1 > 1 else 1
    _future_reference(m, G, int(m[S + SET_REFERENCE]), hmask, qlo, lead + AHEAD - 1, lead, omega, dt)
    xs = G + G_XS - qlo
    wo = A + _W0
    xb = wo + taps + int(m[A + _POS])
    y0 = 0.0
    y1 = 0.0
    y2 = 0.0
    y3 = 0.0
    # taps i < lead reach no further back than n+1 in any row: predicted reference only
    nf = lead if lead < taps else taps
    for i in range(nf):
        w = m[wo + i]
        q = xs + lead - i
        y0 += w * m[q]
        y1 += w * m[q + 1]
        y2 += w * m[q + 2]
        y3 += w * m[q + 3]
    # taps i >= lead (lead < taps): row j reaches x(n+lead+j−i), the history where that is <= n
    for i in range(nf, taps):
        w = m[wo + i]
        r = i - lead                 # row 0: x(n − r)
        y0 += w * m[xb + r]
        y1 += w * (m[xb + r - 1] if r >= 1 else m[xs + 1 - r])
        y2 += w * (m[xb + r - 2] if r >= 2 else m[xs + 2 - r])
        y3 += w * (m[xb + r - 3] if r >= 3 else m[xs + 3 - r])
    return y0, y1, y2, y3


@njit(cache=True)
def _ahead(m, a, S, A, G, algo, hmask, taps, on, gain, fade_step, clamp_v, slew_step, o, omega, dt):
    """Predict this axis's output for the AHEAD (= 4) periods n+L .. n+L+3 (L = the lead,
    ``m[G + G_LEAD]``) into ``m[G + G_AHEAD + j*4 + a]``, j = 0..3 (RT-safe).

    The weights just updated are the ones the next ticks start from; the reference is carried
    forward on the tach's rotor angle (``θ + q·ω·dt`` at period n+q): sin/cos of kθ rotated by
    the per-period rotation (sync and sine references; from k(θ + (L−1)·ω·dt) when L > 1), the
    pulse train from where the angle wraps (pulse references).  FIR modes sum the history where
    the tap reaches back to sample n or before and the predicted reference after it.  The fade
    continues as it is going (``on``) for L+j steps, then clamp and slew as in the output stage
    (the first row may move L·slew from this tick's output, each next row one slew).  Exact for a
    constant speed and unchanged weights — what the board needs for a period whose command is
    late (docs/protocol.md, "Look-ahead").  L = 1 is the unrolled four-row form.
    """
    base = G + G_AHEAD + a
    if gain <= 0.0 and not on:
        m[base] = 0.0
        m[base + N_AXES] = 0.0
        m[base + 2 * N_AXES] = 0.0
        m[base + 3 * N_AXES] = 0.0
        return
    lead = int(m[G + G_LEAD])
    y0 = 0.0
    y1 = 0.0
    y2 = 0.0
    y3 = 0.0
    if algo == ALGO_SYNC:
        so = A + _W0 + 5 * taps + 2 * RH_N
        cb = G + G_COS if lead <= 1 else G + G_LCOS
        for k in range(1, MAX_HARMONICS + 1):
            if not ((hmask >> (k - 1)) & 1):
                continue
            wr = m[so + 2 * (k - 1)]
            wi = m[so + 2 * (k - 1) + 1]
            c0, s0, c1, s1, c2, s2, c3, s3 = _rotated4(m, cb, G + G_RCOS, k)
            y0 += wr * c0 - wi * s0
            y1 += wr * c1 - wi * s1
            y2 += wr * c2 - wi * s2
            y3 += wr * c3 - wi * s3
    elif lead > 1:
        y0, y1, y2, y3 = _fir_far(m, S, A, G, hmask, taps, lead, omega, dt)
    else:
        # the predicted reference x(n+1) .. x(n+4)
        x0 = 0.0
        x1 = 0.0
        x2 = 0.0
        x3 = 0.0
        ref = int(m[S + SET_REFERENCE])
        if ref == REF_PULSE or ref == REF_PULSE_ZERO_MEAN:
            two_pi = 2.0 * math.pi
            wd = omega * dt
            off = 0.0
            if ref == REF_PULSE_ZERO_MEAN:
                spr = two_pi / wd if wd > 0.0 else 0.0
                off = 1.0 / spr if spr > 1.0 else 0.0
            r0 = math.floor(m[G + TS_ANGLE] / two_pi)
            r1 = math.floor((m[G + TS_ANGLE] + wd) / two_pi)
            r2 = math.floor((m[G + TS_ANGLE] + 2.0 * wd) / two_pi)
            r3 = math.floor((m[G + TS_ANGLE] + 3.0 * wd) / two_pi)
            r4 = math.floor((m[G + TS_ANGLE] + 4.0 * wd) / two_pi)
            x0 = (1.0 if r1 > r0 else 0.0) - off
            x1 = (1.0 if r2 > r1 else 0.0) - off
            x2 = (1.0 if r3 > r2 else 0.0) - off
            x3 = (1.0 if r4 > r3 else 0.0) - off
        else:
            for k in range(1, MAX_HARMONICS + 1):
                if not ((hmask >> (k - 1)) & 1):
                    continue
                c0, s0, c1, s1, c2, s2, c3, s3 = _rotated4(m, G + G_COS, G + G_RCOS, k)
                x0 += s0
                x1 += s1
                x2 += s2
                x3 += s3
        # y(n+1+j) = Σ_i w_i x(n+1+j-i): the history x(n-r) = m[xb + r] carries w_{r+1+j}
        wo = A + _W0
        xb = wo + taps + int(m[A + _POS])
        stop = taps - 4 if taps > 4 else 0
        for r in range(stop):
            x = m[xb + r]
            y0 += m[wo + r + 1] * x
            y1 += m[wo + r + 2] * x
            y2 += m[wo + r + 3] * x
            y3 += m[wo + r + 4] * x
        for r in range(stop, taps - 1):
            x = m[xb + r]
            y0 += m[wo + r + 1] * x
            if r + 2 < taps:
                y1 += m[wo + r + 2] * x
            if r + 3 < taps:
                y2 += m[wo + r + 3] * x
            if r + 4 < taps:
                y3 += m[wo + r + 4] * x
        w0 = m[wo]
        w1 = m[wo + 1] if taps > 1 else 0.0
        w2 = m[wo + 2] if taps > 2 else 0.0
        w3 = m[wo + 3] if taps > 3 else 0.0
        y0 += w0 * x0
        y1 += w0 * x1 + w1 * x0
        y2 += w0 * x2 + w1 * x1 + w2 * x0
        y3 += w0 * x3 + w1 * x2 + w2 * x1 + w3 * x0
    # the fade L steps on (a ramp in progress; at 0 or 1 it stays), the first row's slew over L
    g = K.fade_gain(gain, on, fade_step)
    if lead > 1:
        for _ in range(lead - 1):
            if (on and g >= 1.0) or (not on and g <= 0.0):
                break
            g = K.fade_gain(g, on, fade_step)
    p = K.output_stage(y0, o, g, clamp_v, lead * slew_step) if math.isfinite(y0) else math.nan
    m[base] = p
    g = K.fade_gain(g, on, fade_step)
    p = K.output_stage(y1, p, g, clamp_v, slew_step) if math.isfinite(y1) else math.nan
    m[base + N_AXES] = p
    g = K.fade_gain(g, on, fade_step)
    p = K.output_stage(y2, p, g, clamp_v, slew_step) if math.isfinite(y2) else math.nan
    m[base + 2 * N_AXES] = p
    g = K.fade_gain(g, on, fade_step)
    p = K.output_stage(y3, p, g, clamp_v, slew_step) if math.isfinite(y3) else math.nan
    m[base + 3 * N_AXES] = p


@njit(cache=True)
def schedule_mu(g11r, g11i, g12r, g12i, g21r, g21i, g22r, g22i, coupled, converge_s, fade_s, dt):
    """The convergence schedule (``converge_s`` > 0, sync): ``(μ, mimo)`` for an axis whose
    plane's gains at the running speed are ``G = [[g11, g12], [g21, g22]]`` (the axis is 1,
    its same-plane partner 2; ``coupled``: the partner runs sync on the same error too).

    μ_τ = 1 − exp(−ln 10·dt/(converge_s − fade_s)): a loop whose matrix is the identity
    (the plane's inverse, or an uncoupled axis) reaches 20 dB ``converge_s`` after enable (the
    fade first).  Coupled, the per-axis loop matrix ``G·diag(1/g11, 1/g22)`` has eigenvalues
    ``1 ± r``, r² = g12·g21/(g11·g22): the slow one (real part 0.15 at 4,200 rpm) sets the time.
    The plane inverse makes it the identity but multiplies the gain of the weak direction by
    ρ = max|g_aa|/σ_min(G); it is used where ρ ≤ RHO_MIMO_MAX, else the per-axis form with
    μ = μ_τ/Re(λ_slow), capped at AXIS_LOOP_MAX/|λ_fast| (docs/lms.md, "Convergence schedule").
    """
    t = converge_s - fade_s
    if t < 20.0 * dt:
        t = 20.0 * dt
    mu_t = 1.0 - math.exp(-math.log(10.0) * dt / t)
    if not coupled:
        return mu_t, False
    d1 = g11r * g11r + g11i * g11i
    d2 = g22r * g22r + g22i * g22i
    if not (d1 > 1e-30 and d2 > 1e-30):
        return mu_t, False
    # σ_min² of the 2×2 complex G: (F − sqrt(F² − 4|det|²))/2, F = ‖G‖²_F
    fro = d1 + d2 + g12r * g12r + g12i * g12i + g21r * g21r + g21i * g21i
    dr = g11r * g22r - g11i * g22i - (g12r * g21r - g12i * g21i)
    di = g11r * g22i + g11i * g22r - (g12r * g21i + g12i * g21r)
    det2 = dr * dr + di * di
    disc = fro * fro - 4.0 * det2
    smin2 = 0.5 * (fro - math.sqrt(disc if disc > 0.0 else 0.0))
    if smin2 > 1e-30:
        rho = math.sqrt(max(d1, d2) / smin2)
        if rho <= RHO_MIMO_MAX:
            return mu_t, True
    # r² = g12·g21/(g11·g22)
    nr = g12r * g21r - g12i * g21i
    ni = g12r * g21i + g12i * g21r
    qr = g11r * g22r - g11i * g22i
    qi = g11r * g22i + g11i * g22r
    q2 = qr * qr + qi * qi
    r2r = (nr * qr + ni * qi) / q2
    r2i = (ni * qr - nr * qi) / q2
    # principal square root of r²
    mod = math.sqrt(math.sqrt(r2r * r2r + r2i * r2i))
    ang = 0.5 * math.atan2(r2i, r2r)
    rr = mod * math.cos(ang)
    ri = mod * math.sin(ang)
    slow = 1.0 - abs(rr)
    fast = _hyp(1.0 + abs(rr), ri)
    mu = mu_t / max(slow, SLOW_FLOOR)
    cap = AXIS_LOOP_MAX / fast
    if mu > cap:
        mu = cap
    return mu, False


@njit(cache=True)
def _ramp_feedforward(m, so, omega, accel, dt):
    """Scale the 1× sync weight at ``so`` (re, im) by the speed change of this tick,
    ``1 + 2·accel·dt/omega``: the optimum displacement-mode weight is the bearing force that
    balances the imbalance force me·ω² (measured on the plant from 1,000 to 30,000 rpm: |W*|/ω²
    at bearing 1 within 15 % from 1,500 to 15,000 rpm, through both rigid-body criticals, while
    the path's phase turns by up to 100°/s there).  Returns the factor applied (1 if none)."""
    if not (omega > 0.0 and math.isfinite(accel)):
        return 1.0
    g = 2.0 * accel * dt / omega
    if abs(g) > RAMP_FF_MAX_STEP:
        return 1.0
    m[so] *= 1.0 + g
    m[so + 1] *= 1.0 + g
    return 1.0 + g


@njit(cache=True)
def _axis_main(m, a, S, A, SP, AP, P, G, taps, tach_state, omega, pulse, dt):
    """Second pass for one axis: reference, output, update, guard, output stage; returns volts.

    ``stp``/``sp`` are the state and settings rows of the same-plane partner axis (MIMO sync).
    """
    en = m[S + SET_ENABLE] > 0.5
    algo = int(m[S + SET_ALGORITHM])
    force = _force_error(m, S, A)
    mode = 1 if force else 0
    e = m[A + _E]
    ok_set = m[A + _SET_OK] != 0.0
    fault_now = 0
    if not ok_set:
        fault_now = FAULT_BAD_SETTINGS
    tach_ok = tach_state == TACH_LOCKED
    if ok_set and algo == ALGO_FXLMS and m[S + SET_PATH_MODEL] == PATH_FIR and int(m[P + 1]) == 0:
        # the FIR model was asked for but the loaded table has none
        ok_set = False
        fault_now = FAULT_BAD_SETTINGS
    if en and not tach_ok and fault_now == 0 and tach_state != TACH_ACQUIRING:
        fault_now = FAULT_TACH_IMPLAUSIBLE if tach_state == TACH_IMPLAUSIBLE else FAULT_TACH_LOST
    if not ok_set:
        # fall back to the defaults for the output stage: the correction fades out bumplessly
        clamp_v = _DEF_CLAMP
        slew_step = _DEF_SLEW * dt
        fade_step = dt / _DEF_FADE
        mu = 0.0
        leak = 0.0
        hmask = 1
    else:
        clamp_v = m[S + SET_CLAMP_V]
        slew_step = m[S + SET_SLEW_V_PER_S] * dt
        fade_step = 1.0 if m[S + SET_FADE_S] <= dt else dt / m[S + SET_FADE_S]
        mu = m[S + SET_MU]
        leak = m[S + SET_LEAK]
        hmask = int(m[S + SET_HARMONICS])
    keep = 1.0 - leak
    normalise = m[S + SET_NORMALISE] > 0.5
    f1 = omega / (2.0 * math.pi)
    if algo != ALGO_PAPER and m[S + SET_MU_PER_REV] > 0.0:
        # the same noise averaging per revolution at low speed (eq. 12 itself keeps its μ)
        mr = m[S + SET_MU_PER_REV] * f1 * dt
        if mr < mu:
            mu = mr
    k1 = _lowest_harmonic(hmask)
    sched_mimo = -1.0     # the schedule's plane form (−1: no schedule, SET_MIMO as set)
    pa = a + 2 if a < 2 else a - 2
    if algo == ALGO_SYNC and ok_set and m[S + SET_CONVERGE_S] > 0.0:
        fs1 = k1 * f1
        coupled = m[SP + SET_ENABLE] > 0.5 and int(m[SP + SET_ALGORITHM]) == ALGO_SYNC \
            and _force_error(m, SP, AP) == force and int(m[SP + SET_HARMONICS]) == hmask
        key = m[G + G_PATHVER] * 4.0 + (2.0 if coupled else 0.0) + float(mode) \
            + m[S + SET_CONVERGE_S] * 1e6 + m[S + SET_FADE_S] * 1e3
        if abs(m[A + _SC_F] - fs1) > GAIN_REUSE_REL * fs1 or m[A + _SC_KEY] != key:
            s11r, s11i = gain_at(m, P, mode, a, a, fs1)
            s12r, s12i = gain_at(m, P, mode, a, pa, fs1)
            s21r, s21i = gain_at(m, P, mode, pa, a, fs1)
            s22r, s22i = gain_at(m, P, mode, pa, pa, fs1)
            smu, smimo = schedule_mu(s11r, s11i, s12r, s12i, s21r, s21i, s22r, s22i, coupled,
                                     m[S + SET_CONVERGE_S], m[S + SET_FADE_S], dt)
            m[A + _SC_F] = fs1
            m[A + _SC_KEY] = key
            m[A + _SC_MU] = smu
            m[A + _SC_MIMO] = 1.0 if smimo else 0.0
        mu = m[A + _SC_MU]
        sched_mimo = m[A + _SC_MIMO]
        if m[A + _LOCK_S] > LOCK_HOLD_S:
            mu *= LOCKED_MU     # converged: a quieter step (the ramp is fed forward)

    # model gain at the (lowest) cancelled harmonic, for status and fx/sync
    fk1 = k1 * f1
    # re-read the table only when the speed moved by more than GAIN_REUSE_REL (the path gain
    # changes by far less than its own uncertainty over 0.1 % of frequency; the tach estimate
    # jitters every tick, so an exact-equality cache would re-read it every tick)
    if abs(m[A + _GC_F] - fk1) > GAIN_REUSE_REL * fk1 or m[A + _GC_MODE] != mode \
            or m[A + _GC_VER] != m[G + G_PATHVER]:
        g_re, g_im = gain_at(m, P, mode, a, a, fk1)
        m[A + _GC_F] = fk1
        m[A + _GC_MODE] = mode
        m[A + _GC_VER] = m[G + G_PATHVER]
        m[A + _GC_RE] = g_re
        m[A + _GC_IM] = g_im
    else:
        g_re = m[A + _GC_RE]
        g_im = m[A + _GC_IM]
    m[A + ST_PATH_RE] = g_re
    m[A + ST_PATH_IM] = g_im
    if m[S + SET_ERROR] == 2.0 and m[A + _MODE_T] < AUTO_SOFT_S and m[A + ST_MODE] != MODE_LIMIT:
        mu *= AUTO_SOFT_MU    # just after an auto mode change: a soft transition
    m[A + ST_MU] = mu

    running = en and m[A + _LATCH] == 0.0 and fault_now == 0 and tach_ok and m[G + G_HOLD] == 0.0
    gain = K.fade_gain(m[A + ST_FADE], running, fade_step)
    m[A + ST_FADE] = gain
    adapting = running and gain >= 1.0 and math.isfinite(e) and m[A + _SH_K] == 0.0

    # ---- reference and output -----------------------------------------------------------
    y = 0.0
    wn2 = 0.0
    sat_now = False
    if algo != ALGO_SYNC:
        ref = int(m[S + SET_REFERENCE])
        x = 0.0
        if ref == REF_PULSE:
            x = pulse
        elif ref == REF_PULSE_ZERO_MEAN:
            spr = 2.0 * math.pi / (omega * dt) if omega > 0.0 else 0.0
            x = pulse - (1.0 / spr if spr > 1.0 else 0.0)
        else:
            for k in range(1, MAX_HARMONICS + 1):
                if (hmask >> (k - 1)) & 1:
                    x += m[G + G_SIN + k - 1]
        wo = A + _W0
        xo = wo + taps
        if algo == ALGO_PAPER:
            pos = _push_pow(m, A, xo, int(m[A + _POS]), taps, x)
        else:
            pos = K.push(m, xo, int(m[A + _POS]), taps, x)
        m[A + _POS] = pos
        y = K.fir_output(m, wo, m, xo + pos, taps)
        ub = xo + pos        # where the update's reference vector starts
        if algo == ALGO_FXLMS:
            ro = wo + 5 * taps
            rpos = K.push(m, ro, int(m[A + _RPOS]), RH_N, x)
            m[A + _RPOS] = rpos
            if m[S + SET_PATH_MODEL] == PATH_FIR:
                xf = 0.0
                nfir = int(m[P + 1])
                if nfir > RH_N:
                    nfir = RH_N
                for j in range(nfir):
                    xf += fir_tap(m, P, mode, a, j) * m[ro + rpos + j]
            else:
                wt = omega * k1 * dt
                if abs(wt - m[A + _FX_WT]) > GAIN_REUSE_REL * wt or m[A + _FX_GR] != g_re or m[A + _FX_GI] != g_im:
                    # speed or model gain moved: re-derive the two-tap filter (else reuse it)
                    q = K.quarter_period_delay(wt, RH_N - 1)
                    ca, cb = K.two_tap_from_gain(g_re, g_im, wt, q)
                    m[A + _FX_WT] = wt
                    m[A + _FX_GR] = g_re
                    m[A + _FX_GI] = g_im
                    m[A + _FX_Q] = q
                    m[A + _FX_A] = ca
                    m[A + _FX_B] = cb
                q = int(m[A + _FX_Q])
                xf = m[A + _FX_A] * m[ro + rpos] + m[A + _FX_B] * m[ro + rpos + q]
            fo = wo + 3 * taps
            fpos = _push_pow(m, A, fo, int(m[A + _FPOS]), taps, xf)
            m[A + _FPOS] = fpos
            ub = fo + fpos
        sat_now = abs(y) >= clamp_v
        if adapting:
            step = mu
            if normalise:
                # NLMS: the window's power, kept running by the pushes and summed exactly every
                # UPOW_EXACT_TICKS ticks and whenever the tracked buffer changed (algorithm)
                k = m[A + _UPOW_K] + 1.0
                px = m[A + _UPOW]
                if k >= UPOW_EXACT_TICKS or px < 0.0 or m[A + _UPOW_ALGO] != algo + 1.0:
                    px = K.window_power(m, ub, taps)
                    m[A + _UPOW] = px
                    m[A + _UPOW_ALGO] = algo + 1.0
                    k = 0.0
                m[A + _UPOW_K] = k
                step = mu / (m[S + SET_NLMS_EPS] + px)
            # anti-windup: at the clamp, skip an update that would push |y| further out
            dy = 0.0
            if sat_now:
                for i in range(taps):
                    dy += m[xo + pos + i] * m[ub + i]
                dy *= -step * e
            if sat_now and dy * y > 0.0:
                for i in range(taps):
                    wn2 += m[wo + i] * m[wo + i]
            else:
                wn2 = K.lms_update(m, wo, m, ub, taps, step * e, keep)
        else:
            for i in range(taps):
                wn2 += m[wo + i] * m[wo + i]
    else:
        so = A + _W0 + 5 * taps + 2 * RH_N
        mimo = (m[S + SET_MIMO] == 1.0 if sched_mimo < 0.0 else sched_mimo == 1.0) and m[SP + SET_ENABLE] > 0.5 and int(m[SP + SET_ALGORITHM]) == ALGO_SYNC \
            and _force_error(m, SP, AP) == force and int(m[SP + SET_HARMONICS]) == hmask
        ep = m[AP + _E]
        if not math.isfinite(ep):
            mimo = False
        if adapting and (hmask & 1) and not force and m[S + SET_CONVERGE_S] > 0.0:
            # the optimum 1× weight grows as ω² along a speed ramp: carry it forward
            _ramp_feedforward(m, so, omega, m[G + _TACH_ACCEL], dt)
        amp = 0.0
        for k in range(1, MAX_HARMONICS + 1):
            if not ((hmask >> (k - 1)) & 1):
                continue
            c = m[G + G_COS + k - 1]
            sn = m[G + G_SIN + k - 1]
            wr = m[so + 2 * (k - 1)]
            wi = m[so + 2 * (k - 1) + 1]
            y += K.sync_output(wr, wi, c, sn)
            if adapting:
                fk = k * f1
                if k == k1:
                    gr, gi = g_re, g_im
                else:
                    gr, gi = gain_at(m, P, mode, a, a, fk)
                # per-harmonic step: no harmonic's correction gain μ_k·|H_k| exceeds the lowest
                # harmonic's μ·|H_k1| (with H = 1/Ĝ: μ_k = μ·|Ĝ(kΩ)|/|Ĝ(k1Ω)| where the path is
                # weaker).  The notch's out-of-band loop gain grows with μ|H|; a 1/Ĝ step at 2×
                # (|Ĝ| 6.6× below 1×'s at 12,000 rpm) drove the bearings' in-phase mode near
                # 110 Hz unstable (docs/lms.md, "Harmonics")
                muk = mu
                if k != k1:
                    hkr, hki = K.phase_correction(gr, gi, normalise)
                    h1r_, h1i_ = K.phase_correction(g_re, g_im, normalise)
                    nk = _hyp(hkr, hki)
                    n1 = _hyp(h1r_, h1i_)
                    if nk > n1:
                        muk = mu * n1 / nk
                above = fk > HARMONIC_MAX_FRAC / dt
                if mimo:
                    # ΔW = -μ [H E]_a with H = Ĝ⁻¹ (normalise) or Ĝᴴ over the plane's 2×2 matrix
                    g12r, g12i = gain_at(m, P, mode, a, pa, fk)
                    g21r, g21i = gain_at(m, P, mode, pa, a, fk)
                    g22r, g22i = gain_at(m, P, mode, pa, pa, fk)
                    if normalise:
                        dr = gr * g22r - gi * g22i - (g12r * g21r - g12i * g21i)
                        di = gr * g22i + gi * g22r - (g12r * g21i + g12i * g21r)
                        d2 = dr * dr + di * di
                        if d2 > 1e-30:
                            # row a of the inverse: [g22, -g12] / det
                            h1r = (g22r * dr + g22i * di) / d2
                            h1i = (g22i * dr - g22r * di) / d2
                            h2r = (-g12r * dr - g12i * di) / d2
                            h2i = (-g12i * dr + g12r * di) / d2
                        else:
                            h1r, h1i = K.phase_correction(gr, gi, True)
                            h2r, h2i = 0.0, 0.0
                    else:
                        # row a of Ĝᴴ: conj(G_aa), conj(G_pa)
                        h1r, h1i = gr, -gi
                        h2r, h2i = g21r, -g21i
                    wr, wi = K.sync_update(wr, wi, e, c, sn, h1r, h1i, muk, keep)
                    wr, wi = K.sync_update(wr, wi, ep, c, sn, h2r, h2i, muk, 1.0)
                else:
                    hr, hi = K.phase_correction(gr, gi, normalise)
                    wr, wi = K.sync_update(wr, wi, e, c, sn, hr, hi, muk, keep)
                if above:
                    # above HARMONIC_MAX_FRAC·fs: not adapted, the weight decays (no aliased output)
                    wr = m[so + 2 * (k - 1)] * (1.0 - mu)
                    wi = m[so + 2 * (k - 1) + 1] * (1.0 - mu)
                m[so + 2 * (k - 1)] = wr
                m[so + 2 * (k - 1) + 1] = wi
            amp += _hyp(wr, wi)
        # saturation: project the weights so the output amplitude stays within the clamp
        if amp >= clamp_v * (1.0 - 1e-3) and math.isfinite(amp):
            sat_now = True
            if adapting and amp > clamp_v:
                sc = clamp_v / amp
                for i in range(2 * MAX_HARMONICS):
                    m[so + i] *= sc
        for i in range(2 * MAX_HARMONICS):
            wn2 += m[so + i] * m[so + i]

    # ---- guard ------------------------------------------------------------------------------
    wn = math.sqrt(wn2)
    m[A + ST_WEIGHT_NORM] = wn
    if en and m[A + _LATCH] == 0.0 and ok_set:
        if not (math.isfinite(wn) and math.isfinite(y)):
            m[A + _LATCH] = FAULT_NONFINITE_STATE
        elif running and _over_limit(m, S, A):
            m[A + _LATCH] = FAULT_DISPLACEMENT_LIMIT
        elif running and m[A + _STUCK] * dt >= STUCK_S:
            m[A + _LATCH] = FAULT_SENSOR_STUCK
        elif wn > m[S + SET_WEIGHT_LIMIT]:
            m[A + _LATCH] = FAULT_WEIGHT_LIMIT
        elif running and m[A + _BASE_OK] != 0.0 and \
                m[A + _PFAST] > m[S + SET_GROWTH_LIMIT] * m[S + SET_GROWTH_LIMIT] * \
                max(m[A + _PBASE], GROWTH_FLOOR_V * GROWTH_FLOOR_V):
            m[A + _LATCH] = FAULT_ERROR_GROWTH
    m[A + _CLAMPFRAC] += (dt / 0.05) * ((1.0 if sat_now else 0.0) - m[A + _CLAMPFRAC])
    saturated = running and m[A + _CLAMPFRAC] > SAT_FRAC
    if saturated:
        m[A + ST_SAT_S] += dt
        if m[S + SET_SAT_FAULT_S] > 0.0 and m[A + ST_SAT_S] > m[S + SET_SAT_FAULT_S] and m[A + _LATCH] == 0.0:
            m[A + _LATCH] = FAULT_SATURATION_TIMEOUT
    else:
        m[A + ST_SAT_S] = 0.0

    # ---- output stage -----------------------------------------------------------------------
    if math.isfinite(y):
        m[A + _YHOLD] = y
    else:
        y = m[A + _YHOLD]
    if m[A + _LATCH] != 0.0 and running:
        # tripped this tick: start fading now
        gain = K.fade_gain(gain, False, fade_step)
        m[A + ST_FADE] = gain
    o = K.output_stage(y, m[A + _OUT], gain, clamp_v, slew_step)
    m[A + _OUT] = o
    m[A + ST_CORRECTION_V] = o
    if m[G + G_LOOKAHEAD] != 0.0:
        _ahead(m, a, S, A, G, algo, hmask, taps, running and m[A + _LATCH] == 0.0, gain, fade_step,
               clamp_v, slew_step, o, omega, dt)

    # ---- state ------------------------------------------------------------------------------
    latch = m[A + _LATCH]
    if en:
        m[A + ST_ON_S] += dt
    fault = latch if latch != 0.0 else float(fault_now)
    m[A + ST_FAULT] = fault if en or latch != 0.0 else 0.0
    m[A + ST_ADAPTING] = 1.0 if (adapting and latch == 0.0) else 0.0
    r = m[A + ST_RUNOUT_V]
    m[A + _ASLOW] += (dt / TAU_LOCK_S) * (r - m[A + _ASLOW])
    if adapting and (abs(r - m[A + _ASLOW]) <= LOCK_TOL * m[A + _ASLOW] or r < LOCK_FLOOR_V):
        m[A + _LOCK_S] += dt
    else:
        m[A + _LOCK_S] = 0.0
    if en and fault != 0.0:
        state = STATE_FAULTED
    elif not en:
        state = STATE_IDLE
    elif m[A + _SH_T] > 0.0:
        state = STATE_RECONVERGING    # for SHED_EVENT_S, also in mode limit (ST_MODE still says
    elif m[A + ST_MODE] == MODE_LIMIT:  # limit): the daemon counts the entries into this state
        state = STATE_ORBIT_LIMIT
    elif saturated:
        state = STATE_SATURATED
    elif m[A + _LOCK_S] > LOCK_HOLD_S:
        state = STATE_LOCKED
    else:
        state = STATE_CONVERGING
    m[A + ST_STATE] = state
    return o


@njit(cache=True)
def _shed_armed(m, S, A, G, tach_ok):
    """The re-convergence detector runs on this axis: sync with the convergence schedule
    (converge_s > 0), 1× in the mask, enabled, valid, not faulted, faded in, on ≥ SHED_ARM_S,
    tach locked, no link hold."""
    return (tach_ok and m[S + SET_ENABLE] > 0.5 and int(m[S + SET_ALGORITHM]) == ALGO_SYNC
            and m[A + _SET_OK] != 0.0 and m[A + _LATCH] == 0.0 and m[S + SET_CONVERGE_S] > 0.0
            and (int(m[S + SET_HARMONICS]) & 1) == 1 and m[A + ST_FADE] >= 1.0
            and m[A + ST_ON_S] >= SHED_ARM_S and m[G + G_HOLD] == 0.0)


@njit(cache=True)
def _shed_step(m, A, taps, clamp_v, dr, di):
    """Add ``dr + j·di`` to the 1× sync weight of the axis at ``A``, then project the weights
    into the clamp (Σ|W_k| ≤ clamp_v) as the saturation rule does (RT-safe)."""
    if not (math.isfinite(dr) and math.isfinite(di)):
        return
    so = A + _W0 + 5 * taps + 2 * RH_N
    m[so] += dr
    m[so + 1] += di
    amp = 0.0
    for k in range(MAX_HARMONICS):
        amp += _hyp(m[so + 2 * k], m[so + 2 * k + 1])
    if amp > clamp_v:
        sc = clamp_v / amp
        for i in range(2 * MAX_HARMONICS):
            m[so + i] *= sc


@njit(cache=True)
def _shed_tick(m, n, O_S, O_A, axl, G, P, taps, tach_ok, c, sn, omega, dt):
    """Re-convergence after a sudden imbalance change (mass shed, tool change; RT-safe).

    Between the first pass (errors) and the second (updates): a per-sample innovation test on
    every armed axis (:func:`_shed_armed`): the error's AC part beyond SHED_K × its running rms
    and SHED_FLOOR_V on SHED_TICKS ticks in a row is an *event* (not a fault) on every armed
    axis at once: the state shows RECONVERGING for SHED_EVENT_S, the count goes up, the
    displacement guard widens (:func:`_over_limit`), adaptation freezes while the new 1× error
    phasor E = mean(2·e·e^{−jθ}) is measured over whole revolutions spanning SHED_BLOCK_S, and
    then the 1× weights take one full Newton step ΔW = −Ĝ⁻¹E: the plane's 2×2 inverse from the
    table where both axes of the plane measured, else −E/Ĝ_aa.  The LMS then goes on as before.
    With error = auto the block measures the error in use (its mode's table gives Ĝ); a block
    during which the mode changes (only the urgent force → limit change can: the others wait for
    the block, :func:`_auto_modes`) is dropped without a step.
    """
    trigger = False
    for a in range(n):
        S = O_S + a * N_SETTINGS
        A = O_A + a * axl
        if m[A + _SH_T] > 0.0:
            m[A + _SH_T] = max(0.0, m[A + _SH_T] - dt)
        if not _shed_armed(m, S, A, G, tach_ok):
            m[A + _SH_OVER] = 0.0
            m[A + _SH_K] = 0.0
            continue
        if m[A + _SH_K] == 0.0 and m[A + _SH_T] <= 0.0:
            x = abs(m[A + _EAC])
            if x > SHED_K * math.sqrt(m[A + _PSLOW]) and x > SHED_FLOOR_V:
                m[A + _SH_OVER] += 1.0
            else:
                m[A + _SH_OVER] = 0.0
            if m[A + _SH_OVER] >= SHED_TICKS:
                trigger = True
    if trigger and omega > 0.0:
        spr = 2.0 * math.pi / (omega * dt)           # samples per revolution
        revs = math.ceil(SHED_BLOCK_S / (spr * dt))
        nb = float(max(4, int(round(revs * spr))))
        for a in range(n):
            S = O_S + a * N_SETTINGS
            A = O_A + a * axl
            if _shed_armed(m, S, A, G, tach_ok) and m[A + _SH_K] == 0.0 and m[A + _SH_T] <= 0.0:
                m[A + _SH_K] = nb
                m[A + _SH_N] = nb
                m[A + _SH_ER] = 0.0
                m[A + _SH_EI] = 0.0
                m[A + _SH_T] = SHED_EVENT_S
                m[A + _SH_COUNT] += 1.0
                m[A + _SH_OVER] = 0.0
                m[A + _SH_MODE] = 1.0 if _force_error(m, S, A) else 0.0
    f1 = omega / (2.0 * math.pi)
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] > 0.0 and (1.0 if _force_error(m, O_S + a * N_SETTINGS, A) else 0.0) \
                != m[A + _SH_MODE]:
            m[A + _SH_K] = 0.0       # error = auto changed the error signal mid-block: no step
        if m[A + _SH_K] > 0.0:
            # Hann window over the block: the ring of the rigid modes (tens of Hz from 1×)
            # that the force step starts leaks ~40 dB less into the 1× phasor than a flat block
            nb = m[A + _SH_N]
            w = 1.0 - math.cos(2.0 * math.pi * (nb - m[A + _SH_K] + 0.5) / nb)
            e = m[A + _EAC] * w
            m[A + _SH_ER] += 2.0 * e * c
            m[A + _SH_EI] -= 2.0 * e * sn
            m[A + _SH_K] -= 1.0
            if m[A + _SH_K] == 0.0:
                m[A + _SH_K] = -1.0                  # measured this tick: step below
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] != -1.0:
            continue
        S = O_S + a * N_SETTINGS
        mode = int(m[A + _SH_MODE])              # the error the block measured (auto: its mode)
        ea = complex(m[A + _SH_ER], m[A + _SH_EI]) / m[A + _SH_N]
        p = a + 2 if a < 2 else a - 2
        AP = O_A + p * axl
        r, i = gain_at(m, P, mode, a, a, f1)
        gaa = complex(r, i)
        dw = 0j
        done = False
        if p < n and (m[AP + _SH_K] == -1.0 or m[AP + _SH_K] == -2.0) \
                and m[AP + _SH_MODE] == m[A + _SH_MODE]:
            ep = complex(m[AP + _SH_ER], m[AP + _SH_EI]) / m[AP + _SH_N]
            r, i = gain_at(m, P, mode, a, p, f1)
            gap = complex(r, i)
            r, i = gain_at(m, P, mode, p, a, f1)
            gpa = complex(r, i)
            r, i = gain_at(m, P, mode, p, p, f1)
            gpp = complex(r, i)
            det = gaa * gpp - gap * gpa
            if abs(det) > 1e-15:
                dw = -(gpp * ea - gap * ep) / det
                done = True
        if not done and abs(gaa) > 1e-15:
            dw = -ea / gaa
        m[A + _SH_K] = -2.0                          # stepped (the partner reads E until the end)
        clamp_v = m[S + SET_CLAMP_V]
        _shed_step(m, A, taps, clamp_v, dw.real, dw.imag)
    for a in range(n):
        A = O_A + a * axl
        if m[A + _SH_K] == -2.0:
            m[A + _SH_K] = 0.0


@njit(cache=True)
def _hyp(x, y):
    return math.sqrt(x * x + y * y)


@njit(cache=True)
def _bank_tick(m, sample, out):
    """One tick of the whole bank held in the flat block ``m`` (RT-safe: no allocation).

    ``m`` = header (offsets), settings rows, per-axis state rows, globals ``g`` (tach state,
    trig table), secondary-path table; every access is an offset into it, so one call costs
    one dispatch of three arrays and no view construction.
    """
    n = int(m[_M_N])
    axl = int(m[_M_AXLEN])
    O_S = int(m[_M_OSET])
    O_A = int(m[_M_OAX])
    G = int(m[_M_OG])
    P = int(m[_M_OPATH])
    dt = m[G + C_DT]
    taps = int(m[G + G_TAPS])
    tach_tick(m, G, sample[TACH], sample[TACH_EDGE_AGE], sample[TACH_EDGES])
    tstate = int(m[G + TS_STATE])
    theta = m[G + TS_ANGLE]
    omega = m[G + TS_OMEGA]
    pulse = m[G + TS_PULSE]
    tach_ok = tstate == TACH_LOCKED
    c1 = math.cos(theta)
    s1 = math.sin(theta)
    r1 = math.cos(omega * dt)
    q1 = math.sin(omega * dt)
    ck = c1
    sk = s1
    rk = r1
    qk = q1
    for k in range(MAX_HARMONICS):
        m[G + G_COS + k] = ck
        m[G + G_SIN + k] = sk
        m[G + G_RCOS + k] = rk
        m[G + G_RSIN + k] = qk
        ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
        rk, qk = rk * r1 - qk * q1, qk * r1 + rk * q1
    if m[G + G_LOOKAHEAD] != 0.0:
        # the lead of this tick's rows: 1, or with a horizon H > AHEAD H − 3 on odd ticks
        hz = int(m[G + G_HORIZON])
        lead = 1
        if hz > AHEAD and (int(m[G + G_TICKS]) & 1) == 1:
            lead = hz - AHEAD + 1
            _lead_table(m, G, theta, omega, dt, lead)
        m[G + G_LEAD] = lead
    _auto_modes(m, n, axl, O_S, O_A, P, G, taps, omega, tach_ok, dt)
    for a in range(n):
        _axis_pre(m, O_S + a * N_SETTINGS, O_A + a * axl, sample[SENSOR + a], sample[CONTROL + a],
                  c1, s1, tach_ok, dt)
    _shed_tick(m, n, O_S, O_A, axl, G, P, taps, tach_ok, c1, s1, omega, dt)
    for a in range(n):
        p = a + 2 if a < 2 else a - 2
        if p >= n:
            p = a
        out[a] = _axis_main(m, a, O_S + a * N_SETTINGS, O_A + a * axl, O_S + p * N_SETTINGS,
                            O_A + p * axl, P, G, taps, tstate, omega, pulse, dt)
    m[G + G_ROT] = r1 if (tach_ok and m[G + G_LOOKAHEAD] != 0.0) else math.nan
    m[G + G_TICKS] += 1.0


@njit(cache=True)
def _bank_step(m):
    """:func:`_bank_tick` on the block's own sample buffer and output (RT-safe).  One array
    argument instead of three: each array argument costs the numba dispatcher ~0.15 µs per call,
    about a sixth of a whole four-axis tick."""
    o = int(m[_M_OIO])
    _bank_tick(m, m[o:o + SAMPLE_LEN], m[o + SAMPLE_LEN:o + SAMPLE_LEN + N_AXES])


@njit(cache=True)
def _bank_apply(m, new):
    """Copy a settings block in and validate each row once (RT-safe)."""
    n = int(m[_M_N])
    axl = int(m[_M_AXLEN])
    O_S = int(m[_M_OSET])
    O_A = int(m[_M_OAX])
    for a in range(n):
        for c in range(N_SETTINGS):
            m[O_S + a * N_SETTINGS + c] = new[a, c]
        m[O_A + a * axl + _SET_OK] = 1.0 if _settings_ok(m, O_S + a * N_SETTINGS) else 0.0


@njit(cache=True)
def _bank_reset(m, axis):
    n = int(m[_M_N])
    axl = int(m[_M_AXLEN])
    O_A = int(m[_M_OAX])
    for a in range(n):
        if axis < 0 or a == axis:
            _axis_reset(m, O_A + a * axl, axl)


class Bank:
    """Four adaptive balancing channels (1x, 1y, 2x, 2y) stepped together.

    Construction allocates everything (not RT).  ``tick``, ``apply`` and ``reset`` are RT-safe.

    Parameters: ``fs`` sample rate (Hz), ``taps`` FIR length for the paper/fxlms algorithms,
    ``n_axes`` (4), ``path`` a :class:`~lms_core.path.SecondaryPath`, a JSON file name, or None
    for the shipped default; ``rpm_min``/``rpm_max`` plausible speed range; ``settings`` an
    initial block (default :data:`DEFAULT_SETTINGS` on every axis).
    """

    def __init__(self, fs: float = 2000.0, taps: int = 20, n_axes: int = N_AXES, path=None,
                 rpm_min: float = 300.0, rpm_max: float = 60000.0, settings=None, **tach_config):
        if not (isinstance(fs, (int, float)) and math.isfinite(fs) and fs > 0):
            raise ValueError(f"Bank: fs must be a finite number > 0 (Hz), got {fs!r}")
        if not (isinstance(taps, (int, np.integer)) and 1 <= taps <= 4096):
            raise ValueError(f"Bank: taps must be an integer in 1..4096, got {taps!r}")
        if not (isinstance(n_axes, (int, np.integer)) and 1 <= n_axes <= N_AXES):
            raise ValueError(f"Bank: n_axes must be an integer in 1..{N_AXES}, got {n_axes!r}")
        self.fs = float(fs)
        self.taps = int(taps)
        self.n_axes = int(n_axes)
        if path is None:
            path = SecondaryPath.default()
        elif not isinstance(path, SecondaryPath):
            path = SecondaryPath.load(path)
        axl = ax_len(self.taps)
        n = self.n_axes
        o_set = _M_HDR
        o_ax = o_set + n * N_SETTINGS
        o_g = o_ax + n * axl
        o_path = o_g + G_LEN
        plen = flat_len(MAX_PATH_FREQS, MAX_FIR)
        o_io = o_path + plen
        #: the one flat float64 block the jitted tick works on (views below alias it)
        self._mem = np.zeros(o_io + SAMPLE_LEN + N_AXES, dtype=np.float64)
        m = self._mem
        m[_M_OIO] = o_io
        m[_M_N] = n
        m[_M_AXLEN] = axl
        m[_M_OSET] = o_set
        m[_M_OAX] = o_ax
        m[_M_OG] = o_g
        m[_M_OPATH] = o_path
        #: float64[n_axes, N_SETTINGS] (write through :meth:`apply`)
        self.settings = m[o_set:o_ax].reshape(n, N_SETTINGS)
        self._ax = m[o_ax:o_g].reshape(n, axl)
        self._g = m[o_g:o_path]
        self._path_region = m[o_path:o_io]
        #: float64[SAMPLE_LEN] view: the sample buffer :meth:`step` reads (a driver can read
        #: straight into it) and float64[4] view: the output :meth:`step` writes
        self.sample = m[o_io:o_io + SAMPLE_LEN]
        self.sample[:] = new_sample()
        self.out = m[o_io + SAMPLE_LEN:o_io + SAMPLE_LEN + N_AXES]
        self._g[:TACH_LEN] = new_tach_state(fs, rpm_min=rpm_min, rpm_max=rpm_max, **tach_config)
        self._g[G_TAPS] = self.taps
        self.load_path(path)
        self.apply(np.tile(DEFAULT_SETTINGS, (n, 1)))
        if settings is not None:
            self.apply(np.asarray(settings, dtype=np.float64))
        #: float64[n_axes, N_STATUS] view (read-only by convention)
        self.status = self._ax[:, :N_STATUS]
        #: float64[N_TACH_STATUS] view (read-only by convention)
        self.tach_status = self._g[:N_TACH_STATUS]
        #: float64[AHEAD, 4] view: row j = the output predicted for the period after this
        #: tick's by lead+j periods (what ``tick`` would write then with the weights and speed
        #: of now); NaN for axes the bank does not have.  Refreshed by every ``tick``; the
        #: daemon sends it with the command (``Driver.write(out, ahead)``).  Read-only by
        #: convention.
        self.ahead = self._g[G_AHEAD:G_AHEAD + AHEAD * N_AXES].reshape(AHEAD, N_AXES)
        #: float64[1] view: the lead of the rows now in :attr:`ahead` (row j is for the period
        #: that starts at sample n + lead + j): 1 with the default horizon; with
        #: :meth:`set_horizon` (H > AHEAD) 1 on even ticks and H − 3 on odd ones.  Sent with the
        #: command (protocol v3 ``lead``).  Read-only by convention.
        self.lead = self._g[G_LEAD:G_LEAD + 1]
        self._g[G_HORIZON] = AHEAD
        #: float64[1] view: cos(ω·dt), the 1× tone's rotation over one period, while the tach is
        #: locked (NaN otherwise or with the look-ahead off).  Sent with the command (``rot``)
        #: so the board can continue the correction past the look-ahead and fade it out along
        #: that continuation on a watchdog trip (docs/protocol.md).  Read-only by convention.
        self.rot = self._g[G_ROT:G_ROT + 1]
        self.set_lookahead(True)
        # bound fast paths: one C-level partial call into the jitted tick (3 arguments), and
        # the in-block form the hard loop uses (1 argument: ~0.3 µs less dispatch per tick)
        self.tick = functools.partial(_bank_tick, self._mem)
        self.step = functools.partial(_bank_step, self._mem)

    def tick(self, sample, out):  # noqa: F811 - replaced per instance by a partial (same contract)
        """RT-safe: process one sample (``drivers.sample`` layout) and write ``out[:n_axes]`` volts."""
        _bank_tick(self._mem, sample, out)

    def step(self):  # noqa: F811 - replaced per instance by a partial (same contract)
        """RT-safe: ``tick(self.sample, self.out)`` — the same tick on the bank's own sample
        buffer and output, with one array argument less to dispatch twice (the hard loop's form:
        the driver reads into ``bank.sample``)."""
        _bank_step(self._mem)

    def apply(self, new_settings) -> None:
        """RT-safe (no allocation for a float64 array of the right shape): copy a settings block in.

        Each row is validated here (once, jitted); a row with an invalid value faults that axis
        with FAULT_BAD_SETTINGS (output faded to zero) until a valid block is applied.  Write
        settings only through ``apply`` (``bank.settings`` is for reading).  Use
        :func:`validate_settings` off the loop for a descriptive error.
        """
        a = new_settings
        if not (isinstance(a, np.ndarray) and a.shape == self.settings.shape):
            raise ValueError(f"Bank.apply: expected an array of shape {self.settings.shape}, "
                             f"got {getattr(a, 'shape', type(a).__name__)}")
        if a.dtype != np.float64:
            raise ValueError(f"Bank.apply: expected float64, got {a.dtype}")
        _bank_apply(self._mem, a)

    def reset(self, axis: int | None = None) -> None:
        """RT-safe: zero weights and histories and clear latched faults of one axis (or all)."""
        if axis is not None and not (0 <= int(axis) < self.n_axes):
            raise ValueError(f"Bank.reset: axis must be in 0..{self.n_axes - 1} or None, got {axis!r}")
        _bank_reset(self._mem, -1 if axis is None else int(axis))

    def set_lookahead(self, on: bool) -> None:
        """Not RT (call before the loop starts): compute :attr:`ahead` every tick (``on``, the
        default) or not (every row NaN = "no prediction": a board then holds the last command
        over a late period, as protocol v1 did).  Costs a few tenths of a µs per tick (four
        rows × four axes; ``make bench`` reports the tick with and without it); the in-process
        ``sim`` driver never has a late command, so the daemon switches it off there."""
        self._g[G_LOOKAHEAD] = 1.0 if on else 0.0
        self.ahead[:] = math.nan
        self.rot[0] = math.nan
        self.lead[0] = 1.0
        if on:
            self.ahead[:, :self.n_axes] = 0.0

    @property
    def lookahead(self) -> bool:
        return bool(self._g[G_LOOKAHEAD] != 0.0)

    def set_horizon(self, periods: int) -> None:
        """Not RT (call before the loop starts): predict over ``periods`` = H periods, AHEAD (4,
        the default) .. MAX_HORIZON (255).  H = 4: every tick's rows are for the periods
        n+1 .. n+4 (lead 1, as before the horizon existed).  H > 4: the lead alternates with
        the bank's tick count, 1 on even ticks and H − 3 on odd ticks (rows n+H−3 .. n+H), and
        :attr:`lead` says which.  A board that keeps the newest prediction per sample index
        then holds one for every period up to H − 1 (last command from an even tick) or H + 1
        (odd) past the last command it got: n+1 .. n+4 from the near rows, the rest from the far
        rows of the odd ticks before (made up to H ticks earlier).  Costs a cos and a sin per odd
        tick and the far rows' sums (``make bench``).  Resets the rows as :meth:`set_lookahead`
        does."""
        if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) \
                or not (AHEAD <= periods <= MAX_HORIZON):
            raise ValueError(f"Bank.set_horizon: periods must be an integer in {AHEAD}..{MAX_HORIZON} "
                             f"(sample periods the predictions cover), got {periods!r}")
        self._g[G_HORIZON] = int(periods)
        self.set_lookahead(self.lookahead)

    @property
    def horizon(self) -> int:
        """The periods the predictions cover (:meth:`set_horizon`; AHEAD = 4 by default)."""
        return int(self._g[G_HORIZON])

    def set_hold(self, on: bool) -> None:
        """RT-safe: hold every axis (``on``): adaptation frozen, the correction fading to zero
        over ``fade_s`` as on a fault, but no fault code; clearing it fades back in with the
        weights kept.  The daemon holds while the link is degraded."""
        self._g[G_HOLD] = 1.0 if on else 0.0

    @property
    def holding(self) -> bool:
        return bool(self._g[G_HOLD] != 0.0)

    def reset_tach(self) -> None:
        """RT-safe: forget the tach tracker's speed and phase."""
        tach_reset(self._g, 0)

    def load_path(self, path) -> None:
        """Not RT: replace the secondary-path model (a SecondaryPath, a JSON file name, or None
        for the shipped default).  Copied into the bank's fixed region (at most
        MAX_PATH_FREQS frequencies and MAX_FIR FIR taps)."""
        if path is None:
            path = SecondaryPath.default()
        elif not isinstance(path, SecondaryPath):
            path = SecondaryPath.load(path)
        if path.freq_hz.size > MAX_PATH_FREQS:
            raise ValueError(f"Bank.load_path: at most {MAX_PATH_FREQS} frequencies, got {path.freq_hz.size}")
        flat = path.to_flat()
        self._path_region[:flat.size] = flat
        self._mem[_M_PLEN] = flat.size
        self._g[G_PATHVER] += 1.0
        self.path_model = path

    # -- introspection (not RT) -----------------------------------------------------------------
    def reconverge_count(self, axis: int) -> int:
        """Re-convergence events (a sudden imbalance change detected) on ``axis`` since
        construction or its last reset (docs/lms.md, "After a mass shed")."""
        return int(self._ax[axis, _SH_COUNT])

    def state_name(self, axis: int) -> str:
        return STATE_NAMES[int(self.status[axis, ST_STATE])]

    def fault_name(self, axis: int):
        return FAULT_NAMES[int(self.status[axis, ST_FAULT])]

    def tach_state_name(self) -> str:
        return TACH_STATE_NAMES[int(self.tach_status[TS_STATE])]

    def warmup(self) -> None:
        """Not RT: compile and exercise every kernel path (all algorithms, references, error
        modes, MIMO, faults), then restore a fresh state with the current settings."""
        saved = self.settings.copy()
        horizon = self.horizon
        # both leads: 1 on even ticks, a far one on odd ticks (the far rows' code and scratch)
        self._g[G_HORIZON] = horizon if horizon > AHEAD else 40
        lookahead = self.lookahead
        self._g[G_LOOKAHEAD] = 1.0
        fs = self.fs
        sample = new_sample()
        out = np.zeros(N_AXES)
        rev = max(3, int(fs / 200.0))
        combos = []
        for algo in (ALGO_PAPER, ALGO_FXLMS, ALGO_SYNC):
            for ref in (REF_PULSE, REF_PULSE_ZERO_MEAN, REF_SINE):
                for err in (ERR_DISPLACEMENT, ERR_FORCE, ERR_AUTO):
                    for pm in (PATH_GAIN, PATH_FIR):
                        combos.append((algo, ref, err, pm))
        s = np.empty_like(self.settings)
        s[:] = DEFAULT_SETTINGS
        n = 0
        for algo, ref, err, pm in combos:
            s[:, SET_ENABLE] = 1.0
            s[:, SET_ALGORITHM] = algo
            s[:, SET_REFERENCE] = ref
            s[:, SET_ERROR] = err
            s[:, SET_PATH_MODEL] = pm
            s[:, SET_MIMO] = 1.0 if n % 2 else 0.0
            s[:, SET_HARMONICS] = 3.0
            s[:, SET_NORMALISE] = float(n % 2)
            self.apply(s)
            for _ in range(4 * rev):
                n += 1
                sample[TACH] = 5.0 if n % rev == 0 else 0.0
                sample[SENSOR:SENSOR + 4] = 0.01 * math.sin(2 * math.pi * n / rev)
                sample[CONTROL:CONTROL + 4] = 0.02 * math.cos(2 * math.pi * n / rev)
                self.tick(sample, out)
        self.sample[:] = sample
        self.step()
        sample[SENSOR] = math.nan
        self.tick(sample, out)
        s[:, SET_MU] = -1.0
        self.apply(s)
        self.tick(sample, out)
        self.reset()
        self.reset(0)
        self.reset_tach()
        self._ax[:] = 0.0
        self.sample[:] = new_sample()
        self.out[:] = 0.0
        self.set_hold(False)
        self._g[G_HORIZON] = horizon
        self.set_lookahead(lookahead)
        self.apply(saved)


def validate_settings(block) -> list[str]:
    """Not RT: human-readable problems with a settings block (empty list when valid)."""
    b = np.asarray(block, dtype=np.float64)
    problems = []
    if b.ndim != 2 or b.shape[1] != N_SETTINGS:
        return [f"settings must have shape (n_axes, {N_SETTINGS}), got {b.shape}"]
    for a in range(b.shape[0]):
        if not _settings_ok(b[a], 0):
            row = {SETTING_NAMES[i]: float(b[a, i]) for i in range(N_SETTINGS)}
            problems.append(f"axis {a}: invalid settings {row}")
    return problems
