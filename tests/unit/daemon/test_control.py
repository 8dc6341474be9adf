"""The control socket (daemon/control.py) against a fake ControlAPI.

Every request shape, malformed input, huge lines, many clients at once with a garbage sender and
a subscriber that never reads, peer authorization, the socket's mode/group and path safety, and a
hypothesis fuzz of the request parser.
"""

from __future__ import annotations

import json
import math
import os
import socket
import stat
import threading
import time

import pytest
from hypothesis import given, settings, strategies as st

from daemon import control
from daemon.control import ControlServer, RequestError, authorize, parse_request
from daemon.errors import ControlError
from drivers.sample import AXES


# ------------------------------------------------------------------------------------------
# a fake API with the ControlAPI shape (docs/architecture.md)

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


# ------------------------------------------------------------------------------------------
# helpers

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


# ------------------------------------------------------------------------------------------
# request shapes

def test_every_command_round_trip(server):
    c = Conn(server.path)
    st_ = c.ask({"id": 1, "cmd": "status"})
    assert st_["id"] == 1 and st_["ok"] is True
    assert set(st_["axes"]) == set(AXES) and st_["loop"]["rate_hz"] == 2000.0
    assert c.ask({"id": "g", "cmd": "get"}) == {"id": "g", "ok": True,
                                                "mu": {a: 0.01 for a in AXES}}
    assert c.ask({"id": 2, "cmd": "get", "key": "mu", "axis": "2Y"})["mu"] == {"2y": 0.01}
    r = c.ask({"id": 3, "cmd": "set", "key": "mu", "value": 0.02, "axis": "1x"})
    assert r == {"id": 3, "ok": True, "key": "mu", "axes": {"1x": {"old": 0.01, "new": 0.02}}}
    r = c.ask({"id": 4, "cmd": "set", "key": "mu", "value": 0.03, "axes": ["2x", "1y", "2x"]})
    assert list(r["axes"]) == ["1y", "2x"]
    r = c.ask({"id": 5, "cmd": "set", "key": "mu", "value": 0.04, "axes": "all"})
    assert sorted(r["axes"]) == sorted(AXES)
    assert c.ask({"id": 6, "cmd": "enable", "axes": ["1x"]})["axes"] == ["1x"]
    assert c.ask({"id": 7, "cmd": "disable"})["axes"] == list(AXES)
    assert c.ask({"id": 8, "cmd": "reset", "axis": "all"})["axes"] == list(AXES)
    assert c.ask({"id": 9, "cmd": "identify"})["points"] == 12
    r = c.ask({"id": 10, "cmd": "record", "action": "start", "path": "/tmp/x.csv", "seconds": 2})
    assert r["active"] is True and r["path"] == "/tmp/x.csv"
    assert c.ask({"id": 11, "cmd": "record", "action": "status"})["active"] is True
    assert c.ask({"id": 12, "cmd": "record", "action": "stop"})["active"] is False
    assert server.api.record_mkdir is False                 # the default, passed on
    c.ask({"id": 14, "cmd": "record", "action": "start", "path": "runs/x.csv", "mkdir": True})
    assert server.api.record_mkdir is True and server.api.record_overwrite is False
    c.ask({"id": 15, "cmd": "record", "action": "stop"})
    c.ask({"id": 16, "cmd": "record", "action": "start", "path": "x.csv", "overwrite": True})
    assert server.api.record_overwrite is True
    r = c.ask({"id": 17, "cmd": "record", "action": "status", "overwrite": True})
    assert r["ok"] is False and "overwrite only goes with start" in r["error"]
    r = c.ask({"id": 18, "cmd": "record", "action": "start", "path": "y.csv", "overwrite": 1})
    assert r["ok"] is False and "record overwrite must be true or false" in r["error"]
    v = c.ask({"id": 13, "cmd": "version"})
    assert v["version"] == "0.1.0-fake" and v["protocol"] == control.PROTOCOL_VERSION
    # the peer passed to the API is this process (SO_PEERCRED)
    peers = [call[-1] for call in server.api.calls if call[0] in ("set", "enable", "identify")]
    assert peers and all(p == {"uid": os.getuid(), "gid": os.getgid(), "pid": os.getpid()}
                         for p in peers)
    # a request without id is answered with id null
    assert c.ask({"cmd": "version"})["id"] is None
    c.close()


