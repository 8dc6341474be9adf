"""ambctl against a real ControlServer over a fake API: output, messages and exit codes."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from daemon import ambctl, ambctl_client
from daemon.control import ControlServer
from test_control import AXES, FakeAPI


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


# ------------------------------------------------------------------------------------------
# plot

def _write_record(path, runout_um=(75.0, 75.0, 20.0, 20.0), fs=2000.0, seconds=1.0, rpm=12000.0,
                  missing=(1000,)):
    """A small record in the documented format: sensor volts from eq. 7 of a known 1x orbit;
    the ticks in ``missing`` are absent and the next row carries gap=1."""
    from lms_core.measure import SENSOR_CUBIC_V_PER_M3 as B, SENSOR_LIN_V_PER_M as A
    n = int(fs * seconds)
    w = 2 * np.pi * rpm / 60
    names = ["gap", "seq", "t"] + [f"sensor_{a}" for a in AXES] + \
        [f"correction_{a}" for a in AXES] + ["tach", "rpm"]
    with open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        gap = 0
        for i in range(n):
            if i in missing:
                gap = 1
                continue
            t = i / fs
            vals = [gap, i, t]
            gap = 0
            for k, amp in enumerate(runout_um):
                x = amp * 1e-6 * np.cos(w * t - (np.pi / 2 if k % 2 else 0.0))
                vals.append(A * x + B * x ** 3)
            vals += [0.0] * 4 + [5.0 if (w * t) % (2 * np.pi) < 0.3 else 0.0, rpm]
            fh.write(",".join(repr(float(v)) for v in vals) + "\n")
    units = {"gap": "1", "seq": "1", "t": "s", "tach": "V", "rpm": "rpm"}
    with open(path + ".json", "w") as fh:
        json.dump({"format": "ambalance-record", "version": 1,
                   "columns": [{"name": c, "unit": units.get(c, "V"), "description": ""}
                               for c in names],
                   "metadata": {"fs_hz": fs}}, fh)


def test_plot_writes_png(tmp_path, capsys):
    rec = str(tmp_path / "run.csv")
    _write_record(rec)
    rc = ambctl.main(["plot", rec, "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    info = json.loads(out)
    png = tmp_path / "run.png"
    assert info["png"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 20000
    # the record has a seq column, no tick column: one board sample missing
    assert info["rows"] == 1999 and info["gaps"] == 1 and info["missing_samples"] == 1
    assert info["missing_ticks"] is None and info["missed_samples"] == 1
    assert info["runout_window"]["revolutions"] == 40          # 0.2 s at 200 Hz, whole revs
    assert info["runout_method"].startswith("synchronous") and info["rpm"] == 12000.0
    # the inverse of eq. 7 recovers the orbit we wrote
    for a, amp in zip(AXES, (75.0, 75.0, 20.0, 20.0)):
        assert abs(info["runout_um"][a] - amp) < 0.01 * amp, (a, info["runout_um"][a])
    rc = ambctl.main(["plot", rec, "-o", str(tmp_path / "other.png")])
    out, _ = capsys.readouterr()
    assert rc == 0 and "1x 75.00 um" in out and (tmp_path / "other.png").exists()


def test_plot_reads_a_simulation_record_in_metres(tmp_path, capsys):
    import recfile as record
    fs, rpm, n = 2000.0, 9000.0, 1500
    t = np.arange(n) / fs
    ang = (2 * np.pi * rpm / 60 * t) % (2 * np.pi)
    amps = (40e-6, 40e-6, 10e-6, 10e-6)
    disp = np.column_stack([a * np.cos(ang + (np.pi / 2 if k % 2 else 0)) for k, a in enumerate(amps)])
    cols = [("t", "s", "time")] + [(f"disp_{a}", "m", "true displacement") for a in AXES] + \
        [("angle", "rad", "rotor angle"), ("rpm", "rpm", "speed")]
    path = str(tmp_path / "sim.csv")
    with record.RecordWriter(path, cols, {"fs_hz": fs}) as w:
        w.write_rows(np.column_stack([t, disp, ang, np.full(n, rpm)]))
    rc = ambctl.main(["plot", path, "--json"])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0 and info["source"] == "displacement column (m)"
    for a, amp in zip(AXES, amps):
        assert abs(info["runout_um"][a] - amp * 1e6) < 0.01 * amp * 1e6


def test_plot_bad_files_exit_4(tmp_path, capsys):
    assert ambctl.main(["plot", str(tmp_path / "missing.csv")]) == 4
    assert "cannot read" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert ambctl.main(["plot", str(bad)]) == 4
    assert "no sensor_<axis>" in capsys.readouterr().err
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert ambctl.main(["plot", str(empty)]) == 4
    assert "empty" in capsys.readouterr().err


# the PNG, read back: daemon records with gaps, faults and the LMS switch-on

def _png_checks(info):
    """Read the PNG back: its size, and every panel's pixel box drawn on (not blank)."""
    import matplotlib.image as mpimg
    im = mpimg.imread(info["png"])
    h, w = im.shape[:2]
    assert [w, h] == info["png_size"] and w >= 1000 and h >= 1100
    for p in info["panels"]:
        x0, y0, x1, y1 = p["bbox_px"]
        assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h, p
        box = im[y0:y1, x0:x1, :3]
        ink = np.mean(np.any(box < 0.8, axis=2))           # share of non-white pixels
        assert ink > 0.01 and box.std() > 0.03, (p["name"], ink, box.std())
    return {p["name"]: p for p in info["panels"]}


