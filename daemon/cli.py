"""``ambd``: the balancing daemon's command line.

    ambd --config FILE                       run per the config (examples in systemd/)
    ambd --sim [--rpm 12000] [--seconds N]   the embedded simulated rig, documented defaults
    ambd --sim --seconds 5 --enable-at 0.5 --axes 1x,1y,2x,2y --summary-json
    ambd --probe-host [--probe-seconds 3] [--json]   the host's wake-up latency, then exit

The command line overrides the environment (``AMBD_*``), which overrides the file, which
overrides the defaults (docs/config.md).  ``--config`` may also come from ``$AMBD_CONFIG``.
With ``--summary-json`` stdout carries exactly one JSON object at exit and the log goes to
stderr; otherwise the log goes to stdout (JSON lines when it is not a terminal, for journald).
Two lines on stderr say how start-up goes: one when the loop process starts (the driver is
opened and the kernels compiled: a minute or more on a cold numba cache), one when the loop
ticks, with the time it took and the control socket's path (the socket answers from then on).
``--probe-host`` measures the host's wake-up latency as ``cyclictest -m -p<loop.priority>
-i<1/fs>`` does (daemon/hostprobe.py), prints p50/p99/p99.9/max in µs and exits 0.

Exit status: 0 after a normal stop (SIGTERM, SIGINT, ``--seconds``), 1 when the loop could not
start or failed while running, 2 for bad arguments or a bad configuration.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from daemon.config import AXES, default_socket_path, load_config, override
from daemon.errors import ConfigError
from cliutil.args import OneLineParser, add_version, nonneg, number, positive


def _axes_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError("expected a comma-separated list of 1x,1y,2x,2y")
    if names == ["all"]:
        return list(AXES)
    bad = [n for n in names if n not in AXES]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown axis {bad[0]!r}; expected a comma-separated "
                                         "list of 1x, 1y, 2x, 2y (or all)")
    return names


_positive = number(float, positive, "{text!r} is not a number", "{text!r}: expected a finite number > 0",
                   "_positive")
_nonneg = number(float, nonneg, "{text!r} is not a number", "{text!r}: expected a finite number >= 0",
                 "_nonneg")

#: bad arguments: one line naming the argument (``ambd: error: argument --rpm: ...``), exit
#: status 2; ``--help`` has the usage
_Parser = OneLineParser


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="ambd", description="Adaptive LMS spindle balancing daemon for the MBC500 "
        "(supervisor + 2 kHz hard loop).",
        epilog="Precedence: command line > AMBD_* environment > config file > defaults "
               "(docs/config.md).  Exit status: 0 after a normal stop (SIGTERM, SIGINT, "
               "--seconds), 1 when the loop could not start or failed while running, 2 for bad "
               "arguments or a bad configuration.")
    add_version(ap)
    ap.add_argument("--config", metavar="FILE", help="YAML config file (default: $AMBD_CONFIG, "
                    "else the built-in defaults)")
    ap.add_argument("--sim", action="store_true", help="run on the embedded simulated rig "
                    "(driver.kind=sim; real time, 12000 rpm, paper imbalance unless overridden)")
    ap.add_argument("--driver", choices=("sim", "serial", "can"), help="driver.kind")
    ap.add_argument("--url", help="driver.serial.url (any pyserial URL)")
    ap.add_argument("--can-interface", metavar="I", help="driver.can.interface")
    ap.add_argument("--can-channel", metavar="C", help="driver.can.channel")
    ap.add_argument("--rpm", type=_nonneg, help="driver.sim.rpm (sim only)")
    ap.add_argument("--lockstep", action="store_true", help="driver.sim.mode=lockstep")
    ap.add_argument("--socket", metavar="PATH", help="control.socket")
    ap.add_argument("--no-control", action="store_true", help="do not serve the control socket")
    ap.add_argument("--seconds", type=_positive, metavar="N", help="stop after N s of ticking")
    ap.add_argument("--enable-at", type=_nonneg, metavar="S",
                    help="switch the LMS on S s after the loop is ticking")
    ap.add_argument("--axes", type=_axes_list, metavar="LIST",
                    help="axes for --enable-at, e.g. 1x,1y,2x,2y (default all)")
    ap.add_argument("--priority", type=int, metavar="P", help="loop.priority (0 = no SCHED_FIFO)")
    ap.add_argument("--log-format", choices=("auto", "json", "console"), help="logging.format")
    ap.add_argument("--summary-json", action="store_true",
                    help="print one JSON summary object on stdout at exit (log to stderr)")
    ap.add_argument("--check-config", action="store_true",
                    help="validate the configuration, print it as JSON and exit")
    ap.add_argument("--probe-host", action="store_true",
                    help="measure the host's wake-up latency like cyclictest (a thread at "
                         "loop.priority, absolute sleeps every 1/fs), print p50/p99/p99.9/max "
                         "in µs and exit")
    ap.add_argument("--probe-seconds", type=_positive, default=3.0, metavar="S",
                    help="length of --probe-host (default 3 s)")
    ap.add_argument("--json", action="store_true",
                    help="with --probe-host: print the result as one JSON object")
    return ap


def overrides_from_args(args) -> list:
    ov = []
    if args.sim:
        ov.append(override("driver.kind", "sim", "command line --sim"))
    if args.driver:
        ov.append(override("driver.kind", args.driver, "command line --driver"))
    if args.url:
        ov.append(override("driver.serial.url", args.url, "command line --url"))
    if args.can_interface:
        ov.append(override("driver.can.interface", args.can_interface,
                           "command line --can-interface"))
    if args.can_channel:
        ov.append(override("driver.can.channel", args.can_channel, "command line --can-channel"))
    if args.rpm is not None:
        ov.append(override("driver.sim.rpm", args.rpm, "command line --rpm"))
    if args.lockstep:
        ov.append(override("driver.sim.mode", "lockstep", "command line --lockstep"))
    if args.socket:
        ov.append(override("control.socket", args.socket, "command line --socket"))
    if args.priority is not None:
        ov.append(override("loop.priority", args.priority, "command line --priority"))
    if args.log_format:
        ov.append(override("logging.format", args.log_format, "command line --log-format"))
    # command-line values are typed already: mark them so
    return [o._replace(text=False) for o in ov]


def _probe_host(cfg, args) -> int:
    from daemon import hostprobe
    res = hostprobe.probe(args.probe_seconds, 1.0 / cfg.fs, cfg.loop.priority,
                          mlock=cfg.loop.mlockall)
    for w in res["warnings"]:
        print(f"ambd: warning: {w}", file=sys.stderr)
    print(json.dumps(res) if args.json else f"ambd: {hostprobe.format_result(res)}", flush=True)
    return 0


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.axes and args.enable_at is None:
        ap.error("argument --axes: needs --enable-at S")
    if args.rpm is not None and args.driver not in (None, "sim"):
        ap.error("argument --rpm: only for the sim driver")
    if args.json and not args.probe_host:
        ap.error("argument --json: only with --probe-host (the daemon's summary: --summary-json)")
    path = args.config or os.environ.get("AMBD_CONFIG") or None
    overrides = overrides_from_args(args)
    try:
        cfg = load_config(path, overrides)
    except ConfigError as exc:
        print(f"ambd: error: {exc}", file=sys.stderr)
        return 2
    if args.check_config:
        print(json.dumps(cfg.to_dict(), indent=1))
        return 0
    if args.probe_host:
        return _probe_host(cfg, args)

    from daemon import logsetup
    import structlog
    stream = sys.stderr if args.summary_json else sys.stdout
    logsetup.configure(cfg.logging.format, cfg.logging.level, stream=stream)
    log = structlog.get_logger("ambd")

    from daemon.supervisor import Supervisor
    sock = cfg.control.socket or default_socket_path()
    sup = Supervisor(cfg, config_path=path, overrides=overrides, socket_path=sock,
                     serve_control=not args.no_control)
    log.info("starting", config=path, driver=cfg.driver.kind, fs=cfg.fs,
             rpm=cfg.driver.sim.rpm if cfg.driver.kind == "sim" else None)
    try:
        from daemon.supervisor import StopRequested
        sup.install_signals()
        t_start = time.monotonic()
        print(f"ambd: starting the loop ({cfg.driver.kind} driver, {cfg.fs:g} Hz): opening the "
              "driver and compiling the kernels (a cold numba cache takes a minute or more)",
              file=sys.stderr, flush=True)
        try:
            sup.start()
        except StopRequested as exc:
            log.info("start_aborted", reason=str(exc))
            sup.shutdown()
            return 0
        except RuntimeError as exc:
            log.error("start_failed", reason=str(exc))
            print(f"ambd: error: {exc}", file=sys.stderr)
            sup.shutdown()
            return 1
        except Exception as exc:  # noqa: BLE001 - e.g. the control socket cannot be bound
            log.error("start_failed", reason=f"{type(exc).__name__}: {exc}")
            print(f"ambd: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            sup.shutdown()
            return 1
        took = time.monotonic() - t_start
        where = "no control socket (--no-control)" if args.no_control else f"control socket {sock}"
        print(f"ambd: loop ready after {took:.1f} s; {where}", file=sys.stderr, flush=True)
        code = sup.run(seconds=args.seconds, enable_at=args.enable_at, enable_axes=args.axes)
        if args.summary_json:
            print(json.dumps(sup.summary()), flush=True)
        return code
    finally:
        sup.close()


if __name__ == "__main__":
    raise SystemExit(main())
