"""daemon.notify against real AF_UNIX datagram sockets (file-system path and abstract)."""

from __future__ import annotations

import os
import shutil
import socket
import struct
import tempfile
import uuid

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from daemon import notify


class Receiver:
    """A datagram socket playing systemd's side: receives one notification with the
    sender's kernel credentials (what systemd checks for NotifyAccess=main)."""

    def __init__(self, abstract: bool):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.dir = None
        if abstract:
            name = f"ambalance-test-{os.getpid()}-{uuid.uuid4().hex}"
            self.sock.bind("\0" + name)
            self.env_value = "@" + name
        else:
            self.dir = tempfile.mkdtemp(prefix="ambn", dir="/tmp")  # short: sun_path is 108 B
            self.env_value = os.path.join(self.dir, "notify")
            self.sock.bind(self.env_value)
        self.sock.settimeout(5.0)
        self.env = {"NOTIFY_SOCKET": self.env_value}

    def recv(self) -> tuple[bytes, int | None]:
        creds_size = struct.calcsize("3i")
        data, anc, _flags, _addr = self.sock.recvmsg(65536, socket.CMSG_SPACE(creds_size))
        pid = None
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid, _uid, _gid = struct.unpack("3i", payload[:creds_size])
        return data, pid

    def pending(self) -> bool:
        self.sock.setblocking(False)
        try:
            self.sock.recv(65536)
            return True
        except BlockingIOError:
            return False
        finally:
            self.sock.settimeout(5.0)

    def close(self):
        self.sock.close()
        if self.dir:
            shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(params=["path", "abstract"])
def rx(request):
    r = Receiver(abstract=request.param == "abstract")
    yield r
    r.close()


def test_ready_with_status_exact_bytes_and_sender_pid(rx):
    assert notify.ready(status="running: 12000 rpm", environ=rx.env) is True
    data, pid = rx.recv()
    assert data == b"READY=1\nSTATUS=running: 12000 rpm\n"
    assert pid == os.getpid()  # systemd's NotifyAccess=main accepts only the main pid


def test_each_helper_exact_bytes(rx):
    cases = [
        (lambda: notify.ready(environ=rx.env), b"READY=1\n"),
        (lambda: notify.status("1x locked, 1y converging", environ=rx.env),
         b"STATUS=1x locked, 1y converging\n"),
        (lambda: notify.watchdog(environ=rx.env), b"WATCHDOG=1\n"),
        (lambda: notify.stopping(environ=rx.env), b"STOPPING=1\n"),
        (lambda: notify.stopping(status="fading out", environ=rx.env),
         b"STOPPING=1\nSTATUS=fading out\n"),
        (lambda: notify.reloading(environ=rx.env), b"RELOADING=1\n"),
        (lambda: notify.extend_timeout(2.5, environ=rx.env), b"EXTEND_TIMEOUT_USEC=2500000\n"),
        (lambda: notify.notify(rx.env, ready=True, status="µ=0.02 ✓"),
         "READY=1\nSTATUS=µ=0.02 ✓\n".encode()),
    ]
    for call, expected in cases:
        assert call() is True
        data, _ = rx.recv()
        assert data == expected


def test_newline_in_value_cannot_inject_a_field(rx):
    assert notify.status("line one\nREADY=1\r\nthree", environ=rx.env) is True
    data, _ = rx.recv()
    assert data == b"STATUS=line one READY=1 three\n"
    assert data.count(b"\n") == 1


@settings(max_examples=60, deadline=None)
@given(text=st.text(max_size=200))
def test_any_status_text_is_exactly_one_field(text):
    r = Receiver(abstract=True)
    try:
        assert notify.status(text, environ=r.env) is True
        data, _ = r.recv()
        lines = data.split(b"\n")
        assert lines[-1] == b"" and len(lines) == 2
        assert lines[0].startswith(b"STATUS=")
        if text.isprintable():
            assert lines[0] == b"STATUS=" + text.encode("utf-8", "replace")
    finally:
        r.close()


def test_not_under_systemd_is_a_silent_noop():
    with capture_logs() as logs:
        assert notify.ready(status="x", environ={}) is False
        assert notify.watchdog(environ={"NOTIFY_SOCKET": ""}) is False
        assert notify.enabled({}) is False
    assert logs == []


def test_missing_socket_is_logged_not_raised():
    d = tempfile.mkdtemp(prefix="ambn", dir="/tmp")
    try:
        env = {"NOTIFY_SOCKET": os.path.join(d, "gone")}
        with capture_logs() as logs:
            assert notify.watchdog(environ=env) is False
        assert len(logs) == 1
        ev = logs[0]
        assert ev["event"] == "sd_notify_failed" and ev["log_level"] == "error"
        assert "FileNotFoundError" in ev["reason"] and ev["fields"] == "WATCHDOG"
        assert ev["socket"] == env["NOTIFY_SOCKET"]
    finally:
        shutil.rmtree(d)


def test_socket_that_is_not_listening_is_logged():
    # a datagram socket bound, then closed: the path exists but nobody receives (ECONNREFUSED)
    d = tempfile.mkdtemp(prefix="ambn", dir="/tmp")
    try:
        p = os.path.join(d, "dead")
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.bind(p)
        s.close()
        with capture_logs() as logs:
            assert notify.ready(environ={"NOTIFY_SOCKET": p}) is False
        assert logs and "ConnectionRefusedError" in logs[0]["reason"]
    finally:
        shutil.rmtree(d)