def _daemon_record(path, lost=(), missed_every=0, missed_from=0, missed_to=0, seconds=10.0,
                   tail=0):
    """A daemon record written by the daemon's own recorder from synthetic ring blocks:
    75 µm runout, the LMS on at tick 4000 (2 s; runout falls to 1 µm), fault code 5 on 2x
    over ticks 12000-12400, ring losses over the tick ranges ``lost``, a board sample missed
    every ``missed_every`` ticks in [missed_from, missed_to), the last ``tail`` ticks lost."""
    from daemon.recorder import TelemetryRecorder
    from test_record import ring_rows
    n = int(seconds * 2000)
    ticks = np.arange(n)
    step = np.ones(n, dtype=np.int64)
    if missed_every:
        sel = (ticks >= missed_from) & (ticks < missed_to) & (ticks % missed_every == 0)
        step[sel] = 2
    seq = 100 + np.cumsum(step)
    keep = ticks < n - tail
    for a, b in lost:
        keep &= (ticks < a) | (ticks >= b)
    blk = ring_rows(ticks, seq, on_tick=4000, fault=(2, 5, 12000, 12400))[keep]
    r = TelemetryRecorder(str(path), seconds, 2000.0)
    r.add(blk)
    r.add(ring_rows([n + 5]))           # the next record drained is past the span's end
    assert r.done
    return int((step - 1)[keep].sum()), int(n - keep.sum())


