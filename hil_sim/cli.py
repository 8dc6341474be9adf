"""``amb-hil``: the MBC500 hardware-in-the-loop model from the command line.

Subcommands::

    amb-hil frf --input 1x --output 1x [--fmin 5] [--fmax 1000] [--points N] [--json] [--plot F.png]
    amb-hil simulate --rpm 12000 --seconds 3 [--json] [--plot F.png] [--record F [--overwrite]]
                     [--imbalance paper|natural|none] [--seed N] [--no-noise] [--fs HZ]
    amb-hil sweep --grid mu=1e-4..1e-1:13:log rpm=1000..40000:14 path-phase-deg=-80..80:5
                  [--algorithms sync,fxlms,paper] [--imbalance paper,natural] [--seeds N]
                  [--seconds S] [--lms-on-at S] [--axes ...] [--harmonics ...] [--error ...]
                  [--out F.parquet|F.csv] [--workers N] [--scheduler tcp://HOST:8786]
                  [--no-dask] [--batch N] [--plot [F.png]]   (hil_sim.sweep, docs/lms.md)
    amb-hil serve ...            (the board side of the wire protocol: hil_sim.serve)

Bad arguments exit 2 with one line ``amb-hil <cmd>: error: argument --x: ...``.
See docs/plant.md for the model and the ``--json`` objects.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from drivers.sample import AXES
from cliutil.args import OneLineParser, add_version, nonneg, number, positive


_Parser = OneLineParser   # one-line error (no usage block), exit status 2

_NAN = "{text!r} is not a number"
_NOT_INT = "{text!r} is not an integer"


def _positive_float(name: str):
    return number(float, positive, _NAN, "{text!r}: expected a number > 0", name)


_nonneg_float = number(float, nonneg, _NAN, "{text!r}: expected a number >= 0", "_nonneg_float")
_finite_float = number(float, math.isfinite, _NAN, "{text!r}: expected a finite number", "_finite_float")
_points = number(int, lambda v: 3 <= v <= 2000, _NOT_INT, "{text!r}: expected an integer in 3..2000",
                 "_points")
_seed = number(int, lambda v: v >= 0, _NOT_INT, "{text!r}: expected an integer >= 0", "_seed")


def _params_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", metavar="FILE.yaml", default=None,
                   help="plant parameter file (default: hil_sim/params.yaml)")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="amb-hil", description="MBC500 hardware-in-the-loop model (hil_sim)")
    add_version(ap)
    sub = ap.add_subparsers(dest="cmd", metavar="{frf,simulate,sweep,serve}", parser_class=_Parser)
    sub.required = True

    f = sub.add_parser("frf", help="stepped-sine FRF of the nonlinear model (paper Fig. 6/7)",
                       description="Stepped-sine FRF from one axis's correction voltage to another's sensor "
                                   "voltage, all PIDs closed, not rotating, no imbalance.")
    f.add_argument("--input", required=True, choices=AXES, help="axis whose correction voltage is driven")
    f.add_argument("--output", required=True, choices=AXES, help="axis whose sensor voltage is measured")
    f.add_argument("--fmin", type=_positive_float("fmin"), default=5.0, help="lowest frequency, Hz (default 5)")
    f.add_argument("--fmax", type=_positive_float("fmax"), default=1000.0,
                   help="highest frequency, Hz, at most fs/2 (default 1000)")
    f.add_argument("--points", type=_points, default=80, help="log-spaced frequencies (default 80)")
    f.add_argument("--amplitude", type=_positive_float("amplitude"), default=None,
                   help="sine amplitude, V (default 0.05: the nominal operating amplitude)")
    f.add_argument("--fs", type=_positive_float("fs"), default=2000.0, help="sample rate, Hz (default 2000)")
    f.add_argument("--seed", type=_seed, default=0, help="noise seed (default 0)")
    f.add_argument("--no-noise", action="store_true", help="switch sensor noise off")
    f.add_argument("--json", action="store_true", help="print one JSON object")
    f.add_argument("--plot", metavar="F.png", default=None, help="write a magnitude/phase plot")
    _params_arg(f)
    f.set_defaults(func=_cmd_frf)

    s = sub.add_parser("simulate", help="closed-loop simulation (analog PIDs; paper Fig. 10 plot)",
                       description="Simulate the rig spinning with its imbalance, PIDs closed.")
    s.add_argument("--rpm", type=_nonneg_float, default=12000.0, help="rotor speed, rpm (default 12000)")
    s.add_argument("--seconds", type=_positive_float("seconds"), default=3.0, help="simulated time, s (default 3)")
    s.add_argument("--rpm-ramp", type=_finite_float, default=0.0, metavar="RPM_PER_S",
                   help="speed ramp, rpm/s (default 0: constant)")
    s.add_argument("--rpm-end", type=_nonneg_float, default=None, metavar="RPM", help="end speed of the ramp, rpm")
    s.add_argument("--imbalance", choices=("paper", "natural", "none"), default="paper",
                   help="imbalance preset: paper (75 um at 12,000 rpm, default), natural (5 um), none")
    s.add_argument("--seed", type=_seed, default=0, help="noise and tach-jitter seed (default 0)")
    s.add_argument("--no-noise", action="store_true", help="switch sensor noise and tach jitter off")
    s.add_argument("--fs", type=_positive_float("fs"), default=2000.0, help="sample rate, Hz (default 2000)")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--plot", metavar="F.png", default=None, help="write a paper Fig. 10 style plot")
    s.add_argument("--record", metavar="F", default=None,
                   help="write the run as CSV F plus JSON sidecar F.json (docs/record-format.md)")
    s.add_argument("--overwrite", action="store_true",
                   help="replace the --record files if they exist (default: refused)")
    s.add_argument("--inject", action="append", default=[], metavar="KIND@START[:K=V,...]",
                   help="a plant event at START s, repeatable: mass_shed (factor, me, phase_deg) or "
                        "speed_step (rpm), as amb-hil serve --inject")
    _params_arg(s)
    from hil_sim.closed_loop import add_arguments as _add_lms_arguments
    _add_lms_arguments(s)   # --lms, --axes, --mu, --taps, --reference, --harmonics, --error, --lms-on-at
    s.set_defaults(func=_cmd_simulate)

    _add_sweep(sub)

    from . import serve
    serve.add_subparser(sub)
    return ap


def _grid_arg(text: str):
    from .sweep_grid import GridError, parse_axis
    try:
        return parse_axis(text)
    except GridError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _choices_list(allowed: tuple[str, ...]):
    def conv(text: str) -> tuple[str, ...]:
        names = [t.strip() for t in text.split(",") if t.strip()]
        bad = [n for n in names if n not in allowed]
        if not names or bad or len(set(names)) != len(names):
            raise argparse.ArgumentTypeError(f"got {text!r}; expected a comma list of distinct names from "
                                             f"{', '.join(allowed)}")
        return tuple(names)
    conv.__name__ = "list"
    return conv


_count = number(int, lambda v: 1 <= v <= 1000, _NOT_INT, "{text!r}: expected an integer in 1..1000", "_count")
_workers = number(int, lambda v: 1 <= v <= 4096, _NOT_INT, "{text!r}: expected an integer in 1..4096", "_workers")
_batch = number(int, lambda v: 1 <= v <= 100000, _NOT_INT, "{text!r}: expected an integer >= 1", "_batch")


def _add_sweep(sub) -> None:
    from hil_sim import closed_loop as C
    from .sweep_case import ALGORITHMS, IMBALANCES

    w = sub.add_parser("sweep", help="design maps: a grid of closed-loop LMS runs on Dask -> one table",
                       description="Run every combination of the grid axes, algorithms, imbalances and "
                                   "seeds as one closed-loop simulate run each, on a Dask cluster; write "
                                   "one row per case to OUT (resumable) and print which mu reaches 20 dB "
                                   "at every speed (docs/lms.md, 'Design maps').")
    w.add_argument("--grid", nargs="+", type=_grid_arg, default=[], metavar="NAME=SPEC",
                   help="axes mu, rpm, path-phase-deg, each NAME=START..STOP:N[:log] or NAME=V1,V2,... "
                        "(default: mu 0.01, rpm 12000, path-phase-deg 0)")
    w.add_argument("--algorithms", type=_choices_list(ALGORITHMS), default=ALGORITHMS, metavar="sync,fxlms,paper",
                   help="algorithms (default all three)")
    w.add_argument("--imbalance", type=_choices_list(IMBALANCES), default=IMBALANCES, metavar="paper,natural",
                   help="imbalance presets (default both)")
    w.add_argument("--seeds", type=_count, default=1, help="noise seeds per operating point (default 1)")
    w.add_argument("--seconds", type=_positive_float("seconds"), default=2.0,
                   help="simulated time per case, s (default 2)")
    w.add_argument("--lms-on-at", type=C.time_arg, default=0.5, metavar="SECONDS",
                   help="time the LMS is switched on (default 0.5 s)")
    w.add_argument("--axes", type=C.axes_arg, default=(0, 1, 2, 3), metavar="1x[,1y,2x,2y]",
                   help="axes the LMS controls (default all four)")
    w.add_argument("--harmonics", type=C.harmonics_arg, default=(1,), metavar="1[,2,3]",
                   help="harmonics of the speed to cancel (default 1)")
    w.add_argument("--error", choices=("displacement", "force"), default="displacement",
                   help="error signal (default displacement)")
    w.add_argument("--fs", type=_positive_float("fs"), default=2000.0, help="sample rate, Hz (default 2000)")
    w.add_argument("--out", metavar="F.parquet|F.csv", default=None,
                   help="results table (default sweep.parquet, or sweep.csv without pyarrow); "
                        "cases already in it are skipped")
    w.add_argument("--workers", type=_workers, default=None,
                   help="LocalCluster worker processes (default: one per core)")
    w.add_argument("--scheduler", metavar="tcp://HOST:8786", default=None,
                   help="run on this existing Dask cluster instead of a LocalCluster")
    w.add_argument("--no-dask", action="store_true", help="run in this process (with --workers 1; debugging)")
    w.add_argument("--batch", type=_batch, default=None,
                   help="cases per Dask task (default: about 6 tasks per worker, at most 64)")
    w.add_argument("--plot", metavar="F.png", nargs="?", const="", default=None,
                   help="draw the stability maps of this grid (default name: OUT with .png)")
    w.set_defaults(func=_cmd_sweep)


def _load_params(path):
    from .params import load_params
    return load_params(path)


def _fail(args, message: str) -> int:
    print(f"amb-hil {args.cmd}: error: {message}", file=sys.stderr)
    return 2


def _cmd_frf(args) -> int:
    from .params import ParamError
    from . import frf

    if args.fmax > args.fs / 2:
        return _fail(args, f"argument --fmax: {args.fmax:g} Hz is above the Nyquist frequency {args.fs / 2:g} Hz (fs/2)")
    if args.fmin >= args.fmax:
        return _fail(args, f"argument --fmin: {args.fmin:g} Hz must be below --fmax {args.fmax:g} Hz")
    try:
        params = _load_params(args.params)
    except ParamError as exc:
        return _fail(args, f"argument --params: {exc}")
    amp = args.amplitude if args.amplitude is not None else frf.DEFAULT_AMPLITUDE_V
    top = frf.NYQUIST_MARGIN * args.fs / 2
    if args.fmax > top:
        # said whatever the output mode: the table's last row is not the frequency asked for
        print(f"amb-hil frf: note: --fmax {args.fmax:g} Hz is at the Nyquist frequency, where a "
              f"sine is sampled at its zeros; the top point is measured at {top:g} Hz "
              f"({frf.NYQUIST_MARGIN:g} fs/2)", file=sys.stderr)
    from cliutil.progress import Progress
    bar = Progress("frf", args.points, "frequencies", enabled=sys.stderr.isatty() and not args.json)
    t0 = time.monotonic()
    bar.note("amb-hil frf: compiling the plant model (numba; cached after the first run) ...")

    def progress(done: int, total: int) -> None:
        if done == 0:
            bar.note(f"amb-hil frf: plant model ready in {time.monotonic() - t0:.1f} s; "
                     f"stepping {total} frequencies")
            bar.start(total)
        bar.update(done, total)

    r = frf.measure(params, input=args.input, output=args.output, fmin=args.fmin, fmax=args.fmax,
                    points=args.points, fs=args.fs, amplitude=amp, seed=args.seed,
                    noise=not args.no_noise, progress=progress)
    bar.close(f"amb-hil frf: {r.freq_hz.size} frequencies in {time.monotonic() - t0:.1f} s")
    if args.plot:
        _mkparent(args.plot)
        frf.plot(r, args.plot)
    if args.json:
        print(json.dumps(r.as_json()))
    else:
        print(f"FRF correction {r.input} -> sensor {r.output}, {r.freq_hz.size} points "
              f"{r.freq_hz[0]:g}-{r.freq_hz[-1]:g} Hz, {r.amplitude_v:g} V stepped sine, PIDs closed")
        print(f"{'freq_hz':>10} {'mag_v_per_v':>12} {'phase_deg':>10}")
        for f_, m_, p_ in zip(r.freq_hz, r.mag, r.phase_deg):
            print(f"{f_:10.2f} {m_:12.4f} {p_:10.1f}")
        pk = ", ".join(f"{p:.1f}" for p in r.peaks_hz())
        noise = r.noise_maxima_hz()
        if r.noise_floor is None:
            print(f"peaks_hz: {pk or 'none'}")
        else:
            print(f"peaks_hz: {pk or 'none'} (resonances: |H| at least {frf.PEAK_SNR:g}x its "
                  f"noise floor; {len(noise)} maxima below that are noise)")
        if args.plot:
            print(f"plot: {args.plot}")
    return 0


def _cmd_simulate(args) -> int:
    from .params import ParamError
    from .plant import Plant
    from . import simulate

    if args.rpm_end is not None and args.rpm_ramp == 0:
        return _fail(args, "argument --rpm-end: needs --rpm-ramp (rpm/s, non-zero)")
    if args.rpm_ramp != 0 and args.rpm_end is not None and (args.rpm_end - args.rpm) * args.rpm_ramp < 0:
        return _fail(args, f"argument --rpm-end: a ramp of {args.rpm_ramp:g} rpm/s from {args.rpm:g} rpm never reaches {args.rpm_end:g} rpm")
    if args.seconds * args.fs < 2:
        return _fail(args, f"argument --seconds: {args.seconds:g} s is shorter than two ticks at {args.fs:g} Hz")
    if args.overwrite and not args.record:
        return _fail(args, "argument --overwrite: only goes with --record F")
    if args.record and not args.overwrite:
        from recfile import sidecar_path
        for p in (Path(args.record), sidecar_path(args.record)):
            if p.exists():        # before the run, not after it
                return _fail(args, f"argument --record: {p} already exists (a record is never "
                                   "overwritten unless asked: --overwrite)")
    from hil_sim import closed_loop
    lms, err = closed_loop.configure(args)
    if err:
        return _fail(args, err)
    try:
        params = _load_params(args.params)
    except ParamError as exc:
        return _fail(args, f"argument --params: {exc}")
    from .inject import PLANT_EVENT_KINDS, InjectError, Injector
    try:
        inj = Injector(args.inject, seed=args.seed, fs=args.fs)
    except InjectError as exc:      # the message already names the option and its spec
        return _fail(args, str(exc))
    bad = [(spec, f.kind) for spec, f in zip(args.inject, inj.faults) if f.kind not in PLANT_EVENT_KINDS]
    if bad:
        return _fail(args, f"--inject {bad[0][0]!r}: {bad[0][1]!r} is a link or sample fault; simulate "
                           "takes the plant events mass_shed and speed_step")
    plant = Plant(params, fs=args.fs, rpm=args.rpm, rpm_ramp=args.rpm_ramp, rpm_end=args.rpm_end,
                  imbalance=args.imbalance, seed=args.seed, noise=not args.no_noise)
    hook = (lambda k, pl: inj.before_step(pl, k / args.fs)) if inj else None
    if lms is None:
        res = simulate.run(plant, args.seconds, on_tick=hook)
    else:
        res, bank, _ = closed_loop.run(plant, args.seconds, lms, on_tick=hook)
    res.meta.update({"inject": list(args.inject), "rpm": args.rpm, "rpm_ramp": args.rpm_ramp, "rpm_end": args.rpm_end,
                     "imbalance": args.imbalance, "seed": args.seed, "noise": not args.no_noise,
                     "params": params.source_path,
                     "lms_on_s": None if lms is None else lms.on_at,
                     "lms_axes": None if lms is None else [AXES[a] for a in lms.axes],
                     "controller": "analog PIDs only" if lms is None else
                     f"analog PIDs + lms_core {lms.algorithm} on {','.join(AXES[a] for a in lms.axes)} "
                     f"from {lms.on_at:g} s"})
    out = simulate.summary(res, args.rpm)
    if lms is not None:
        closed_loop.merge_summary(out, closed_loop.summary_additions(res, lms, bank))
    if args.record:
        _mkparent(args.record)
        simulate.write_record(res, args.record, overwrite=args.overwrite)
    if args.plot:
        _mkparent(args.plot)
        simulate.plot(res, args.plot, title=f"{args.rpm:g} rpm, imbalance {args.imbalance}, " + (
            "PIDs only" if lms is None else f"LMS {lms.algorithm} on {','.join(AXES[a] for a in lms.axes)} at {lms.on_at:g} s"),
            lms_on_s=None if lms is None else lms.on_at)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"simulated {out['sim_seconds']:.3f} s at {args.rpm:g} rpm (imbalance {args.imbalance}) in "
              f"{out['wall_seconds']:.3f} s wall: {out['realtime_factor']:.0f}x real time")
        print("runout over the last 0.2 s (1x, by projection on the rotor angle):")
        print(f"{'axis':>6} {'runout_um':>10} {'peak_um':>9}")
        for ax in AXES:
            a = out["axes"][ax]
            print(f"{ax:>6} {a['runout_um']:10.2f} {a['peak_um']:9.2f}")
        if lms is not None:
            print("\n".join(closed_loop.text_lines(out)))
        if args.record:
            print(f"record: {args.record} (+ {args.record}.json)")
        if args.plot:
            print(f"plot: {args.plot}")
    return 0


def _cmd_sweep(args) -> int:
    import os

    from drivers.sample import AXES as _AX
    from . import sweep, sweep_maps, sweep_store
    from .sweep_grid import DEFAULTS

    names = [name for name, _ in args.grid]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        return _fail(args, f"argument --grid: axis {dup[0]}: given twice; expected each of mu, rpm, "
                           "path-phase-deg at most once")
    grid = {name: [v] for name, v in DEFAULTS.items()}
    grid.update(dict(args.grid))
    if args.lms_on_at < 0.2:
        return _fail(args, f"argument --lms-on-at: {args.lms_on_at:g} s; expected >= 0.2 s "
                           "(the runout before is measured over 0.2 s)")
    if args.lms_on_at >= args.seconds - 0.2:
        return _fail(args, f"argument --lms-on-at: {args.lms_on_at:g} s leaves less than 0.2 s of a "
                           f"{args.seconds:g} s run to measure")
    if args.no_dask and args.scheduler:
        return _fail(args, "argument --no-dask: runs in this process; expected no --scheduler with it")
    if args.no_dask and args.workers not in (None, 1):
        return _fail(args, f"argument --workers: {args.workers}: --no-dask runs in this process; expected --workers 1")
    if args.scheduler and "://" not in args.scheduler:
        return _fail(args, f"argument --scheduler: {args.scheduler!r}; expected an address like tcp://HOST:8786")
    out = args.out or sweep_store.default_path()
    try:
        sweep_store.table_format(out)
    except sweep_store.StoreError as exc:
        return _fail(args, f"argument --out: {exc}")
    if not args.no_dask:
        try:
            import distributed  # noqa: F401
        except ImportError:
            return _fail(args, "dask.distributed is not installed (pip install '.[sweep]'); "
                               "expected it, or --workers 1 --no-dask")
    opts = sweep.Options(seconds=args.seconds, lms_on_at=args.lms_on_at,
                         axes=",".join(_AX[a] for a in args.axes),
                         harmonics=",".join(str(h) for h in args.harmonics), error=args.error, fs=args.fs)
    cases = sweep.build_cases(grid, args.algorithms, args.imbalance, args.seeds, opts)
    _mkparent(out)
    try:
        st = sweep.run_sweep(cases, out, workers=args.workers or (1 if args.no_dask else os.cpu_count()),
                             scheduler=args.scheduler, dask=not args.no_dask, batch=args.batch)
    except sweep_store.StoreError as exc:
        return _fail(args, f"argument --out: {exc}")
    except sweep.ClusterError as exc:
        return _fail(args, f"argument --scheduler: {exc}")
    rate = st.ran / st.elapsed_s if st.elapsed_s > 0 else 0.0
    print(f"sweep: {st.total} cases, {st.skipped} already in {out}, {st.ran} run"
          + (f" in {st.batches} batches of up to {st.batch_size} on {st.engine} ({st.workers} "
             f"worker{'s' if st.workers != 1 else ''}) in {st.elapsed_s:.1f} s: {rate:.2f} cases/s "
             f"(start and warm-up {st.warm_s:.1f} s)" if st.ran else ""))
    ids = {c.case_id for c in cases}
    rows = [r for r in sweep_store.read_file(out) if r["case_id"] in ids]
    print("\n".join(sweep_maps.summary_lines(rows)))
    print(f"table: {out}")
    if args.plot is not None:
        png = args.plot or str(Path(out).with_suffix(".png"))
        _mkparent(png)
        sweep_maps.plot(rows, png)
        print(f"plot: {png}")
    return 0


def _mkparent(path) -> None:
    Path(path).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
