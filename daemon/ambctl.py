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

Not real-time code (a client process).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import socket
import sys
import time
from typing import Any, Iterator

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
EXIT_CONNECT = 3
EXIT_LOCAL = 4

AXES = ("1x", "1y", "2x", "2y")
SYSTEM_SOCKET_PATH = "/run/ambd/control.sock"
SETTABLE_HELP = ("mu, converge_s, leakage, clamp, reference, harmonics, error, algorithm, ... "
                 "(the daemon validates the key, the type and the configured range)")
MAX_REPLY = 16 * 1024 * 1024


def default_socket_path(env: dict | None = None) -> str:
    """``$AMBD_SOCKET``; else ``/run/ambd/control.sock`` if it exists; else the per-user path
    (``$XDG_RUNTIME_DIR/ambd/control.sock``, else ``/tmp/ambd-$UID/control.sock``) — the same
    place ``ambd`` binds when its config leaves ``control.socket`` null."""
    env = os.environ if env is None else env
    if env.get("AMBD_SOCKET"):
        return env["AMBD_SOCKET"]
    if os.path.exists(SYSTEM_SOCKET_PATH):
        return SYSTEM_SOCKET_PATH
    xdg = env.get("XDG_RUNTIME_DIR")
    if xdg:
        return os.path.join(xdg, "ambd", "control.sock")
    return f"/tmp/ambd-{os.getuid()}/control.sock"


# ------------------------------------------------------------------------------------------
# the client

def _refused_why(path: str) -> str:
    """Why a connect() to ``path`` was refused: a socket nobody listens on (stale), or a path
    that is not a socket at all (the kernel refuses both alike)."""
    import stat
    try:
        mode = os.stat(path).st_mode
    except OSError:
        mode = None
    if mode is not None and not stat.S_ISSOCK(mode):
        kind = ("a regular file" if stat.S_ISREG(mode) else "a directory" if stat.S_ISDIR(mode)
                else "not a socket")
        return (f"connection refused: it is {kind}, not a socket (give --socket the path ambd "
                "prints at start, or set AMBD_SOCKET)")
    return "connection refused (a stale socket: ambd is not running)"


class CannotConnect(Exception):
    """The daemon could not be reached or stopped answering (exit 3)."""


class Refused(Exception):
    """The daemon answered ``ok: false`` (exit 1)."""


class Client:
    """A blocking control-socket client (one connection, requests answered in order)."""

    def __init__(self, path: str, timeout: float = 10.0):
        self.path = path
        self.timeout = timeout
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._ids = itertools.count(1)
        self.pending_events: list[dict] = []

    def connect(self) -> "Client":
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout)
        try:
            sock.connect(self.path)
        except FileNotFoundError:
            sock.close()
            raise CannotConnect(f"cannot connect to {self.path}: no such socket (is ambd running? "
                                "give --socket PATH or set AMBD_SOCKET)") from None
        except PermissionError:
            sock.close()
            raise CannotConnect(f"cannot connect to {self.path}: permission denied (the socket "
                                "admits root, the daemon's user and its group; are you in it?)") from None
        except ConnectionRefusedError:
            sock.close()
            raise CannotConnect(f"cannot connect to {self.path}: {_refused_why(self.path)}") \
                from None
        except socket.timeout:
            sock.close()
            raise CannotConnect(f"cannot connect to {self.path}: timed out after "
                                f"{self.timeout:g} s") from None
        except OSError as exc:
            sock.close()
            raise CannotConnect(f"cannot connect to {self.path}: {exc.strerror or exc}") from None
        self._sock = sock
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self):
        return self.connect() if self._sock is None else self

    def __exit__(self, *exc):
        self.close()

    def send(self, obj: dict) -> None:
        assert self._sock is not None, "connect() first"
        data = (json.dumps(obj, allow_nan=False) + "\n").encode()
        try:
            self._sock.sendall(data)
        except OSError as exc:
            raise CannotConnect(f"lost the connection to {self.path}: {exc.strerror or exc}") from None

    def read_message(self, timeout: float | None = None) -> dict:
        """The next line from the daemon as an object (a reply or an event)."""
        assert self._sock is not None, "connect() first"
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                if not line.strip():
                    continue
                try:
                    msg = json.loads(line)
                except ValueError:
                    raise CannotConnect(f"the daemon at {self.path} sent a line that is not "
                                        f"JSON: {line[:80]!r}") from None
                if not isinstance(msg, dict):
                    raise CannotConnect(f"the daemon at {self.path} sent a non-object: {line[:80]!r}")
                return msg
            if len(self._buf) > MAX_REPLY:
                raise CannotConnect(f"the daemon at {self.path} sent a line over {MAX_REPLY} bytes")
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CannotConnect(f"no answer from {self.path} within {timeout:g} s")
                self._sock.settimeout(left)
            else:
                self._sock.settimeout(None)
            try:
                chunk = self._sock.recv(65536)
            except socket.timeout:
                raise CannotConnect(f"no answer from {self.path} within {timeout:g} s") from None
            except OSError as exc:
                raise CannotConnect(f"lost the connection to {self.path}: "
                                    f"{exc.strerror or exc}") from None
            if not chunk:
                raise CannotConnect(f"the daemon closed the connection on {self.path}")
            self._buf += chunk

    def call(self, cmd: str, timeout: float | None = None, **fields) -> dict:
        """Send one request and return the reply's fields (without ``id``/``ok``).
        Raises :class:`Refused` with the daemon's message, or :class:`CannotConnect`."""
        if self._sock is None:
            self.connect()
        req_id = next(self._ids)
        self.send({"id": req_id, "cmd": cmd, **{k: v for k, v in fields.items() if v is not None}})
        timeout = self.timeout if timeout is None else timeout
        while True:
            msg = self.read_message(timeout)
            if "ok" not in msg:                 # an event of a subscription on this connection
                self.pending_events.append(msg)
                continue
            if msg.get("id") not in (req_id, None):
                continue
            if not msg.get("ok"):
                raise Refused(str(msg.get("error", "refused (no reason given)")))
            return {k: v for k, v in msg.items() if k not in ("id", "ok")}

    def subscribe(self, rate_hz: float, timeout: float | None = None) -> Iterator[dict]:
        """Subscribe on this connection; yields each telemetry event's ``data`` (with the
        ``dropped`` count added as ``_dropped``) until the stream ends."""
        self.call("subscribe", rate_hz=rate_hz)
        while True:
            msg = self.pending_events.pop(0) if self.pending_events else self.read_message(timeout)
            ev = msg.get("event")
            if ev == "telemetry":
                data = dict(msg.get("data") or {})
                data["_dropped"] = msg.get("dropped", 0)
                yield data
            elif ev == "end":
                return