def test_plot_of_a_gapped_daemon_record(tmp_path, capsys):
    rec = tmp_path / "gapped.csv"
    missed, missing = _daemon_record(rec, lost=[(6000, 6100)], missed_every=37,
                                     missed_from=14000, missed_to=18000, tail=200)
    rc = ambctl.main(["plot", str(rec), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    info = json.loads(out)
    print({k: v for k, v in info.items() if k != "panels"})
    panels = _png_checks(info)
    assert set(panels) == {"x_time", "y_time", "orbit_1_before", "orbit_1_after",
                           "orbit_2_before", "orbit_2_after", "spectrum_before", "spectrum_after"}
    # what is missing, counted as the record says: ticks (ring, end) and board samples
    assert info["missing_ticks"] == missing == 300 and info["missed_samples"] == missed > 100
    assert info["gaps"] == 1 + missed + 1             # the ring loss, each missed sample, the end
    # time from the start of the record; LMS on, faults and gaps marked
    xt = panels["x_time"]
    assert panels["y_time"]["xlabel"] == "time from the start of the record (s)"
    assert xt["xlim"][0] == 0.0 and panels["y_time"]["xlim"] == xt["xlim"]
    assert 10.0 <= xt["xlim"][1] <= 10.3
    assert {"LMS on (1x,1y,2x,2y)", "missing samples", "fault"} <= set(xt["legend"])
    assert info["lms_on_s"] == [{"axes": "1x,1y,2x,2y", "t_s": 2.0}]
    assert [(f["axis"], f["code"]) for f in info["faults"]] == [("2x", 5)]
    assert abs(info["faults"][0]["t0_s"] - 6.0) < 0.01
    # runout over whole revolutions of gap-free samples, the latest such window
    w = info["runout_window"]
    assert w["revolutions"] == 40 and w["samples"] == 400 and w["t1_s"] > 9.8
    for a in AXES:
        assert abs(info["runout_um"][a] - (1.0 if a[0] == "1" else 20.0 / 75.0)) < 0.02, a
    # two spectra, before the LMS went on and at the end, whole revolutions of gap-free data
    before, after = info["spectra"]
    assert before["t1_s"] <= 2.0 and before["revolutions"] == 200
    assert after["t1_s"] > 9.8 and after["revolutions"] >= 10
    assert abs(before["peak_1x_um"]["1x"] - 75.0) < 1.0 and after["peak_1x_um"]["1x"] < 1.5
    assert panels["spectrum_before"]["yscale"] == "log" and panels["spectrum_before"]["lines"] >= 4
    # orbits: the samples of several revolutions and the synchronous orbit through them
    for name in ("orbit_1_before", "orbit_1_after", "orbit_2_before", "orbit_2_after"):
        assert panels[name]["lines"] == 2 and "synchronous orbit (1×–4×)" in panels[name]["legend"]
        assert any(t.startswith("samples, 20 rev") for t in panels[name]["legend"])


def test_plot_says_why_when_no_window_of_whole_revolutions_is_gap_free(tmp_path, capsys):
    """The issue's case: so many gaps that no stretch holds three revolutions.  No runout
    over a fraction of a revolution: the summary says why."""
    rec = tmp_path / "holes.csv"
    _daemon_record(rec, missed_every=25, missed_from=0, missed_to=20000, seconds=2.0)
    rc = ambctl.main(["plot", str(rec)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "no runout: no gap-free stretch of 3 whole revolutions (longest: 2.5)" in out
    assert "no spectrum at the end: no gap-free stretch of 10 whole revolutions" in out
    rc = ambctl.main(["plot", str(rec), "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["runout_um"] == {} and "3 whole revolutions" in info["runout_window"]["reason"]
    assert all("reason" in sp for sp in info["spectra"])


# ------------------------------------------------------------------------------------------
# against the real daemon (ambd --sim in real time): the acceptance tests

ROOT = str(Path(__file__).resolve().parents[3])


def _runout_trace(client, axis, seconds, rate_hz=50.0):
    """(t, runout_um) of one axis from a subscribe stream for ``seconds`` of daemon time."""
    ts, rs = [], []
    for msg in client.subscribe(rate_hz, timeout=5.0):
        ts.append(msg["t"])
        rs.append(msg["axes"][axis]["runout_um"])
        if ts[-1] - ts[0] >= seconds:
            break
    client.call("unsubscribe")
    return np.array(ts) - ts[0], np.array(rs)


def _time_to(ts, rs, level):
    below = np.flatnonzero(rs <= level)
    return float(ts[below[0]]) if below.size else float("inf")


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.needs_jit
def test_live_daemon_mu_and_twenty_clients(tmp_path, cpu_noise):
    """On `ambd --sim`, beside a busy process on every core (conftest ``cpu_noise``): `ambctl set mu` changes the convergence rate visibly in telemetry; an
    out-of-range or non-finite mu is refused naming the range with the running value unchanged;
    20 clients at once (one sending garbage, one subscribing and never reading) get correct,
    timely replies and leave the loop's deadline misses where they were."""
    sock = str(tmp_path / "c.sock")
    # the example records to the service's state directory; here, to the test's own
    env = dict(os.environ, NUMBA_CACHE_DIR=os.path.join(ROOT, ".numba-cache"),
               AMBD_RECORD_DIR=str(tmp_path))
    env.pop("NOTIFY_SOCKET", None)
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", "--config",
                             os.path.join(ROOT, "systemd", "ambd-sim.yaml"), "--socket", sock,
                             "--log-format", "json"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=open(tmp_path / "ambd.err", "w"))
    try:
        deadline = time.monotonic() + 240
        c = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                c = ambctl_client.Client(sock, timeout=10).connect()
                if c.call("status")["loop"]["ticks"] > 2000:
                    break
                c.close()
            except (ambctl_client.CannotConnect, ambctl_client.Refused):
                pass
            time.sleep(0.3)
        assert proc.poll() is None, (tmp_path / "ambd.err").read_text()[-2000:]
        # refused changes: the range is named and the running value stays
        for bad, needle in (("5", "[0, 0.1]"), ("-1", "allowed range: 1x [0, 0.1]")):
            r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "--socket", sock, "set", "mu",
                                bad, "--axis", "1x"], capture_output=True, text=True, env=env)
            assert r.returncode == 1 and needle in r.stderr and "mu" in r.stderr, r.stderr
        r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "--socket", sock, "set", "mu",
                            "nan"], capture_output=True, text=True, env=env)
        assert r.returncode == 2
        assert c.call("get", key="mu", axis="1x")["mu"]["1x"] == 0.01

        # convergence: slow mu, then (after disable + reset) a 10x larger one
        traces = {}
        for mu in (0.0005, 0.02):
            c.call("disable", axes=["1x"])
            time.sleep(1.0)
            c.call("reset", axes=["1x"])
            c.call("set", key="mu", value=mu, axes=["1x"])
            start = c.call("status")["axes"]["1x"]["runout_um"]
            c.call("enable", axes=["1x"])
            ts, rs = _runout_trace(c, "1x", 2.5)
            traces[mu] = (start, _time_to(ts, rs, start / 2), float(rs[-1]))
        print("mu -> (runout before um, time to half s, runout after 2.5 s um):", traces)
        (s0, half_slow, end_slow), (s1, half_fast, end_fast) = traces[0.0005], traces[0.02]
        assert s0 > 40 and s1 > 40                      # uncontrolled before each run
        assert half_fast < 0.5 * half_slow               # visibly faster

        # ambctl record: 10 s at 2 kHz, every tick the loop ran or a marked gap; then plot it
        c.call("enable")
        rec = str(tmp_path / "run.csv")
        r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "--socket", sock, "record", rec,
                            "--seconds", "10", "--json"], capture_output=True, text=True, env=env,
                           timeout=120)
        summary = json.loads(r.stdout)
        assert r.returncode == (0 if summary["complete"] else 1), r.stderr
        from recfile import read_record
        cols = read_record(rec, require_sidecar=True).columns
        tick, gap = cols["tick"], cols["gap"]
        d = np.diff(tick)
        ds = np.diff(cols["seq"]) if "seq" in cols else np.ones_like(d)
        print(f"record: {summary}; tick steps {np.unique(d)}, board seq jumps {int((ds > 1).sum())}"
              f", gap rows {int(gap.sum())}")
        assert summary["rows"] == len(tick) and not summary["active"]
        # gaps marked exactly where ticks are missing (loop ticks or board samples), no others
        assert np.all(d >= 1) and np.array_equal(gap[1:] != 0, (d > 1) | (ds > 1))
        # 10 s of 2 kHz ticks, every one a row or counted missing
        assert summary["span_ticks"] == 20000 and summary["ended"] == "span end"
        assert len(tick) + summary["missing_ticks"] == 20000
        r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "plot", rec, "--json"],
                           capture_output=True, text=True, env=env, timeout=120)
        assert r.returncode == 0, r.stderr
        info = json.loads(r.stdout)
        print("plot:", {k: v for k, v in info.items() if k != "panels"})
        assert os.path.getsize(info["png"]) > 20000
        assert info["rows"] == len(tick) and info["gaps"] == summary["gaps"]
        assert info["missing_ticks"] == summary["missing_ticks"]
        assert info["missed_samples"] == summary["missed_samples"]
        if info["runout_um"]:
            assert sorted(info["runout_um"]) == list(AXES)
            assert all(math.isfinite(v) and 0 <= v < 400 for v in info["runout_um"].values())
        else:
            assert "whole revolutions" in info["runout_window"]["reason"]
        r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "--socket", sock, "watch",
                            "--count", "2", "--interval", "0.2"], capture_output=True, text=True,
                           env=env, timeout=60)
        assert r.returncode == 0 and r.stdout.count("ambctl watch") == 2 and "locked" in r.stdout

        # 20 clients at once against the live daemon
        def misses():
            lp = c.call("status")["loop"]
            return lp["deadline_misses"], lp["ticks"]
        m0, t0 = misses()
        time.sleep(3.0)
        m1, t1 = misses()
        stalled = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(sock)
        stalled.sendall(b'{"id":"s","cmd":"subscribe","rate_hz":100}\n')
        stop = threading.Event()

        def garbage():
            g = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            g.connect(sock)
            g.settimeout(5)
            while not stop.is_set():
                g.sendall(os.urandom(300).replace(b"\n", b"x") + b"\n")
                g.recv(65536)
            g.close()

        lat, fails = [], []

        def worker(k):
            try:
                with ambctl_client.Client(sock, timeout=10) as w:
                    for i in range(15):
                        t_0 = time.monotonic()
                        st_ = w.call("status")
                        assert isinstance(st_["state"], str) and len(st_["axes"]) == 4
                        if i % 5 == 0:
                            res = w.call("set", key="mu", value=0.02, axes=[AXES[k % 4]])
                            assert res["axes"][AXES[k % 4]]["new"] == 0.02
                        lat.append(time.monotonic() - t_0)
                        time.sleep(0.1)
            except Exception as exc:  # noqa: BLE001
                fails.append(repr(exc))

        gt = threading.Thread(target=garbage)
        gt.start()
        ws = [threading.Thread(target=worker, args=(k,)) for k in range(18)]
        for w in ws:
            w.start()
        for w in ws:
            w.join(60)
        m2, t2 = misses()
        stop.set()
        gt.join(5)
        stalled.close()
        quiet = (m1 - m0) / max(1, t1 - t0)
        busy = (m2 - m1) / max(1, t2 - t1)
        print(f"deadline misses per tick: quiet {quiet:.2e} ({m1 - m0} in {t1 - t0}), with 20 "
              f"clients {busy:.2e} ({m2 - m1} in {t2 - t1}); reply latency max "
              f"{max(lat) * 1e3:.1f} ms, median {sorted(lat)[len(lat) // 2] * 1e3:.1f} ms")
        assert not fails, fails
        assert len(lat) == 18 * 15 and max(lat) < 2.0
        assert busy <= 2 * quiet + 2e-3      # the loop does not notice the clients
        assert proc.poll() is None
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