def test_api_refusal_becomes_error_and_state_is_unchanged(server):
    c = Conn(server.path)
    r = c.ask({"id": 1, "cmd": "set", "key": "mu", "value": 5.0})
    assert r["ok"] is False and r["id"] == 1 and "[0.0, 0.1]" in r["error"]
    assert server.api.mu == {a: 0.01 for a in AXES}
    r = c.ask({"id": 2, "cmd": "get", "key": "bogus"})
    assert not r["ok"] and "bogus" in r["error"]
    c.close()


def test_api_crash_is_an_error_not_a_dead_server(server):
    def boom():
        raise ZeroDivisionError("oops")
    server.api.identify = lambda peer: boom()
    c = Conn(server.path)
    r = c.ask({"id": 1, "cmd": "identify"})
    assert not r["ok"] and "ZeroDivisionError" in r["error"]
    assert c.ask({"id": 2, "cmd": "status"})["ok"]
    c.close()


def test_numpy_and_nonfinite_results_are_encoded(server):
    import numpy as np
    server.api.version = lambda: {"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"),
                                  "d": np.int64(7)}
    c = Conn(server.path)
    assert c.ask({"id": 1, "cmd": "version"}) == {"id": 1, "ok": True, "a": 1.5, "b": [0, 1, 2],
                                                  "c": None, "d": 7, "protocol": 1}
    c.close()


BAD_REQUESTS = [
    (b"{not json", None, "malformed JSON"),
    (b"[1, 2]", None, "must be a JSON object"),
    (b"42", None, "must be a JSON object"),
    (b'"status"', None, "must be a JSON object"),
    (b'{"id": 1}', 1, "needs cmd"),
    (b'{"id": 1, "cmd": 5}', 1, "needs cmd"),
    (b'{"id": 1, "cmd": "explode"}', 1, "unknown command"),
    (b'{"id": [1], "cmd": "status"}', None, "id must be"),
    (b'{"id": 1, "cmd": "status", "verbose": true}', 1, "unknown field 'verbose'"),
    (b'{"id": 1, "cmd": "set", "value": 0.1}', 1, "needs key"),
    (b'{"id": 1, "cmd": "set", "key": "mu"}', 1, "needs a value"),
    (b'{"id": 1, "cmd": "set", "key": "mu", "value": NaN}', None, "malformed JSON"),
    (b'{"id": 1, "cmd": "set", "key": "mu", "value": Infinity}', None, "malformed JSON"),
    (b'{"id": 1, "cmd": "set", "key": "mu", "value": 0.1, "axis": "3x"}', 1, "not an axis"),
    (b'{"id": 1, "cmd": "set", "key": "mu", "value": 0.1, "axis": 1}', 1, "axis must be"),
    (b'{"id": 1, "cmd": "set", "key": "mu", "value": 0.1, "axis": "1x", "axes": ["1y"]}', 1,
     "not both"),
    (b'{"id": 1, "cmd": "enable", "axes": []}', 1, "empty list"),
    (b'{"id": 1, "cmd": "enable", "axes": {"1x": true}}', 1, "must be a list"),
    (b'{"id": 1, "cmd": "subscribe", "rate_hz": 0}', 1, "> 0"),
    (b'{"id": 1, "cmd": "subscribe", "rate_hz": "fast"}', 1, "must be a number"),
    (b'{"id": 1, "cmd": "record"}', 1, "action must be"),
    (b'{"id": 1, "cmd": "record", "action": "start"}', 1, "needs path"),
    (b'{"id": 1, "cmd": "record", "action": "start", "path": "a/../../etc/x"}', 1, "no '..'"),
    (b'{"id": 1, "cmd": "record", "action": "start", "path": ""}', 1, "non-empty"),
    (b'{"id": 1, "cmd": "record", "action": "start", "path": "/a", "seconds": -1}', 1, "> 0"),
    (b'{"id": 1, "cmd": "record", "action": "start", "path": "a", "mkdir": "yes"}', 1,
     "mkdir must be true or false"),
    (b'{"id": 1, "cmd": "record", "action": "stop", "mkdir": true}', 1,
     "record mkdir only goes with start, not stop"),
    (b'{"id": 1, "cmd": "get", "key": 3}', 1, "key must be"),
    (b'\xff\xfe{}', None, "UTF-8"),
    (b"[" * 2000 + b"]" * 2000, None, "nests too deeply"),
]


