"""The C firmware core and the Python board model in the closed loop: the MBC500 plant, the
daemon's bank as the PC (its default config and horizon), one seeded pattern of a late PC.

The randomized sequences (test_firmware_sequences.py) drive both boards open loop; here the
board's output moves the plant, the plant's samples feed the bank, and the bank's command,
predictions, ``rot`` and ``lead`` go back over CAN FD frames, each board decoding them with its
own decoder (``amb-hil serve --board c`` uses the core's).  The PC is late the way a loaded hard
loop is: it stalls now and then for 1-12 periods and then answers the whole backlog in one burst
(the samples the board has passed by more than the horizon skipped, as daemon/hardloop.py does);
once it stalls past the board's watchdog (a trip, the fade, the re-arm: an ARM frame, then the
command).  Both runs see the same samples only if both boards applied the same corrections:
asserted are the same counters and command bookkeeping, every period's output within float32
rounding, the sensors within 1e-5 V over the whole run and every axis at 20 dB after the same
time.  (What answered issue 14's question whether the C board converged slower in an e2e run
than the Python board because of what it does: it does the same.)
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S
from hil_sim import board as B
from hil_sim import cboard as C
from hil_sim import late_pc

from tests._firmware_cases import TOL_V, _COUNTERS

FS = 2000.0
SECONDS = 3.0
ENABLE_AT = 0.3            # s: the balancer on, all four axes
BIG_STALL_AT = 2.0         # s: the PC silent past the watchdog (50 ms) ...
BIG_STALL = 130            # ... for this many periods (65 ms)
WINDOW = 100               # runout per 0.05 s window (10 revolutions at 12,000 rpm)

pytestmark = pytest.mark.needs_jit


def _closed_loop(board_cls, decode, seed: int):
    from bench._late_pc import daemon_bank
    from daemon.config import build_config
    from hil_sim.params import load_params
    from hil_sim.plant import Plant

    cfg = build_config({})
    plant = Plant(load_params(None), fs=FS, rpm=12000.0, imbalance="paper", seed=0, noise=True)
    plant.warmup()
    board = board_cls(plant, FS)
    bank, h, on = daemon_bank(cfg)
    n_tot = int(SECONDS * FS)
    sens = np.zeros((n_tot, S.N_AXES))
    outs = np.zeros((n_tot, S.N_AXES))

    def on_period(k, s):
        outs[k] = board.u
        sens[k] = s[S.SENSOR:S.SENSOR + S.N_AXES]
        if k == int(ENABLE_AT * FS):
            bank.apply(on)
        return BIG_STALL if k == int(BIG_STALL_AT * FS) else None

    late_pc.run(board, bank, h, decode, n_tot, rng=random.Random(seed), p_stall=0.03,
                max_stall=12, on_period=on_period)
    return board, sens, outs


def _t20(sens: np.ndarray) -> list:
    """Per axis: seconds after the enable of the first 0.05 s window whose 1x runout is 20 dB
    below the one before the enable (None: never)."""
    from lms_core.measure import sync_amplitude
    ang = 2.0 * math.pi * 200.0 * np.arange(len(sens)) / FS
    amp = np.array([[sync_amplitude(sens[i:i + WINDOW, a], ang[i:i + WINDOW], 1)[0]
                     for a in range(S.N_AXES)] for i in range(0, len(sens) - WINDOW + 1, WINDOW)])
    k_on = int(ENABLE_AT * FS) // WINDOW
    before = amp[k_on - 4:k_on].mean(axis=0)
    out = []
    for a in range(S.N_AXES):
        hit = np.flatnonzero(amp[k_on:, a] <= before[a] / 10.0)
        out.append(float(hit[0] * WINDOW / FS) if hit.size else None)
    return out


def test_both_boards_drive_the_plant_alike_under_a_late_pc():
    py, s_py, o_py = _closed_loop(B.Board, P.decode_command_can, seed=3)
    c, s_c, o_c = _closed_loop(C.CBoard, C.decode_command_can, seed=3)
    assert isinstance(c.wd, C.CWatchdog)
    wp, wc = py.wd, c.wd
    for key in _COUNTERS:
        assert getattr(wp, key) == getattr(wc, key), key
    assert (py.cmds_in, py.answers, py.cmds_stale, py.arms, py.trip_delays) == \
           (c.cmds_in, c.answers, c.cmds_stale, c.arms, c.trip_delays)
    d_out = float(np.max(np.abs(o_py - o_c)))
    d_sens = float(np.max(np.abs(s_py - s_c)))
    t_py, t_c = _t20(s_py), _t20(s_c)
    print(f"closed loop, late PC: fresh {wp.periods_fresh} bridged {wp.periods_bridged} "
          f"unbridged {wp.periods_unbridged} (continued {wp.extrapolated}), trips {wp.trips}, "
          f"stale commands {py.cmds_stale}; |py - c| outputs {d_out:.3g} V, sensors "
          f"{d_sens:.3g} V; 20 dB after {t_py} s (py) {t_c} s (c)")
    # the scenario reached every path: predictions, the continuation, a trip with its fade, a re-arm
    assert wp.periods_bridged > 100 and wp.periods_unbridged > 10 and wp.extrapolated > 0
    assert wp.trips == 1 and wp.trip_fades == 1 and py.arms == 2
    assert d_out <= TOL_V, d_out
    assert d_sens <= 1e-5, d_sens
    assert None not in t_py and t_py == t_c
