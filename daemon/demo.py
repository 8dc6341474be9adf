"""``python -m daemon.demo`` — what ``make demo`` runs: the real daemon on the embedded rig.

The supervisor and its hard-loop process on the simulated MBC500 at 12,000 rpm (paper
imbalance), real time, the LMS switched on on all four axes after 0.5 s, 5 s in all.  The
telemetry of the whole run is recorded (``out/demo-telemetry.csv`` + ``.json``); the demo prints
the runout before/after per axis (measured as ``amb-hil simulate`` does) and the loop statistics,
and writes ``out/demo.png``: X/Y displacement at both bearings against time, control off then on
(paper Fig. 11 style).

It states plainly whether it balanced: the attenuation on every axis against the target
(``--target``, 500× on all four axes), and when it did not, exit status 1 and the reasons
(an axis not locked or faulted, μ = 0, the loop losing samples because the host stalled, link
holds, periods the board could not bridge, samples lost).  Exit status 2 for bad arguments or
a bad ``--config``; the daemon's own code when it failed.

Options: ``--seconds``, ``--enable-at``, ``--rpm``, ``--config FILE`` (an ``ambd`` config; the
demo still runs the embedded sim at ``--rpm`` and records into ``--out``), ``--target X``,
``--out DIR``, ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

TARGET_X = 500.0      # attenuation the demo must reach on all four axes to call it balanced


def _plot(csv: Path, png: Path, enable_at_t: float | None, cfg, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from recfile import read_record
    from lms_core.measure import sensor_volts_to_metres

    cols = read_record(csv).columns
    t = np.asarray(cols["t"], dtype=float)
    t = t - t[0]
    fig, axs = plt.subplots(2, 2, figsize=(11, 6), sharex=True, sharey=True)
    for k, axis in enumerate(("1x", "1y", "2x", "2y")):
        ax = axs[k % 2][k // 2]
        x_um = sensor_volts_to_metres(np.asarray(cols[f"sensor_{axis}"], dtype=float),
                                      cfg.sensor.lin_v_per_m, cfg.sensor.cubic_v_per_m3) * 1e6
        ax.plot(t, x_um, lw=0.5)
        if enable_at_t is not None:
            ax.axvline(enable_at_t, color="k", ls="--", lw=0.8)
        ax.set_title(f"bearing {axis[0]}, {axis[1].upper()}")
        ax.set_ylabel("displacement, µm")
        ax.grid(True, alpha=0.3)
    for ax in axs[1]:
        ax.set_xlabel("time, s")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m daemon.demo",
                                 description="run ambd on the embedded rig: LMS off, then on")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--enable-at", type=float, default=0.5)
    ap.add_argument("--rpm", type=float, default=12000.0)
    ap.add_argument("--config", metavar="FILE", default=None,
                    help="an ambd config file (the demo still forces the embedded sim at --rpm "
                         "and records into --out)")
    ap.add_argument("--target", type=float, default=TARGET_X, metavar="X",
                    help=f"attenuation to reach on all four axes (default {TARGET_X:g}x)")
    ap.add_argument("--out", default="out")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = ap.parse_args(argv)
    if not (0 <= args.enable_at < args.seconds):
        ap.error(f"argument --enable-at: {args.enable_at} must be in [0, --seconds)")
    if not args.target > 1:
        ap.error(f"argument --target: {args.target} must be a number > 1 (an attenuation, x)")

    from daemon import logsetup
    from daemon.config import ConfigError, load_config, override
    from daemon.supervisor import Supervisor

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    try:
        cfg = load_config(args.config, [override("driver.kind", "sim"),
                                 override("driver.sim.rpm", float(args.rpm)),
                                 override("telemetry.record_dir", str(out))], environ={})
    except ConfigError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    logsetup.configure("console" if sys.stderr.isatty() else "json", "warning", stream=sys.stderr)
    print(f"ambalance demo: ambd on the embedded MBC500 rig, {args.rpm:g} rpm, paper imbalance; "
          f"LMS ({cfg.axes['1x'].algorithm}) on all axes at {args.enable_at:g} s, "
          f"{args.seconds:g} s in all (compiling kernels on the first run takes a while)")
    sup = Supervisor(cfg, serve_control=False)
    csv = out / "demo-telemetry.csv"
    try:
        sup.install_signals()
        t0 = time.monotonic()
        sup.start()
        if not args.json:
            print(f"loop ready after {time.monotonic() - t0:.1f} s; running {args.seconds:g} s",
                  flush=True)
        # the demo's own output file, replaced by every run (as demo.png is)
        sup.api.record("start", str(csv), None, {"via": "demo"}, overwrite=True)
        code = sup.run(seconds=args.seconds, enable_at=args.enable_at, enable_axes=None)
        summary = sup.summary()
        safety = sup.api.status()["safety"]       # the loop's counters (before the memory goes)
    finally:
        sup.close()
    if code != 0:
        print(f"demo: the daemon stopped with exit code {code}", file=sys.stderr)
        return code
    loop = summary["loop"]
    verdict = judge(summary, safety, cfg, args.target)
    if args.json:
        print(json.dumps({**summary, **verdict}, indent=1))
    else:
        print(f"{'axis':>5} {'before um':>10} {'after um':>9} {'attenuation':>12} {'state':>11}")
        for a, v in summary["axes"].items():
            att = f"{v['attenuation']:.1f}x" if v["attenuation"] else "-"
            print(f"{a:>5} {v['runout_um_before'] or float('nan'):10.2f} "
                  f"{v['runout_um'] or float('nan'):9.3f} {att:>12} {v['state']:>11}")
        w, c = loop["wake_latency_us"], loop["compute_us"]
        print(f"loop: {loop['rate_hz']} Hz; samples sent {loop['samples_sent']}, processed "
              f"{loop['samples_processed']}, lost {loop['samples_lost']}; commands late (bridged "
              f"by the board) {loop['commands_late']}, periods unbridged "
              f"{loop['periods_unbridged']} (horizon {loop['horizon_ms']} ms); wake latency "
              f"p50/p99/p99.9/max {w['p50']}/{w['p99']}/{w['p999']}/{w['max']} us; compute "
              f"{c['p50']}/{c['p99']}/{c['p999']}/{c['max']} us")
    png = out / "demo.png"
    try:
        import numpy as np
        from recfile import read_record as rr
        cols = rr(csv).columns
        t0 = float(np.asarray(cols["t"], dtype=float)[0])
        # the enable instant on the recording's clock: first row where any axis left idle
        states = np.asarray(cols["state_1x"], dtype=float)
        idx = np.nonzero(states != 0)[0]
        t_on = float(np.asarray(cols["t"], dtype=float)[idx[0]]) - t0 if idx.size else None
        _plot(csv, png, t_on, cfg, f"ambd on the simulated MBC500, {args.rpm:g} rpm: "
                                   f"LMS off, then on at the dashed line")
        print(f"plot: {png}   telemetry: {csv}")
    except ImportError as exc:
        print(f"demo: no plot ({exc}; install the 'plot' extra)", file=sys.stderr)
    worst = verdict["worst_attenuation"]
    worst_txt = "none measured" if worst is None else f"{worst:.1f}x"
    if verdict["balanced"]:
        if not args.json:
            print(f"balanced: every axis at least {args.target:g}x (the target; lowest "
                  f"{worst_txt})")
        return 0
    print(f"demo: NOT balanced: target {args.target:g}x on all four axes, lowest {worst_txt}; "
          + "; ".join(verdict["reasons"]), file=sys.stderr)
    return 1


def judge(summary: dict, safety: dict, cfg, target: float) -> dict:
    """Whether the run balanced (every axis's attenuation ≥ ``target``) and, if not, why, from
    the summary, the loop's safety counters and the config."""
    axes = summary["axes"]
    att = {a: v.get("attenuation") for a, v in axes.items()}
    short = [a for a, x in att.items() if x is None or x < target]
    worst = min((x for x in att.values() if x is not None), default=None)
    if not short:
        return {"balanced": True, "target": target, "worst_attenuation": worst, "reasons": []}
    reasons = ["below target: " + ", ".join(
            f"{a} {'not measured' if att[a] is None else format(att[a], '.1f') + 'x'}"
            for a in short)]
    never = [a for a in short if axes[a].get("runout_um_before") is None]
    if never:
        reasons.append("the LMS was never switched on for " + ", ".join(never))
    # raw μ only: the convergence schedule (sync with converge_s > 0) does not use mu
    mu0 = [a for a in short if cfg.axes[a].mu == 0.0
           and not (cfg.axes[a].algorithm == "sync" and cfg.axes[a].converge_s > 0.0)]
    if mu0:
        reasons.append("mu = 0 on " + ", ".join(mu0) + " (the weights never adapt)")
    bad = [f"{a} {axes[a]['state']}" + (f" ({axes[a]['fault']})" if axes[a].get("fault") else "")
           for a in short if axes[a].get("state") != "locked"]
    if bad:
        reasons.append("not locked: " + ", ".join(bad))
    loss = int(safety.get("sample_loss_events") or 0)
    if loss:
        reasons.append(f"the loop lost samples {loss} time(s): the host stalled (safe state: "
                       "weights frozen, the board faded the correction out)")
    holds = int(safety.get("link_holds") or 0)
    if holds:
        reasons.append(f"{holds} link hold(s): sequence gaps or bad frames over their limits")
    loop = summary["loop"]
    unbridged = int(loop.get("periods_unbridged") or 0)
    if unbridged:
        reasons.append(f"{unbridged} period(s) unbridged: the host stalled past the "
                       f"{loop.get('horizon_ms')} ms horizon of the board's predictions")
    lost = int(loop.get("samples_lost") or 0)
    if lost:
        reasons.append(f"{lost} board sample(s) lost (sequence gaps)")
    return {"balanced": False, "target": target, "worst_attenuation": worst,
            "reasons": reasons}


if __name__ == "__main__":
    os.environ.setdefault("NUMBA_CACHE_DIR", str(Path(".numba-cache").resolve()))
    sys.exit(main())