@pytest.mark.parametrize("line,req_id,needle", BAD_REQUESTS)
def test_bad_request_gets_error_and_connection_survives(server, line, req_id, needle):
    c = Conn(server.path)
    c.send_raw(line + b"\n")
    r = c.reply()
    assert r["ok"] is False and r["id"] == req_id and needle in r["error"], r
    assert c.ask({"id": 99, "cmd": "version"})["ok"] is True
    c.close()


def test_pipelined_requests_answered_in_order(server):
    c = Conn(server.path)
    c.send_raw(b"".join((json.dumps({"id": i, "cmd": "get", "key": "mu"}) + "\n").encode()
                        for i in range(50)) + b"\n  \n")
    assert [c.reply()["id"] for _ in range(50)] == list(range(50))
    c.close()


def test_huge_line_gets_error_then_close(server):
    c = Conn(server.path)
    c.send_raw(b'{"id": 1, "cmd": "status", "pad": "' + b"x" * 10000)   # no newline yet
    r = c.reply()
    assert r["ok"] is False and "longer than 4096 bytes" in r["error"]
    assert c.closed()
    # a complete over-long line too
    c = Conn(server.path)
    c.send_raw(b" " * 5000 + b'{"cmd":"status"}\n')
    assert "longer than" in c.reply()["error"] and c.closed()
    assert Conn(server.path).ask({"id": 1, "cmd": "status"})["ok"]


def test_max_clients(sock_dir):
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), max_clients=3)
    with srv:
        conns = [Conn(srv.path) for _ in range(3)]
        for c in conns:
            assert c.ask({"id": 1, "cmd": "version"})["ok"]
        extra = Conn(srv.path)
        r = extra.recv()
        assert r["ok"] is False and "too many clients (3" in r["error"] and extra.closed()
        conns[0].close()
        time.sleep(0.2)
        assert Conn(srv.path).ask({"id": 1, "cmd": "version"})["ok"]


def test_subscribe_streams_events_until_client_goes(server):
    c = Conn(server.path)
    r = c.ask({"id": "s", "cmd": "subscribe", "rate_hz": 50})
    assert r == {"id": "s", "ok": True, "subscribed": True, "rate_hz": 50.0}
    events = [c.recv() for _ in range(10)]
    assert all(e["id"] == "s" and e["event"] == "telemetry" for e in events)
    seqs = [e["data"]["seq"] for e in events]
    assert seqs == list(range(seqs[0], seqs[0] + 10))
    # requests still work on a subscribed connection
    assert c.ask({"id": 2, "cmd": "get", "key": "mu", "axis": "1x"})["mu"] == {"1x": 0.01}
    r = c.ask({"id": 3, "cmd": "subscribe"})
    assert not r["ok"] and "already subscribed" in r["error"]
    r = c.ask({"id": 4, "cmd": "unsubscribe"})
    assert r["ok"] and r["unsubscribed"] == "s"
    c.close()
    deadline = time.monotonic() + 3
    while server.api.closed_subs < 1 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.api.closed_subs == 1
    # a subscriber that simply goes away is cleaned up too
    c = Conn(server.path)
    c.ask({"id": 1, "cmd": "subscribe", "rate_hz": 100})
    c.close()
    deadline = time.monotonic() + 3
    while server.api.closed_subs < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.api.closed_subs == 2


