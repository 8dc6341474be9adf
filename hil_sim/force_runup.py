"""The automatic force mode's run-up targets (issue 12 item 1), measured offline.

``runup_targets()`` runs the plant twice with the same seed — PIDs only, and the sync canceller
with ``error = auto`` on all four axes — over a speed ramp, and returns the figures the issue
asks for, per bearing (1x+1y, 2x+2y): the mode changes (time, rpm, from → to), the worst
displacement attenuation below the switch-over and the worst synchronous control-voltage
attenuation above it (both against the PIDs-only run, 0.2 s windows at the same times), the
largest 1× orbit above it against the orbit limit, the kick at each change, the ticks in a
saturated or orbit-limit state, and the touchdown contacts.  ``format_table`` prints them.

Definitions (docs/lms.md, "Force mode, automatic"): a window is settled ``settle_s`` after the
LMS is switched on and after each mode change; the kick of a change is the largest 1×
amplitude of the true displacement in 0.05 s windows over ``kick_s`` after it, less the larger
of the 1× amplitudes in the 0.2 s before the change and the 0.2 s after ``kick_s`` (the slow
trend), and it is compared with the runout before the change.  Not real-time code.

Part of the closed-loop harness in ``hil_sim`` (it runs the plant); imports ``hil_sim``,
``lms_core`` and ``drivers.sample``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.sample import AXES
from hil_sim.closed_loop import LmsConfig, make_bank, orbit_limit_v, run
from lms_core import bank as B
from lms_core.measure import sync_amplitude

BEARINGS = ((0, 1), (2, 3))
BEARING_NAMES = ("bearing 1 (1x,1y)", "bearing 2 (2x,2y)")


@dataclass
class BearingFigures:
    changes: list = field(default_factory=list)       # (t_s, rpm, from, to)
    disp_att_db: float = math.nan                       # worst, below the first change
    disp_worst_t: float = math.nan                      #   at this time (window end), s
    ctrl_att_db: float = math.nan                       # worst, above the first change (force)
    ctrl_worst_t: float = math.nan
    orbit_um: float = math.nan                          # largest 1× orbit above it
    kicks: list = field(default_factory=list)           # (t_s, kick_um, runout_before_um)


@dataclass
class RunupFigures:
    rpm0: float
    rpm1: float
    ramp: float
    imbalance: str
    orbit_limit_um: float
    bearings: list
    sat_ticks: int              # ticks with any axis saturated or at the orbit limit
    contact_ticks: int          # ticks with a backup-bearing contact (LMS run)
    contact_ticks_off: int      # the same, PIDs only
    peak_um: float              # largest |true displacement| (LMS run)
    peak_um_off: float          # the same, PIDs only


def _amp(x, ang, i0, i1):
    return sync_amplitude(x[i0:i1], ang[i0:i1], 1)[0]


def _db(ref, val):
    return 20.0 * math.log10(ref / val) if val > 0 else math.inf


def runup_targets(rpm0: float = 6000.0, rpm1: float = 40000.0, ramp: float = 1000.0,
                  imbalance: str = "paper", fs: float = 2000.0, on_at: float = 0.5,
                  tail_s: float = 1.0, settle_s: float = 0.5, kick_s: float = 0.5,
                  window_s: float = 0.2, seed: int = 0, orbit_limit_um: float = 80.0) -> RunupFigures:
    from hil_sim import simulate
    from hil_sim.plant import Plant

    seconds = on_at + abs(rpm1 - rpm0) / ramp + tail_s
    lim_m = orbit_limit_um * 1e-6
    lim_v = orbit_limit_v(orbit_limit_um)
    cfg = LmsConfig(error="auto", on_at=on_at, fs=fs, extra={B.SET_ORBIT_LIMIT_V: lim_v})

    def plant():
        return Plant(rpm=rpm0, rpm_ramp=math.copysign(ramp, rpm1 - rpm0), rpm_end=rpm1,
                     imbalance=imbalance, seed=seed, fs=fs)

    n = int(round(seconds * fs))
    modes = np.zeros((n, 4))
    states = np.zeros((n, 4))
    holder = {}

    def on_tick(k, pl):
        b = holder.get("bank")
        if b is not None and k > 0:
            modes[k - 1] = b.status[:, B.ST_MODE]
            states[k - 1] = b.status[:, B.ST_STATE]

    bank = make_bank(cfg)
    holder["bank"] = bank
    res, bank, _ = run(plant(), seconds, cfg, bank=bank, on_tick=on_tick)
    modes[-1] = bank.status[:, B.ST_MODE]
    states[-1] = bank.status[:, B.ST_STATE]
    ref = simulate.run(plant(), seconds)

    w = int(round(window_s * fs))
    k_on = int(round(on_at * fs))
    ang, rang = res.angle, ref.angle
    bearings = []
    for bi, axes in enumerate(BEARINGS):
        fig = BearingFigures()
        a0 = axes[0]
        m = modes[:, a0]
        idx = np.flatnonzero(np.diff(m[k_on:]) != 0) + k_on + 1
        for k in idx:
            fig.changes.append((k / fs, float(res.rpm[k]), B.MODE_NAMES[int(m[k - 1])], B.MODE_NAMES[int(m[k])]))
        first = int(idx[0]) if idx.size else n
        settle = int(round(settle_s * fs))
        # below the switch-over: displacement against PIDs only
        worst_d = math.inf
        for i in range(k_on + settle, first - w + 1, w):
            for a in axes:
                v = _db(_amp(ref.disp_m[:, a], rang, i, i + w), _amp(res.disp_m[:, a], ang, i, i + w))
                if v < worst_d:
                    worst_d, fig.disp_worst_t = v, (i + w) / fs
        fig.disp_att_db = worst_d if math.isfinite(worst_d) else math.nan
        # above it: synchronous control voltage against PIDs only, and the orbit
        worst_c = math.inf
        orbit = 0.0
        bounds = list(idx) + [n]
        for j, k in enumerate(idx):
            if m[k] != B.MODE_FORCE and m[k] != B.MODE_LIMIT:
                continue
            for i in range(int(k) + settle, int(bounds[j + 1]) - w + 1, w):
                for a in axes:
                    v = _db(_amp(ref.control_v[:, a], rang, i, i + w), _amp(res.control_v[:, a], ang, i, i + w))
                    if v < worst_c:
                        worst_c, fig.ctrl_worst_t = v, (i + w) / fs
                    orbit = max(orbit, _amp(res.disp_m[:, a], ang, i, i + w) * 1e6)
        fig.ctrl_att_db = worst_c if math.isfinite(worst_c) else math.nan
        fig.orbit_um = orbit if idx.size else math.nan
        # kicks
        kw = int(round(0.05 * fs))
        ks = int(round(kick_s * fs))
        for k in idx:
            k = int(k)
            if k - w < 0 or k + ks + w > n:
                continue
            before = max(_amp(res.disp_m[:, a], ang, k - w, k) for a in axes) * 1e6
            after = max(_amp(res.disp_m[:, a], ang, k + ks, k + ks + w) for a in axes) * 1e6
            peak = max(_amp(res.disp_m[:, a], ang, i, i + kw)
                       for a in axes for i in range(k, k + ks - kw + 1, kw // 5)) * 1e6
            fig.kicks.append((k / fs, max(0.0, peak - max(before, after)), before))
        bearings.append(fig)
    sat = np.isin(states[k_on:], (B.STATE_SATURATED, B.STATE_ORBIT_LIMIT)).any(axis=1)
    from hil_sim.plant import AUX_CONTACT
    return RunupFigures(rpm0=rpm0, rpm1=rpm1, ramp=ramp, imbalance=imbalance, orbit_limit_um=orbit_limit_um,
                        bearings=bearings, sat_ticks=int(sat.sum()),
                        contact_ticks=int((res.aux[:, AUX_CONTACT] > 0).sum()),
                        contact_ticks_off=int((ref.aux[:, AUX_CONTACT] > 0).sum()),
                        peak_um=float(np.abs(res.disp_m).max() * 1e6),
                        peak_um_off=float(np.abs(ref.disp_m).max() * 1e6))


def format_table(f: RunupFigures) -> list[str]:
    """Markdown rows: target, figure, met."""
    yes = (lambda ok: "yes" if ok else "**no**")
    rows = [f"{f.imbalance} imbalance, run-up {f.rpm0:,.0f} → {f.rpm1:,.0f} rpm at {f.ramp:,.0f} rpm/s, "
            f"sync `error = auto` on all four axes against PIDs only (orbit limit {f.orbit_limit_um:g} µm)", "",
            "| case | target | measured | met |", "| --- | --- | --- | --- |",
            f"| saturation / orbit-limit state | none | {f.sat_ticks} ticks | {yes(f.sat_ticks == 0)} |",
            f"| touchdown contact | none | {f.contact_ticks} ticks (PIDs only: {f.contact_ticks_off}); "
            f"peak {f.peak_um:.1f} µm (PIDs only {f.peak_um_off:.1f}) | {yes(f.contact_ticks == 0)} |"]
    for name, b in zip(BEARING_NAMES, f.bearings):
        ch = "; ".join(f"{t:.2f} s {rpm:,.0f} rpm {a}→{z}" for t, rpm, a, z in b.changes) or "none"
        rows.append(f"| {name}: mode changes | ≤ 2 | {len(b.changes)}: {ch} | {yes(len(b.changes) <= 2)} |")
        rows.append(f"| {name}: displacement below the switch-over | ≥ 20 dB | {b.disp_att_db:.1f} dB "
                    f"(worst window ending {b.disp_worst_t:.1f} s) | "
                    f"{yes(b.disp_att_db >= 20.0)} |")
        rows.append(f"| {name}: sync control voltage above it | ≥ 20 dB | {b.ctrl_att_db:.1f} dB "
                    f"(worst window ending {b.ctrl_worst_t:.1f} s) | "
                    f"{yes(b.ctrl_att_db >= 20.0)} |")
        rows.append(f"| {name}: 1× orbit above it | ≤ {f.orbit_limit_um:g} µm | {b.orbit_um:.1f} µm | "
                    f"{yes(b.orbit_um <= f.orbit_limit_um)} |")
        for t, kick, before in b.kicks:
            rows.append(f"| {name}: kick at {t:.2f} s | ≤ runout before ({before:.2f} µm) | {kick:.2f} µm | "
                        f"{yes(kick <= before)} |")
    return rows
