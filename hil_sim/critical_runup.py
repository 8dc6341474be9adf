"""Crossing the critical speeds (issue 12 item 4), measured offline.

``crossing()`` runs the plant twice with the same seed over a speed ramp — PIDs only, and the
sync canceller on all four axes (on at ``on_at``) — and returns, per 0.2 s window from ``t_from``
on and per axis whose uncontrolled 1× amplitude there is at least ``floor_um``, the attenuation
of the synchronous amplitude of the TRUE displacement against the PIDs-only run (the same
windows of the same samples).  The target: >= 30 dB in every such window, natural imbalance,
run-up 1,000 -> 30,000 rpm and coast-down 30,000 -> 1,000 rpm at 1,000 rpm/s.  ``format_rows``
prints the worst windows.  Not real-time code.

Part of the closed-loop harness in ``hil_sim`` (it runs the plant); imports ``hil_sim``,
``lms_core`` and ``drivers.sample``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.sample import AXES
from hil_sim.closed_loop import LmsConfig, run
from lms_core.measure import sync_amplitude


@dataclass
class Crossing:
    rpm0: float
    rpm1: float
    ramp: float
    converge_s: float
    windows: list = field(default_factory=list)   # (t_end_s, rpm_end, axis, uncontrolled_um, att_db)
    faults: list = field(default_factory=list)
    tach_implausible: int = 0                     # tach edges flagged implausible in the LMS run

    @property
    def worst(self):
        """The worst window (t_end_s, rpm_end, axis, uncontrolled_um, att_db), or None."""
        return min(self.windows, key=lambda w: w[4]) if self.windows else None


def crossing(rpm0: float = 1000.0, rpm1: float = 30000.0, ramp: float = 1000.0, converge_s: float = 0.2,
             on_at: float = 0.5, t_from: float = 2.0, window_s: float = 0.2, floor_um: float = 1.0,
             seed: int = 0, imbalance: str = "natural", fs: float = 2000.0, noise: bool = True) -> Crossing:
    """The ramp ``rpm0`` -> ``rpm1`` at ``ramp`` rpm/s (the run ends with the ramp)."""
    from hil_sim import simulate
    from hil_sim.plant import Plant
    from lms_core.tach import TS_IMPLAUSIBLE

    seconds = abs(rpm1 - rpm0) / ramp

    def plant():
        return Plant(rpm=rpm0, rpm_ramp=math.copysign(ramp, rpm1 - rpm0), rpm_end=rpm1,
                     imbalance=imbalance, seed=seed, fs=fs, noise=noise)

    cfg = LmsConfig(on_at=on_at, converge_s=converge_s, fs=fs)
    res, bank, _ = run(plant(), seconds, cfg)
    ref = simulate.run(plant(), seconds)
    out = Crossing(rpm0=rpm0, rpm1=rpm1, ramp=ramp, converge_s=converge_s,
                   faults=[bank.fault_name(a) for a in range(4)],
                   tach_implausible=int(bank.tach_status[TS_IMPLAUSIBLE]))
    w = int(round(window_s * fs))
    for i in range(int(round(t_from * fs)), res.t.shape[0] - w + 1, w):
        for a in range(4):
            b = sync_amplitude(ref.disp_m[i:i + w, a], ref.angle[i:i + w], 1)[0] * 1e6
            if b < floor_um:
                continue
            c = sync_amplitude(res.disp_m[i:i + w, a], res.angle[i:i + w], 1)[0] * 1e6
            out.windows.append(((i + w) / fs, float(res.rpm[i + w - 1]), a, b,
                                20.0 * math.log10(b / c) if c > 0 else math.inf))
    return out


def format_rows(c: Crossing, label: str, n_worst: int = 3) -> list[str]:
    """Markdown table rows: label, windows counted, worst (and the next ones), faults."""
    ws = sorted(c.windows, key=lambda w: w[4])
    worst = "; ".join(f"{d:.1f} dB at {r:,.0f} rpm ({AXES[a]}, {t:.1f} s, uncontrolled {b:.1f} µm)"
                      for t, r, a, b, d in ws[:n_worst]) or "no window"
    met = "yes" if ws and ws[0][4] >= 30.0 else "**no**"
    faults = ", ".join(f"{AXES[a]} {f}" for a, f in enumerate(c.faults) if f) or "none"
    return [f"| {label} | {len(ws)} | {worst} | {faults} | {c.tach_implausible} | {met} |"]
