"""Issue 12, the balancing envelope: the target tables measured in one run.

The shed part (``_shed_section``; branch ``shed``): a sudden imbalance change at 12,000 rpm
(``plant.set_imbalance`` at 1.5 s, sync on all four axes with ``converge_s`` 0.2 s, on at
0.5 s), time back to 20 dB of the new uncontrolled runout (true displacement,
``closed_loop.time_to``), faults, re-convergence events, the largest true displacement after the
change and the ticks in touchdown contact.  The same runs as
``amb-hil simulate --lms sync --converge-s 0.2 --imbalance I --seconds 2.3
--inject mass_shed@1.5:factor=F,phase_deg=P``.

The real-time shed part (``_shed_rt_section``): the same sheds through
``ambd --driver serial`` and ``amb-hil serve --inject mass_shed@45:...`` in real time, measured
from the daemon's record by ``bench/_shed_rt.py`` (what ``tests/e2e/test_shed_realtime.py`` asserts
on), one busy process per core beside each run.

The force-mode part (``_force_section``; issue 12 item 1, branch ``force``): paper imbalance,
run-up 6,000 → 40,000 rpm at 1,000 rpm/s, the sync canceller with ``error = auto`` on all four
axes (on at 0.5 s, 1 s held at 40,000 rpm after the ramp), measured against the same run with
the PIDs only (``--lms off``, same seed): per bearing the mode changes, the displacement
attenuation below the switch-over, the synchronous control-voltage attenuation and the 1× orbit
above it, the kick at each change; the saturation / orbit-limit ticks and the touchdown contacts
(``hil_sim/force_runup.py`` defines each figure).  ``--quick``: 6,000 → 20,000 rpm (both
bearings still switch).

The critical-speed part (``_critical_section``; issue 12 item 4, branch ``crit``): natural
imbalance, run-up 1,000 → 30,000 rpm and coast-down 30,000 → 1,000 rpm at ±1,000 rpm/s, sync on
all four axes from 0.5 s, against the same run with the PIDs only: every 0.2 s window from 2 s
on where the uncontrolled 1× amplitude is >= 1 µm (``hil_sim/critical_runup.py``), raw μ 0.01
and ``converge_s`` 0.2 s.  ``--quick``: 1,000 → 8,000 rpm.

The uniform-convergence part (``_uniform_section``; item 2): time to 20 dB of the true 1×
displacement (``closed_loop.time_to``) at constant speeds 1k-40k rpm, natural imbalance, four
axes on at 0.5 s, one configuration per column (raw μ 0.01; ``converge_s`` 0.2 s), 2 s runs.

``python -m bench.run --only bench_envelope [--update]`` or ``python -m bench.bench_envelope``.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

SHED_CASES = (("natural", 0.3, 0.0), ("natural", 1.0, 90.0), ("natural", 0.3, 90.0),
              ("paper", 0.3, 0.0), ("paper", 1.0, 90.0), ("paper", 0.3, 90.0))
#: measured on main before the detector (docs/lms.md, the same runs)
SHED_BEFORE = {("natural", 0.3, 0.0): "0.49 s", ("natural", 1.0, 90.0): "0.24 s",
               ("natural", 0.3, 90.0): "0.38 s", ("paper", 0.3, 0.0): "`displacement_limit` 1y",
               ("paper", 1.0, 90.0): "`displacement_limit` 1x, 1y", ("paper", 0.3, 90.0): "`displacement_limit` 1y, 2y"}


def runout_before_um(res) -> np.ndarray:
    """The uncontrolled 1× runout per axis, µm, on 0.3-0.5 s of a closed-loop run (before the
    balancer comes on at 0.5 s): what the time to 20 dB is measured against."""
    from lms_core.measure import sync_amplitude

    i0, i1 = int(0.3 * res.fs), int(0.5 * res.fs)
    return np.array([sync_amplitude(res.disp_m[i0:i1, a], res.angle[i0:i1], 1)[0] * 1e6
                     for a in range(4)])


def converge_case(rpm, converge_s, seconds=2.0):
    """Natural imbalance at constant ``rpm``, sync on all four axes at 0.5 s: returns (time to
    20 dB of the true 1× displacement, the bank, the uncontrolled runout per axis in µm);
    ``tests/unit/hil_sim/test_envelope.py`` asserts on it."""
    from hil_sim.plant import Plant
    from hil_sim import closed_loop as CL

    cfg = CL.LmsConfig(on_at=0.5, converge_s=converge_s)
    res, bank, _ = CL.run(Plant(rpm=rpm, imbalance="natural", seed=0), seconds, cfg)
    before = runout_before_um(res)
    return CL.time_to(res, 0.5, before, 20.0, (0, 1, 2, 3)), bank, before


def estimate_floor_um(t_s: float, fs: float = 2000.0) -> float:
    """The rms error of the best 1× phasor estimate from ``t_s`` of sensor data: 2σ/√N (the
    least-squares cos and sin coefficients of a sinusoid in white noise σ each have variance
    2σ²/N), σ the plant's sensor noise (``sensor.noise_v_rms`` over ``sensor.lin_v_per_m``), µm.
    No balancer that learns from the sensor can leave a smaller 1× residual after ``t_s``."""
    from hil_sim.params import load_params

    p = load_params()
    sigma_um = p.sensor.noise_v_rms / p.sensor.lin_v_per_m * 1e6
    return 2.0 * sigma_um / math.sqrt(t_s * fs)


def shed_case(imbalance, factor, dphase, t_shed=1.5, seconds=2.3, seed=0, rpm=12000.0):
    """``rpm`` (12,000), converged (sync, ``converge_s`` 0.2 s, on at 0.5 s), the imbalance × ``factor``
    and turned by ``dphase`` degrees at ``t_shed``: the time back to 20 dB of the new
    uncontrolled runout (the old one × factor, the plant is linear in it), the faults, the
    re-convergence events, the peak displacement and the contact ticks after the change, the
    lift-off (``lift_s``: the end of the last contact tick after the change, s from it; 0 when
    none), the bank's touchdown counts and whether the state showed ``touchdown`` on every axis
    that counted one; ``tests/unit/hil_sim/test_envelope.py`` asserts on it."""
    from hil_sim.plant import AUX_CONTACT, Plant
    from hil_sim import closed_loop as CL
    from lms_core import bank as B

    cfg = CL.LmsConfig(on_at=0.5, converge_s=0.2)
    pl = Plant(rpm=rpm, imbalance=imbalance, seed=seed)
    k_shed = int(round(t_shed * pl.fs))

    def hook(k, p):
        if k == k_shed:
            p.set_imbalance(p.mass_ecc_kg_m * factor, p.imbalance_phase_rad + math.radians(dphase))

    res, bank, st = CL.run(pl, seconds, cfg, on_tick=hook, record_status=True)
    t20 = CL.time_to(res, t_shed, runout_before_um(res) * factor, 20.0, (0, 1, 2, 3))
    faults = [bank.fault_name(a) for a in range(4)]
    touch = np.flatnonzero(res.aux[k_shed:, AUX_CONTACT])
    td = [bank.touchdown_count(a) for a in range(4)]
    shown = [bool(np.any(st[k_shed:, a, B.ST_STATE] == B.STATE_TOUCHDOWN)) for a in range(4)]
    return {"t20": t20, "faults": faults, "events": [bank.reconverge_count(a) for a in range(4)],
            "peak_um": float(np.max(np.abs(res.disp_m[k_shed:]))) * 1e6,
            "contact": int(touch.size), "lift_s": (int(touch[-1]) + 1) / pl.fs if touch.size else 0.0,
            "touchdowns": td, "touchdown_shown": shown}


def _shed_section(quick: bool) -> list[str]:
    lines = ["### Mass shed at 12,000 rpm (issue 12 part 3)", "",
             "Target: back to 20 dB within 0.3 s, no fault, no guard trip.", "",
             "| imbalance | change | before the detector (main) | time to 20 dB | faults | events (1x,1y,2x,2y) | peak after | contact ticks | lift-off | 20 dB after lift-off | touchdowns (state) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for imb, f, d in SHED_CASES:
        r = shed_case(imb, f, d)
        ch = " and ".join(x for x in ((f"× {f:g}" if f != 1.0 else ""), (f"{d:g}°" if d else "")) if x)
        t = f"{r['t20']:.2f} s" if math.isfinite(r["t20"]) else "never"
        fl = ", ".join(f"{a} {x}" for a, x in zip(("1x", "1y", "2x", "2y"), r["faults"]) if x) or "none"
        lift = f"{r['lift_s'] * 1e3:.1f} ms" if r["contact"] else "—"
        after = (f"{r['t20'] - r['lift_s']:.2f} s" if math.isfinite(r["t20"]) else "never") if r["contact"] else "—"
        lines.append(f"| {imb} | {ch} | {SHED_BEFORE[(imb, f, d)]} | {t} | {fl} | {r['events']} | "
                     f"{r['peak_um']:.0f} µm | {r['contact']} | {lift} | {after} | {r['touchdowns']} |")
    if not quick:
        lines += [""] + _shed_spread_lines() + [""] + _shed_late_lines()
    lines += ["", "Lift-off: the end of the last contact tick after the change; 20 dB after lift-off: the "
              "time to 20 dB less that (its 0.05 s windows included).  Touchdowns: the bank's count of "
              "entries into state `touchdown` (in an event, the sensor past `disp_limit_v`; "
              "docs/lms.md, \"After a mass shed\").", ""]
    return lines


#: the paper 90° shed at instants long after the enable (the daemon's comes tens of seconds
#: after it): SPREAD_N instants uniform in SPREAD_T_S, this seed (docs/lms.md, "A shed long
#: after the enable")
SPREAD_N, SPREAD_T_S, SPREAD_SEED = 30, (1.5, 9.0), 7


def _shed_spread_lines() -> list[str]:
    import random

    rng = random.Random(SPREAD_SEED)
    ts = [rng.uniform(*SPREAD_T_S) for _ in range(SPREAD_N)]
    rs = [shed_case("paper", 1.0, 90.0, t_shed=t, seconds=t + 0.8) for t in ts]
    t20 = [r["t20"] for r in rs]
    lift = [r["lift_s"] for r in rs if r["contact"]]
    faults = sum(1 for r in rs if any(r["faults"]))
    over = sum(1 for x in t20 if not x <= 0.3)
    fin = [x for x in t20 if math.isfinite(x)]
    rng_s = f"{min(fin):.2f}-{max(fin):.2f} s" if fin else "never"
    lift_s = f"{min(lift) * 1e3:.1f}-{max(lift) * 1e3:.1f} ms" if lift else "no contact"
    return [f"Paper 90° at {SPREAD_N} shed instants drawn uniformly from "
            f"{SPREAD_T_S[0]:g}-{SPREAD_T_S[1]:g} s (the enable at 0.5 s; seed {SPREAD_SEED}): "
            f"time to 20 dB {rng_s}, {over} of {SPREAD_N} over 0.3 s, lift-off after {lift_s}, "
            f"{faults} with a fault."]


#: the paper 90° shed with a late PC (bench/_late_pc.py): these seeds (plant noise and the PC's
#: stalls) at these instants
LATE_SEEDS, LATE_T_S = tuple(range(16)), (2.5, 4.1)


def _shed_late_lines() -> list[str]:
    from bench._late_pc import MAX_STALL, P_STALL, shed_case_late

    rs = [shed_case_late("paper", 1.0, 90.0, t_shed=t, seed=k) for t in LATE_T_S for k in LATE_SEEDS]
    t20 = [r["t20"] for r in rs]
    fin = [x for x in t20 if math.isfinite(x)]
    lift = [r["lift_s"] for r in rs if r["contact"]]
    over = sum(1 for x in t20 if not x <= 0.3)
    faults = sum(1 for r in rs if any(r["faults"]))
    bridged = sum(r["bridged"] for r in rs) / len(rs)
    rng_s = f"{min(fin):.2f}-{max(fin):.2f} s" if fin else "never"
    lift_s = f"{min(lift) * 1e3:.1f}-{max(lift) * 1e3:.1f} ms" if lift else "no contact"
    return [f"Paper 90° with a late PC (bench/_late_pc.py: the daemon's default config, the board "
            f"bridging; {P_STALL:.0%} of the periods start a stall of 1-{MAX_STALL} periods), "
            f"{len(LATE_SEEDS)} seeds at {', '.join(f'{t:g}' for t in LATE_T_S)} s: time to 20 dB "
            f"{rng_s}, {over} of {len(rs)} over 0.3 s, lift-off after {lift_s}, {faults} with a "
            f"fault; {bridged:.0f} periods bridged per run."]


def _shed_rt_section(quick: bool) -> list[str]:
    """The same sheds through the daemon in real time (``bench/_shed_rt.py``, which the e2e test
    ``tests/e2e/test_shed_realtime.py`` asserts on), with one busy process per core beside each run
    (the tests' ``cpu_noise``).  ``--quick``: the natural × 0.3 and the paper 90° cases only."""
    import tempfile

    from bench._procs import busy_cores, warm_numba_cache
    from bench._shed_rt import (CASES, FLOOR_FRAC, T_SHED, WINDOWS_S, LateStart, change_label,
                                run_shed_in_time, shed_figures)

    warm_numba_cache()
    cases = (CASES[0], CASES[4]) if quick else CASES
    lines = ["### Mass shed through the daemon in real time (issue 12 item 3)", "",
             "`amb-hil serve --transport serial --rpm 12000 --imbalance I --inject "
             "mass_shed@45:factor=F,phase_deg=P` in real time, `ambd --driver serial` over its pty "
             "with `axes.default.converge_s: 0.2`, enabled once up (6-25 s of plant time), one busy "
             "process per core beside it.  From the daemon's full-rate record: the 1× runout of "
             "the sensors on windows every 10 ms, the *window* the shortest of "
             f"{', '.join(f'{w:g}' for w in WINDOWS_S)} s whose *floor* (the sensor noise's: the "
             "largest window in the converged second before the shed) is at most "
             f"{FLOOR_FRAC:.2g} of the 20 dB limit on every axis, else the longest (0.05 s is the "
             "offline table's window), time back to 20 dB of the new uncontrolled runout "
             "(window ends; and on 0.2 s windows, whose own length adds up to 0.15 s), the fault "
             "codes in any row from the enable on, the daemon's `reconverge_events`, the largest "
             "sensor excursion after the shed, the samples the loop lost (and the telemetry records "
             "the supervisor lost: the record's missing ticks; the run needs 95 % of the rows "
             "after the shed), and the time the periods "
             "after the shed were *unbridged* (no fresh command and no prediction at the board: "
             "the loaded chain held the correction).  *ambd up*: seconds from the bench's ready "
             "line to a locked tach; a daemon up too late for the shed at "
             f"{T_SHED:g} s ran once more with a later shed (both times shown).", "",
             "| imbalance | change | 20 dB limit (1x,1y,2x,2y) | window | floor | time to 20 dB | on 0.2 s windows | faults | "
             "events | peak after (sensor) | samples lost (telemetry lost) | unbridged after | ambd up |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for imb, f, d in cases:
        with tempfile.TemporaryDirectory(prefix="shed_rt_") as tmp, busy_cores():
            try:
                r = shed_figures(run_shed_in_time(tmp, imb, f, d, error=RuntimeError))
            except (RuntimeError, LateStart) as e:     # late twice on a loaded machine: this row only
                lines.append(f"| {imb} | {change_label(f, d)} | run failed: {str(e)[:200]} |||||||||||")
                continue
        print(f"bench_envelope: real-time shed {imb} {change_label(f, d)}: "
              f"{ {k: v for k, v in r.items() if k != 'axis_faults'} }", file=sys.stderr)
        def _t(x):
            if math.isnan(x):        # run_shed refuses a short record; kept as a guard
                return f"not measured (the record ends {r['record_after_s']:.2f} s after the shed)"
            return f"{x:.2f} s" if math.isfinite(x) else "never"
        t = _t(r["t20"])
        t02 = _t(r["t20_by_window"][0.2])
        up = (f"{r['late_up_s']:.1f} s, then {r['up_s']:.1f} s (shed at {r['t_shed']:g} s)"
              if r["late_up_s"] is not None else f"{r['up_s']:.1f} s")
        fl = ", ".join(r["fault_codes"]) or "none"
        lim = ", ".join(f"{x:.2f}" for x in r["lim_um"])
        floor = ", ".join(f"{x:.2f}" for x in r["floor_um"] or ())
        lines.append(f"| {imb} | {change_label(f, d)} | {lim} µm | {r['window_s']:g} s | {floor} µm | {t} | {t02} | {fl} | "
                     f"{r['reconverge_events']} | {r['peak_um']:.0f} µm | {r['samples_lost']} ({r['telemetry_lost']}) | "
                     f"{r['unbridged_after_s']:.2f} s | {up} |")
    lines.append("")
    return lines


def _force_section(quick: bool) -> list[str]:
    from hil_sim.force_runup import format_table, runup_targets

    rpm1 = 20000.0 if quick else 40000.0
    t0 = time.perf_counter()
    f = runup_targets(rpm0=6000.0, rpm1=rpm1, ramp=1000.0)
    wall = time.perf_counter() - t0
    lines = ["### Automatic force mode: run-up targets (issue 12 item 1)", ""]
    lines += format_table(f)
    lines += ["", f"Both runs together took {wall:.0f} s of wall time.", ""]
    return lines


def _critical_section(quick: bool) -> list[str]:
    from hil_sim.critical_runup import crossing, format_rows

    top = 8000.0 if quick else 30000.0
    lines = ["### Crossing the critical speeds (issue 12 item 4)", "",
             "Target: >= 30 dB in every 0.2 s window from 2 s on where the uncontrolled 1× amplitude is "
             ">= 1 µm (all four axes), natural imbalance, ±1,000 rpm/s, against the PIDs only (true "
             "displacement). Rigid-body criticals: 2,742 rpm (pitch), 4,458 rpm (bounce).", "",
             "| run | windows | worst (next) | faults | tach re-acquisitions | met |", "|---|---|---|---|---|---|"]
    t0 = time.perf_counter()
    for r0, r1 in ((1000.0, top), (top, 1000.0)):
        for cs in (0.0, 0.2):
            c = crossing(rpm0=r0, rpm1=r1, ramp=1000.0, converge_s=cs)
            step = f"converge_s {cs:g} s" if cs else "raw μ 0.01"
            lines += format_rows(c, f"{r0:,.0f} → {r1:,.0f} rpm, {step}")
    lines += ["", f"The four runs (and their PIDs-only references) took {time.perf_counter() - t0:.0f} s of wall time.", ""]
    return lines


UNIFORM_RPM = (1000.0, 2700.0, 4200.0, 6000.0, 12000.0, 24000.0, 40000.0)


def _uniform_section(quick: bool) -> list[str]:
    from lms_core import bank as B

    speeds = (2700.0, 12000.0) if quick else UNIFORM_RPM
    lines = ["### Uniform convergence across speed (issue 12 item 2)", "",
             "Target: time to 20 dB within a factor 2 of each other, the slowest <= 0.3 s, one "
             "configuration; natural imbalance, four axes on at 0.5 s, 2 s runs.", "",
             "| rpm | raw μ 0.01 | `converge_s` 0.2 s | μ in use at the end (1x; locked: 0.25 × the schedule's) | 20 dB level, smallest axis | faults |", "|---|---|---|---|---|---|"]
    fmt = (lambda t: f"{t:.2f} s" if math.isfinite(t) else "never")
    per = {0.0: [], 0.2: []}
    for rpm in speeds:
        row = [f"{rpm:,.0f}"]
        fl, mu, lvl = [], "", ""
        for cs in (0.0, 0.2):
            t, bank, before = converge_case(rpm, cs)
            lvl = f"{before.min() / 10.0:.4f} µm"
            per[cs].append(t)
            row.append(fmt(t))
            fl += [f"{'cs' if cs else 'raw'} {a} {f}" for a, f in enumerate(bank.fault_name(x) for x in range(4)) if f]
            if cs:
                mu = f"{bank.status[0, B.ST_MU]:.4f}"
        lines.append(f"| {' | '.join(row)} | {mu} | {lvl} | {', '.join(fl) or 'none'} |")
    for cs, ts in per.items():
        fin = [t for t in ts if math.isfinite(t)]
        name = f"converge_s {cs:g} s" if cs else "raw μ 0.01"
        if fin:
            lines.append(f"\n{name}: {len(fin)} of {len(ts)} speeds reach 20 dB, {min(fin):.2f}-{max(fin):.2f} s "
                         f"(factor {max(fin) / min(fin):.2f})")
    lines.append(f"\nThe sensor noise's floor under any 1× estimate (2σ/√N, the plant's sensor noise): "
                 f"{estimate_floor_um(0.3):.4f} µm after 0.3 s of data, {estimate_floor_um(1.5):.4f} µm "
                 f"after the 1.5 s the balancer is on here; pooling a bearing's x and y sensors (one "
                 f"imbalance seen twice, as an isotropic rotor allows) divides it by √2 at most: "
                 f"{estimate_floor_um(0.6):.4f} µm after 0.3 s.  A 20 dB level below it cannot be "
                 f"reached in that time by any balancer that learns from the sensors (docs/lms.md, "
                 f"\"Convergence schedule\").")
    lines.append("")
    return lines


def run(quick: bool = False) -> str:
    out = ["## Balancing envelope (issue 12)", ""]
    out += _shed_section(quick)
    out += _shed_rt_section(quick)
    out += _force_section(quick)
    out += _critical_section(quick)
    out += _uniform_section(quick)
    out.append("_(bench_envelope; `python -m bench.run --only bench_envelope`)_")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    import sys
    print(run(quick="--quick" in sys.argv))
