"""`amb-hil serve`: the HIL bench playing the DSP board's end of the wire around the plant.

::

    amb-hil serve --transport serial --link /tmp/amb-board          # a pty, slave linked there
    amb-hil serve --transport can --can-interface udp_multicast --can-channel 239.74.163.2
    amb-hil serve ... --lockstep                                    # plant advances per command

The bench runs the board model (hil_sim/board.py) and streams its sample frames at ``--fs``
(real time: absolute deadlines on the monotonic clock; when the bench process itself was late it
catches up, ticking every missed period at its own instant, and sends every sample it made; what
the link does not take at once waits in the board's sample FIFO) and applies each valid command
frame through the board watchdog (``drivers.protocol.BoardWatchdog``: outputs zero until ARM, faded to zero
over ``--trip-fade-ms`` when commands stop for the armed timeout).  Wire format: docs/protocol.md.  ``--lockstep`` advances
the plant only on a command answering the current sample (deterministic, as fast as the PC
answers).  ``--inject`` schedules faults (hil_sim/inject.py).  SIGTERM/SIGINT stop it cleanly
(the link is removed); ``--json`` prints a summary object at exit.

This module owns the serving loops (:class:`Bench`) and the command line; the transports (the
pty, the python-can bus) are hil_sim/links.py, the board model hil_sim/board.py (or the C core,
hil_sim/cboard.py).

Also runnable as ``python -m hil_sim.serve ...`` (same options).

RT-safety: none of this runs in the daemon's hard loop.  The bench's per-tick path (plant step,
encode, send, command decode) uses preallocated buffers and creates only small transient
objects; set-up (plant build and JIT warm-up, link, signal handlers) allocates freely.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
import types

from drivers import protocol as P
from drivers import sample as S
from hil_sim.board import Board
from hil_sim.links import CanLink, LinkError, PtyLink


# --- the serving loops ----------------------------------------------------------------------------
class Bench:
    """The whole bench: a :class:`Board` on a link, run in real time or lockstep.

    ``stop()`` (from a signal handler or another thread) ends :meth:`run` within one period
    (real time) or ``lockstep_timeout`` (lockstep)."""

    def __init__(self, board: Board, link, *, lockstep: bool = False, seconds: float | None = None,
                 lockstep_timeout: float = 0.1):
        self.board = board
        self.link = link
        self.lockstep = lockstep
        self.seconds = seconds
        self.lockstep_timeout = lockstep_timeout
        self.stopping = False
        self.overruns = 0
        self.resends = 0
        self.starved = 0
        self.frames = bytearray(P.SAMPLE_FRAME_LEN)
        self.encode = P.encode_sample_into   # --board c: the firmware core's (hil_sim/cboard.py)
        self._sync = link.kind == "serial"
        self.late_wakeups = 0       # real time: wake-ups after the period had ended ...
        self.max_late_s = 0.0       # ... the worst of them
        self.wall_s = 0.0

    def stop(self, *_):
        self.stopping = True

    def _flush(self) -> None:
        """Send the queued samples, oldest first, as fast as the link takes them; what it does
        not take now stays in the board's FIFO for the next period."""
        b, link = self.board, self.link
        fifo = b.fifo
        inj = b.injector
        if not b.listening():
            # nobody has answered for a while (no PC yet, or it died): as on a real wire the
            # frames the link cannot take now are lost, not queued for a PC that is not there
            # (one that connects later gets fresh samples, not a second of stale ones)
            if link.discard_pending():
                b.unheard += 1
                b.samples_sent -= 1
            if not link.ready():
                b.unheard += fifo.count
                fifo.clear()
                return
        while fifo.count and link.ready():
            s = fifo.oldest()
            n = self.encode(self.frames, s, sync=self._sync)
            view = memoryview(self.frames)[:n]
            if inj:
                inj.transmit(view, s[S.T], link.send)
            elif not link.send(view):
                break                      # the bus refused it: try again next period
            b.mark_sent(s)
            fifo.drop()

    def _done(self) -> bool:
        return self.stopping or (self.seconds is not None and self.board.t >= self.seconds)

    def run(self) -> None:
        t0 = time.monotonic()
        try:
            if self.lockstep:
                self._run_lockstep(t0)
            else:
                self._run_realtime(t0)
        finally:
            self.wall_s = time.monotonic() - t0

    def _run_realtime(self, t0: float) -> None:
        """Period k ends at ``t0 + k / fs`` on the monotonic clock.  Commands are read as they
        arrive until the period ends; then the board ticks.  When this process was itself late
        (a loaded host, SIGSTOP) it first reads the commands that came meanwhile, as a real
        board's UART/CAN interrupt would have, then ticks every period it missed, each at its
        own instant, and sends every sample it made: the plant never waits and no sample is
        skipped (the lateness is reported: ``bench_late``)."""
        b, link = self.board, self.link
        fs = b.fs
        k = 0
        while not self._done():
            due = t0 + (k + 1) / fs
            while True:
                now = time.monotonic()
                if now >= due or self.stopping:
                    break
                link.poll(due - now, b, t0)
            late_s = time.monotonic() - due
            late = int(late_s * fs)
            if late > 0:
                link.poll(0.0, b, t0)
                self.late_wakeups += 1
                self.overruns += late
                if late_s > self.max_late_s:
                    self.max_late_s = late_s
            for _ in range(late + 1):
                k += 1
                b.tick(k / fs)
            self._flush()

    def _run_lockstep(self, t0: float) -> None:
        b, link = self.board, self.link
        b.tick(b.t)
        self._flush()
        while not self._done():
            end = time.monotonic() + self.lockstep_timeout
            while not b.answered and not self.stopping:
                rem = end - time.monotonic()
                if rem <= 0:
                    break
                link.poll(rem, b, t0)
            if self.stopping:
                return
            if b.answered:
                if b.wd.armed:
                    b.wd.last_feed = b.t   # lockstep: the board clock is the plant clock
                b.tick(b.t)
                self._flush()
            elif b.answers == 0:           # no PC in step yet (none, or only its ARM): offer it again
                self.resends += 1
                self._resend_newest()
            else:                          # the PC stopped answering: starve the watchdog, go on
                if b.wd.check(math.inf):
                    b.trip_delays.append(math.nan)
                self.starved += 1
                b.tick(b.t)
                self._flush()

    def _resend_newest(self) -> None:
        b = self.board
        if not b.fifo.count:
            b.fifo.push(b.sample)
        self._flush()

    def summary(self) -> dict:
        b, link = self.board, self.link
        wd = b.wd
        return {
            "transport": link.kind,
            "board": getattr(b, "kind", "py"),
            "link": link.describe(),
            "mode": "lockstep" if self.lockstep else "realtime",
            "fs": b.fs,
            "ticks": b.n,
            "plant_t_s": round(b.t, 6),
            "wall_s": round(self.wall_s, 3),
            "frames_out": link.frames_out,
            "tx_dropped": link.tx_dropped,
            "overruns": self.overruns,
            "bench_late": {"wakeups": self.late_wakeups, "periods_caught_up": self.overruns,
                           "max_ms": round(self.max_late_s * 1e3, 3)},
            "samples": {"made": b.n, "sent": b.samples_sent, "queued": b.fifo.count,
                        "unheard": b.unheard,
                        "fifo_overflow": b.fifo.overflow, "fifo_high_water": b.fifo.high_water,
                        "fifo_capacity": b.fifo.capacity},
            "resends": self.resends,
            "starved": self.starved,
            "commands": {"valid": b.cmds_in, "bad": b.cmds_bad, "stale": b.cmds_stale,
                         "unarmed": b.cmds_unarmed, "arms": b.arms},
            "watchdog": {"armed": wd.armed, "tripped": wd.tripped, "trips": wd.trips,
                         "trip_fades": wd.trip_fades, "fade_ms": round(wd.fade_s * 1e3, 3),
                         "timeout_ms": round(wd.timeout_s * 1e3, 3),
                         "trip_delay_ms": [round(d * 1e3, 3) for d in b.trip_delays if d == d]},
            "lookahead": {"used": wd.lookahead_used, "exhausted": wd.lookahead_exhausted,
                          "extrapolated": wd.extrapolated, "late_periods": wd.late_periods},
            "periods": {"fresh": wd.periods_fresh, "bridged": wd.periods_bridged,
                        "unbridged": wd.periods_unbridged},
            "command_latency": b.latency_percentiles(),
            "injected": dict(b.injector.counts) if b.injector else {},
        }


