"""ambctl against a live ambd on the embedded rig: a μ change seen in the runout, with twenty
clients at once.
"""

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

from daemon import ambctl_client
from drivers.sample import AXES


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

        # the example file schedules μ (converge_s 0.2, which does not use mu): a μ set live is
        # meant to be used, so the axes it sets go to raw μ, and the reply and the text say so
        assert c.call("get", key="converge_s")["converge_s"] == {a: 0.2 for a in AXES}
        r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "--socket", sock, "set", "mu",
                            "0.01", "--axis", "2y"], capture_output=True, text=True, env=env)
        assert r.returncode == 0, r.stderr
        assert "mu: 2y 0.01 -> 0.01" in r.stdout and "converge_s: 2y 0.2 -> 0" in r.stdout, r.stdout
        assert "raw mu now" in r.stdout, r.stdout
        res = c.call("set", key="mu", value=0.01, axes=["1x", "2y"])
        assert res["also"] == {"converge_s": {"1x": {"old": 0.2, "new": 0.0}}}, res
        assert c.call("get", key="converge_s")["converge_s"] == {"1x": 0.0, "1y": 0.2, "2x": 0.2,
                                                                 "2y": 0.0}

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
