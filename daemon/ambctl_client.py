"""The control-socket client: a blocking connection to ``ambd`` (``docs/operating.md``).

Owns: where the socket is (:func:`default_socket_path`: the same rule ``ambd`` binds by),
:class:`Client` (one connection, requests answered in order, subscription events kept aside)
and its two failures, :class:`CannotConnect` (the message names the socket path and why) and
:class:`Refused` (the daemon's own message).  Used by ``ambctl`` and by the tests.

Imports only the standard library: ``ambctl`` starts in a fraction of a second, and
``drivers`` (whose package pulls in numba through the protocol) would add more than a
second to every command.  So :data:`AXES` is spelled here; tests/unit/daemon/test_ambctl_commands.py checks that
it equals ``drivers.sample.AXES``.

Not real-time code (a client process).
"""

from __future__ import annotations

import itertools
import json
import os
import socket
import stat
import time
from typing import Iterator

AXES = ("1x", "1y", "2x", "2y")             # = drivers.sample.AXES (see above)
SYSTEM_SOCKET_PATH = "/run/ambd/control.sock"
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


def _refused_why(path: str) -> str:
    """Why a connect() to ``path`` was refused: a socket nobody listens on (stale), or a path
    that is not a socket at all (the kernel refuses both alike)."""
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