# --- command line ---------------------------------------------------------------------------------
def _can_id(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer id such as 0x100") from None


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--transport", choices=("serial", "can"), required=True,
                   help="serial: a pty linked at --link; can: a python-can bus")
    p.add_argument("--link", help="serial: path of the symlink to the pty slave (the PC opens it)")
    p.add_argument("--can-interface", help="can: python-can interface (socketcan, virtual, udp_multicast, ...)")
    p.add_argument("--can-channel", help="can: python-can channel (can0, a multicast group, ...)")
    p.add_argument("--can-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="can: extra python-can Bus keyword (repeatable; ints/floats/bools parsed), e.g. port=43114")
    p.add_argument("--can-id-base", type=_can_id, default=P.CAN_ID_BASE_DEFAULT,
                   help="can: command id = base, sample id = base + 1 (default 0x100)")
    p.add_argument("--fs", type=float, default=2000.0, help="sample rate, Hz (default 2000)")
    p.add_argument("--rpm", type=float, default=12000.0, help="spindle speed, rpm (default 12000)")
    p.add_argument("--rpm-ramp", type=float, default=0.0, help="speed ramp, rpm/s")
    p.add_argument("--rpm-end", type=float, default=None, help="speed where the ramp stops, rpm")
    p.add_argument("--imbalance", choices=("paper", "natural", "none"), default="paper",
                   help="imbalance preset, as in simulate: paper (75 um at 12,000 rpm, default), natural, none")
    p.add_argument("--params", metavar="FILE.yaml", default=None,
                   help="plant parameter file (default: hil_sim/params.yaml)")
    p.add_argument("--seed", type=int, default=0, help="noise and injection seed")
    p.add_argument("--no-noise", action="store_true", help="sensor noise and tach jitter off")
    p.add_argument("--seconds", type=float, default=None, help="stop after this much plant time")
    p.add_argument("--lockstep", action="store_true",
                   help="advance the plant on each answering command frame instead of real time")
    p.add_argument("--lockstep-timeout", type=float, default=0.1,
                   help="lockstep: wall seconds without an answer before the sample is re-sent (no PC "
                        "yet) or the watchdog starves and the plant moves on (default 0.1)")
    p.add_argument("--watchdog-ms", type=float, default=50.0,
                   help="board watchdog timeout used when an ARM carries 0 (default 50 ms)")
    p.add_argument("--trip-fade-ms", type=float, default=P.TRIP_FADE_DEFAULT_S * 1e3,
                   help="at a watchdog trip, fade the outputs to zero over this long along the "
                        "continued correction (default 20 ms; 0 = cut to zero at once)")
    p.add_argument("--inject", action="append", default=[], metavar="SPEC",
                   help="fault KIND@START[+DUR][:K=V,...] (repeatable; see hil_sim/inject.py)")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="SCHED_FIFO priority for the bench (0 = normal scheduling)")
    p.add_argument("--board", choices=("py", "c"), default="py",
                   help="the board logic: py (the Python model, hil_sim/board.py; default) or c "
                        "(the firmware's C core, firmware/core via hil_sim/cboard.py: watchdog, "
                        "queue, continuation, fade, the command parser (serial) or CAN FD "
                        "decoder, and the sample frame encoder)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout at exit")


