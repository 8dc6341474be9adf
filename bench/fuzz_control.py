"""Fuzz inputs and targets for the control protocol (part of ``bench/bench_fuzz.py``): random
request objects and lines (fields, keys, values, strings that are nearly right), through
``daemon.control.parse_request`` and through a live ``ControlServer`` on a socket with a fake
API; every answer must be a reply or an error naming what was wrong, never a crash or a hang."""

from __future__ import annotations

import json
import math
import os
import random
import re
import shutil

from bench.fuzz_harness import MAX_EXAMPLES, Result, _clock  # noqa: F401
from daemon import control as C

# ------------------------------------------------------------------------------------------
# control protocol requests
# ------------------------------------------------------------------------------------------

_FIELDS = ("key", "value", "axis", "axes", "rate_hz", "action", "path", "seconds")
_KEYS = ("mu", "leakage", "clamp", "clamp_v", "reference", "harmonics", "error", "slew_v_per_s",
         "enabled", "")
_STRINGS = ("1x", "1y", "2x", "2y", "all", "ALL", " 1x ", "3z", "", "start", "stop", "status",
            "../etc/passwd", "/var/lib/ambd/run.csv", "run.csv", "a\x00b", "µ", "\u2028",
            "\ud800", "x" * 300, "NaN", "Infinity")


def _rand_value(rng: random.Random, depth: int = 0):
    r = rng.random()
    if r < 0.15:
        return rng.choice([None, True, False])
    if r < 0.35:
        return rng.choice([0, 1, -1, 2 ** 31, 2 ** 64, -(2 ** 63), rng.randint(-10 ** 6, 10 ** 6)])
    if r < 0.55:
        return rng.choice([0.0, 0.02, -0.5, 1e308, -1e-320, 5e-324, rng.uniform(-1e3, 1e3),
                           math.nan, math.inf, -math.inf])
    if r < 0.8:
        return rng.choice(_STRINGS)
    if depth > 3:
        return None
    if r < 0.9:
        return [_rand_value(rng, depth + 1) for _ in range(rng.randint(0, 5))]
    return {rng.choice(_FIELDS + ("x", "id", "cmd")): _rand_value(rng, depth + 1)
            for _ in range(rng.randint(0, 4))}


def _rand_request_obj(rng: random.Random) -> dict:
    obj: dict = {}
    if rng.random() < 0.9:
        obj["id"] = (rng.choice([rng.randint(0, 10 ** 9), "req-7", None, 1.5, "é"])
                     if rng.random() < 0.85 else
                     rng.choice([True, [1], {"a": 1}, "i" * 300, math.nan, -0.0, 10 ** 30]))
    if rng.random() < 0.95:
        obj["cmd"] = (rng.choice(C.COMMANDS) if rng.random() < 0.8
                      else rng.choice(["STATUS", "stat", "", 7, None, "set ", "shutdown"]))
    cmd = obj.get("cmd")
    # mostly the right fields for the command, with plausible values; sometimes wrong ones
    if cmd == "set" or rng.random() < 0.2:
        obj["key"] = rng.choice(_KEYS) if rng.random() < 0.8 else _rand_value(rng)
        obj["value"] = (rng.uniform(-0.1, 0.3) if rng.random() < 0.5 else _rand_value(rng))
    if cmd in ("set", "get", "enable", "disable", "reset") or rng.random() < 0.1:
        r = rng.random()
        if r < 0.4:
            obj["axis"] = rng.choice(_STRINGS[:8]) if rng.random() < 0.8 else _rand_value(rng)
        elif r < 0.8:
            obj["axes"] = ([rng.choice(_STRINGS[:8]) for _ in range(rng.randint(0, 5))]
                           if rng.random() < 0.8 else _rand_value(rng))
    if cmd == "subscribe" or rng.random() < 0.05:
        obj["rate_hz"] = rng.choice([10, 0, -1, 1e9, "10", math.inf, 99999.9, None])
    if cmd == "record" or rng.random() < 0.05:
        obj["action"] = rng.choice(["start", "stop", "status", "pause", None, 1])
        if rng.random() < 0.7:
            obj["path"] = rng.choice(_STRINGS[8:16]) if rng.random() < 0.8 else _rand_value(rng)
        if rng.random() < 0.5:
            obj["seconds"] = rng.choice([10, 0.5, 0, -3, math.nan, "5", None])
        if rng.random() < 0.2:
            obj["mkdir"] = rng.choice([True, False, "yes", 1, None])
    if rng.random() < 0.1:
        obj[rng.choice(["extra", "mu", "Cmd", "id "])] = _rand_value(rng)
    return obj


