"""The control socket (daemon/control/) against a fake ControlAPI: every request shape, API
refusals and crashes, encoded results, malformed input, pipelining, huge lines, the client limit.
"""

from __future__ import annotations

import json
import os
import time

import pytest

from daemon import control
from daemon.control import ControlServer
from drivers.sample import AXES

from tests._control_fakes import Conn, FakeAPI, server, sock_dir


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