def _one_line_error(self, message: str):
    """argparse errors as one line naming the argument (no usage dump), exit status 2."""
    self.exit(2, f"amb-hil serve: error: {message} (see --help)\n")


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("serve", help="serve the board side of the wire protocol around the plant",
                              description=__doc__.split("\n\n")[0])
    p.error = types.MethodType(_one_line_error, p)
    _add_arguments(p)
    p.set_defaults(func=run_serve)


def _opt_value(v: str):
    low = v.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            return conv(v)
        except ValueError:
            pass
    return v


def _fail(msg: str) -> int:
    print(f"amb-hil serve: error: {msg}", file=sys.stderr)
    return 2


def run_serve(args: argparse.Namespace, *, plant=None, bus=None, ready=None, bench_out=None) -> int:
    """Run the bench from parsed arguments.  ``plant``/``bus`` inject objects (tests);
    ``ready()`` is called once the link is published; ``bench_out`` (a list) receives the Bench."""
    if not (math.isfinite(args.fs) and 1.0 <= args.fs <= 1e6):
        return _fail(f"--fs {args.fs!r}: expected 1 .. 1e6 Hz")
    if not (math.isfinite(args.watchdog_ms) and 0.001 <= args.watchdog_ms <= 65.535):
        return _fail(f"--watchdog-ms {args.watchdog_ms!r}: expected 0.001 .. 65.535 ms")
    if not (math.isfinite(args.trip_fade_ms) and 0.0 <= args.trip_fade_ms <= 1000.0):
        return _fail(f"--trip-fade-ms {args.trip_fade_ms!r}: expected 0 .. 1000 ms "
                     "(0 = cut to zero at a trip)")
    if args.seconds is not None and not (args.seconds > 0 and math.isfinite(args.seconds)):
        return _fail(f"--seconds {args.seconds!r}: expected a duration > 0 s")
    if not (args.lockstep_timeout > 0 and math.isfinite(args.lockstep_timeout)):
        return _fail(f"--lockstep-timeout {args.lockstep_timeout!r}: expected > 0 s")
    if args.transport == "serial" and not args.link:
        return _fail("--link: required with --transport serial (path of the pty symlink)")
    bus_cfg = None
    if args.transport == "can":
        if bus is None and not args.can_interface:
            return _fail("--can-interface: required with --transport can (socketcan, virtual, udp_multicast, ...)")
        if not (0 <= args.can_id_base <= 0x7FE):
            return _fail(f"--can-id-base {args.can_id_base:#x}: expected an 11-bit id 0 .. 0x7FE")
        bus_cfg = {"interface": args.can_interface}
        if args.can_channel:
            bus_cfg["channel"] = args.can_channel
        for kv in args.can_opt:
            k, eq, v = kv.partition("=")
            if not eq or not k:
                return _fail(f"--can-opt {kv!r}: expected KEY=VALUE")
            bus_cfg[k] = _opt_value(v)
    from hil_sim.inject import InjectError, Injector
    try:
        injector = Injector(args.inject, seed=args.seed, fs=args.fs)
    except InjectError as e:
        return _fail(str(e))

    if plant is None:
        try:
            from hil_sim.params import ParamError, load_params
            params = load_params(args.params)
        except (ParamError, OSError) as e:
            return _fail(f"--params {args.params!r}: {e}")
        try:
            from hil_sim.plant import Plant
            plant = Plant(params, fs=args.fs, rpm=args.rpm, rpm_ramp=args.rpm_ramp, rpm_end=args.rpm_end,
                          imbalance=args.imbalance, seed=args.seed, noise=not args.no_noise)
            plant.warmup()
        except ValueError as e:       # the plant names the bad value
            return _fail(str(e))

    try:
        link = PtyLink(args.link) if args.transport == "serial" else CanLink(bus_cfg, args.can_id_base, bus=bus)
    except LinkError as e:
        return _fail(str(e))
    except Exception as e:
        return _fail(f"cannot open the {args.transport} link: {e}")

    if args.rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except (OSError, AttributeError) as e:
            print(f"amb-hil serve: warning: SCHED_FIFO {args.rt_priority} not permitted ({e}); "
                  "running with normal scheduling", file=sys.stderr)

    board_cls = Board
    if getattr(args, "board", "py") == "c":
        from hil_sim import cboard
        try:
            cboard.load()
        except (cboard.CBoardError, OSError) as e:
            link.close()
            return _fail(f"--board c: {e}")
        board_cls = cboard.CBoard
        if args.transport == "serial":
            link.parser = cboard.CStreamParser()         # the firmware's parser on the pty
        else:
            link.decode = cboard.decode_command_can      # ... its CAN FD command decoder
    board = board_cls(plant, args.fs, args.watchdog_ms, injector if injector else None,
                      args.trip_fade_ms)
    bench = Bench(board, link, lockstep=args.lockstep, seconds=args.seconds,
                  lockstep_timeout=args.lockstep_timeout)
    if board_cls is not Board:
        bench.encode = cboard.encode_sample_into         # ... and its sample frame encoder
    if bench_out is not None:
        bench_out.append(bench)
    old = {}
    if ready is None:     # main thread: signals stop the bench cleanly
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, bench.stop)
    try:
        link.publish()
        print(f"amb-hil serve: ready: {link.describe()}, fs {args.fs:g} Hz, "
              f"{'lockstep' if args.lockstep else 'real time'}, watchdog {args.watchdog_ms:g} ms",
              file=sys.stderr, flush=True)
        if ready is not None:
            ready()
        bench.run()
    finally:
        link.close()
        for sig, h in old.items():
            signal.signal(sig, h)
    summ = bench.summary()
    if args.json:
        print(json.dumps(summ), flush=True)
    else:
        lat = summ["command_latency"]
        print(f"amb-hil serve: {summ['ticks']} ticks in {summ['wall_s']} s, {summ['frames_out']} frames out, "
              f"{summ['commands']['valid']} commands ({summ['commands']['bad']} bad), "
              f"{summ['watchdog']['trips']} watchdog trips, {summ['overruns']} overruns, "
              f"command latency p50 {lat.get('p50_us', '-')} µs max {lat.get('max_us', '-')} µs",
              file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="amb-hil serve", description=__doc__.split("\n\n")[0])
    ap.error = types.MethodType(_one_line_error, ap)
    _add_arguments(ap)
    return run_serve(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