def test_twenty_clients_with_garbage_and_a_stalled_subscriber(sock_dir):
    """The acceptance test: 20 clients at once, one sending garbage and one subscribing and
    never reading; the others' replies are correct and timely, and the stalled subscriber's
    events are dropped and counted (memory stays bounded) instead of blocking anyone."""
    api = FakeAPI(ack_s=0.02)
    srv = ControlServer(api, os.path.join(sock_dir, "c.sock"), sub_high_water=64 * 1024)
    with srv:
        stalled = Conn(srv.path)
        stalled.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.send({"id": "sub", "cmd": "subscribe", "rate_hz": 20000})
        stop = threading.Event()

        def garbage():
            g = Conn(srv.path)
            n = 0
            while not stop.is_set():
                g.send_raw(os.urandom(200).replace(b"\n", b"x") + b"\n")
                try:
                    g.reply()          # read its errors so it keeps being served
                    n += 1
                except (EOFError, ValueError, OSError):
                    g = Conn(srv.path)
            g.close()

        gt = threading.Thread(target=garbage)
        gt.start()
        time.sleep(0.5)            # the stalled subscriber's buffers fill up
        latencies, failures = [], []

        def worker(k):
            try:
                c = Conn(srv.path)
                for i in range(10):
                    t0 = time.monotonic()
                    r = c.ask({"id": i, "cmd": "status"})
                    assert r["id"] == i and r["ok"] and r["loop"]["rate_hz"] == 2000.0
                    if i % 3 == 0:
                        r = c.ask({"id": f"{k}-{i}", "cmd": "set", "key": "mu",
                                   "value": 0.001 * (k + 1), "axis": AXES[k % 4]})
                        assert r["ok"] and r["axes"][AXES[k % 4]]["new"] == 0.001 * (k + 1)
                    latencies.append(time.monotonic() - t0)
                c.close()
            except Exception as exc:   # noqa: BLE001 - reported below
                failures.append(repr(exc))

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(18)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        stop.set()
        gt.join(5)
        assert not failures, failures
        assert len(latencies) == 180
        latencies.sort()
        # every reply arrived, none held up behind the garbage or the stalled subscriber (a
        # generous bound: a hang detector, not a speed target)
        assert latencies[-1] < 5.0, latencies[-5:]
        assert srv.stats["events_dropped"] > 0
        assert srv.stats["errors"] > 0          # the garbage was answered with errors
        stalled.close()


def test_stalled_subscriber_is_closed_after_stall_timeout(sock_dir):
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), sub_high_water=8 * 1024,
                        stall_timeout=0.5)
    with srv:
        c = Conn(srv.path)
        c.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        c.send({"id": 1, "cmd": "subscribe", "rate_hz": 20000})
        deadline = time.monotonic() + 10
        while srv.api.closed_subs == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.api.closed_subs == 1 and srv.stats["events_dropped"] > 0
        assert c.closed(5)


def test_client_not_reading_replies_is_closed(sock_dir):
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), write_timeout=0.5)
    with srv:
        c = Conn(srv.path)
        c.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        big = (json.dumps({"id": 1, "cmd": "status"}) + "\n").encode() * 2000
        try:
            c.s.settimeout(5)
            c.send_raw(big)
        except (BrokenPipeError, ConnectionResetError, socket.timeout):
            pass
        time.sleep(1.5)
        assert Conn(srv.path).ask({"id": 1, "cmd": "version"})["ok"]   # others unaffected
        assert c.closed(5)


def test_idle_client_closed_but_not_a_quiet_subscriber(sock_dir):
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), idle_timeout=0.3)
    with srv:
        sub = Conn(srv.path)
        assert sub.ask({"id": 1, "cmd": "subscribe", "rate_hz": 20})["ok"]
        c = Conn(srv.path)
        r = c.recv()
        assert not r["ok"] and "idle" in r["error"] and c.closed()
        time.sleep(0.3)
        n = [sub.recv()["event"] for _ in range(5)]   # still streaming after > idle_timeout
        assert n == ["telemetry"] * 5


def test_last_line_without_newline_is_answered_at_half_close(server):
    c = Conn(server.path)
    c.send_raw(b'{"id": 1, "cmd": "version"}\n{"id": 2, "cmd": "status"}')
    c.s.shutdown(socket.SHUT_WR)
    assert c.reply()["id"] == 1 and c.reply()["id"] == 2 and c.closed()