# ------------------------------------------------------------------------------------------
# output helpers

def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


def _mode_text(a: dict) -> str:
    """The error mode in use; with `error: auto` marked so (`auto:force`)."""
    mode = a.get("mode")
    if mode is None:
        return "-"
    return f"auto:{mode}" if a.get("error") == "auto" else str(mode)


def _fmt(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and spec:
        return format(v, spec)
    if isinstance(v, (list, tuple)):
        return ",".join(_fmt(x) for x in v)
    return str(v)


def _print_tree(obj: Any, indent: int = 0) -> None:
    pad = "  " * indent
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, dict):
                print(f"{pad}{k}:")
                _print_tree(v, indent + 1)
            else:
                print(f"{pad}{k}: {_fmt(v)}")
    else:
        print(f"{pad}{_fmt(obj)}")


def _pct(d: Any, key: str) -> str:
    if isinstance(d, dict):
        return _fmt(d.get(key), ".0f")
    return "-"


def render_status(st: dict) -> str:
    """A terminal rendering of the status object (used by ``status`` and ``watch``)."""
    lines = []
    drv = st.get("driver") or {}
    lines.append(f"ambd {st.get('state', '?')}   driver {drv.get('kind', '?')} "
                 f"(frames {_fmt(drv.get('frames_in'))}, bad {_fmt(drv.get('frames_bad'))}, "
                 f"seq gaps {_fmt(drv.get('seq_gaps'))})")
    lines.append(f"speed {_fmt(st.get('rpm'), '.0f')} rpm   tach {_fmt(st.get('tach'))}")
    lp = st.get("loop") or {}
    wl, cu = lp.get("wake_latency_us"), lp.get("compute_us")
    dl = (f"deadline misses {_fmt(lp.get('deadline_misses'))}"
          if lp.get("deadlines", True) else "lockstep: no deadline")
    lines.append(f"loop {_fmt(lp.get('rate_hz'), '.0f')} Hz   ticks {_fmt(lp.get('ticks'))}   "
                 f"{dl}   wake p99 {_pct(wl, 'p99')} us "
                 f"max {_pct(wl, 'max')} us   compute p99 {_pct(cu, 'p99')} us max {_pct(cu, 'max')} us")
    lines.append(f"samples sent {_fmt(lp.get('samples_sent'))}   processed "
                 f"{_fmt(lp.get('samples_processed'))}   lost {_fmt(lp.get('samples_lost'))}   "
                 f"commands late {_fmt(lp.get('commands_late'))} (bridged)   unbridged "
                 f"{_fmt(lp.get('periods_unbridged'))}   horizon {_fmt(lp.get('horizon_ms'))} ms   "
                 f"host p99.9 {_pct(lp.get('host_latency_us'), 'p999')} us")
    lines.append("")
    lines.append(f"{'axis':<5}{'on':<4}{'algorithm':<11}{'mu':>10}  {'state':<11}{'fault':<15}"
                 f"{'runout um':>10}{'atten dB':>10}{'corr V':>9}{'|w|':>9}  {'mode':<13}"
                 f"{'headroom':>9}{'orbit mgn':>10}")
    axes = st.get("axes") or {}
    for name in AXES:
        a = axes.get(name)
        if not isinstance(a, dict):
            continue
        lines.append(f"{name:<5}{_fmt(a.get('enabled')):<4}{_fmt(a.get('algorithm')):<11}"
                     f"{_fmt(a.get('mu'), '.4g'):>10}  {_fmt(a.get('state')):<11}"
                     f"{_fmt(a.get('fault')):<15}{_fmt(a.get('runout_um'), '.2f'):>10}"
                     f"{_fmt(a.get('attenuation_db'), '.1f'):>10}{_fmt(a.get('correction_v'), '.3f'):>9}"
                     f"{_fmt(a.get('weight_norm'), '.3g'):>9}  {_mode_text(a):<13}"
                     f"{_fmt(a.get('headroom'), '+.2f'):>9}{_fmt(a.get('orbit_margin'), '+.2f'):>10}")
    ar = (st.get("safety") or {}).get("auto_reset")
    if isinstance(ar, dict) and isinstance(ar.get("axes"), dict):
        faults = ", ".join(ar.get("faults") or []) or "none"
        parts = []
        for name in AXES:
            x = ar["axes"].get(name)
            if not isinstance(x, dict):
                continue
            txt = f"{name} {_fmt(x.get('auto_resets'))}"
            if x.get("exhausted"):
                txt += " EXHAUSTED (ambctl reset)"
            elif x.get("pending"):
                txt += f" pending {x['pending']}"
            parts.append(txt)
        lines.append("")
        lines.append(f"auto reset of {faults} after {_fmt(ar.get('after_s'), 'g')} s, at most "
                     f"{_fmt(ar.get('max_resets'))} per {_fmt(ar.get('window_s'), 'g')} s: "
                     + ", ".join(parts))
    ident = st.get("identify")
    if isinstance(ident, dict) and ident.get("running"):
        lines.append("")
        lines.append(f"identify: {_fmt(ident.get('phase'))}, {_fmt(ident.get('ticks'))}/"
                     f"{_fmt(ident.get('ticks_total'))} probe ticks")
    return "\n".join(lines)


