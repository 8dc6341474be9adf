"""The control socket's protocol: newline-delimited JSON requests and replies (pure, no I/O).

Each request is one line holding a JSON object ``{"id": ..., "cmd": ..., ...}``; it gets exactly
one reply line ``{"id": ..., "ok": true, ...}`` or ``{"id": ..., "ok": false, "error": "..."}``.
A ``subscribe`` request, after its reply, also streams event lines
``{"id": <the subscribe id>, "event": "telemetry", "dropped": d, "data": {...}}`` until
the client goes (or sends ``unsubscribe``).  The protocol and every command are documented in
``docs/operating.md``.

Owns: the command list, :func:`parse_request` (one line -> a validated :class:`Request`, or a
:class:`RequestError` naming the field, the value and what was expected; fuzzed by
tests/unit/daemon/test_control_fuzz.py and bench/bench_fuzz.py) and the reply encoding (:func:`encode`,
:func:`ok_reply`, :func:`error_reply`).  Imports only the standard library and
``drivers.sample`` (the axis names).  Not real-time code.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

from drivers.sample import AXES

PROTOCOL_VERSION = 1

COMMANDS = ("status", "get", "set", "enable", "disable", "reset", "identify",
            "subscribe", "unsubscribe", "record", "version")
RECORD_ACTIONS = ("start", "stop", "status")
DEFAULT_SUBSCRIBE_HZ = 10.0
MAX_SUBSCRIBE_HZ = 100_000.0


# ------------------------------------------------------------------------------------------
# request parsing (pure; fuzzed by tests/unit/daemon/test_control_fuzz.py)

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


def shorten(value: Any, limit: int = 60) -> str:
    """``value`` as JSON for an error message, cut to ``limit`` characters."""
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
                         f"got {_type_name(value)} {shorten(value)}")
    name = value.strip().lower()
    if name == "all":
        return None
    if name not in AXES:
        raise ValueError(f"{field} {shorten(value)} is not an axis; expected one of "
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
        raise ValueError(f"axes must be a list of axis names, got {_type_name(val)} {shorten(val)}")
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
        raise ValueError(f"{field} must be a number, got {_type_name(val)} {shorten(val)}")
    val = float(val)
    if not math.isfinite(val) or val <= 0.0:
        raise ValueError(f"{field} must be a finite number > 0, got {shorten(obj[field])}")
    if upper is not None and val > upper:
        raise ValueError(f"{field} must be at most {upper:g}, got {shorten(obj[field])}")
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
                             f"{shorten(key)}")
        axis = obj.get("axis")
        axis = None if axis is None else _axis_name(axis, "axis")
        return {"key": None if key is None else key.strip(), "axis": axis}
    if cmd == "set":
        _check_fields(obj, cmd, ("key", "value", "axis", "axes"))
        key = obj.get("key")
        if not isinstance(key, str) or not key.strip():
            raise ValueError("set needs key: a setting name string (mu, leakage, clamp, ...), got "
                             + ("nothing" if "key" not in obj else f"{_type_name(key)} {shorten(key)}"))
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
                             + ("nothing" if "action" not in obj else shorten(action)))
        path = obj.get("path")
        if path is not None:
            if not isinstance(path, str) or not path or "\x00" in path:
                raise ValueError(f"record path must be a non-empty file path string, got "
                                 f"{_type_name(path)} {shorten(path)}")
            if not os.path.isabs(path) and ".." in path.replace("\\", "/").split("/"):
                raise ValueError(f"record path {shorten(path)} must be absolute or a name "
                                 "inside the daemon's record directory (no '..')")
        if action == "start" and path is None:
            raise ValueError("record start needs path")
        seconds = _positive_number(obj, "seconds")
        if action != "start" and seconds is not None:
            raise ValueError(f"seconds only goes with record start, not {action}")
        out = {"action": action, "path": path, "seconds": seconds}
        for flag in ("mkdir", "overwrite"):  # the two start-only switches
            on = obj.get(flag, False)
            if not isinstance(on, bool):
                raise ValueError(f"record {flag} must be true or false, got {_type_name(on)} "
                                 f"{shorten(on)}")
            if on and action != "start":
                raise ValueError(f"record {flag} only goes with start, not {action}")
            out[flag] = on
        return out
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
        raise RequestError(f"unknown command {shorten(cmd)}; expected one of {', '.join(COMMANDS)}",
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