def _rand_request_line(rng: random.Random) -> tuple[str, bytes]:
    r = rng.random()
    if r < 0.55:
        text = json.dumps(_rand_request_obj(rng), allow_nan=True, ensure_ascii=rng.random() < 0.5)
        return "request", text.encode("utf-8", "surrogatepass")
    if r < 0.8:                                              # textual mutation of a request
        text = json.dumps(_rand_request_obj(rng), allow_nan=True)
        chars = list(text)
        for _ in range(rng.randint(1, 4)):
            op = rng.random()
            pos = rng.randrange(0, len(chars) + 1)
            if op < 0.3 and chars:
                del chars[min(pos, len(chars) - 1)]
            elif op < 0.6:
                chars.insert(pos, rng.choice('{}[]",:0123456789eE.-+ \\ntfn\x00\u00e9'))
            elif op < 0.8:
                chars = chars[:pos]
            else:
                chars[pos:pos] = chars[rng.randrange(0, len(chars) + 1):][:20]
        return "mutated", "".join(chars).encode("utf-8", "surrogatepass")
    if r < 0.88:                                             # raw bytes (often invalid UTF-8)
        return "bytes", bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200)))
    if r < 0.93:                                             # deep nesting
        depth = rng.choice([10, 100, 1000, 5000, 50000])
        inner = "[" * depth + "]" * depth
        if rng.random() < 0.5:
            return "deep", ('{"id":1,"cmd":"set","key":"mu","value":' + inner + "}").encode()
        return "deep", inner.encode()
    if r < 0.97:                                             # huge numbers and tokens
        big = rng.choice(["9" * 5000, "1e99999", "-1e-99999", "NaN", "Infinity", "-Infinity",
                          "1" * 4300, "0." + "1" * 5000])
        return "numbers", ('{"id":' + big + ',"cmd":"set","key":"mu","value":' + big + "}"
                           ).encode()
    # long lines up to the server's default max_line (64 KiB), the longest it passes on
    n = rng.choice([1000, 20000, 65000])
    return "long", ('{"id":"' + "a" * n + '","cmd":"status"}').encode()


_KIND_PATTERNS = [
    (re.compile(r"^malformed JSON"), "malformed JSON"),
    (re.compile(r"not valid UTF-8"), "not UTF-8"),
    (re.compile(r"nests too deeply"), "nests too deeply"),
    (re.compile(r"not valid JSON \(values must be finite"), "NaN/Infinity token"),
    (re.compile(r"must be finite"), "non-finite value"),
    (re.compile(r"^request must be a JSON object"), "not an object"),
    (re.compile(r"^id "), "bad id"),
    (re.compile(r"^request needs cmd"), "missing cmd"),
    (re.compile(r"^unknown command"), "unknown command"),
    (re.compile(r"^unknown field"), "unknown field"),
    (re.compile(r"axis|axes"), "bad axis"),
    (re.compile(r"^set needs key|^key must"), "bad key"),
    (re.compile(r"needs a value"), "missing value"),
    (re.compile(r"^record"), "bad record"),
    (re.compile(r"^seconds|^rate_hz"), "bad number"),
]


def _error_kind(message: str) -> str:
    for pat, kind in _KIND_PATTERNS:
        if pat.search(message):
            return kind
    return "other: " + " ".join(message.split()[:3])


def _control_target():
    def one(rng: random.Random, res: Result) -> None:
        how, line = _rand_request_line(rng)
        t0 = _clock()
        try:
            req = C.parse_request(line)
        except C.RequestError as exc:
            res.parse_s += _clock() - t0
            msg = exc.message
            if not isinstance(msg, str) or not msg.strip():
                res.fail("RequestError without a message", line)
                return
            res.kinds[f"error: {_error_kind(msg)}"] += 1
            try:
                wire = C.encode(C.error_reply(exc.id, msg))
            except Exception as e2:
                res.fail(f"error reply does not encode: {type(e2).__name__}", line)
                return
            if wire.count(b"\n") != 1 or not wire.endswith(b"\n"):
                res.fail("error reply is not exactly one line", line)
            if len(msg) > 2000:
                res.fail(f"error message of {len(msg)} chars (echoes the input?)", line)
            return
        except Exception as exc:
            exc._input = line
            raise
        res.parse_s += _clock() - t0
        res.kinds[f"ok: {req.cmd}"] += 1
        if req.cmd not in C.COMMANDS or not isinstance(req.args, dict):
            res.fail(f"accepted request with cmd {req.cmd!r} / args {type(req.args)}", line)
        try:
            wire = C.encode(C.ok_reply(req.id, req.args))
        except Exception as e2:
            res.fail(f"ok reply does not encode: {type(e2).__name__}", line)
            return
        if wire.count(b"\n") != 1:
            res.fail("ok reply is not exactly one line", line)

    return one