@pytest.mark.parametrize(
    "value, words",
    [
        ("relative/path", "absolute path"),
        ("vsock:2:1234", "absolute path"),
        ("/" + "x" * 200, "108-byte"),
        ("@" + "x" * 200, "108-byte"),
    ],
)
def test_bad_notify_socket_value_is_logged_with_the_value(value, words):
    with capture_logs() as logs:
        assert notify.status("x", environ={"NOTIFY_SOCKET": value}) is False
    assert len(logs) == 1 and words in logs[0]["reason"] and value[:20] in logs[0]["reason"]


def test_bad_field_name_and_empty_message_are_logged(rx):
    with capture_logs() as logs:
        assert notify.notify(rx.env, **{"BAD KEY": 1}) is False
        assert notify.notify(rx.env) is False
        assert notify.extend_timeout(0, environ=rx.env) is False
    assert [e["event"] for e in logs] == ["sd_notify_failed"] * 3
    assert "'BAD KEY'" in logs[0]["reason"]
    assert "no fields" in logs[1]["reason"]
    assert "seconds=0" in logs[2]["reason"]
    assert not rx.pending()  # nothing half-sent


def test_oversized_datagram_is_logged(rx):
    with capture_logs() as logs:
        assert notify.status("x" * (1 << 20), environ=rx.env) is False
    assert len(logs) == 1 and "Message too long" in logs[0]["reason"]


def test_full_queue_times_out_instead_of_hanging(monkeypatch):
    # Nobody reads: the receiver's queue fills; a send must give up after SEND_TIMEOUT_S.
    monkeypatch.setattr(notify, "SEND_TIMEOUT_S", 0.02)
    r = Receiver(abstract=True)
    r.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
    try:
        with capture_logs() as logs:
            results = []
            for _ in range(3000):
                results.append(notify.status("y" * 200, environ=r.env))
                if not results[-1]:
                    break
        assert results[0] is True, "the first datagram must be queued"
        assert results[-1] is False, "3000 datagrams of 200 B all queued: queue never filled"
        assert len(logs) == 1 and "TimeoutError" in logs[0]["reason"]
        assert r.recv()[0] == b"STATUS=" + b"y" * 200 + b"\n"  # the queued ones are intact
    finally:
        r.close()


def test_watchdog_interval_is_half_the_timeout():
    env = {"WATCHDOG_USEC": "10000000"}
    assert notify.watchdog_timeout(env) == 10.0
    assert notify.watchdog_interval(env) == 5.0
    env_pid = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}
    assert notify.watchdog_interval(env_pid) == 1.5


def test_watchdog_for_another_pid_or_unset_is_none():
    with capture_logs() as logs:
        assert notify.watchdog_interval({}) is None
        assert notify.watchdog_interval({"WATCHDOG_USEC": "1000000",
                                         "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert logs == []


@pytest.mark.parametrize("env", [
    {"WATCHDOG_USEC": "abc"},
    {"WATCHDOG_USEC": "0"},
    {"WATCHDOG_USEC": "-5"},
    {"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "me"},
])
def test_malformed_watchdog_env_is_logged_and_none(env):
    with capture_logs() as logs:
        assert notify.watchdog_interval(env) is None
    assert len(logs) == 1 and logs[0]["event"] == "sd_watchdog_env_invalid"


def test_default_environ_is_os_environ(rx, monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", rx.env_value)
    monkeypatch.setenv("WATCHDOG_USEC", "400000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert notify.enabled()
    assert notify.watchdog() is True
    assert rx.recv()[0] == b"WATCHDOG=1\n"
    assert notify.watchdog_interval() == 0.2


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_watchdog_feeder_pings_at_the_period_only_when_healthy(rx):
    clock = FakeClock()
    env = {**rx.env, "WATCHDOG_USEC": "2000000"}
    f = notify.WatchdogFeeder(env, clock=clock)
    assert f.enabled and f.period == 1.0
    assert f.feed(True) is True                      # first healthy check pings at once
    assert rx.recv()[0] == b"WATCHDOG=1\n"
    clock.t += 0.5
    assert f.feed(True) is False                     # not yet due
    clock.t += 0.6
    assert f.feed(False) is False                    # due, but the loop is not ticking
    assert not rx.pending()
    assert f.feed(True) is True                      # healthy again: ping
    assert rx.recv()[0] == b"WATCHDOG=1\n"
    assert (f.sent, f.withheld) == (2, 1)


def test_watchdog_feeder_disabled_without_watchdog_or_socket(rx):
    assert not notify.WatchdogFeeder(rx.env).enabled            # no WATCHDOG_USEC
    assert not notify.WatchdogFeeder({"WATCHDOG_USEC": "1000000"}).enabled   # no socket
    f = notify.WatchdogFeeder({**rx.env, "WATCHDOG_USEC": "1000000",
                               "WATCHDOG_PID": str(os.getpid() + 1)})
    assert not f.enabled and f.feed(True) is False
    assert not rx.pending()
