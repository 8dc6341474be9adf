"""``amb-hil``: the MBC500 hardware-in-the-loop model from the command line.

Subcommands::

    amb-hil frf --input 1x --output 1x [--fmin 5] [--fmax 1000] [--points N] [--json] [--plot F.png]
    amb-hil simulate --rpm 12000 --seconds 3 [--json] [--plot F.png] [--record F]
                     [--imbalance paper|natural|none] [--seed N] [--no-noise] [--fs HZ]
    amb-hil serve ...            (the board side of the wire protocol: hil_sim.serve)

Bad arguments exit 2 with one line ``amb-hil <cmd>: error: argument --x: ...``.
See docs/plant.md for the model and the ``--json`` objects.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from drivers.sample import AXES
from lms_core.cli_args import OneLineParser, nonneg, number, positive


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
    sub = ap.add_subparsers(dest="cmd", metavar="{frf,simulate,serve}", parser_class=_Parser)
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
    _params_arg(s)
    from lms_core.closed_loop import add_arguments as _add_lms_arguments
    _add_lms_arguments(s)   # --lms, --axes, --mu, --taps, --reference, --harmonics, --error, --lms-on-at
    s.set_defaults(func=_cmd_simulate)

    from . import serve
    serve.add_subparser(sub)
    return ap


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
    r = frf.measure(params, input=args.input, output=args.output, fmin=args.fmin, fmax=args.fmax,
                    points=args.points, fs=args.fs, amplitude=amp, seed=args.seed, noise=not args.no_noise)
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
        pk = ", ".join(f"{p:.1f}" for p in r.peaks_hz()) or "none"
        print(f"peaks_hz: {pk}")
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
    from lms_core import closed_loop
    lms, err = closed_loop.configure(args)
    if err:
        return _fail(args, err)
    try:
        params = _load_params(args.params)
    except ParamError as exc:
        return _fail(args, f"argument --params: {exc}")
    plant = Plant(params, fs=args.fs, rpm=args.rpm, rpm_ramp=args.rpm_ramp, rpm_end=args.rpm_end,
                  imbalance=args.imbalance, seed=args.seed, noise=not args.no_noise)
    if lms is None:
        res = simulate.run(plant, args.seconds)
    else:
        res, bank, _ = closed_loop.run(plant, args.seconds, lms)
    res.meta.update({"rpm": args.rpm, "rpm_ramp": args.rpm_ramp, "rpm_end": args.rpm_end,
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
        simulate.write_record(res, args.record)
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


def _mkparent(path) -> None:
    Path(path).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
