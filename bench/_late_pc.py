"""The mass shed with the daemon's bank as a late PC around the board and the plant
(hil_sim/late_pc.py), offline and seeded: what the real-time shed meets (the PC stalls, then
answers the backlog in a burst; the board bridges with the predictions), measured as the
lockstep shed is (bench_envelope ``shed_case``).  tests/unit/hil_sim/test_shed_late_pc.py
asserts on it; bench_envelope prints its spread."""

from __future__ import annotations

import math
import random
from types import SimpleNamespace

import numpy as np

#: the lateness of the spread: 3 % of the periods start a stall of 1-12 periods (0.5-6 ms at
#: 2 kHz), as the firmware closed-loop test's late PC
P_STALL, MAX_STALL = 0.03, 12


def daemon_bank(cfg):
    """The bank as the daemon builds it for ``cfg`` (daemon.config): its horizon set, warmed up,
    every axis configured and off.  Returns ``(bank, horizon periods, the settings with every
    axis on)``."""
    from daemon.config import AXES
    from daemon.loop import bank_horizon, build_bank, horizon_periods
    from daemon.params import settings_block

    bank = build_bank(cfg)
    h = horizon_periods(cfg)
    bank.set_horizon(bank_horizon(h))
    bank.warmup()
    bank.apply(settings_block(cfg, cfg.axes, {a: False for a in AXES}))
    return bank, h, settings_block(cfg, cfg.axes, {a: True for a in AXES})


def shed_case_late(imbalance, factor, dphase, t_shed=2.5, seed=0, p_stall=P_STALL,
                   max_stall=MAX_STALL, after_s=0.8):
    """12,000 rpm, the daemon's default config (the convergence schedule), every axis on at
    0.5 s, the imbalance × ``factor`` and turned by ``dphase`` degrees at ``t_shed``; plant
    noise and the PC's stalls seeded by ``seed``.  Returns the time back to 20 dB of the new
    uncontrolled runout (true displacement, 0.05 s windows, as ``shed_case``), the faults, the
    re-convergence events, the lift-off (s after the change; 0: no contact), the contact ticks,
    the peak displacement after the change and the board's bridged / unbridged periods and
    watchdog trips."""
    from daemon.config import build_config
    from drivers import protocol as P
    from hil_sim import board as B
    from hil_sim import closed_loop as CL
    from hil_sim import late_pc
    from hil_sim.plant import Plant

    from bench.bench_envelope import runout_before_um

    cfg = build_config({})
    fs = float(cfg.fs)
    plant = Plant(fs=fs, rpm=12000.0, imbalance=imbalance, seed=seed)
    plant.warmup()
    board = B.Board(plant, fs)
    bank, h, on = daemon_bank(cfg)
    n = int(round((t_shed + after_s) * fs))
    k_on, k_shed = int(round(0.5 * fs)), int(round(t_shed * fs))
    disp = np.zeros((n, 4))
    ang = np.zeros(n)
    contact = np.zeros(n, dtype=bool)

    def on_period(k, _s):
        disp[k] = plant.displacement_m()
        ang[k] = plant.angle
        contact[k] = plant.touched_down
        if k == k_on:
            bank.apply(on)
        if k == k_shed - 1:      # the change from period k_shed on
            plant.set_imbalance(plant.mass_ecc_kg_m * factor,
                                plant.imbalance_phase_rad + math.radians(dphase))
        return None

    late_pc.run(board, bank, h, P.decode_command_can, n, rng=random.Random(seed),
                p_stall=p_stall, max_stall=max_stall, on_period=on_period)
    res = SimpleNamespace(fs=fs, t=np.arange(n) / fs, disp_m=disp, angle=ang)
    t20 = CL.time_to(res, t_shed, runout_before_um(res) * factor, 20.0, (0, 1, 2, 3))
    touch = np.flatnonzero(contact[k_shed:])
    wd = board.wd
    return {"t20": t20, "faults": [bank.fault_name(a) for a in range(4)],
            "events": [bank.reconverge_count(a) for a in range(4)],
            "lift_s": (int(touch[-1]) + 1) / fs if touch.size else 0.0, "contact": int(touch.size),
            "peak_um": float(np.max(np.abs(disp[k_shed:]))) * 1e6,
            "bridged": wd.periods_bridged, "unbridged": wd.periods_unbridged, "trips": wd.trips}