def test_restart_after_stop(sock_dir):
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"))
    for _ in range(2):
        with srv:
            c = Conn(srv.path)
            assert c.ask({"id": 1, "cmd": "subscribe", "rate_hz": 50})["ok"]
            assert c.recv()["event"] == "telemetry"


def test_blocking_change_does_not_block_queries_or_other_changes(sock_dir):
    """A set that blocks (waiting for the loop's ack) holds up neither queries nor other
    clients' changes: they are answered while it is still pending."""
    api = FakeAPI(ack_s=0.0)
    gate = threading.Event()
    real_set = api.set

    def gated_set(key, value, axes, peer):
        if value == 0.05:
            gate.wait(30)
        return real_set(key, value, axes, peer)
    api.set = gated_set
    with ControlServer(api, os.path.join(sock_dir, "c.sock")) as srv:
        slow = Conn(srv.path)
        slow.send({"id": 1, "cmd": "set", "key": "mu", "value": 0.05, "axis": "1x"})
        assert Conn(srv.path).ask({"id": 2, "cmd": "status"})["ok"]
        r = Conn(srv.path).ask({"id": 3, "cmd": "set", "key": "mu", "value": 0.03, "axis": "2y"})
        assert r["ok"] and not gate.is_set()          # answered while the first still blocks
        gate.set()
        assert slow.reply() == {"id": 1, "ok": True, "key": "mu",
                                "axes": {"1x": {"old": 0.01, "new": 0.05}}}


def test_call_timeout(sock_dir):
    api = FakeAPI(ack_s=2.0)
    with ControlServer(api, os.path.join(sock_dir, "c.sock"), call_timeout=0.2) as srv:
        r = Conn(srv.path).ask({"id": 1, "cmd": "set", "key": "mu", "value": 0.05})
        assert not r["ok"] and "did not answer within 0.2 s" in r["error"]


# ------------------------------------------------------------------------------------------
# access control, mode, group, path safety

def test_authorize_rules():
    own = dict(owner_uid=1000, group_gid=500)
    assert authorize({"uid": 0, "gid": 0, "pid": 1}, mode=0o600, **own) is None
    assert authorize({"uid": 1000, "gid": 1000, "pid": 1}, mode=0o600, **own) is None
    assert authorize({"uid": 1001, "gid": 500, "pid": 1}, mode=0o660, **own) is None
    assert authorize({"uid": 1001, "gid": 7, "pid": 1}, mode=0o660, groups={500}, **own) is None
    why = authorize({"uid": 1001, "gid": 7, "pid": 42}, mode=0o660, groups={8}, **own)
    assert why and "uid 1001" in why and "group 500" in why and "0660" in why
    assert authorize({"uid": 1001, "gid": 500, "pid": 1}, mode=0o600, **own) is not None
    assert authorize({"uid": 1001, "gid": 7, "pid": 1}, mode=0o666, **own) is None


def test_socket_mode_and_group(sock_dir):
    gid = 12345
    srv = ControlServer(FakeAPI(), os.path.join(sock_dir, "sub", "c.sock"), mode=0o660, group=gid)
    with srv:
        st_ = os.lstat(srv.path)
        assert stat.S_ISSOCK(st_.st_mode) and stat.S_IMODE(st_.st_mode) == 0o660
        assert st_.st_gid == gid and st_.st_uid == os.geteuid()
        d = os.lstat(os.path.dirname(srv.path))
        assert stat.S_IMODE(d.st_mode) == 0o750 and d.st_gid == gid
        assert not [n for n in os.listdir(os.path.dirname(srv.path)) if n.startswith(".ctl")]
    assert not os.path.exists(srv.path)          # removed on stop


