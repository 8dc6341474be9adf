"""The bank's data contract: settings and status columns, their codes and defaults, and the
generated layout of the one flat float64 block the jitted tick works on.

Owns: every column and code of :mod:`lms_core.bank` (``SET_*``, ``ST_*``, ``ALGO_*``, ``REF_*``,
``ERR_*``, ``PATH_*``, ``MODE_*``, ``STATE_*``, ``FAULT_*`` and their ``*_NAMES``),
``DEFAULT_SETTINGS``, and the offsets of the block: the header (``_M_*``), the private per-axis
columns after the status (``_POS`` .. ``_W0``), the bank globals after the tach state
(``G_*``).  No offset is typed by hand: each region is declared as a list of fields in order
(:class:`Layout`), and the offsets are counted from that list at import, so that two fields
cannot share a slot and a field added in the middle moves the ones after it.  They are plain
``int`` module globals: numba freezes a global int into the machine code as a constant, so an
offset costs nothing at run time (``lms_core/__init__`` recompiles when this file changes).

May import: numpy, numba, :mod:`drivers.sample`, :mod:`lms_core.tach` (its state is the head of
the globals region).  Nothing else of ours; no jitted code lives here except the offset helpers.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from drivers.sample import N_AXES
from lms_core.tach import TACH_LEN


class Layout:
    """Fields laid out one after the other from ``start``: :meth:`field` returns the next free
    offset (a plain ``int``) and reserves ``width`` slots; :attr:`size` is the first offset after
    the last field.  Import time only."""

    def __init__(self, region: str, start: int = 0):
        self.region = region
        self.start = int(start)
        self.size = int(start)
        self.fields: dict[str, tuple[int, int]] = {}

    def field(self, name: str, width: int = 1) -> int:
        if name in self.fields:
            raise ValueError(f"{self.region}: field {name!r} declared twice")
        if not (isinstance(width, int) and width >= 1):
            raise ValueError(f"{self.region}: field {name!r} width must be an int >= 1, got {width!r}")
        off = self.size
        self.fields[name] = (off, width)
        self.size += width
        return off

    def names(self) -> tuple[str, ...]:
        return tuple(self.fields)


# --- settings columns (bank.settings[axis, SET_*]; the names are the config's keys) --------------
SETTINGS = Layout("settings")
SET_ENABLE = SETTINGS.field("enable")
SET_ALGORITHM = SETTINGS.field("algorithm")
SET_MU = SETTINGS.field("mu")
SET_LEAK = SETTINGS.field("leak")
SET_NORMALISE = SETTINGS.field("normalise")
SET_CLAMP_V = SETTINGS.field("clamp_v")
SET_SLEW_V_PER_S = SETTINGS.field("slew_v_per_s")
SET_REFERENCE = SETTINGS.field("reference")
SET_HARMONICS = SETTINGS.field("harmonics")
SET_ERROR = SETTINGS.field("error")
SET_FADE_S = SETTINGS.field("fade_s")
SET_GROWTH_LIMIT = SETTINGS.field("growth_limit")
SET_WEIGHT_LIMIT = SETTINGS.field("weight_limit")
SET_SAT_FAULT_S = SETTINGS.field("sat_fault_s")
SET_NLMS_EPS = SETTINGS.field("nlms_eps")
SET_PATH_MODEL = SETTINGS.field("path_model")
SET_ERROR_SCALE = SETTINGS.field("error_scale")
SET_MIMO = SETTINGS.field("mimo")
SET_MU_PER_REV = SETTINGS.field("mu_per_rev")
SET_DISP_LIMIT_V = SETTINGS.field("disp_limit_v")
SET_CONVERGE_S = SETTINGS.field("converge_s")
SET_ORBIT_LIMIT_V = SETTINGS.field("orbit_limit_v")
N_SETTINGS = SETTINGS.size
SETTING_NAMES = SETTINGS.names()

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

#: look-ahead depth: each tick the bank predicts its output for the next AHEAD periods
#: (``Bank.ahead``); the daemon sends them with the command so that the board has the right
#: correction for a period whose command is late (docs/protocol.md, "Look-ahead")
AHEAD = 4                 # the prediction code (bank_ahead) is unrolled for exactly four rows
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

# --- status columns (bank.status[axis, ST_*]) -------------------------------------------------
STATUS = Layout("status")
ST_STATE = STATUS.field("state")
ST_FAULT = STATUS.field("fault")
ST_WEIGHT_NORM = STATUS.field("weight_norm")
ST_RUNOUT_V = STATUS.field("runout_v")
ST_CORRECTION_V = STATUS.field("correction_v")
ST_DISP_RUNOUT_V = STATUS.field("disp_runout_v")
ST_FORCE_RUNOUT_V = STATUS.field("force_runout_v")
ST_BASELINE_RUNOUT_V = STATUS.field("baseline_runout_v")
ST_ERROR_RMS_V = STATUS.field("error_rms_v")
ST_FADE = STATUS.field("fade")
ST_SAT_S = STATUS.field("sat_s")
ST_ON_S = STATUS.field("on_s")
ST_PATH_RE = STATUS.field("path_re")
ST_PATH_IM = STATUS.field("path_im")
ST_ADAPTING = STATUS.field("adapting")
ST_MU = STATUS.field("mu")              # the step size in use (the schedule's when converge_s > 0; 0 while the settings are bad)
ST_MODE = STATUS.field("mode")          # the error in use: MODE_DISPLACEMENT, MODE_FORCE, MODE_LIMIT (error = auto)
ST_HEADROOM = STATUS.field("headroom")  # sync: 1 − (the 1× correction displacement mode needs)/clamp_v; < 0: it would saturate
ST_ORBIT_MARGIN = STATUS.field("orbit_margin")  # 1 − (1× sensor runout)/orbit_limit_v; < 0: past the limit
N_STATUS = STATUS.size

MODE_DISPLACEMENT = 0
MODE_FORCE = 1
MODE_LIMIT = 2        # auto: force mode would pass the orbit limit; displacement error at the clamp
MODE_NAMES = ("displacement", "force", "limit")

STATE_IDLE = 0
STATE_CONVERGING = 1
STATE_LOCKED = 2
STATE_SATURATED = 3
STATE_FAULTED = 4
STATE_RECONVERGING = 5  # a sudden imbalance change is being re-converged (bank_shed)
STATE_ORBIT_LIMIT = 6  # error = auto: the orbit reached orbit_limit_v with the actuator at its limit
STATE_TOUCHDOWN = 7  # in a re-convergence event the sensor went past disp_limit_v: the rotor rides the backup bearing
STATE_NAMES = ("idle", "converging", "locked", "saturated", "faulted", "reconverging", "orbit_limit",
               "touchdown")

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

# --- private per-axis state: the columns after the status, then the weights and histories ------
AXIS = Layout("axis state", N_STATUS)
_POS = AXIS.field("_POS")                # newest-sample index of the reference history
_FPOS = AXIS.field("_FPOS")              #   ... of the filtered-x history
_RPOS = AXIS.field("_RPOS")              #   ... of the raw reference history (fxlms path filter)
_DCS = AXIS.field("_DCS")                # DC trackers of the sensor and the control voltage
_DCF = AXIS.field("_DCF")
_PFAST = AXIS.field("_PFAST")            # error power: fast, slow, baseline (taken at enable)
_PSLOW = AXIS.field("_PSLOW")
_PBASE = AXIS.field("_PBASE")
_DSRE = AXIS.field("_DSRE")              # 1× demodulators: sensor (re, im), control voltage (re, im)
_DSIM = AXIS.field("_DSIM")
_DFRE = AXIS.field("_DFRE")
_DFIM = AXIS.field("_DFIM")
_ASLOW = AXIS.field("_ASLOW")            # slow runout average (lock test) and time locked
_LOCK_S = AXIS.field("_LOCK_S")
_EN_PREV = AXIS.field("_EN_PREV")        # enable at the previous tick (0→1 transition)
_LATCH = AXIS.field("_LATCH")            # latched fault code
_CLAMPFRAC = AXIS.field("_CLAMPFRAC")    # fraction of recent ticks at the clamp
_YHOLD = AXIS.field("_YHOLD")            # the last finite canceller output
_OUT = AXIS.field("_OUT")                # the output stage's last volts
_E = AXIS.field("_E")                    # error used by the update at this tick (for MIMO second pass)
_SEEN_S = AXIS.field("_SEEN_S")          # time the input monitors have run (baseline settled after 2·TAU_SLOW_S)
_BASE_OK = AXIS.field("_BASE_OK")        # 1 when the growth baseline is valid
_SET_OK = AXIS.field("_SET_OK")          # 1 when the settings row passed _settings_ok at the last apply
_DC0 = AXIS.field("_DC0")                # sensor DC at enable (centre of the displacement limit)
_OVER = AXIS.field("_OVER")              # consecutive ticks beyond the displacement limit
_VS = AXIS.field("_VS")                  # sensor volts this tick
_FX_WT = AXIS.field("_FX_WT")            # filtered-x two-tap filter cache: ωT, model gain, q, a, b
_FX_GR = AXIS.field("_FX_GR")
_FX_GI = AXIS.field("_FX_GI")
_FX_Q = AXIS.field("_FX_Q")
_FX_A = AXIS.field("_FX_A")
_FX_B = AXIS.field("_FX_B")
_GC_F = AXIS.field("_GC_F")              # cache of the model gain at the lowest harmonic: frequency,
_GC_MODE = AXIS.field("_GC_MODE")        #   mode, path version, value
_GC_VER = AXIS.field("_GC_VER")
_GC_RE = AXIS.field("_GC_RE")
_GC_IM = AXIS.field("_GC_IM")
_VPREV = AXIS.field("_VPREV")            # sensor volts at the previous tick (stuck-sensor test)
_STUCK = AXIS.field("_STUCK")            # consecutive ticks with a bit-identical sensor reading
_UPOW = AXIS.field("_UPOW")              # NLMS: running Σu² over the update's reference window (FIR modes)
_UPOW_K = AXIS.field("_UPOW_K")          # ticks since it was last summed exactly
_UPOW_ALGO = AXIS.field("_UPOW_ALGO")    # the algorithm whose buffer it tracks (+1; 0 = none yet)
_SC_F = AXIS.field("_SC_F")              # convergence schedule cache: frequency, key (path version,
_SC_KEY = AXIS.field("_SC_KEY")          #   converge_s, coupled), scheduled μ, 1 = plane inverse (mimo)
_SC_MU = AXIS.field("_SC_MU")
_SC_MIMO = AXIS.field("_SC_MIMO")
_AM_F = AXIS.field("_AM_F")              # automatic force mode: the 1× frequency of the cached gains,
_AM_VER = AXIS.field("_AM_VER")          #   the path version they came from,
_MODE_T = AXIS.field("_MODE_T")          #   time since the last mode change, s,
_AM_ORBF = AXIS.field("_AM_ORBF")        #   the displacement orbit force mode would leave (sensor V),
_AM_PSD = AXIS.field("_AM_PSD")          #   slow power of the sensor's and the control voltage's AC part
_AM_PSF = AXIS.field("_AM_PSF")          #   (the guard's baseline when the error signal changes),
_AM_NEED = AXIS.field("_AM_NEED")        #   the 1× correction displacement mode needs / clamp_v,
_AM_G = AXIS.field("_AM_G", 8)           #   this axis's row of its plane's table at 1×, displacement
                                         #   (own, partner) then force (own, partner), re/im each,
_AM_CONF = AXIS.field("_AM_CONF")        #   how long the bearing's change condition has held, s
_SH_OVER = AXIS.field("_SH_OVER")        # re-convergence (bank_shed): consecutive ticks of innovation over threshold,
_SH_K = AXIS.field("_SH_K")              #   block ticks left (0 = none), block length, block sums of 2e·e^{−jθ},
_SH_N = AXIS.field("_SH_N")              #   event time left (s; state RECONVERGING, widened displacement guard),
_SH_ER = AXIS.field("_SH_ER")            #   events counted since construction or reset (Bank.reconverge_count),
_SH_EI = AXIS.field("_SH_EI")            #   the error's AC part this tick, the error signal the block measures
_SH_T = AXIS.field("_SH_T")              #   (1 = control voltage: a block that sees an error = auto mode
_SH_COUNT = AXIS.field("_SH_COUNT")      #   change is dropped, its two signals are not one phasor)
_EAC = AXIS.field("_EAC")
_SH_MODE = AXIS.field("_SH_MODE")
_SH_AGE = AXIS.field("_SH_AGE")          # touchdown in an event (bank_shed): time since the event's detection, s,
_TD_NOW = AXIS.field("_TD_NOW")          #   1 on a tick with the sensor past disp_limit_v in the event,
_TD_S = AXIS.field("_TD_S")              #   touchdown hold left (s; state TOUCHDOWN), touchdowns counted
_TD_COUNT = AXIS.field("_TD_COUNT")      #   since construction or reset (Bank.touchdown_count),
_SH_TDN = AXIS.field("_SH_TDN")          #   the open block's touchdown ticks, 1 = the event's
_SH_RETRY = AXIS.field("_SH_RETRY")      #   block rode the backup bearing (measure again at
                                         #   lift-off; 2: meanwhile the weights on W = r·W₀,
                                         #   bank_shed._shed_contact, their own LMS frozen)
_SH_LIVE = AXIS.field("_SH_LIVE")        #   1 = the open block adapts (after lift-off)
_SH_WR = AXIS.field("_SH_WR")            #   and sums the Hann-weighted 1× weight (re, im) too
_SH_WI = AXIS.field("_SH_WI")
_SH_W0R = AXIS.field("_SH_W0R")          #   the 1× weight (re, im) at the event's detection: the old
_SH_W0I = AXIS.field("_SH_W0I")          #   optimum a change of imbalance multiplies (bank_shed._shed_ratio)
_W0 = AXIS.size                          # the taps-long regions start here (ax_len, _w_* below)
#: what an axis reset zeroes besides the weights and histories (``bank_kernels._axis_reset``)
_AXIS_RESET = (_POS, _FPOS, _RPOS, _LATCH, ST_FAULT, ST_WEIGHT_NORM, _YHOLD, _CLAMPFRAC, ST_SAT_S,
               _LOCK_S, _UPOW, _UPOW_ALGO, _SH_OVER, _SH_K, _SH_T, _SH_COUNT, _SH_AGE, _TD_NOW,
               _TD_S, _TD_COUNT, _SH_RETRY, _SH_LIVE)

RH_N = 64             # raw reference history for the filtered-x path filter


def ax_len(taps: int) -> int:
    """Length of one axis's row for ``taps`` FIR taps: the columns above, then the FIR weights
    (taps), the reference history (2·taps), the filtered-x history (2·taps), the raw reference
    history (2·RH_N) and the sync weights (re, im per harmonic)."""
    return _W0 + taps + 2 * taps + 2 * taps + 2 * RH_N + 2 * MAX_HARMONICS


@njit(cache=True, inline="always")
def _w_xhist(taps):
    """Offset in the axis row of the reference history (double length, ``kernels._push``)."""
    return _W0 + taps


@njit(cache=True, inline="always")
def _w_fxhist(taps):
    """Offset in the axis row of the filtered-x reference history."""
    return _W0 + 3 * taps


@njit(cache=True, inline="always")
def _w_rawhist(taps):
    """Offset in the axis row of the raw reference history (RH_N, the fxlms path filter)."""
    return _W0 + 5 * taps


@njit(cache=True, inline="always")
def _w_sync(taps):
    """Offset in the axis row of the sync weights (re, im of harmonic k at 2(k−1))."""
    return _W0 + 5 * taps + 2 * RH_N


# --- bank globals (after the tach state in the shared ``g`` region) -------------------------------
#: the lead > 1 predicted-reference scratch: x(n+q) for q = q_lo .. lead+3
XS_LEN = MAX_LEAD + AHEAD - 1
GLOBALS = Layout("globals", TACH_LEN)
G_TAPS = GLOBALS.field("G_TAPS")
G_TICKS = GLOBALS.field("G_TICKS")
G_PATHVER = GLOBALS.field("G_PATHVER")        # incremented by load_path (invalidates the gain caches)
G_HOLD = GLOBALS.field("G_HOLD")              # 1 while the daemon holds the link (fade out, weights frozen)
G_FADE_CAP = GLOBALS.field("G_FADE_CAP")      # ceiling on every axis's fade gain this tick (1: none; Bank.cap_fade)
G_FADE_CAP_STEP = GLOBALS.field("G_FADE_CAP_STEP")  # ... and its rise per tick back to 1
G_LOOKAHEAD = GLOBALS.field("G_LOOKAHEAD")    # 1: compute Bank.ahead every tick (the default); 0: rows stay NaN
G_ROT = GLOBALS.field("G_ROT")                # cos(ω·dt) while the tach is locked (look-ahead on), else NaN
G_HORIZON = GLOBALS.field("G_HORIZON")        # Bank.set_horizon (AHEAD .. MAX_HORIZON)
G_LEAD = GLOBALS.field("G_LEAD")              # the lead of the rows now in G_AHEAD (row j = period n+lead+j)
G_COS = GLOBALS.field("G_COS", MAX_HARMONICS)     # cos(kθ), k = 1..MAX_HARMONICS, this tick
G_SIN = GLOBALS.field("G_SIN", MAX_HARMONICS)     # sin(kθ)
G_RCOS = GLOBALS.field("G_RCOS", MAX_HARMONICS)   # cos(k·ω·dt): the rotation of harmonic k over one period
G_RSIN = GLOBALS.field("G_RSIN", MAX_HARMONICS)   # sin(k·ω·dt)
G_AHEAD = GLOBALS.field("G_AHEAD", AHEAD * N_AXES)  # predicted outputs, row j = period n+lead+j, column = axis
G_LCOS = GLOBALS.field("G_LCOS", MAX_HARMONICS)   # lead > 1: cos(k·(θ + (lead−1)·ω·dt)), k = 1..MAX_HARMONICS
G_LSIN = GLOBALS.field("G_LSIN", MAX_HARMONICS)   # and its sin
G_XKEY = GLOBALS.field("G_XKEY")              # what G_XS holds this tick (reference·256 + harmonics; −1 none)
G_XS = GLOBALS.field("G_XS", XS_LEN)          # lead > 1, FIR modes: the predicted reference x(n+q) for
                                              #   q = q_lo .. lead+3 at G_XS + q − q_lo (scratch, one tick)
G_LEN = GLOBALS.size

# --- the block's header: offsets of its regions (header, settings, axes, g, path, io) -------------
MAX_PATH_FREQS = 512
HEADER = Layout("header")
_M_N = HEADER.field("_M_N")            # axes
_M_AXLEN = HEADER.field("_M_AXLEN")    # one axis row's length (ax_len)
_M_OSET = HEADER.field("_M_OSET")      # the settings rows
_M_OAX = HEADER.field("_M_OAX")        # the axis rows
_M_OG = HEADER.field("_M_OG")          # the globals (tach state first)
_M_OPATH = HEADER.field("_M_OPATH")    # the secondary-path table (fixed capacity)
_M_PLEN = HEADER.field("_M_PLEN")      # its length in use
_M_OIO = HEADER.field("_M_OIO")        # the in-block sample buffer and output (Bank.sample, Bank.out, Bank.step)
_M_HDR = HEADER.size

#: every generated region, for the layout test and introspection
LAYOUTS = (SETTINGS, STATUS, AXIS, GLOBALS, HEADER)

#: the public names (``lms_core.bank`` re-exports them): the columns, codes, names, defaults and
#: the globals' offsets; the private axis columns and the header stay here
__all__ = sorted(n for n, v in dict(globals()).items()
                 if not n.startswith("_") and (n.isupper() and isinstance(v, (int, float, tuple, np.ndarray)))
                 and n not in ("N_AXES", "TACH_LEN", "LAYOUTS")) + ["ax_len"]
