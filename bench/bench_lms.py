"""lms_core benchmark: cost of one four-axis bank tick, the paper LMS per sample against padasip,
and (with the HIL plant) convergence time to 20 dB and 40 dB at 12,000 rpm per algorithm.

``python -m bench.run --only bench_lms`` (``--quick`` for a smoke run).
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from drivers.sample import CONTROL, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES, new_command, new_sample
from lms_core import bank as B
from drivers.sample import AXES
from lms_core.offline import PaperLMS


def _bank_for(algo: int, lookahead: bool = True, horizon: int = B.AHEAD) -> B.Bank:
    bank = B.Bank(fs=2000.0, taps=20)
    bank.set_lookahead(lookahead)
    bank.set_horizon(horizon)
    s = bank.settings.copy()
    s[:, B.SET_ENABLE] = 1.0
    s[:, B.SET_ALGORITHM] = algo
    s[:, B.SET_REFERENCE] = B.REF_SINE
    s[:, B.SET_NORMALISE] = 0.0 if algo == B.ALGO_PAPER else 1.0
    s[:, B.SET_MU] = 1e-3
    bank.apply(s)
    return bank


def _tick_costs_us(algo: int, n: int, configs):
    """Per-tick cost of ``bank.tick(sample, out)`` and of ``bank.step()`` (the hard loop's call
    on the bank's own buffers) called from Python, for each ``(lookahead, horizon)`` in
    ``configs``: median and best over chunks of 5,000 ticks.  A first bank runs a toy closed
    loop (sensor = runout + 0.38·correction of the last tick) and its input frames are
    recorded; one identical bank per configuration replays them, so each runs exactly the
    converged closed-loop path while only the call is timed (minus the bare loop).  The banks
    take turns chunk by chunk (tick on even chunks, step on odd ones), so the configurations
    see the same machine load; before its calls each chunk also runs through every bank's
    kernel from a jitted loop (no dispatch).  Returns ``[(tick median, tick best, step median,
    step best, axis state, step per chunk, kernel per chunk)]`` (µs per tick) in the order of
    ``configs``."""
    fs = 2000.0
    f = 12000.0 / 60.0
    warm = 4000
    k = np.arange(n + warm)
    ang = 2 * np.pi * f * k / fs
    frames = np.zeros((k.size, 16))
    frames[:, CONTROL:CONTROL + 4] = 0.4 * np.cos(ang)[:, None]
    frames[:, TACH] = np.where((ang / (2 * np.pi)) % 1.0 < 0.5, 5.0, 0.0)
    frames[:, TACH_EDGE_AGE] = np.nan
    frames[:, TACH_EDGES] = 0.0
    p = 0.3 * np.cos(ang)[:, None] * np.ones(4)
    rec = _bank_for(algo)
    out = new_command()
    for i in range(k.size):
        frames[i, SENSOR:SENSOR + 4] = p[i] + 0.38 * out
        rec.tick(frames[i], out)
    banks = []
    for la, h in configs:
        bank = _bank_for(algo, la, h)
        bank.warmup()
        for i in range(warm):
            bank.tick(frames[i], out)
        _replay(bank._mem, frames, 0, 0, out)      # compiled before anything is timed
        banks.append(bank)
    rows = [frames[warm + i] for i in range(n)]
    chunk = 5000
    reps = [[] for _ in banks]
    reps_step = [[] for _ in banks]
    kern = [[] for _ in banks]
    copy = np.copyto
    for c in range(0, n - chunk + 1, chunk):
        part = rows[c:c + chunk]
        order = range(len(banks)) if (c // chunk) % 4 < 2 else range(len(banks) - 1, -1, -1)
        # the kernel alone, no dispatch: a jitted loop over this chunk's frames in pieces of
        # 500 ticks (~1 ms: most fit in one time slice of a loaded machine), the banks taking
        # turns piece by piece; the calls below then replay the chunk once more (12,000 rpm at
        # 2 kHz is 10 samples a turn: the tach and the loop see a continuous signal)
        for p0 in range(0, chunk, 500):
            for b in order:
                mem = banks[b]._mem
                t0 = time.perf_counter()
                _replay(mem, frames, warm + c + p0, warm + c + p0 + 500, out)
                kern[b].append((time.perf_counter() - t0) / 500 * 1e6)
        for b in order:
            bank = banks[b]
            if (c // chunk) % 2 == 0:
                tick = bank.tick
                t0 = time.perf_counter()
                for r in part:
                    tick(r, out)
                t1 = time.perf_counter()
                for r in part:
                    pass
                t2 = time.perf_counter()
                reps[b].append(((t1 - t0) - (t2 - t1)) / chunk * 1e6)
            else:
                # the hard loop's call: the driver has read the sample into bank.sample; the copy
                # that stands in for the driver here is timed alone and subtracted
                step = bank.step
                buf = bank.sample
                t0 = time.perf_counter()
                for r in part:
                    copy(buf, r)
                    step()
                t1 = time.perf_counter()
                for r in part:
                    copy(buf, r)
                t2 = time.perf_counter()
                reps_step[b].append(((t1 - t0) - (t2 - t1)) / chunk * 1e6)
    return [(float(np.median(reps[b])), float(np.min(reps[b])), float(np.median(reps_step[b])),
             float(np.min(reps_step[b])), banks[b].state_name(0), np.asarray(reps_step[b]),
             np.asarray(kern[b])) for b in range(len(banks))]


@njit(cache=True)
def _replay(mem, frames, i0, i1, out):
    """The bank's tick kernel over frames[i0:i1] from jitted code (no dispatch per tick)."""
    for i in range(i0, i1):
        B._bank_tick(mem, frames[i], out)


def _padasip_comparison(n: int, taps: int = 20, mu: float = 0.01):
    import padasip as pa

    rng = np.random.default_rng(0)
    x = rng.normal(size=n)
    p = np.convolve(x, rng.normal(size=taps))[:n] + 0.01 * rng.normal(size=n)
    X = np.zeros((n, taps))
    for i in range(taps):
        X[i:, i] = x[:n - i]
    ours = PaperLMS(taps, mu)
    ours.run(x[:100], p[:100])                # compile
    t_pa, t_ours = math.inf, math.inf
    for _ in range(3):                        # interleaved, best of 3 (shared machine)
        f = pa.filters.FilterLMS(n=taps, mu=mu, w="zeros")
        t0 = time.perf_counter()
        y_pa, e_pa, w_pa = f.run(-p, X)      # padasip: e = d - y, w += mu e x; same filter with d = -p
        t_pa = min(t_pa, time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = ours.run(x, p)
        t_ours = min(t_ours, time.perf_counter() - t0)
    dw = float(np.max(np.abs(res.w - w_pa)))
    dy = float(np.max(np.abs(res.y - y_pa)))
    de = float(np.max(np.abs(res.e + e_pa)))
    return t_pa / n * 1e6, t_ours / n * 1e6, dw, dy, de


def _convergence(quick: bool) -> list[tuple[str, str, str, str, str]]:
    """Closed loop on the HIL plant at 12,000 rpm, paper imbalance, 1x only (paper Fig. 10 set-up)
    and all four axes: time from LMS on to the runout staying 20 dB / 40 dB below its value
    before."""
    try:
        from hil_sim.closed_loop import convergence_times
    except ImportError as exc:  # phase 2 not there
        return [("(closed loop unavailable)", str(exc), "", "", "")]
    return convergence_times(quick=quick)


def run(quick: bool = False) -> str:
    n = 20000 if quick else 200000
    lines = ["## lms_core (bench_lms)", ""]
    lines.append("One tick of the four-axis bank (called from Python as the hard loop calls it, "
                 "replaying the inputs of a converged toy closed loop; the bare "
                 f"Python loop is subtracted; median and best over chunks of 5,000 ticks, {n} ticks in all, "
                 "at 12,000 rpm, tach locked, all four axes adapting):")
    lines.append("")
    lines.append("`step()` is the call the hard loop makes (the driver reads into `bank.sample`; one array "
                 "argument for the numba dispatcher instead of three, ~0.3 µs less); `tick(sample, out)` "
                 "is the general form, timed on alternate chunks of the same run. ")
    lines.append("Each is timed three times, the three banks taking turns chunk by chunk: as the "
                 "kernel alone (look-ahead off), with the four-period look-ahead the daemon sends "
                 "with every command over a real link (`Bank.ahead`, horizon 4: lead 1 every tick; "
                 "on by default), and with horizon 40 (20 ms at 2 kHz: `Bank.set_horizon(40)`, the "
                 "rows at lead 1 on even ticks and at lead 37 on odd ticks). The machine is shared "
                 "(load varies within a run): medians, and differences taken chunk by chunk. "
                 "*kernel µs*: the same tick from a jitted loop over each chunk in pieces of 500 "
                 "ticks (no dispatch: the computation alone). *40 − 4*: the horizon's extra cost over the four-period "
                 "look-ahead, the median over chunks (pieces) of the difference between the two banks' "
                 "chunks timed back to back (`step()`, and the kernel); target ≤ 0.5 µs.")
    lines.append("")
    lines.append("| algorithm | look-ahead | `step()` µs (median) | `step()` µs (best) | "
                 "`tick(sample, out)` µs (median) | kernel µs (median) | target | axis state | "
                 "40 − 4: `step()` µs | 40 − 4: kernel µs |")
    lines.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    configs = ((False, B.AHEAD), (True, B.AHEAD), (True, 40))
    names = ("off", "on, horizon 4", "on, horizon 40")
    for algo, label in ((B.ALGO_PAPER, "paper LMS, 20 taps, sine"),
                        (B.ALGO_FXLMS, "filtered-x, 20 taps, sine"),
                        (B.ALGO_SYNC, "sync canceller, 1x")):
        res = _tick_costs_us(algo, n, configs)
        for i, (med, best, smed, sbest, st, steps, kern) in enumerate(res):
            kmed = float(np.median(kern))
            extra = extra_k = ""
            if i == 2:
                extra = f"{float(np.median(steps - res[1][5])):+.2f}"
                extra_k = f"{float(np.median(kern - res[1][6])):+.2f}"
            lines.append(f"| {label} | {names[i]} | {smed:.2f} | {sbest:.2f} | {med:.2f} | {kmed:.2f} "
                         f"| < 2 | {st} | {extra} | {extra_k} |")
    lines.append("")
    m = 20000 if quick else 100000
    t_pa, t_ours, dw, dy, de = _padasip_comparison(m)
    lines.append(f"Paper LMS per sample against padasip `FilterLMS` (20 taps, μ 0.01, {m} white-noise "
                 "samples, identical data and initial weights; padasip's `d = −p`; both return the full "
                 "weight history; best of 3, interleaved):")
    lines.append("")
    lines.append("| implementation | µs/sample | ratio |")
    lines.append("| --- | --- | --- |")
    lines.append(f"| padasip FilterLMS.run | {t_pa:.3f} | 1 |")
    lines.append(f"| lms_core PaperLMS.run (same kernels as the bank) | {t_ours:.4f} | "
                 f"{t_pa / t_ours:.0f}× faster (target ≥ 50×) |")
    lines.append("")
    lines.append(f"Largest difference over the whole run: weights {dw:.1e}, output {dy:.1e}, "
                 f"error {de:.1e} (required ≤ 1e-9: {'yes' if max(dw, dy, de) <= 1e-9 else 'NO'}).")
    lines.append("")
    rows = _convergence(quick)
    lines.append("Convergence on the HIL plant at 12,000 rpm (paper imbalance, noise and tach jitter "
                 "on), time from LMS on until the 1× runout stays below −20 dB / −40 dB of its "
                 "value before; the paper: 10× (20 dB) in 3 s in simulation:")
    lines.append("")
    lines.append("| configuration | axes | to 20 dB | to 40 dB | final attenuation |")
    lines.append("| --- | --- | --- | --- | --- |")
    for r in rows:
        lines.append("| " + " | ".join(r) + " |")
    lines.append("")
    if not quick:
        from hil_sim.closed_loop import speed_sweep
        lines.append("One default configuration (sync canceller, μ 0.01, shipped path table, all four "
                     "axes, on at 0.5 s of 3 s) at constant speeds, natural imbalance: attenuation of the "
                     "1× runout (`amb-hil simulate` measure: sensor volts, last 0.2 s) — target ≥ 10× "
                     "(20 dB); the paper's eq. 12 diverges at 2,700-4,200 rpm (physics-notes):")
        lines.append("")
        lines.append("| rpm | 1x | 1y | 2x | 2y | states |")
        lines.append("| --- | --- | --- | --- | --- | --- |")
        for rpm, att, st in speed_sweep():
            lines.append(f"| {rpm:,.0f} | " + " | ".join(f"{att[n]:.0f}×" for n in AXES) + " | "
                         + ", ".join(sorted(set(st))) + " |")
        lines.append("")
        lines.append("The same with the paper imbalance (75 µm at 12,000 rpm; the needed force grows "
                     "with ω², the clamp is 1.5 V):")
        lines.append("")
        lines.append("| rpm | 1x | 1y | 2x | 2y | states |")
        lines.append("| --- | --- | --- | --- | --- | --- |")
        for rpm, att, st in speed_sweep((12000.0, 24000.0, 40000.0), imbalance="paper"):
            lines.append(f"| {rpm:,.0f} | " + " | ".join(f"{att[n]:.1f}×" for n in AXES) + " | "
                         + ", ".join(sorted(set(st))) + " |")
        lines.append("")
        from hil_sim.closed_loop import runup_attenuation
        t0 = time.perf_counter()
        worst, per = runup_attenuation()
        lines.append("Run-up 6,000 → 30,000 rpm at 1,000 rpm/s, natural imbalance, default sync canceller on "
                     "at 0.5 s, against the same run without LMS (true displacement, 0.2 s windows from 1 s "
                     f"after switching on): worst attenuation over all axes and windows **{worst:.0f}×** "
                     f"({20 * math.log10(worst):.0f} dB; target ≥ 20 dB); median of the per-window worst "
                     f"{np.median(per):.0f}× ({time.perf_counter() - t0:.0f} s wall).")
        lines.append("")
    lines.append("Reproduce: `python -m bench.run --only bench_lms`.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(run(quick=True))
