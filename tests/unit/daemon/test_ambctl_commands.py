"""ambctl against a real ControlServer over a fake API: output, messages and exit codes of every
command, the socket path, value parsing.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading

import pytest

from daemon import ambctl, ambctl_client
from daemon.control import ControlServer
from drivers.sample import AXES
from tests._control_fakes import FakeAPI


@pytest.fixture
def srv():
    d = f"/tmp/ambctl-cli-{os.getpid()}-{threading.get_ident() % 100000}"
    os.makedirs(d, exist_ok=True)
    os.chmod(d, 0o755)
    server = ControlServer(FakeAPI(ack_s=0.01), os.path.join(d, "control.sock"))
    server.start()
    yield server
    server.stop()
    for n in os.listdir(d):
        os.unlink(os.path.join(d, n))
    os.rmdir(d)


def run(srv, capsys, *argv):
    rc = ambctl.main(["--socket", srv.path, *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_status_json_is_the_status_object(srv, capsys):
    rc, out, err = run(srv, capsys, "status", "--json")
    assert rc == 0 and err == ""
    assert json.loads(out) == srv.api.status()


def test_json_before_or_after_the_command(srv, capsys):
    for argv in (["--json", "status"], ["status", "--json"]):
        rc, out, _ = run(srv, capsys, *argv)
        assert rc == 0 and json.loads(out)["state"] == "running"
    rc, out, _ = run(srv, capsys, "status")
    assert rc == 0 and out.startswith("ambd running")


def test_status_human(srv, capsys):
    srv.api.enabled["1x"] = True
    rc, out, _ = run(srv, capsys, "status")
    assert rc == 0
    assert "12000 rpm" in out and "deadline misses 0" in out
    row = next(line for line in out.splitlines() if line.startswith("1x"))
    assert "locked" in row and "3.50" in row and "26.6" in row


def test_set_and_get(srv, capsys):
    rc, out, err = run(srv, capsys, "set", "mu", "0.02", "--axis", "1x")
    assert (rc, err) == (0, "") and out.strip() == "mu: 1x 0.01 -> 0.02"
    assert srv.api.mu == {"1x": 0.02, "1y": 0.01, "2x": 0.01, "2y": 0.01}
    rc, out, _ = run(srv, capsys, "set", "mu", "0.03", "--axis", "1y,2x", "--json")
    assert rc == 0 and json.loads(out)["axes"] == {"1y": {"old": 0.01, "new": 0.03},
                                                   "2x": {"old": 0.01, "new": 0.03}}
    rc, out, _ = run(srv, capsys, "get", "mu", "--axis", "2x", "--json")
    assert rc == 0 and json.loads(out) == {"mu": {"2x": 0.03}}
    rc, out, _ = run(srv, capsys, "get")
    assert rc == 0 and "1x: 0.02" in out


def test_refused_set_exit_1_and_value_unchanged(srv, capsys):
    rc, out, err = run(srv, capsys, "set", "mu", "5")
    assert rc == 1 and out == ""
    assert "refused" in err and "[0.0, 0.1]" in err
    assert srv.api.mu == {a: 0.01 for a in AXES}
    rc, _, err = run(srv, capsys, "set", "gain", "3")
    assert rc == 1 and "gain" in err


def test_usage_errors_exit_2(srv, capsys):
    rc, _, err = run(srv, capsys, "set", "mu", "nan")
    assert rc == 2 and "not finite" in err
    with pytest.raises(SystemExit) as exc:
        ambctl.main(["--socket", srv.path, "enable", "3x"])
    assert exc.value.code == 2
    assert "'3x' is not an axis" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        ambctl.main(["frobnicate"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        ambctl.main(["--timeout", "-1", "status"])
    assert exc.value.code == 2 and "--timeout" in capsys.readouterr().err
    assert srv.api.calls == []


def test_enable_disable_reset(srv, capsys):
    rc, out, _ = run(srv, capsys, "enable", "1x", "2y")
    assert rc == 0 and out.strip() == "enabled 1x 2y"
    assert srv.api.enabled == {"1x": True, "1y": False, "2x": False, "2y": True}
    rc, out, _ = run(srv, capsys, "disable")
    assert rc == 0 and out.strip() == "disabled 1x 1y 2x 2y"
    rc, out, _ = run(srv, capsys, "reset", "all", "--json")
    assert rc == 0 and json.loads(out) == {"axes": list(AXES)}
    peers = [c[-1] for c in srv.api.calls if c[0] in ("enable", "disable", "reset")]
    assert all(p["pid"] == os.getpid() for p in peers) and len(peers) == 3


def test_identify_and_version(srv, capsys):
    rc, out, _ = run(srv, capsys, "identify", "--json")
    assert rc == 0 and json.loads(out)["points"] == 12
    rc, out, _ = run(srv, capsys, "version", "--json")
    v = json.loads(out)
    assert rc == 0 and v["daemon"]["version"] == "0.1.0-fake" and v["daemon"]["protocol"] == 1
    assert v["ambctl"]


def test_watch(srv, capsys):
    rc, out, _ = run(srv, capsys, "watch", "--count", "3", "--interval", "0.05", "--json")
    lines = out.strip().splitlines()
    assert rc == 0 and len(lines) == 3 and all(json.loads(x)["state"] == "running" for x in lines)
    rc, out, _ = run(srv, capsys, "watch", "--once")
    assert rc == 0 and out.count("ambctl watch") == 1 and "2y" in out


def test_record(srv, capsys, tmp_path):
    rc, out, err = run(srv, capsys, "record", str(tmp_path / "run.csv"), "--seconds", "0.3")
    assert rc == 0, err
    assert f"wrote {tmp_path / 'run.csv'}" in out and "600 rows" in out
    start = next(c for c in srv.api.calls if c[0] == "record" and c[1] == "start")
    assert start[2] == str(tmp_path / "run.csv") and start[3] == 0.3
    rc, _, err = run(srv, capsys, "record", "x.csv")
    assert rc == 2 and "--seconds" in err
    # a relative path goes as typed (the daemon resolves it against its record directory,
    # not against our working directory); --mkdir is passed on
    rc, out, _ = run(srv, capsys, "record", "bare.csv", "--seconds", "0.1", "--json")
    assert rc == 0 and json.loads(out)["path"] == "bare.csv" and json.loads(out)["active"] is False
    assert srv.api.record_mkdir is False
    rc, out, _ = run(srv, capsys, "record", "runs/a.csv", "--seconds", "0.1", "--mkdir")
    assert rc == 0 and srv.api.recording["path"] == "runs/a.csv" and srv.api.record_mkdir is True
    assert srv.api.record_overwrite is False
    rc, out, _ = run(srv, capsys, "record", "runs/a.csv", "--seconds", "0.1", "--overwrite")
    assert rc == 0 and srv.api.record_overwrite is True                 # passed on
    # the daemon refuses '..' (exit 1, its message); nothing is made absolute here
    rc, _, err = run(srv, capsys, "record", "../etc/x.csv", "--seconds", "0.1")
    assert rc == 1 and "no '..'" in err
    # a second start while one runs is refused by the daemon: exit 1 with its message
    srv.api.recording = {"active": True, "path": "/tmp/a.csv", "seconds": 100, "rows": 0,
                         "gaps": 0, "t0": 1e18}
    rc, _, err = run(srv, capsys, "record", "/tmp/b.csv", "--seconds", "1")
    assert rc == 1 and "already recording" in err


def test_record_incomplete_exits_1_naming_what_is_missing(srv, capsys, monkeypatch):
    """A recording the daemon ended at its span with ticks missing: the file is written, the
    summary says INCOMPLETE and how much, and the exit status is 1 (scripts must not take it
    for a whole record)."""
    real = srv.api.record

    def record(action, path, seconds, peer, mkdir=False, overwrite=False):
        res = real(action, path, seconds, peer, mkdir, overwrite)
        if action == "status":
            res.update(active=False, rows=12098, gaps=3, missing_ticks=7902, span_ticks=20000,
                       complete=False, ended="span end")
        return res
    monkeypatch.setattr(srv.api, "record", record)
    rc, out, err = run(srv, capsys, "record", "run.csv", "--seconds", "10")
    assert rc == 1
    assert "12098 rows, 3 gaps, 7902 ticks missing" in out and "INCOMPLETE" in out
    assert "incomplete: 7902 of 20000 ticks have no row (ended: span end)" in err


def test_cannot_connect_exit_3(tmp_path, capsys):
    missing = str(tmp_path / "none.sock")
    assert ambctl.main(["--socket", missing, "status"]) == 3
    err = capsys.readouterr().err
    assert missing in err and "no such socket" in err
    stale = str(tmp_path / "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(stale)
    s.close()
    assert ambctl.main(["--socket", stale, "status", "--json"]) == 3
    err = capsys.readouterr().err
    assert stale in err and "connection refused" in err


def test_console_script_exit_codes(tmp_path):
    exe = os.path.join(os.path.dirname(sys.executable), "ambctl")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "daemon.ambctl"]
    p = subprocess.run(cmd + ["--socket", str(tmp_path / "x.sock"), "status"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 3 and str(tmp_path / "x.sock") in p.stderr
    p = subprocess.run(cmd + ["set", "mu"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "VALUE" in p.stderr


def test_default_socket_path(tmp_path):
    assert ambctl_client.default_socket_path({"AMBD_SOCKET": "/x/y.sock"}) == "/x/y.sock"
    if not os.path.exists(ambctl_client.SYSTEM_SOCKET_PATH):
        assert ambctl_client.default_socket_path({"XDG_RUNTIME_DIR": "/run/user/7"}) == \
            "/run/user/7/ambd/control.sock"
        assert ambctl_client.default_socket_path({}) == f"/tmp/ambd-{os.getuid()}/control.sock"


def test_ambctl_axes_are_the_drivers_axes():
    """ambctl spells the axis names itself (importing drivers would cost it a second per
    command); they must stay the project's."""
    from drivers.sample import AXES as DRIVER_AXES
    assert ambctl_client.AXES == DRIVER_AXES


def test_default_socket_path_agrees_with_the_daemon():
    from daemon import config
    env = {"XDG_RUNTIME_DIR": "/run/user/7"}
    if not os.path.exists(ambctl_client.SYSTEM_SOCKET_PATH):
        assert ambctl_client.default_socket_path(env) == config.default_socket_path(env)
        assert ambctl_client.default_socket_path({}) == config.default_socket_path({})


def test_parse_value():
    pv = ambctl._parse_value
    assert pv("0.02") == 0.02 and pv("1e-3") == 0.001 and pv("20") == 20
    assert pv("true") is True and pv("sync") == "sync" and pv("1,2,3") == [1, 2, 3]
    assert pv("[1, 2]") == [1, 2]
    for bad in ("nan", "inf", "-Infinity", "1e999", "NaN"):
        with pytest.raises(ValueError, match="not finite"):
            pv(bad)
