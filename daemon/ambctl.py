"""``ambctl``: talk to a running ``ambd`` over its control socket, and plot records.

::

    ambctl [--socket PATH] [--timeout S] COMMAND ...
    ambctl status [--json]                     the daemon's status object
    ambctl get [KEY] [--axis AXIS] [--json]    settings (all, one key, one axis)
    ambctl set KEY VALUE [--axis AXIS ...]     mu, converge_s, leakage, clamp, reference, harmonics, ...
    ambctl enable|disable|reset [AXIS ...]     default: every axis
    ambctl identify                            secondary-path identification (takes a while)
    ambctl watch [--interval S] [--once | --count N] [--json]
    ambctl record FILE --seconds N [--mkdir] [--overwrite] [--json]
                                               the daemon records full-rate telemetry to FILE
                                               (relative to its telemetry.record_dir)
    ambctl record --stop                       stop a running recording
    ambctl plot FILE [-o PNG] [--json]         Fig. 11-style displacement, orbits, spectrum
    ambctl version [--json]

Exit codes (scriptable): 0 ok; 1 the daemon refused the request (its message on stderr), or a
recording ended incomplete (ticks missing); 2 usage error (argparse: names the argument); 3
cannot connect to or talk with the daemon (names the socket path and why); 4 a local file
could not be read or written (plot).

The socket: ``--socket``, else ``$AMBD_SOCKET``, else ``/run/ambd/control.sock`` if it exists
(the systemd service), else the per-user path ``ambd`` uses by default
(``$XDG_RUNTIME_DIR/ambd/control.sock`` or ``/tmp/ambd-$UID/control.sock``).

The parts: :mod:`daemon.ambctl_client` (the socket and :class:`Client`),
:mod:`daemon.ambctl_format` (what is printed), :mod:`daemon.recplot` (``plot``); this module
holds the commands, the parser and :func:`main` (the exit codes).

Not real-time code (a client process).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

from daemon.ambctl_client import AXES, CannotConnect, Client, Refused, default_socket_path
from daemon.ambctl_format import (describe_change, fmt_value, print_json, print_tree,
                                  render_status)

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_CONNECT = 3
EXIT_LOCAL = 4

SETTABLE_HELP = ("mu, converge_s, leakage, clamp, reference, harmonics, error, algorithm, ... "
                 "(the daemon validates the key, the type and the configured range)")


# ------------------------------------------------------------------------------------------
# commands

def _parse_value(text: str) -> Any:
    """A command-line value: JSON if it parses (numbers, true/false, [lists], "strings"), a
    comma list of such values, else the plain string.  Non-finite numbers are refused."""
    t = text.strip()
    low = t.lower()
    if low in ("nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"):
        raise ValueError(f"value {text!r} is not finite")
    try:
        val = json.loads(t, parse_constant=lambda c: (_ for _ in ()).throw(
            ValueError(f"value {text!r} is not finite")))
    except ValueError as exc:
        if "not finite" in str(exc):
            raise
        if "," in t:
            return [_parse_value(p) for p in t.split(",") if p.strip()]
        return t
    if isinstance(val, float) and not math.isfinite(val):   # 1e999
        raise ValueError(f"value {text!r} is not finite")
    return val


def _axes_arg(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    out: list[str] = []
    for v in values:
        for part in v.split(","):
            p = part.strip().lower()
            if not p:
                continue
            if p == "all":
                return None
            out.append(p)
    return out or None


def _axis_type(text: str) -> str:
    for part in text.split(","):
        p = part.strip().lower()
        if p and p != "all" and p not in AXES:
            raise argparse.ArgumentTypeError(f"{part!r} is not an axis (expected {', '.join(AXES)} "
                                             "or all)")
    return text


def cmd_status(args, client: Client) -> int:
    st = client.call("status")
    if args.json:
        print_json(st)
    else:
        print(render_status(st))
    return EXIT_OK


def cmd_get(args, client: Client) -> int:
    axes = _axes_arg([args.axis] if args.axis else None)
    res = client.call("get", key=args.key, axis=axes[0] if axes else None)
    if args.json:
        print_json(res)
    else:
        print_tree(res)
    return EXIT_OK


def cmd_set(args, client: Client) -> int:
    try:
        value = _parse_value(args.value)
    except ValueError as exc:
        print(f"ambctl set: argument VALUE: {exc}", file=sys.stderr)
        return EXIT_USAGE
    res = client.call("set", key=args.key, value=value, axes=_axes_arg(args.axis))
    if args.json:
        print_json(res)
    else:
        print(describe_change(args.key, res))
    return EXIT_OK


def _cmd_axes(name: str):
    past = {"enable": "enabled", "disable": "disabled", "reset": "reset"}[name]

    def run(args, client: Client) -> int:
        axes = _axes_arg(args.axes)
        res = client.call(name, axes=axes)
        if args.json:
            print_json(res)
        else:
            done = res.get("axes")
            if isinstance(done, dict):
                done = list(done)
            print(f"{past} {' '.join(done) if isinstance(done, list) and done else ' '.join(axes or AXES)}")
        return EXIT_OK
    return run


def cmd_identify(args, client: Client) -> int:
    from cliutil.progress import Progress
    bar = Progress("identify", 0, "ticks", enabled=sys.stderr.isatty() and not args.json)
    if bar.enabled:
        res = _identify_with_progress(args, client, bar)
    else:
        res = client.call("identify", timeout=args.wait)
    if args.json:
        print_json(res)
    else:
        print_tree(res)
    return EXIT_OK


_IDENT_PHASES = {"fading": "fading the balancer out on every axis",
                 "probing": "probing the secondary path (stepped sine, one axis at a time)",
                 "fitting": "probe done; fitting the table",
                 "loading": "storing the table and loading it into the bank"}


def _identify_with_progress(args, client: Client, bar) -> dict:
    """``identify`` on ``client`` in a thread while a second connection polls the daemon's
    ``status.identify`` (the loop's probe tick count) for the bar.  Terminal only."""
    import threading
    box: dict = {}

    def work() -> None:
        try:
            box["res"] = client.call("identify", timeout=args.wait)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the main thread
            box["exc"] = exc

    th = threading.Thread(target=work, name="ambctl-identify", daemon=True)
    th.start()
    phase = None
    poll = Client(client.path, timeout=min(args.timeout, 5.0))
    try:
        while th.is_alive():
            th.join(0.25)
            if not th.is_alive():
                break
            try:
                ident = poll.call("status").get("identify")
            except (CannotConnect, Refused):
                poll.close()
                continue
            if not isinstance(ident, dict) or not ident.get("running"):
                continue
            if ident.get("phase") != phase:
                phase = ident.get("phase")
                if phase == "probing" and ident.get("probe_s") is not None:
                    bar.note(f"identify: {_IDENT_PHASES[phase]}, {ident['probe_s']:g} s of loop "
                             "time")
                else:
                    bar.note(f"identify: {_IDENT_PHASES.get(phase, phase)}")
            if phase == "probing":
                bar.update(int(ident.get("ticks") or 0), int(ident.get("ticks_total") or 0))
    finally:
        poll.close()
        bar.close()
    if "exc" in box:
        raise box["exc"]
    return box["res"]


def cmd_version(args, client: None) -> int:
    """ambctl's own version always; the daemon's when one answers (exit 3 when none does)."""
    from cliutil.args import package_version
    mine = package_version()
    try:
        with Client(args.socket_path, timeout=args.timeout) as c:
            res = c.call("version")
    except CannotConnect as exc:
        if args.json:
            print_json({"ambctl": mine, "daemon": None, "error": str(exc)})
        else:
            print(f"ambctl {mine}")
        print(f"ambctl: no daemon version: {exc}", file=sys.stderr)
        return EXIT_CONNECT
    if args.json:
        print_json({"ambctl": mine, "daemon": res})
    else:
        print(f"ambctl {mine}")
        print("ambd " + " ".join(f"{k}={fmt_value(v)}" for k, v in res.items()))
    return EXIT_OK


def cmd_watch(args, client: Client) -> int:
    count = 1 if args.once else args.count
    tty = sys.stdout.isatty() and not args.json
    n = 0
    try:
        while count is None or n < count:
            t0 = time.monotonic()
            st = client.call("status")
            n += 1
            if args.json:
                print(json.dumps(st), flush=True)
            else:
                frame = f"ambctl watch  {time.strftime('%H:%M:%S')}  (every {args.interval:g} s, " \
                        f"Ctrl-C to stop)\n" + render_status(st)
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J" + frame + "\n")
                    sys.stdout.flush()
                else:
                    print(frame + "\n", flush=True)
            if count is not None and n >= count:
                break
            time.sleep(max(0.0, args.interval - (time.monotonic() - t0)))
    except KeyboardInterrupt:
        pass
    return EXIT_OK


def cmd_record(args, client: Client) -> int:
    if args.stop:
        res = client.call("record", action="stop")
        print_json(res) if args.json else print_tree(res)
        return EXIT_OK
    if not args.file:
        print("ambctl record: argument FILE: required (or --stop)", file=sys.stderr)
        return EXIT_USAGE
    if args.seconds is None or not (math.isfinite(args.seconds) and args.seconds > 0):
        print(f"ambctl record: argument --seconds: must be a number > 0, got {args.seconds}",
              file=sys.stderr)
        return EXIT_USAGE
    # the path goes as typed: the daemon resolves a relative one against its
    # telemetry.record_dir (never against our working directory) and refuses one outside it
    path = args.file
    req = {"action": "start", "path": path, "seconds": args.seconds}
    if args.mkdir:
        req["mkdir"] = True
    if args.overwrite:
        req["overwrite"] = True
    res = client.call("record", **req)
    if not args.json:
        print(f"recording {args.seconds:g} s to {res.get('path', path)} ...", flush=True)
    deadline = time.monotonic() + args.seconds + max(30.0, 0.2 * args.seconds)
    try:
        while True:
            time.sleep(min(0.5, max(0.05, args.seconds / 20)))
            st = client.call("record", action="status")
            if not st.get("active"):
                break
            if time.monotonic() > deadline:
                st = client.call("record", action="stop")
                print(f"ambctl record: the daemon did not finish the {args.seconds:g} s recording "
                      "in time; stopped it", file=sys.stderr)
                break
    except KeyboardInterrupt:
        st = client.call("record", action="stop")
        print("ambctl record: interrupted; recording stopped", file=sys.stderr)
    if args.json:
        print_json(st)
    else:
        print(f"wrote {st.get('path', path)}: {fmt_value(st.get('rows'))} rows, "
              f"{fmt_value(st.get('gaps'))} gaps, {fmt_value(st.get('missing_ticks'))} ticks missing, "
              f"{fmt_value(st.get('missed_samples'))} board samples missed"
              + (", complete" if st.get("complete") else ", INCOMPLETE"))
    if st.get("error"):
        print(f"ambctl record: the daemon reports: {st['error']}", file=sys.stderr)
    if not st.get("complete"):
        print(f"ambctl record: incomplete: {fmt_value(st.get('missing_ticks'))} of "
              f"{fmt_value(st.get('span_ticks'))} ticks have no row (ended: {st.get('ended')}); "
              f"the sidecar {st.get('path', path)}.json lists them", file=sys.stderr)
        return EXIT_REFUSED
    return EXIT_OK


def cmd_plot(args, client: None) -> int:
    from recfile import RecordError
    out = args.output or os.path.splitext(args.file)[0] + ".png"
    try:
        from daemon.recplot import plot_record
        info = plot_record(args.file, out)
    except RecordError as exc:
        print(f"ambctl plot: {exc}", file=sys.stderr)
        return EXIT_LOCAL
    if args.json:
        print_json(info)
        return EXIT_OK
    missing = []
    if info["missing_ticks"] is not None:
        missing.append(f"{info['missing_ticks']} ticks missing")
    if info["missed_samples"] is not None:
        missing.append(f"{info['missed_samples']} board samples missed")
    if not missing:
        missing.append(f"{info['missing_samples']} samples missing")
    w = info["runout_window"]
    if info["runout_um"]:
        runout = (f"runout ({info['runout_method']}, "
                  + (f"{w['revolutions']} revolutions " if w.get("revolutions") else "")
                  + f"{w['t0_s']:.3f}-{w['t1_s']:.3f} s) "
                  + ", ".join(f"{a} {v:.2f} um" for a, v in info["runout_um"].items()))
    else:
        runout = f"no runout: {w['reason']}"
    print(f"wrote {info['png']} ({info['rows']} rows, {info['seconds']:.3g} s, "
          f"{info['gaps']} gap(s): {', '.join(missing)}; {runout})")
    for sp in info["spectra"]:
        if "reason" in sp:
            print(f"  no spectrum {sp['label']}: {sp['reason']}")
    return EXIT_OK


# ------------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ambctl", description="Control a running ambd over its control socket.",
        epilog="Exit codes: 0 ok, 1 the daemon refused (or a recording is incomplete), 2 usage "
               "error, 3 cannot connect, 4 local file error.  See docs/operating.md.")
    from cliutil.args import add_version
    add_version(p)
    p.add_argument("--socket", metavar="PATH", default=None,
                   help="control socket (default: $AMBD_SOCKET, /run/ambd/control.sock if it "
                        "exists, else the per-user path ambd prints)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for a reply (default 10)")
    p.add_argument("--json", action="store_true", help="print JSON (for scripts); also "
                   "accepted after the command")
    jp = argparse.ArgumentParser(add_help=False)
    jp.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                    help="print JSON (for scripts)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    s = sub.add_parser("status", parents=[jp], help="daemon, driver, loop and per-axis status")
    s.set_defaults(func=cmd_status)

    s = sub.add_parser("get", parents=[jp], help="read settings")
    s.add_argument("key", nargs="?", default=None, help="a setting (default: all)")
    s.add_argument("--axis", type=_axis_type, default=None, help="one axis (default: all)")
    s.set_defaults(func=cmd_get)

    s = sub.add_parser("set", parents=[jp], help="change a setting live", description=
                       "Change a setting at a tick boundary; acknowledged once the loop runs "
                       "with it. KEY: " + SETTABLE_HELP + ". VALUE: a number, true/false, a word, "
                       "or a comma list (harmonics 1,2,3).")
    s.add_argument("key", metavar="KEY")
    s.add_argument("value", metavar="VALUE")
    s.add_argument("--axis", "--axes", type=_axis_type, action="append", default=None,
                   help="axis (repeat or comma-separate; default: all)")
    s.set_defaults(func=cmd_set)

    for name, text in (("enable", "switch balancing on (bumpless fade-in)"),
                       ("disable", "switch balancing off (correction fades out)"),
                       ("reset", "zero the adaptive weights")):
        s = sub.add_parser(name, parents=[jp], help=text)
        s.add_argument("axes", nargs="*", type=_axis_type, metavar="AXIS",
                       help="1x 1y 2x 2y or all (default: all)")
        s.set_defaults(func=_cmd_axes(name))

    s = sub.add_parser("identify", parents=[jp], help="identify the secondary path and store it")
    s.add_argument("--wait", type=float, default=600.0, metavar="S",
                   help="seconds to wait for the identification (default 600)")
    s.set_defaults(func=cmd_identify)

    s = sub.add_parser("watch", parents=[jp], help="live view of runout, attenuation, mu, state")
    s.add_argument("--interval", type=float, default=0.25, metavar="S",
                   help="refresh period (default 0.25 s)")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--once", action="store_true", help="one frame, then exit")
    g.add_argument("--count", type=int, default=None, metavar="N", help="N frames, then exit")
    s.set_defaults(func=cmd_watch)

    s = sub.add_parser("record", parents=[jp], help="record full-rate telemetry (CSV + JSON)",
                       description="The daemon writes every tick the loop runs (gaps marked) to "
                                   "FILE (CSV) and FILE.json; see docs/record-format.md. Exit 1 "
                                   "if the record is incomplete (ticks missing).")
    s.add_argument("file", nargs="?", metavar="FILE", help="CSV file the daemon writes: relative "
                   "to its telemetry.record_dir, or an absolute path inside it")
    s.add_argument("--seconds", type=float, default=None, metavar="N", help="duration")
    s.add_argument("--stop", action="store_true", help="stop a running recording")
    s.add_argument("--mkdir", action="store_true", help="let the daemon create FILE's missing "
                   "directories (inside telemetry.record_dir)")
    s.add_argument("--overwrite", action="store_true", help="replace FILE (and FILE.json) if "
                   "it exists (default: refused, nothing written)")
    s.set_defaults(func=cmd_record)

    s = sub.add_parser("plot", parents=[jp], help="PNG of a record: displacement, orbits, spectrum")
    s.add_argument("file", metavar="FILE", help="a record CSV")
    s.add_argument("-o", "--output", metavar="PNG", default=None, help="default: FILE with .png")
    s.set_defaults(func=cmd_plot, local=True)

    s = sub.add_parser("version", parents=[jp], help="ambctl's version, and the daemon's "
                       "when one answers")
    s.set_defaults(func=cmd_version, local=True)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("timeout", "interval", "wait"):
        val = getattr(args, name, None)
        if val is not None and not (math.isfinite(val) and val > 0):
            parser.error(f"argument --{name}: must be a number > 0, got {val}")
    if getattr(args, "count", None) is not None and args.count < 1:
        parser.error(f"argument --count: must be >= 1, got {args.count}")
    path = args.socket or default_socket_path()
    args.socket_path = path
    if getattr(args, "local", False):
        try:
            return args.func(args, None)
        except BrokenPipeError:      # stdout closed (| head)
            return EXIT_OK
    client = Client(path, timeout=args.timeout)
    try:
        with client:
            return args.func(args, client)
    except Refused as exc:
        print(f"ambctl {args.command}: refused: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    except CannotConnect as exc:
        print(f"ambctl: {exc}", file=sys.stderr)
        return EXIT_CONNECT
    except BrokenPipeError:      # stdout closed (| head)
        return EXIT_OK
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":   # pragma: no cover
    sys.exit(main())
