"""The control socket: newline-delimited JSON on a Unix-domain socket, in the supervisor process.

Each request is one line holding a JSON object ``{"id": ..., "cmd": ..., ...}``; it gets exactly
one reply line ``{"id": ..., "ok": true, ...}`` or ``{"id": ..., "ok": false, "error": "..."}``.
A ``subscribe`` request, after its reply, also streams event lines
``{"id": <the subscribe id>, "event": "telemetry", "dropped": d, "data": {...}}`` until
the client goes (or sends ``unsubscribe``).  The protocol and every command are documented in
``docs/operating.md``; the methods called are the ``ControlAPI`` of ``docs/architecture.md``.

:class:`ControlServer` runs an asyncio loop in its own thread.  API calls may block (``set``
waits for the hard loop's acknowledgement), so they run in small thread pools and never hold up
other clients; quick queries (status, get, version) and changes have separate pools so a slow
``identify`` cannot delay a ``status``.  Robustness: malformed or non-object JSON, unknown
commands and bad fields each get an error reply; a line longer than ``max_line`` gets an error
and the connection is closed; a client that does not read its replies within
``write_timeout`` is closed; a subscriber that stops reading has events dropped (and counted in
the next event it does get) and is closed after ``stall_timeout``; beyond ``max_clients``
connections a newcomer gets an error and is closed.

Access: the socket file gets ``mode`` and ``group`` (chmod/chown before it appears under its
name), so the kernel refuses anyone without write permission; in addition each peer's
credentials (``SO_PEERCRED``) are checked by :func:`authorize` and passed to the API as
``peer = {"uid", "gid", "pid"}``.

Nothing here is real-time code: it never runs in, or shares a process with, the hard loop.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import errno
import grp
import json
import math
import os
import socket
import stat
import struct
import threading
import time
from typing import Any

import structlog

from daemon.errors import ConfigError, ControlError

AXES: tuple[str, ...] = ("1x", "1y", "2x", "2y")   # = drivers.sample.AXES
PROTOCOL_VERSION = 1
SUN_PATH_MAX = 107          # Linux sockaddr_un.sun_path is 108 bytes including the NUL

COMMANDS = ("status", "get", "set", "enable", "disable", "reset", "identify",
            "subscribe", "unsubscribe", "record", "version")
RECORD_ACTIONS = ("start", "stop", "status")
DEFAULT_SUBSCRIBE_HZ = 10.0
MAX_SUBSCRIBE_HZ = 100_000.0

_log = structlog.get_logger("ambd.control")


# ------------------------------------------------------------------------------------------
# request parsing (pure; fuzzed by tests/test_control.py)

class RequestError(Exception):
    """A request that cannot be served; ``id`` is the request's id when it could be read."""

    def __init__(self, message: str, req_id: Any = None):
        super().__init__(message)
        self.message = message
        self.id = req_id


@dataclasses.dataclass(frozen=True)
class Request:
    id: Any
    cmd: str
    args: dict


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON (values must be finite numbers)")