class _FuzzAPI:
    """A ControlAPI that answers everything at once (the server's framing is under test)."""

    def status(self):
        return {"state": "running"}

    def get(self, key, axis):
        return {"key": key, "axis": axis, "value": 0.01}

    def set(self, key, value, axes, peer):
        return {"key": key, "axes": {}}

    def enable(self, axes, peer):
        return {"axes": axes}

    disable = reset = enable

    def identify(self, peer):
        return {"identified": False}

    def subscribe(self, rate_hz):
        from daemon.errors import ControlError
        raise ControlError("subscribe is not part of this fuzz run")

    def record(self, action, path, seconds, peer, mkdir=False, overwrite=False):
        return {"action": action}

    def version(self):
        return {"version": "fuzz"}


def _control_server_target(batch: int = 32):
    """Request lines through a live ControlServer on a Unix socket, pipelined ``batch`` at a
    time; each line must get exactly one reply, in order, with the id the parser reads."""
    import socket as _socket
    import tempfile

    d = tempfile.mkdtemp(prefix="ambfz", dir="/tmp")
    path = os.path.join(d, "control.sock")
    server = C.ControlServer(_FuzzAPI(), path, mode=0o600)
    server.start()
    state: dict = {}

    def connect() -> None:
        if state:
            state["rfile"].close()
            state["conn"].close()
        conn = _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM)
        conn.connect(path)
        conn.settimeout(30.0)
        state.update(conn=conn, rfile=conn.makefile("rb"))

    connect()
    pending: list[bytes] = []

    def expected(line: bytes):
        try:
            req = C.parse_request(line)
        except C.RequestError as exc:
            return False, exc.id, None
        return True, req.id, req.cmd

    def flush(res: Result) -> None:
        conn, rfile = state["conn"], state["rfile"]
        batch_lines = list(pending)
        pending.clear()
        try:
            conn.sendall(b"".join(ln + b"\n" for ln in batch_lines))
        except OSError as exc:
            res.fail(f"server dropped the connection ({type(exc).__name__})", batch_lines[0])
            connect()
            return
        for line in batch_lines:
            raw = rfile.readline()
            if not raw.endswith(b"\n"):
                res.fail("server closed the connection or sent a partial reply", line)
                connect()
                return
            try:
                reply = json.loads(raw)
            except ValueError:
                res.fail("reply is not JSON", raw)
                continue
            ok_exp, id_exp, cmd = expected(line)
            if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
                res.fail("reply without a boolean ok", raw)
                continue
            if reply["ok"] is False and not (isinstance(reply.get("error"), str)
                                             and reply["error"].strip()):
                res.fail("error reply without an error message", raw)
            if reply.get("id") != id_exp:
                res.fail(f"reply id {reply.get('id')!r} != request id {id_exp!r} (out of order?)",
                         line)
            if cmd not in ("subscribe", "unsubscribe") and reply["ok"] is not ok_exp:
                res.fail(f"reply ok={reply['ok']} but the parser says {ok_exp}", line)
            res.kinds[f"reply: {'ok' if reply['ok'] else 'error'}"] += 1

    def one(rng: random.Random, res: Result) -> None:
        while True:
            how, line = _rand_request_line(rng)
            line = line.replace(b"\n", b" ")
            if line.strip() and len(line) <= server.max_line:   # over-long: see finish()
                break
        res.kinds[f"input: {how}"] += 1
        pending.append(line)
        if len(pending) >= batch:
            t0 = _clock()
            try:
                flush(res)
            finally:
                res.parse_s += _clock() - t0

    def finish(res: Result) -> None:
        try:
            if pending:
                flush(res)
            # still healthy: a fresh client is answered, and an over-long line gets its error
            with _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM) as c2:
                c2.connect(path)
                c2.settimeout(10.0)
                f2 = c2.makefile("rb")
                c2.sendall(b'{"id": "after", "cmd": "status"}\n')
                if json.loads(f2.readline()).get("id") != "after":
                    res.fail("server does not answer a fresh client after the fuzz", b"")
                c2.sendall(b"x" * (server.max_line + 10) + b"\n")
                last = json.loads(f2.readline())
                if last.get("ok") is not False or "longer than" not in last.get("error", ""):
                    res.fail("over-long line did not get its error", b"")
            res.note = f"server stats {server.stats}"
        finally:
            state["rfile"].close()
            state["conn"].close()
            server.stop()
            shutil.rmtree(d, ignore_errors=True)

    one.finish = finish
    return one