def _describe_change(key: str, res: dict) -> str:
    axes = res.get("axes")
    if isinstance(axes, dict) and axes:
        parts = []
        for name, ch in axes.items():
            if isinstance(ch, dict) and ("old" in ch or "new" in ch):
                parts.append(f"{name} {_fmt(ch.get('old'))} -> {_fmt(ch.get('new'))}")
            else:
                parts.append(f"{name} {_fmt(ch)}")
        return f"{res.get('key', key)}: " + ", ".join(parts)
    return f"{key}: " + json.dumps(res)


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
        _print_json(st)
    else:
        print(render_status(st))
    return EXIT_OK


def cmd_get(args, client: Client) -> int:
    axes = _axes_arg([args.axis] if args.axis else None)
    res = client.call("get", key=args.key, axis=axes[0] if axes else None)
    if args.json:
        _print_json(res)
    else:
        _print_tree(res)
    return EXIT_OK


def cmd_set(args, client: Client) -> int:
    try:
        value = _parse_value(args.value)
    except ValueError as exc:
        print(f"ambctl set: argument VALUE: {exc}", file=sys.stderr)
        return EXIT_USAGE
    res = client.call("set", key=args.key, value=value, axes=_axes_arg(args.axis))
    if args.json:
        _print_json(res)
    else:
        print(_describe_change(args.key, res))
    return EXIT_OK


def _cmd_axes(name: str):
    past = {"enable": "enabled", "disable": "disabled", "reset": "reset"}[name]

    def run(args, client: Client) -> int:
        axes = _axes_arg(args.axes)
        res = client.call(name, axes=axes)
        if args.json:
            _print_json(res)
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
        _print_json(res)
    else:
        _print_tree(res)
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
            _print_json({"ambctl": mine, "daemon": None, "error": str(exc)})
        else:
            print(f"ambctl {mine}")
        print(f"ambctl: no daemon version: {exc}", file=sys.stderr)
        return EXIT_CONNECT
    if args.json:
        _print_json({"ambctl": mine, "daemon": res})
    else:
        print(f"ambctl {mine}")
        print("ambd " + " ".join(f"{k}={_fmt(v)}" for k, v in res.items()))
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
        _print_json(res) if args.json else _print_tree(res)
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
        _print_json(st)
    else:
        print(f"wrote {st.get('path', path)}: {_fmt(st.get('rows'))} rows, "
              f"{_fmt(st.get('gaps'))} gaps, {_fmt(st.get('missing_ticks'))} ticks missing, "
              f"{_fmt(st.get('missed_samples'))} board samples missed"
              + (", complete" if st.get("complete") else ", INCOMPLETE"))
    if st.get("error"):
        print(f"ambctl record: the daemon reports: {st['error']}", file=sys.stderr)
    if not st.get("complete"):
        print(f"ambctl record: incomplete: {_fmt(st.get('missing_ticks'))} of "
              f"{_fmt(st.get('span_ticks'))} ticks have no row (ended: {st.get('ended')}); "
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
        _print_json(info)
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
