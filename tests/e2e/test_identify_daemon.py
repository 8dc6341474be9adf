"""``ambctl identify`` end to end on ``ambd --sim --lockstep`` (the embedded rig): the probe runs
in the hard loop, the fit in the supervisor, the table is stored where ``lms.secondary_path_file``
says (default: `$STATE_DIRECTORY`, set here as systemd does), loaded by the bank, and the
balancer still converges afterwards; refusals are clear.

The daemon's grid is small (12 points from 40 Hz: an 11 s probe schedule, a second or two in
lockstep); the reference is lms_core's own offline identification of the same plant at the same
speed on the same grid (``identify_plant``), and, looser, the shipped 0 rpm table.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench._procs import terminate

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
AMBD = [str(BIN / "ambd")]
AMBCTL = [str(BIN / "ambctl")]
READY_TIMEOUT = 180.0
POINTS, FMIN = 12, 40.0


def _config(tmp: Path, **lms) -> Path:
    lines = ["telemetry:", f"  record_dir: {tmp}", "lms:", f"  identify_points: {POINTS}",
             f"  identify_fmin_hz: {FMIN}"]
    lines += [f"  {k}: {v}" for k, v in lms.items()]
    p = tmp / "ambd.yaml"
    p.write_text("\n".join(lines) + "\n")
    return p


def _start(tmp: Path, *extra: str, **lms):
    sock = str(tmp / "ambd.sock")
    log = open(tmp / "ambd.log", "w")
    proc = subprocess.Popen(AMBD + ["--sim", "--lockstep", "--config", str(_config(tmp, **lms)),
                                    "--socket", sock, "--log-format", "json", *extra],
                            stdout=log, stderr=subprocess.STDOUT, cwd=str(ROOT),
                            # as systemd's StateDirectory= does: the table's default home
                            env=dict(os.environ, STATE_DIRECTORY=str(tmp)))
    end = time.monotonic() + READY_TIMEOUT
    while not os.path.exists(sock):
        if proc.poll() is not None:
            raise AssertionError(f"ambd exited {proc.returncode}: {(tmp / 'ambd.log').read_text()[-3000:]}")
        if time.monotonic() > end:
            proc.kill()
            raise AssertionError("ambd did not open its socket")
        time.sleep(0.05)
    return proc, sock, log


def _stop(proc, log):
    terminate(proc, 15, 5)
    log.close()


def ctl(sock, *argv, timeout=120.0):
    return subprocess.run(AMBCTL + ["--socket", sock, *argv], capture_output=True, text=True,
                          timeout=timeout)


def _status(sock) -> dict:
    r = ctl(sock, "status", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _wait_locked(sock, timeout=30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        st = _status(sock)
        if st["tach"] == "locked" and (st["rpm"] or 0) > 0:
            return st
        time.sleep(0.1)
    raise AssertionError(f"tach not locked: {st['tach']} at {st['rpm']} rpm")


def _log_events(tmp: Path) -> list[dict]:
    out = []
    for line in (tmp / "ambd.log").read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


@pytest.fixture(scope="module")
def reference():
    """The plant's actual path at the daemon's speed: lms_core's offline identification of the
    same plant (hil_sim, 12000 rpm, paper imbalance, noise on) on the same grid (computed before
    the lockstep daemon takes a core)."""
    from hil_sim.identify import identify_plant
    from hil_sim.plant import Plant
    from lms_core.identify import default_grid
    grid = default_grid(2000.0, POINTS, FMIN)
    return identify_plant(Plant(fs=2000.0, rpm=12000.0, imbalance="paper", seed=1), freq_hz=grid)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory, reference):
    tmp = tmp_path_factory.mktemp("ident")
    proc, sock, log = _start(tmp)
    try:
        _wait_locked(sock)
        yield tmp, sock
    finally:
        _stop(proc, log)


def test_identify_stores_a_table_close_to_the_plant_and_the_balancer_converges(daemon,
                                                                               reference):
    from lms_core.identify import default_grid
    from lms_core.path import SecondaryPath

    tmp, sock = daemon
    # a concurrent second request, and an enable, are refused while the first runs
    first = subprocess.Popen(AMBCTL + ["--socket", sock, "identify", "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 20.0
    while True:                     # wait until the daemon says the first one runs
        dis = ctl(sock, "disable")
        if dis.returncode == 1:
            break
        assert first.poll() is None and time.monotonic() < end, "identify never seen running"
        time.sleep(0.05)
    assert "identification is running" in dis.stderr
    second = ctl(sock, "identify")
    out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert "ETA" not in err and "\r" not in err          # piped: no progress drawn
    assert second.returncode == 1 and "already running" in second.stderr, second
    res = json.loads(out)
    print("identify:", json.dumps({k: res[k] for k in ("path", "points", "rpm", "probe_s",
                                                        "seconds", "seq_gaps")}),
          json.dumps(res["at_running_speed"]["1x"]))

    path = Path(res["path"])
    assert path == tmp / "secondary_path.json" and path.exists()
    sp = SecondaryPath.load(path)              # lms_core's own loader
    grid = default_grid(2000.0, POINTS, FMIN)
    assert res["freq_hz"] == pytest.approx(grid.tolist(), rel=1e-4)
    np.testing.assert_allclose(sp.freq_hz, grid)
    assert sp.fir is not None and sp.fs_hz == 2000.0
    assert abs(res["rpm"] - 12000.0) < 5.0 and res["running_hz"] == pytest.approx(200.0, abs=0.1)

    ref = reference
    g_d = complex(sp.at(200.0)[0, 0])
    g_r = complex(ref.at(200.0)[0, 0])
    g_s = complex(SecondaryPath.default().at(200.0)[0, 0])   # shipped: 0 rpm, 48 points
    dphase = math.degrees(abs(np.angle(g_d / g_r)))
    print(f"1x->1x at 200 Hz: daemon |G| {abs(g_d):.4f} {math.degrees(np.angle(g_d)):.1f} deg; "
          f"offline {abs(g_r):.4f} {math.degrees(np.angle(g_r)):.1f} deg; shipped (0 rpm) "
          f"{abs(g_s):.4f} {math.degrees(np.angle(g_s)):.1f} deg")
    assert abs(abs(g_d) / abs(g_r) - 1) < 0.05 and dphase < 5.0
    assert abs(abs(g_d) / abs(g_s) - 1) < 0.35          # the same plant, another speed and grid
    assert res["at_running_speed"]["1x"]["gain_v_per_v"] == pytest.approx(abs(g_d), rel=1e-3)
    # every diagonal entry on the whole grid, against the offline table
    for a in range(4):
        d = sp.gain[0, :-1, a, a]          # (the top point, 980 Hz, is in the noise)
        r = ref.gain[0, :-1, a, a]
        assert np.all(np.abs(d / r - 1) < 0.15), (a, np.abs(d / r - 1).max())

    ev = [e for e in _log_events(tmp) if e.get("event") == "identify"]
    assert ev and ev[-1]["path"] == str(path) and "peer_uid" in ev[-1] and "peer_pid" in ev[-1]

    # the balancer still converges, with the table just measured
    t_en = _status(sock)["t"]
    r = ctl(sock, "enable")
    assert r.returncode == 0, r.stderr
    end = time.monotonic() + 60.0
    att = {}
    while time.monotonic() < end:
        st = _status(sock)
        att = {a: v["attenuation_db"] for a, v in st["axes"].items()}
        if all(v is not None and v >= 10.0 for v in att.values()):
            break
        time.sleep(0.1)
    print(f"attenuation after identify: {att} at board time {st['t']} s "
          f"({st['t'] - t_en:.1f} s after enable)")
    assert all(v is not None and v >= 10.0 for v in att.values()), att
    # identify again while the balancer runs: it fades out, probes, and is enabled again
    r = ctl(sock, "identify", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["restored"] == ["1x", "1y", "2x", "2y"]
    assert all(v["enabled"] for v in _status(sock)["axes"].values())


def test_identify_shows_the_loops_progress_on_a_terminal(daemon):
    """On a terminal ``ambctl identify`` is not silent: each phase, then a bar of the probe
    ticks the loop has recorded (the daemon's own count, ``status.identify``) with an ETA."""
    import re

    from _pty import run_on_pty

    tmp, sock = daemon
    rc, text = run_on_pty(AMBCTL + ["--socket", sock, "identify"], timeout=300)
    print(text[-3000:])
    assert rc == 0
    # (the fade-out phase lasts fade_s, 50 ms: too short to be seen between two polls)
    assert "identify: probing the secondary path" in text
    bars = re.findall(r"identify \[[#.]+\] +(\d+)/(\d+) ticks +\d+% +[\d:]+ +(ETA [\d:-]+|done)",
                      text)
    assert len(bars) >= 2, text[-2000:]
    done = [int(b[0]) for b in bars]
    assert done == sorted(done) and int(bars[-1][1]) == int(bars[0][1]) > done[0]
    assert any(b[2].startswith("ETA") and b[2] != "ETA -:--" for b in bars)
    assert "path:" in text and "secondary_path.json" in text     # the result, as before


def test_identify_refused_at_zero_speed_and_a_bad_table_falls_back(tmp_path):
    bad = tmp_path / "secondary_path.json"
    bad.write_text('{"format": "ambalance.secondary_path", "version": 1, "freq_hz": "x"}')
    proc, sock, log = _start(tmp_path, "--rpm", "0")
    try:
        time.sleep(0.5)
        r = ctl(sock, "identify")
        assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
        assert "speed is zero" in r.stderr and "identify" in r.stderr, r.stderr
        r = ctl(sock, "identify", "--json")
        assert r.returncode == 1 and "speed is zero" in r.stderr, (r.returncode, r.stderr)
        assert _status(sock)["state"] in ("running", "stalled")   # (stalled: a loaded machine)
    finally:
        _stop(proc, log)
    ev = {e.get("event"): e for e in _log_events(tmp_path)}
    assert ev["secondary_path_unusable"]["path"] == str(bad)
    assert "identify_failed" in ev and "peer_pid" in ev["identify_failed"]
    assert bad.read_text().startswith('{"format"')       # a refusal stores nothing


# --- the lms_core Identifier as the loop uses it (buffer, restart, finish_from) ---------------

def test_identifier_on_a_caller_buffer_matches_a_naive_schedule_and_refits_elsewhere():
    from hil_sim import simulate
    from hil_sim.plant import Plant
    from lms_core.identify import REC_WIDTH, Identifier

    grid = np.array([60.0, 150.0, 420.0])
    n = Identifier.ticks_for(2000.0, grid)
    buf = np.full((n + 5, REC_WIDTH), -7.0)
    ident = Identifier(2000.0, freq_hz=grid, buffer=buf)
    assert ident.n_ticks == n and np.shares_memory(ident._rec, buf)
    plant = Plant(fs=2000.0, rpm=9000.0, imbalance="paper", seed=3)
    simulate.run(plant, ident.seconds, ident)
    assert ident.done and np.all(buf[n:] == -7.0)            # nothing past the schedule
    # naive: the probe phase and value of every tick from the schedule
    for a, i, n0, m0, m1 in ident._sched:
        k = np.arange(n0, m1)
        arg = 2 * np.pi * grid[i] * (k - n0) / 2000.0
        np.testing.assert_allclose(buf[n0:m1, 0], arg, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(buf[n0:m1, 1], ident.probe_v[i] * np.sin(arg), atol=1e-12)
    assert np.isfinite(buf[n // 2:n, 2]).all()                # the tach locked at 9000 rpm
    first = ident.result()
    # the supervisor's side: the same settings fit a copy of the record to the same table
    other = Identifier(2000.0, freq_hz=grid)
    with pytest.raises(RuntimeError, match="not finished"):
        other.result()
    other.finish_from(buf)
    np.testing.assert_allclose(other.result().gain, first.gain)
    # restart: the schedule runs again from the start on the same buffer
    ident.restart()
    assert ident.ticks_done == 0 and not ident.done
    with pytest.raises(ValueError, match="buffer must be float64"):
        Identifier(2000.0, freq_hz=grid, buffer=np.zeros((n - 1, REC_WIDTH)))
    with pytest.raises(ValueError, match="record must be"):
        other.finish_from(np.zeros((n, 3)))