def _child_connect(path, uid, gid, groups=()):
    """Fork; the child drops to uid/gid and tries the socket. Returns what it saw."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:      # child
        try:
            os.close(r)
            os.setgroups(list(groups))
            os.setgid(gid)
            os.setuid(uid)
            try:
                s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                s.settimeout(30)
                s.connect(path)
                s.sendall(b'{"id":1,"cmd":"version"}\n')
                data = b""
                while b"\n" not in data:
                    chunk = s.recv(4096)
                    if not chunk:
                        break
                    data += chunk
                out = data.split(b"\n")[0] or b'{"eof":true}'
            except PermissionError:
                out = b'{"connect":"EACCES"}'
            except BaseException as exc:      # report, so the parent's assertion says what
                out = json.dumps({"child_error": repr(exc)}).encode()
            os.write(w, out)
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while True:
        chunk = os.read(r, 65536)
        if not chunk:
            break
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return json.loads(data)


NOBODY = 65534


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to setuid a child")
def test_peer_outside_mode_and_group_is_refused(sock_dir):
    os.chmod(sock_dir, 0o755)
    group = 4242
    with ControlServer(FakeAPI(), os.path.join(sock_dir, "c.sock"), mode=0o660, group=group) as srv:
        # the kernel refuses by the file mode ...
        assert _child_connect(srv.path, NOBODY, NOBODY) == {"connect": "EACCES"}
        # ... a member of the socket's group gets in (supplementary group) ...
        r = _child_connect(srv.path, NOBODY, NOBODY, groups=[group])
        assert r["ok"] is True
        # ... and the server checks credentials itself as well: with the file opened to
        # everyone but the server configured 0660, an outsider is refused by SO_PEERCRED
        os.chmod(srv.path, 0o666)
        r = _child_connect(srv.path, NOBODY, NOBODY)
        assert r["ok"] is False and "permission denied" in r["error"] and "uid 65534" in r["error"]
        assert srv.stats["refused"] == 1


def test_refuses_to_replace_a_regular_file(sock_dir):
    path = os.path.join(sock_dir, "c.sock")
    with open(path, "w") as fh:
        fh.write("precious")
    with pytest.raises(ControlError, match="regular file; refusing"):
        ControlServer(FakeAPI(), path).start()
    assert open(path).read() == "precious"


def test_refuses_symlink_and_directory(sock_dir):
    target = os.path.join(sock_dir, "target")
    open(target, "w").close()
    link = os.path.join(sock_dir, "c.sock")
    os.symlink(target, link)
    with pytest.raises(ControlError, match="symbolic link"):
        ControlServer(FakeAPI(), link).start()
    os.unlink(link)
    os.mkdir(link)
    with pytest.raises(ControlError, match="directory"):
        ControlServer(FakeAPI(), link).start()
    os.rmdir(link)


def test_refuses_unsafe_parent_directory(sock_dir):
    bad = os.path.join(sock_dir, "open")
    os.mkdir(bad)
    os.chmod(bad, 0o777)
    with pytest.raises(ControlError, match="writable by others"):
        ControlServer(FakeAPI(), os.path.join(bad, "c.sock")).start()
    real = os.path.join(sock_dir, "real")
    os.mkdir(real)
    os.symlink(real, os.path.join(sock_dir, "lnk"))
    with pytest.raises(ControlError, match="symbolic link"):
        ControlServer(FakeAPI(), os.path.join(sock_dir, "lnk", "c.sock")).start()


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to chown")
def test_refuses_a_directory_owned_by_someone_else(sock_dir):
    theirs = os.path.join(sock_dir, "theirs")
    os.mkdir(theirs, 0o755)
    os.chown(theirs, NOBODY, NOBODY)
    with pytest.raises(ControlError, match="owned by uid 65534"):
        ControlServer(FakeAPI(), os.path.join(theirs, "c.sock")).start()
    assert os.listdir(theirs) == []


def test_stale_socket_replaced_live_socket_refused(sock_dir):
    path = os.path.join(sock_dir, "c.sock")
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(path)
    stale.close()                                # nobody listens: stale
    with ControlServer(FakeAPI(), path) as srv:
        assert Conn(path).ask({"id": 1, "cmd": "version"})["ok"]
        with pytest.raises(ControlError, match="in use by another running process"):
            ControlServer(FakeAPI(), path).start()
        assert Conn(path).ask({"id": 1, "cmd": "version"})["ok"]   # the first one unharmed
    assert not os.path.exists(srv.path)


def test_bad_constructor_arguments():
    from daemon.errors import ConfigError
    with pytest.raises(ConfigError, match="at most 107"):
        ControlServer(FakeAPI(), "/tmp/" + "x" * 200)
    with pytest.raises(ConfigError, match="mode"):
        ControlServer(FakeAPI(), "/tmp/a.sock", mode=0o1777)
    with pytest.raises(ConfigError, match="owner write"):
        ControlServer(FakeAPI(), "/tmp/a.sock", mode=0o060)
    with pytest.raises(ConfigError, match="does not exist"):
        ControlServer(FakeAPI(), "/tmp/a.sock", group="no-such-group-ambd")
    with pytest.raises(ConfigError, match="max_line"):
        ControlServer(FakeAPI(), "/tmp/a.sock", max_line=0)


def test_stop_closes_subscribers_and_is_idempotent(sock_dir):
    api = FakeAPI()
    srv = ControlServer(api, os.path.join(sock_dir, "c.sock"))
    srv.start()
    c = Conn(srv.path)
    c.ask({"id": 1, "cmd": "subscribe", "rate_hz": 100})
    srv.stop()
    assert c.closed(3) and api.closed_subs == 1
    srv.stop()


# ------------------------------------------------------------------------------------------
# fuzz: the parser never crashes; each bad input gets a RequestError

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=12)

request_like = st.fixed_dictionaries(
    {"cmd": st.sampled_from(control.COMMANDS + ("bogus", ""))},
    optional={"id": json_values, "key": json_values, "value": json_values, "axis": json_values,
              "axes": json_values, "rate_hz": json_values, "action": json_values,
              "path": json_values, "seconds": json_values, "extra": json_values})


def _check_parse(line):
    try:
        req = parse_request(line)
    except RequestError as exc:
        assert isinstance(exc.message, str) and exc.message
        json.dumps(exc.id)          # the id we echo is JSON
        return None
    assert req.cmd in control.COMMANDS
    json.dumps(req.args, allow_nan=False)
    return req


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_parser_bytes(data):
    _check_parse(data)


@settings(max_examples=400, deadline=None)
@given(request_like)
def test_fuzz_parser_structured(obj):
    req = _check_parse(json.dumps(obj).encode())
    if req is not None and req.cmd == "set":
        assert isinstance(req.args["key"], str) and req.args["value"] is not None
    if req is not None and "axes" in req.args and req.args["axes"] is not None:
        assert set(req.args["axes"]) <= set(AXES)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_fuzz_parser_text(text):
    _check_parse(text)


def test_fuzz_over_the_socket_one_reply_per_line(sock_dir):
    """Random lines over a real connection: each gets exactly one reply, in order, with the
    id echoed when the line had a readable one, and the server keeps serving."""
    srv = ControlServer(FakeAPI(ack_s=0.0), os.path.join(sock_dir, "c.sock"), max_line=4096)
    line_st = st.one_of(
        st.binary(max_size=120).map(lambda b: b.replace(b"\n", b" ")),
        request_like.map(lambda o: json.dumps(o).encode()))
    with srv:
        c = Conn(srv.path)

        @settings(max_examples=150, deadline=None)
        @given(st.lists(line_st, min_size=1, max_size=5))
        def check(lines):
            marked = []
            for i, line in enumerate(lines):
                if not line.strip():
                    continue
                marked.append(line)
            if not marked:
                return
            c.send_raw(b"\n".join(marked) + b"\n")
            c.send({"id": "sentinel", "cmd": "version"})
            replies = []
            while True:
                r = c.reply()
                if r["id"] == "sentinel":
                    break
                replies.append(r)
            assert len(replies) == len(marked)
            for line, r in zip(marked, replies):
                assert r["ok"] in (True, False)
                if not r["ok"]:
                    assert isinstance(r["error"], str) and r["error"]
                if r["ok"] and r.get("subscribed"):
                    c.ask({"id": "u", "cmd": "unsubscribe"})

        check()
        assert srv.stats["errors"] > 0
