"""The sample and command buffers shared by the plant, the drivers and the hard loop.

One sample is what the DSP/DAQ on the MBC500's BNC I/O delivers per tick. It lives in a
preallocated ``float64`` array of length :data:`SAMPLE_LEN`; every producer (``hil_sim.Plant``,
each driver) fills it in place and every consumer (``lms_core``, the daemon) reads it in place,
so nothing is allocated per tick.  Values are volts at the I/O boundary, seconds for times.

Axis order everywhere in the project: :data:`AXES` = ``("1x", "1y", "2x", "2y")``.

Real-time safe: the constants are plain ints; :func:`new_sample` allocates (call it once at
set-up, never in the loop).
"""

from __future__ import annotations

import numpy as np

AXES: tuple[str, ...] = ("1x", "1y", "2x", "2y")
N_AXES = 4

# --- look-ahead (command frame version 3, docs/protocol.md) ----------------------------------
AHEAD = 4          # rows of predicted corrections a command carries besides the answer itself

# --- sample layout (float64[SAMPLE_LEN]) ---------------------------------------------------
SEQ = 0            # board sequence number (uint32 carried exactly in a float64)
T = 1              # board timestamp of the sample instant, s
SENSOR = 2         # 2..5: eddy-current sensor voltages 1x, 1y, 2x, 2y (V, eq. 7)
CONTROL = 6        # 6..9: control voltage into each amplifier (PID output + correction), V
TACH = 10          # tach level at the sample instant, V (0 V low, 5 V high)
TACH_EDGE_AGE = 11  # time from the latest tach rising edge to this sample instant, s; NaN = board
                    # does not time-stamp edges (then tach processing interpolates the level)
TACH_EDGES = 12    # running count of tach rising edges seen by the board (mod 2**16)
FLAGS = 13         # bit field, see FLAG_*
SAMPLE_LEN = 16    # 14, 15 reserved (zero)

FLAG_WATCHDOG_ARMED = 1     # board: correction outputs are live (watchdog armed)
FLAG_WATCHDOG_TRIPPED = 2   # board: watchdog fired since the last re-arm; outputs fade to zero
FLAG_BRIDGED = 4            # board: the period that ended at this sample had no fresh command;
                            # the board applied a prediction it held for it (every axis)
FLAG_UNBRIDGED = 8          # board: that period had no fresh command and no prediction (on some
                            # axis): the board continued the 1x sinusoid, or faded out after a trip
FLAG_PID_OFF_1X = 16        # bits 4..7: that axis's analog PID is switched off (front panel)

TACH_HIGH_V = 5.0
TACH_THRESHOLD_V = 2.5


def new_sample() -> np.ndarray:
    """A zeroed sample buffer (allocates: set-up only)."""
    buf = np.zeros(SAMPLE_LEN, dtype=np.float64)
    buf[TACH_EDGE_AGE] = np.nan
    return buf


def new_block(n: int) -> np.ndarray:
    """``n`` zeroed sample rows, ``float64[n, SAMPLE_LEN]``, for ``Driver.read_block``
    (allocates: set-up only)."""
    buf = np.zeros((int(n), SAMPLE_LEN), dtype=np.float64)
    buf[:, TACH_EDGE_AGE] = np.nan
    return buf


def new_command() -> np.ndarray:
    """A zeroed command buffer: four correction voltages (allocates: set-up only)."""
    return np.zeros(N_AXES, dtype=np.float64)


def new_ahead() -> np.ndarray:
    """A look-ahead buffer ``float64[AHEAD, N_AXES]``, all NaN = "no prediction" (allocates:
    set-up only).  Row ``j`` (0-based) is the predicted correction (V) for the period that
    starts at sample ``seq + lead + j``, where ``seq`` is the sample the command answers and
    ``lead`` (1 .. 252, ``Driver.write(..., lead=)``) the first period the rows are for; NaN in
    an element means no prediction for that axis and row (the board keeps what it queued for
    that period before, else continues the correction)."""
    return np.full((AHEAD, N_AXES), np.nan, dtype=np.float64)