def _short(value: Any, limit: int = 60) -> str:
    try:
        text = json.dumps(value, allow_nan=False)
    except (TypeError, ValueError, RecursionError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _type_name(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _axis_name(value: Any, field: str) -> str | None:
    if not isinstance(value, str):
        raise ValueError(f"{field} must be an axis name string (one of {', '.join(AXES)} or all), "
                         f"got {_type_name(value)} {_short(value)}")
    name = value.strip().lower()
    if name == "all":
        return None
    if name not in AXES:
        raise ValueError(f"{field} {_short(value)} is not an axis; expected one of "
                         f"{', '.join(AXES)} or all")
    return name


def _axes_field(obj: dict) -> list[str] | None:
    """``axis`` (one name) or ``axes`` (a list, or one name); ``all``/absent/null = every axis."""
    if "axis" in obj and "axes" in obj:
        raise ValueError("give either axis or axes, not both")
    if "axis" in obj:
        if obj["axis"] is None:
            return None
        one = _axis_name(obj["axis"], "axis")
        return None if one is None else [one]
    if "axes" not in obj or obj["axes"] is None:
        return None
    val = obj["axes"]
    if isinstance(val, str):
        one = _axis_name(val, "axes")
        return None if one is None else [one]
    if not isinstance(val, list):
        raise ValueError(f"axes must be a list of axis names, got {_type_name(val)} {_short(val)}")
    if not val:
        raise ValueError("axes is an empty list; omit it (or give \"all\") for every axis")
    out: list[str] = []
    for i, item in enumerate(val):
        name = _axis_name(item, f"axes[{i}]")
        if name is None:
            return None
        if name not in out:
            out.append(name)
    return [a for a in AXES if a in out]     # canonical order


def _positive_number(obj: dict, field: str, upper: float | None = None) -> float | None:
    if field not in obj or obj[field] is None:
        return None
    val = obj[field]
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise ValueError(f"{field} must be a number, got {_type_name(val)} {_short(val)}")
    val = float(val)
    if not math.isfinite(val) or val <= 0.0:
        raise ValueError(f"{field} must be a finite number > 0, got {_short(obj[field])}")
    if upper is not None and val > upper:
        raise ValueError(f"{field} must be at most {upper:g}, got {_short(obj[field])}")
    return val


def _check_fields(obj: dict, cmd: str, allowed: tuple[str, ...]) -> None:
    extra = sorted(k for k in obj if k not in ("id", "cmd") and k not in allowed)
    if extra:
        ok = ", ".join(allowed) if allowed else "none"
        raise ValueError(f"unknown field{'s' if len(extra) > 1 else ''} "
                         f"{', '.join(repr(k) for k in extra)} for {cmd} (allowed: {ok})")


def _finite_json(value: Any, path: str = "value", depth: int = 0) -> None:
    if depth > 8:
        raise ValueError(f"{path} nests too deeply")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{path} must be finite, got {value!r}")
    if isinstance(value, list):
        for i, v in enumerate(value):
            _finite_json(v, f"{path}[{i}]", depth + 1)
    elif isinstance(value, dict):
        for k, v in value.items():
            _finite_json(v, f"{path}.{k}", depth + 1)


def _parse_args(cmd: str, obj: dict) -> dict:
    if cmd in ("status", "identify", "version", "unsubscribe"):
        _check_fields(obj, cmd, ())
        return {}
    if cmd == "get":
        _check_fields(obj, cmd, ("key", "axis"))
        key = obj.get("key")
        if key is not None and (not isinstance(key, str) or not key.strip()):
            raise ValueError(f"key must be a setting name string or null, got {_type_name(key)} "
                             f"{_short(key)}")
        axis = obj.get("axis")
        axis = None if axis is None else _axis_name(axis, "axis")
        return {"key": None if key is None else key.strip(), "axis": axis}
    if cmd == "set":
        _check_fields(obj, cmd, ("key", "value", "axis", "axes"))
        key = obj.get("key")
        if not isinstance(key, str) or not key.strip():
            raise ValueError("set needs key: a setting name string (mu, leakage, clamp, ...), got "
                             + ("nothing" if "key" not in obj else f"{_type_name(key)} {_short(key)}"))
        if "value" not in obj or obj["value"] is None:
            raise ValueError(f"set {key.strip()} needs a value")
        _finite_json(obj["value"])
        return {"key": key.strip(), "value": obj["value"], "axes": _axes_field(obj)}
    if cmd in ("enable", "disable", "reset"):
        _check_fields(obj, cmd, ("axis", "axes"))
        return {"axes": _axes_field(obj)}
    if cmd == "subscribe":
        _check_fields(obj, cmd, ("rate_hz",))
        rate = _positive_number(obj, "rate_hz", MAX_SUBSCRIBE_HZ)
        return {"rate_hz": DEFAULT_SUBSCRIBE_HZ if rate is None else rate}
    if cmd == "record":
        _check_fields(obj, cmd, ("action", "path", "seconds", "mkdir", "overwrite"))
        action = obj.get("action")
        if action not in RECORD_ACTIONS:
            raise ValueError(f"record action must be one of {', '.join(RECORD_ACTIONS)}, got "
                             + ("nothing" if "action" not in obj else _short(action)))
        path = obj.get("path")
        if path is not None:
            if not isinstance(path, str) or not path or "\x00" in path:
                raise ValueError(f"record path must be a non-empty file path string, got "
                                 f"{_type_name(path)} {_short(path)}")
            if not os.path.isabs(path) and ".." in path.replace("\\", "/").split("/"):
                raise ValueError(f"record path {_short(path)} must be absolute or a name "
                                 "inside the daemon's record directory (no '..')")
        if action == "start" and path is None:
            raise ValueError("record start needs path")
        seconds = _positive_number(obj, "seconds")
        if action != "start" and seconds is not None:
            raise ValueError(f"seconds only goes with record start, not {action}")
        mkdir = obj.get("mkdir", False)
        if not isinstance(mkdir, bool):
            raise ValueError(f"record mkdir must be true or false, got {_type_name(mkdir)} "
                             f"{_short(mkdir)}")
        if mkdir and action != "start":
            raise ValueError(f"record mkdir only goes with start, not {action}")
        overwrite = obj.get("overwrite", False)
        if not isinstance(overwrite, bool):
            raise ValueError(f"record overwrite must be true or false, got "
                             f"{_type_name(overwrite)} {_short(overwrite)}")
        if overwrite and action != "start":
            raise ValueError(f"record overwrite only goes with start, not {action}")
        return {"action": action, "path": path, "seconds": seconds, "mkdir": mkdir,
                "overwrite": overwrite}
    raise AssertionError(cmd)  # pragma: no cover - guarded by the caller


def parse_request(line: bytes | str) -> Request:
    """Parse and validate one request line.  Raises :class:`RequestError` naming the problem
    (with the request's id when it could be read); never raises anything else."""
    try:
        text = line.decode("utf-8") if isinstance(line, (bytes, bytearray)) else str(line)
    except UnicodeDecodeError as exc:
        raise RequestError(f"request is not valid UTF-8 ({exc.reason} at byte {exc.start})") from None
    try:
        obj = json.loads(text, parse_constant=_reject_constant)
    except RecursionError:
        raise RequestError("request nests too deeply") from None
    except ValueError as exc:       # json.JSONDecodeError, NaN/Infinity, >4300-digit integers
        raise RequestError(f"malformed JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise RequestError(f"request must be a JSON object {{\"id\": ..., \"cmd\": ...}}, got "
                           f"{_type_name(obj)}")
    req_id = obj.get("id")
    if isinstance(req_id, (dict, list)) or isinstance(req_id, bool) or (
            isinstance(req_id, float) and not math.isfinite(req_id)):
        raise RequestError(f"id must be a string, a number or null, got {_type_name(req_id)}")
    if isinstance(req_id, str) and len(req_id) > 256:
        raise RequestError("id is longer than 256 characters")
    cmd = obj.get("cmd")
    if not isinstance(cmd, str):
        raise RequestError("request needs cmd: a command name string (one of "
                           f"{', '.join(COMMANDS)})" + ("" if "cmd" not in obj else
                                                         f", got {_type_name(cmd)}"), req_id)
    if cmd not in COMMANDS:
        raise RequestError(f"unknown command {_short(cmd)}; expected one of {', '.join(COMMANDS)}",
                           req_id)
    try:
        args = _parse_args(cmd, obj)
    except ValueError as exc:
        raise RequestError(str(exc), req_id) from None
    return Request(req_id, cmd, args)


# ------------------------------------------------------------------------------------------
# replies

def _jsonable(value: Any, depth: int = 0) -> Any:
    """Plain-JSON copy of an API result: numpy scalars/arrays to Python, non-finite to null."""
    if depth > 32:
        return None
    if value is None or isinstance(value, (bool, str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, depth + 1) for v in value]
    if hasattr(value, "tolist"):          # numpy array or scalar
        return _jsonable(value.tolist(), depth + 1)
    if hasattr(value, "item"):
        return _jsonable(value.item(), depth + 1)
    return str(value)


def encode(obj: dict) -> bytes:
    """One protocol line (UTF-8 JSON + newline)."""
    return (json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False) + "\n").encode()


def error_reply(req_id: Any, message: str) -> dict:
    return {"id": req_id, "ok": False, "error": message}


def ok_reply(req_id: Any, result: Any) -> dict:
    reply: dict = {"id": req_id, "ok": True}
    if isinstance(result, dict):
        for k, v in result.items():
            if k not in ("id", "ok"):
                reply[k] = v
    elif result is not None:
        reply["result"] = result
    return reply


# ------------------------------------------------------------------------------------------
# access control

def peer_credentials(sock: socket.socket) -> dict:
    """``{"uid", "gid", "pid"}`` of the process at the other end (``SO_PEERCRED``)."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return {"uid": uid, "gid": gid, "pid": pid}


def peer_groups(pid: int) -> set[int]:
    """Supplementary group ids of a process (from ``/proc/PID/status``); empty if unknown."""
    try:
        with open(f"/proc/{int(pid)}/status", encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith("Groups:"):
                    return {int(g) for g in line.split()[1:] if g.isdigit()}
    except (OSError, ValueError):
        pass
    return set()


def authorize(peer: dict, *, owner_uid: int, group_gid: int, mode: int,
              groups: set[int] | None = None) -> str | None:
    """Decide whether a peer may use the socket, mirroring its file mode and group.

    Root always may; the daemon's own user may if the mode grants the owner write; a member of
    ``group_gid`` (primary or supplementary, ``groups``) if it grants the group write; anyone if
    it grants others write.  Returns ``None`` when allowed, else the reason for the refusal.
    """
    uid, gid = peer.get("uid"), peer.get("gid")
    if uid == 0:
        return None
    if uid == owner_uid and mode & stat.S_IWUSR:
        return None
    in_group = gid == group_gid or group_gid in (groups or set())
    if in_group and mode & stat.S_IWGRP:
        return None
    if mode & stat.S_IWOTH:
        return None
    return (f"peer uid {uid} gid {gid} (pid {peer.get('pid')}) is not allowed: the socket admits "
            f"root, the daemon's user (uid {owner_uid}) and members of group {group_gid} "
            f"(mode {mode:04o})")


def resolve_group(group: int | str | None) -> int:
    """A group name or gid as a gid (``None`` = the daemon's effective gid)."""
    if group is None:
        return os.getegid()
    if isinstance(group, bool):
        raise ConfigError(f"control socket group must be a group name or gid, got {group!r}")
    if isinstance(group, int):
        if group < 0:
            raise ConfigError(f"control socket group gid must be >= 0, got {group}")
        return group
    if isinstance(group, str) and group.isdigit():
        return int(group)
    try:
        return grp.getgrnam(str(group)).gr_gid
    except KeyError:
        raise ConfigError(f"control socket group {group!r} does not exist on this system") from None


# ------------------------------------------------------------------------------------------
# socket path safety

def _check_dir(path: str) -> None:
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise ControlError(f"socket directory {path} is a symbolic link; refusing to use it")
    if not stat.S_ISDIR(st.st_mode):
        raise ControlError(f"socket directory {path} exists and is not a directory")
    if st.st_uid not in (0, os.geteuid()):
        raise ControlError(f"socket directory {path} is owned by uid {st.st_uid}, not by this "
                           f"daemon (uid {os.geteuid()}) or root; refusing to use it")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not st.st_mode & stat.S_ISVTX:
        raise ControlError(f"socket directory {path} is writable by others (mode "
                           f"{stat.S_IMODE(st.st_mode):04o}) without the sticky bit; someone else "
                           "could replace the socket")


def prepare_socket_dir(path: str, mode: int, gid: int | None) -> None:
    """Make sure the socket's parent directory exists and is safe.

    A directory created here gets permissions derived from the socket's ``mode`` (the group or
    others get search permission only if the socket admits them) and the socket's group; an
    existing one must be a real directory owned by this user or root and not writable by others.
    """
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        grand = os.path.dirname(parent)
        if not os.path.isdir(grand):
            os.makedirs(grand, mode=0o755, exist_ok=True)
        dmode = 0o700 | (0o050 if mode & 0o060 else 0) | (0o005 if mode & 0o006 else 0)
        try:
            os.mkdir(parent, dmode)
        except FileExistsError:
            pass
        else:
            os.chmod(parent, dmode)          # mkdir's mode is filtered by the umask
            if gid is not None and gid != os.getegid():
                try:
                    os.chown(parent, -1, gid)
                except PermissionError as exc:
                    raise ControlError(f"cannot give socket directory {parent} group {gid}: "
                                       f"{exc.strerror}") from None
    _check_dir(parent)


def check_socket_path(path: str) -> None:
    """Refuse a path that would replace anything but a stale socket; remove a stale socket.

    A live socket (a daemon answers on it) is refused too: two daemons must not share one.
    """
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISSOCK(st.st_mode):
        kind = ("a symbolic link" if stat.S_ISLNK(st.st_mode) else
                "a directory" if stat.S_ISDIR(st.st_mode) else "a regular file"
                if stat.S_ISREG(st.st_mode) else "not a socket")
        raise ControlError(f"control socket path {path} exists and is {kind}; refusing to "
                           "replace it (choose another path or remove it)")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(path)
    except (ConnectionRefusedError, FileNotFoundError):
        return                                  # stale: nobody listens; bind replaces it
    except OSError as exc:
        if exc.errno not in (errno.ECONNREFUSED, errno.ENOENT):
            raise ControlError(f"control socket {path} exists and cannot be probed: "
                               f"{exc.strerror}") from None
        return
    finally:
        probe.close()
    raise ControlError(f"control socket {path} is in use by another running process "
                       "(another ambd?); refusing to take it over")


# ------------------------------------------------------------------------------------------
# the server

class _Client:
    __slots__ = ("peer", "writer", "sub", "sub_id", "sub_task", "sub_thread", "dropped",
                 "events", "stalled_since", "closing")

    def __init__(self, peer: dict, writer: asyncio.StreamWriter):
        self.peer = peer
        self.writer = writer
        self.sub = None
        self.sub_id = None
        self.sub_task = None
        self.sub_thread = None
        self.dropped = 0
        self.events = 0
        self.stalled_since = None
        self.closing = False


class ControlServer:
    """Serve the control protocol on a Unix socket, calling ``api`` (a ControlAPI).

    ``start()`` binds (raising :class:`~daemon.errors.ControlError` or ``OSError`` with the reason
    on failure) and returns once the server accepts; ``stop()`` closes every connection, ends
    subscriptions and removes the socket file.  Both are called from the supervisor; neither is
    RT-safe (nor needs to be: this never runs in the hard loop).
    """

    def __init__(self, api, path: str, mode: int = 0o660, group: int | str | None = None,
                 max_line: int = 65536, max_clients: int = 64, *, call_timeout: float = 300.0,
                 write_timeout: float = 10.0, stall_timeout: float = 30.0,
                 idle_timeout: float = 3600.0, sub_high_water: int = 256 * 1024,
                 workers: int = 4):
        if not isinstance(path, str) or not path or "\x00" in path:
            raise ConfigError(f"control socket path must be a non-empty path string, got {path!r}")
        path = os.path.abspath(path)
        if len(os.fsencode(path)) > SUN_PATH_MAX:
            raise ConfigError(f"control socket path {path} is {len(os.fsencode(path))} bytes; a "
                              f"Unix socket path must be at most {SUN_PATH_MAX}")
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode <= 0o777:
            raise ConfigError(f"control socket mode must be an octal permission like 0o660, got "
                              f"{mode!r}")
        if not mode & stat.S_IWUSR:
            raise ConfigError(f"control socket mode {mode:04o} must let the owner write (0o200)")
        for name, val in (("max_line", max_line), ("max_clients", max_clients),
                          ("workers", workers)):
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise ConfigError(f"control socket {name} must be an integer >= 1, got {val!r}")
        self.api = api
        self.path = path
        self.mode = mode
        self.gid = resolve_group(group)
        self.group_given = group is not None
        self.max_line = max_line
        self.max_clients = max_clients
        self.call_timeout = call_timeout
        self.write_timeout = write_timeout
        self.stall_timeout = stall_timeout
        self.idle_timeout = idle_timeout
        self.sub_high_water = sub_high_water
        self.owner_uid = os.geteuid()
        self._workers = workers
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.AbstractServer | None = None
        self._sock: socket.socket | None = None
        self._ino: tuple[int, int] | None = None
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Task] = set()
        self._fast: concurrent.futures.ThreadPoolExecutor | None = None
        self._slow: concurrent.futures.ThreadPoolExecutor | None = None
        self._stopping = threading.Event()
        self.stats = {"connections": 0, "refused": 0, "requests": 0, "errors": 0,
                      "events_sent": 0, "events_dropped": 0, "overlong": 0, "too_many": 0}

    # --- lifecycle -----------------------------------------------------------------------
    def _bind(self) -> socket.socket:
        gid = self.gid if self.group_given else None
        prepare_socket_dir(self.path, self.mode, gid)
        check_socket_path(self.path)
        # bind under a temporary name, set mode and group, then rename into place, so the
        # socket never appears under its name with the umask's permissions
        tmp = os.path.join(os.path.dirname(self.path), f".ctl{os.getpid()}.{threading.get_ident() % 10000}")
        if len(os.fsencode(tmp)) > SUN_PATH_MAX:
            raise ConfigError(f"control socket directory {os.path.dirname(self.path)} is too long "
                              f"for a Unix socket path (at most {SUN_PATH_MAX - 16} bytes)")
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(tmp)
            os.chmod(tmp, self.mode)
            if self.group_given and os.stat(tmp).st_gid != self.gid:
                try:
                    os.chown(tmp, -1, self.gid)
                except PermissionError as exc:
                    raise ControlError(f"cannot give control socket group {self.gid}: "
                                       f"{exc.strerror} (the daemon must be root or a member)") from None
            sock.listen(max(16, self.max_clients))
            os.rename(tmp, self.path)
        except BaseException:
            sock.close()
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        st = os.lstat(self.path)
        self._ino = (st.st_dev, st.st_ino)
        sock.setblocking(False)
        return sock

    def start(self) -> None:
        """Bind the socket and start serving in a background thread (not RT-safe)."""
        if self._thread is not None:
            raise ControlError("control server already started")
        self._stopping.clear()
        self._sock = self._bind()
        self._fast = concurrent.futures.ThreadPoolExecutor(self._workers, "ambd-ctl-query")
        self._slow = concurrent.futures.ThreadPoolExecutor(self._workers, "ambd-ctl-change")
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, args=(ready, failure),
                                        name="ambd-control", daemon=True)
        self._thread.start()
        ready.wait(10.0)
        if failure:
            self._thread.join(1.0)
            self._thread = None
            self._cleanup_file()
            raise failure[0]
        _log.info("control socket listening", path=self.path, mode=f"{self.mode:04o}",
                  gid=self.gid)

    def _run(self, ready: threading.Event, failure: list) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_unix_server(self._handle, sock=self._sock, limit=self.max_line + 2))
        except BaseException as exc:  # pragma: no cover - start_unix_server on a bound socket
            failure.append(exc)
            ready.set()
            loop.close()
            return
        ready.set()
        try:
            loop.run_forever()
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()

    def stop(self, timeout: float = 5.0) -> None:
        """Close every connection, end subscriptions, remove the socket file (not RT-safe)."""
        self._stopping.set()
        loop, thread = self._loop, self._thread
        if loop is not None and thread is not None and thread.is_alive():
            fut = asyncio.run_coroutine_threadsafe(self._shutdown(), loop)
            try:
                fut.result(timeout)
            except (concurrent.futures.TimeoutError, RuntimeError):
                pass
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout)
        for pool in (self._fast, self._slow):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        self._cleanup_file()
        self._thread = None
        self._loop = None

    def _cleanup_file(self) -> None:
        try:
            st = os.lstat(self.path)
            if self._ino == (st.st_dev, st.st_ino):
                os.unlink(self.path)
        except FileNotFoundError:
            pass

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
        for client in list(self._clients):
            self._close_client(client)
        tasks = [t for t in self._tasks if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=2.0)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()

    # --- per connection --------------------------------------------------------------------
    def _close_client(self, client: _Client) -> None:
        if client.closing:
            return
        client.closing = True
        self._end_subscription(client)
        try:
            client.writer.close()
        except Exception:  # pragma: no cover - transport already gone
            pass

    def _end_subscription(self, client: _Client) -> None:
        sub, client.sub = client.sub, None
        if client.sub_task is not None:
            client.sub_task.cancel()
            client.sub_task = None
        if sub is not None:
            try:
                sub.close()
            except Exception as exc:
                _log.warning("subscription close failed", error=str(exc))

    def _write(self, client: _Client, obj: dict) -> None:
        if client.closing or client.writer.is_closing():
            return
        try:
            client.writer.write(encode(obj))
        except Exception as exc:
            _log.warning("control reply could not be encoded", error=f"{type(exc).__name__}: {exc}")
            client.writer.write(encode(error_reply(obj.get("id"), "internal error: the reply "
                                                   "could not be encoded as JSON")))

    async def _reply(self, client: _Client, obj: dict) -> bool:
        """Write one reply and wait until the client takes it; False (and closed) if it will not."""
        self._write(client, obj)
        try:
            await asyncio.wait_for(client.writer.drain(), self.write_timeout)
        except (asyncio.TimeoutError, ConnectionError, OSError):
            self._close_client(client)
            return False
        return not client.closing

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        client = None
        try:
            sock = writer.get_extra_info("socket")
            try:
                peer = peer_credentials(sock)
            except OSError as exc:
                writer.close()
                _log.warning("control peer credentials unavailable", error=str(exc))
                return
            client = _Client(peer, writer)
            self.stats["connections"] += 1
            reason = authorize(peer, owner_uid=self.owner_uid, group_gid=self.gid, mode=self.mode,
                               groups=peer_groups(peer["pid"]) if peer["uid"] != 0 else None)
            if reason is not None:
                self.stats["refused"] += 1
                _log.warning("control connection refused", **peer)
                self._write(client, error_reply(None, "permission denied: " + reason))
                await self._drain_quietly(writer)
                writer.close()
                return
            if len(self._clients) >= self.max_clients:
                self.stats["too_many"] += 1
                self._write(client, error_reply(None, f"too many clients ({self.max_clients} "
                                                      "connected); try again later"))
                await self._drain_quietly(writer)
                writer.close()
                return
            self._clients.add(client)
            await self._serve(client, reader)
        except asyncio.CancelledError:
            pass
        except Exception as exc:  # never let one connection take the server down
            _log.error("control connection failed", error=f"{type(exc).__name__}: {exc}")
        finally:
            if client is not None:
                self._clients.discard(client)
                self._close_client(client)
            self._tasks.discard(task)

    async def _drain_quietly(self, writer) -> None:
        try:
            await asyncio.wait_for(writer.drain(), 1.0)
        except Exception:
            pass

    async def _serve(self, client: _Client, reader: asyncio.StreamReader) -> None:
        buf = bytearray()
        while not client.closing:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), self.idle_timeout)
            except asyncio.TimeoutError:
                if client.sub is not None:       # a subscriber need not send anything
                    continue
                await self._reply(client, error_reply(None, f"idle for {self.idle_timeout:g} s; "
                                                             "closing"))
                return
            except (ConnectionError, OSError):
                return
            if not chunk:                        # client went (or half-closed its side):
                if buf.strip() and len(buf) <= self.max_line:
                    await self._request(client, bytes(buf))   # answer a last unterminated line
                return
            buf += chunk
            while True:
                nl = buf.find(b"\n")
                if nl < 0:
                    break
                line = bytes(buf[:nl])
                del buf[: nl + 1]
                if len(line) > self.max_line:
                    await self._overlong(client)
                    return
                if not line.strip():
                    continue
                if not await self._request(client, line):
                    return
            if len(buf) > self.max_line:
                await self._overlong(client)
                return

    async def _overlong(self, client: _Client) -> None:
        self.stats["overlong"] += 1
        await self._reply(client, error_reply(None, f"request line longer than {self.max_line} "
                                                    "bytes; closing the connection"))
        self._close_client(client)

    async def _request(self, client: _Client, line: bytes) -> bool:
        self.stats["requests"] += 1
        try:
            req = parse_request(line)
        except RequestError as exc:
            self.stats["errors"] += 1
            return await self._reply(client, error_reply(exc.id, exc.message))
        if req.cmd == "subscribe":
            return await self._subscribe(client, req)
        if req.cmd == "unsubscribe":
            if client.sub is None:
                return await self._reply(client, error_reply(req.id, "not subscribed"))
            info = {"unsubscribed": client.sub_id, "events": client.events,
                    "dropped": client.dropped}
            self._end_subscription(client)
            return await self._reply(client, ok_reply(req.id, info))
        reply = await self._call(req, client.peer)
        if not reply["ok"]:
            self.stats["errors"] += 1
        return await self._reply(client, reply)

    def _invoke(self, req: Request, peer: dict):
        a, api = req.args, self.api
        cmd = req.cmd
        if cmd == "status":
            return api.status()
        if cmd == "get":
            return api.get(a["key"], a["axis"])
        if cmd == "set":
            return api.set(a["key"], a["value"], a["axes"], peer)
        if cmd == "enable":
            return api.enable(a["axes"], peer)
        if cmd == "disable":
            return api.disable(a["axes"], peer)
        if cmd == "reset":
            return api.reset(a["axes"], peer)
        if cmd == "identify":
            return api.identify(peer)
        if cmd == "record":
            return api.record(a["action"], a["path"], a["seconds"], peer, mkdir=a["mkdir"],
                              overwrite=a["overwrite"])
        if cmd == "version":
            result = api.version()
            if isinstance(result, dict):
                result = {**result, "protocol": PROTOCOL_VERSION}
            return result
        raise ControlError(f"command {cmd} has no handler")  # pragma: no cover

    async def _call(self, req: Request, peer: dict) -> dict:
        quick = req.cmd in ("status", "get", "version") or (
            req.cmd == "record" and req.args["action"] == "status")
        pool = self._fast if quick else self._slow
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(pool, self._invoke, req, dict(peer))
        try:
            result = await asyncio.wait_for(fut, self.call_timeout)
        except ControlError as exc:
            return error_reply(req.id, str(exc) or f"{req.cmd} refused")
        except asyncio.TimeoutError:
            return error_reply(req.id, f"{req.cmd}: the daemon did not answer within "
                                       f"{self.call_timeout:g} s")
        except (RuntimeError, concurrent.futures.CancelledError) as exc:
            if self._stopping.is_set():
                return error_reply(req.id, f"{req.cmd}: the daemon is shutting down")
            _log.error("control command failed", cmd=req.cmd, error=f"{type(exc).__name__}: {exc}")
            return error_reply(req.id, f"{req.cmd}: internal error: {type(exc).__name__}: {exc}")
        except Exception as exc:
            _log.error("control command failed", cmd=req.cmd, error=f"{type(exc).__name__}: {exc}")
            return error_reply(req.id, f"{req.cmd}: internal error: {type(exc).__name__}: {exc}")
        return ok_reply(req.id, result)

    # --- subscriptions ---------------------------------------------------------------------
    async def _subscribe(self, client: _Client, req: Request) -> bool:
        if client.sub is not None:
            return await self._reply(client, error_reply(
                req.id, f"already subscribed on this connection (id {_short(client.sub_id)}); "
                        "send unsubscribe first or open another connection"))
        loop = asyncio.get_running_loop()
        rate = req.args["rate_hz"]
        try:
            sub = await asyncio.wait_for(
                loop.run_in_executor(self._fast, self.api.subscribe, rate), self.call_timeout)
        except ControlError as exc:
            return await self._reply(client, error_reply(req.id, str(exc) or "subscribe refused"))
        except Exception as exc:
            _log.error("control subscribe failed", error=f"{type(exc).__name__}: {exc}")
            return await self._reply(client, error_reply(
                req.id, f"subscribe: internal error: {type(exc).__name__}: {exc}"))
        client.sub, client.sub_id = sub, req.id
        client.dropped = client.events = 0
        client.stalled_since = None
        granted = getattr(sub, "rate_hz", rate)          # the daemon may cap the rate
        if isinstance(granted, bool) or not isinstance(granted, (int, float)):
            granted = rate
        ok = await self._reply(client, ok_reply(req.id, {"subscribed": True,
                                                          "rate_hz": float(granted)}))
        if not ok:
            return False
        client.sub_task = asyncio.ensure_future(self._pump(client, sub, req.id))
        return True

    async def _pump(self, client: _Client, sub, sub_id) -> None:
        """Move messages from the subscription (a blocking ``get``) to the client, dropping and
        counting them while the client does not keep up; close it after ``stall_timeout``."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue = asyncio.Queue()
        stop = threading.Event()

        def pull() -> None:     # in its own thread: sub.get blocks
            while not stop.is_set() and not self._stopping.is_set():
                try:
                    msg = sub.get(0.2)
                except Exception as exc:   # the subscription ended (daemon stopping, ...)
                    loop.call_soon_threadsafe(queue.put_nowait, ("end", str(exc)))
                    return
                if msg is None:
                    continue
                batch = [msg]
                while len(batch) < 512:
                    try:
                        more = sub.get(0)
                    except Exception:
                        break
                    if more is None:
                        break
                    batch.append(more)
                try:
                    loop.call_soon_threadsafe(queue.put_nowait, ("data", batch))
                except RuntimeError:        # loop closed
                    return

        thread = threading.Thread(target=pull, name="ambd-ctl-sub", daemon=True)
        thread.start()
        transport = client.writer.transport
        try:
            while not client.closing and client.sub is sub:
                kind, payload = await queue.get()
                if kind == "end":
                    self._write(client, {"id": sub_id, "event": "end",
                                         "reason": payload or "subscription ended",
                                         "dropped": client.dropped})
                    break
                for msg in payload:
                    if transport.get_write_buffer_size() > self.sub_high_water:
                        client.dropped += 1
                        self.stats["events_dropped"] += 1
                        now = time.monotonic()
                        if client.stalled_since is None:
                            client.stalled_since = now
                        elif now - client.stalled_since > self.stall_timeout:
                            _log.warning("control subscriber stalled; closing", **client.peer,
                                         dropped=client.dropped)
                            self._close_client(client)
                            return
                        continue
                    client.stalled_since = None
                    client.events += 1
                    self.stats["events_sent"] += 1
                    self._write(client, {"id": sub_id, "event": "telemetry",
                                         "dropped": client.dropped, "data": msg})
        except asyncio.CancelledError:
            pass
        finally:
            stop.set()
            if client.sub is sub:
                client.sub_task = None          # do not cancel ourselves
                self._end_subscription(client)
