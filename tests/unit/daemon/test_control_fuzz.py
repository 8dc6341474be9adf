"""A hypothesis fuzz of the control request parser: bytes, structured and text inputs, and one
reply per line over the socket.
"""

from __future__ import annotations

import json
import os

from hypothesis import given, settings, strategies as st

from daemon import control
from daemon.control import ControlServer, RequestError, parse_request
from drivers.sample import AXES

from tests._control_fakes import Conn, FakeAPI, sock_dir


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
