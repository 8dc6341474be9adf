"""The control socket's clients over time: subscriptions, many clients at once with a garbage
sender and a subscriber that never reads, stall and idle timeouts, half-close, restart, blocking
changes, the call timeout, stop.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time

from daemon.control import ControlServer
from drivers.sample import AXES

from tests._control_fakes import Conn, FakeAPI, server, sock_dir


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


def test_stop_closes_subscribers_and_is_idempotent(sock_dir):
    api = FakeAPI()
    srv = ControlServer(api, os.path.join(sock_dir, "c.sock"))
    srv.start()
    c = Conn(srv.path)
    c.ask({"id": 1, "cmd": "subscribe", "rate_hz": 100})
    srv.stop()
    assert c.closed(3) and api.closed_subs == 1
    srv.stop()
