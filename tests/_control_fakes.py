"""Test helpers shared by the control-socket tests (tests/unit/daemon/test_control_*.py): a fake
ControlAPI and its subscription, a line-protocol client connection, and the socket directory
and running server fixtures."""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time

import pytest

from daemon.control import ControlServer
from daemon.errors import ControlError
from drivers.sample import AXES


class FakeSubscription:
    def __init__(self, api, rate_hz):
        self.api = api
        self.period = 1.0 / rate_hz
        self.next = time.monotonic()
        self.closed = threading.Event()
        self.n = 0

    def get(self, timeout):
        if self.closed.is_set():
            raise ControlError("subscription closed")
        now = time.monotonic()
        wait = self.next - now
        if wait > timeout:
            self.closed.wait(timeout)
            return None
        if wait > 0:
            time.sleep(wait)
        self.next = max(self.next + self.period, time.monotonic() - 0.5)
        self.n += 1
        return {"seq": self.n, "t": self.n * self.period, "rpm": 12000.0,
                "axes": {a: {"runout_um": 70.0, "mu": self.api.mu[a]} for a in AXES}}

    def close(self):
        self.closed.set()
        self.api.closed_subs += 1


class FakeAPI:
    """Validates like the supervisor does (mu in [0, 0.1]), blocks ``set`` for ``ack_s`` as if
    waiting for the loop's acknowledgement, and records every call with its peer."""

    MU_RANGE = (0.0, 0.1)

    def __init__(self, ack_s=0.05):
        self.ack_s = ack_s
        self.mu = {a: 0.01 for a in AXES}
        self.enabled = {a: False for a in AXES}
        self.calls = []
        self.closed_subs = 0
        self.recording = None
        self.lock = threading.Lock()

    def _log(self, *call):
        with self.lock:
            self.calls.append(call)

    def status(self):
        self._log("status")
        return {"state": "running",
                "driver": {"kind": "sim", "frames_in": 1000, "frames_bad": 0, "seq_gaps": 0},
                "rpm": 12000.0, "tach": "locked",
                "axes": {a: {"enabled": self.enabled[a], "algorithm": "paper", "mu": self.mu[a],
                             "state": "locked" if self.enabled[a] else "idle", "fault": None,
                             "runout_um": 3.5 if self.enabled[a] else 75.0,
                             "attenuation_db": 26.6 if self.enabled[a] else 0.0,
                             "correction_v": 0.1, "weight_norm": 0.5} for a in AXES},
                "loop": {"rate_hz": 2000.0, "ticks": 1000, "deadline_misses": 0,
                         "wake_latency_us": {"p50": 5, "p99": 20, "p999": 40, "max": 55},
                         "compute_us": {"p50": 3, "p99": 6, "p999": 9, "max": 12}}}

    def get(self, key, axis):
        self._log("get", key, axis)
        axes = [axis] if axis else list(AXES)
        if key in (None, "mu"):
            return {"mu": {a: self.mu[a] for a in axes}}
        raise ControlError(f"unknown setting {key!r}; expected one of mu")

    def set(self, key, value, axes, peer):
        self._log("set", key, value, axes, peer)
        if key != "mu":
            raise ControlError(f"unknown setting {key!r}; settable: mu")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ControlError(f"mu must be a finite number, got {value!r}")
        lo, hi = self.MU_RANGE
        if not lo <= value <= hi:
            raise ControlError(f"mu {value} is outside the allowed range [{lo}, {hi}]")
        time.sleep(self.ack_s)          # waits for the loop's acknowledgement
        out = {}
        for a in axes or AXES:
            out[a] = {"old": self.mu[a], "new": float(value)}
            self.mu[a] = float(value)
        return {"key": key, "axes": out}

    def _switch(self, name, axes, on, peer):
        self._log(name, axes, peer)
        for a in axes or AXES:
            self.enabled[a] = on
        return {"axes": list(axes or AXES)}

    def enable(self, axes, peer):
        return self._switch("enable", axes, True, peer)

    def disable(self, axes, peer):
        return self._switch("disable", axes, False, peer)

    def reset(self, axes, peer):
        self._log("reset", axes, peer)
        return {"axes": list(axes or AXES)}

    def identify(self, peer):
        self._log("identify", peer)
        return {"path": "/tmp/secondary-path.json", "points": 12}

    def subscribe(self, rate_hz):
        self._log("subscribe", rate_hz)
        return FakeSubscription(self, rate_hz)

    def record(self, action, path, seconds, peer, mkdir=False, overwrite=False):
        self._log("record", action, path, seconds, peer)
        if action == "start":
            self.record_mkdir = mkdir
            self.record_overwrite = overwrite
            if self.recording and self.recording["active"]:
                raise ControlError("already recording")
            self.recording = {"active": True, "path": path, "seconds": seconds, "rows": 0,
                              "gaps": 0, "missing_ticks": 0, "missed_samples": 0,
                              "span_ticks": None if seconds is None else int(2000 * seconds),
                              "complete": None, "ended": None, "t0": time.monotonic()}
        elif action == "stop":
            if not self.recording:
                raise ControlError("not recording")
            if self.recording["active"]:
                self.recording.update(active=False, complete=False, ended="stopped")
        elif self.recording is None:
            return {"active": False}
        rec = self.recording
        if rec["active"] and rec["seconds"] and time.monotonic() - rec["t0"] >= rec["seconds"]:
            rec.update(active=False, complete=True, ended="span end")
        if rec["active"] or rec["ended"] == "span end":
            rec["rows"] = int(2000 * min(time.monotonic() - rec["t0"], rec["seconds"] or 1e9))
        return {k: v for k, v in rec.items() if k != "t0"}

    def version(self):
        return {"version": "0.1.0-fake"}


class Conn:
    def __init__(self, path, timeout=5.0):
        self.s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.s.settimeout(timeout)
        self.s.connect(path)
        self.buf = b""

    def send_raw(self, data: bytes):
        self.s.sendall(data)

    def send(self, obj):
        self.send_raw((json.dumps(obj) + "\n").encode())

    def recv(self):
        while b"\n" not in self.buf:
            chunk = self.s.recv(65536)
            if not chunk:
                raise EOFError("closed")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return json.loads(line)

    def reply(self):
        while True:
            msg = self.recv()
            if "ok" in msg:
                return msg

    def ask(self, obj):
        self.send(obj)
        return self.reply()

    def closed(self, timeout=3.0):
        """True once the server has closed the connection (EOF)."""
        self.s.settimeout(timeout)
        try:
            while True:
                chunk = self.s.recv(65536)
                if not chunk:
                    return True
        except (ConnectionResetError, BrokenPipeError):
            return True
        except socket.timeout:
            return False

    def close(self):
        self.s.close()


@pytest.fixture
def sock_dir(tmp_path):
    # a short directory: Unix socket paths are limited to 107 bytes
    d = f"/tmp/ambctl-test-{os.getpid()}-{threading.get_ident() % 100000}"
    os.makedirs(d, exist_ok=True)
    os.chmod(d, 0o755)
    yield d
    for name in os.listdir(d):
        p = os.path.join(d, name)
        if os.path.isdir(p) and not os.path.islink(p):
            for n2 in os.listdir(p):
                os.unlink(os.path.join(p, n2))
            os.rmdir(p)
        else:
            os.unlink(p)
    os.rmdir(d)


@pytest.fixture
def server(sock_dir):
    api = FakeAPI()
    srv = ControlServer(api, os.path.join(sock_dir, "control.sock"), max_line=4096)
    srv.start()
    yield srv
    srv.stop()
