"""ambd end to end: the real daemon in a subprocess on the embedded simulated rig, in real time.

The supervisor and the spawn'd hard loop, the real plant, the real bank; we talk to it through
its command line, its signals and its control socket, and read its --summary-json.  The
real-time runs go with one busy process per core at normal priority (conftest ``cpu_noise``),
and are judged on issue 10's targets (bench/_figures.py) whatever the machine's load.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from bench._figures import AXES, failures, figures
from bench._procs import AmbdProc
from bench._procs import child_env as _env

ROOT = Path(__file__).resolve().parents[2]
AMBD = [sys.executable, "-m", "daemon.cli"]
READY_TIMEOUT = 240.0       # a cold numba cache compiles the plant, bank and loop kernels
RUN_S = 8.0                 # the convergence run: 0.5 s uncontrolled, 7.5 s balancing


def _request(path: str, obj: dict, timeout: float = 10.0) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(path)
        s.sendall((json.dumps(obj) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


def _wait_socket(proc, path: str, timeout: float = READY_TIMEOUT) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"ambd exited {proc.returncode} before it was ready:\n{err[-3000:]}")
        if os.path.exists(path):
            try:
                if _request(path, {"id": 0, "cmd": "version"}, 2.0)["ok"]:
                    return
            except OSError:
                pass
        time.sleep(0.2)
    proc.kill()
    pytest.fail("ambd did not become ready")


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.needs_jit
def test_sim_run_converges_with_a_2khz_loop(tmp_path, cpu_noise):
    """The issue's main job: embedded rig, real time, LMS on all four axes after 0.5 s, beside a
    busy process on every core: >= 500x on every axis at the end, >= 99.99 % of the samples
    processed, the runout after settling never above twice its settled value."""
    d = AmbdProc(tmp_path, "ambd", "sim", seconds=RUN_S, enable_at=0.5)
    try:
        d.wait_ready()
        summary = d.finish(timeout=60)            # stdout is exactly one JSON object
    finally:
        d.close()
    loop = summary["loop"]
    fig = figures(summary, d.poller.obs)
    print(json.dumps(summary, indent=1))
    print(f"figures: {json.dumps(fig)}; busy processes {cpu_noise}")
    assert abs(loop["rate_hz"] - 2000.0) < 100.0
    assert 0.9 * 2000 * RUN_S <= loop["ticks"] <= 1.1 * 2000 * RUN_S
    for key in ("wake_latency_us", "compute_us"):
        assert set(loop[key]) == {"p50", "p99", "p999", "max"}
        assert 0 < loop[key]["p50"] <= loop[key]["p99"] <= loop[key]["p999"] <= loop[key]["max"]
    assert summary["driver"]["kind"] == "sim" and summary["driver"]["frames_in"] > 0.9 * 2000 * RUN_S
    for axis in AXES:
        ax = summary["axes"][axis]
        # paper imbalance: tens of µm uncontrolled (75 µm at bearing 1)
        assert ax["runout_um_before"] is not None and ax["runout_um_before"] > 20.0, ax
        # the measured attenuation, not a constant: before / after from the recorded volts
        assert ax["attenuation"] == pytest.approx(ax["runout_um_before"] / ax["runout_um"], rel=2e-2)
        assert ax["state"] in ("converging", "locked") and ax["fault"] is None, (axis, ax)
    bad = failures(fig)
    assert not bad, bad


def test_bad_config_is_refused_with_the_key_and_range(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("axes:\n  1x: {mu: 7}\ndriver: {kind: usb}\n")
    r = subprocess.run(AMBD + ["--config", str(bad)], capture_output=True, text=True, timeout=60,
                       env=_env(), cwd=ROOT)
    assert r.returncode == 2
    assert "axes.1x.mu: got 7" in r.stderr and "[mu_min, mu_max]" in r.stderr
    assert "driver.kind: got 'usb'" in r.stderr
    r = subprocess.run(AMBD + ["--sim", "--axes", "3z", "--enable-at", "1"], capture_output=True,
                       text=True, timeout=60, env=_env(), cwd=ROOT)
    assert r.returncode == 2 and "--axes" in r.stderr and "3z" in r.stderr


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.needs_jit
def test_control_reload_and_sigterm(tmp_path, cpu_noise):
    """Live set through the socket (validated, acked), SIGHUP with a bad file refused and the
    running config kept, SIGTERM: fade, stop, exit 0 quickly."""
    sock = str(tmp_path / "ambd.sock")
    cfg = tmp_path / "ambd.yaml"
    cfg.write_text((ROOT / "systemd" / "ambd-sim.yaml").read_text())
    proc = subprocess.Popen(AMBD + ["--config", str(cfg), "--socket", sock, "--log-format", "json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
                            cwd=ROOT)
    try:
        _wait_socket(proc, sock)
        st = _request(sock, {"id": 1, "cmd": "status"})
        assert st["ok"] and st["state"] in ("running", "safe")
        assert set(st["axes"]["1x"]) >= {"enabled", "algorithm", "mu", "state", "fault",
                                         "runout_um", "attenuation_db", "correction_v",
                                         "weight_norm", "error", "mode",
                                         "headroom", "orbit_margin"}
        assert st["loop"]["ticks"] > 0 and st["driver"]["kind"] == "sim"
        # the 1x runout demodulator (tau 0.1 s) has settled after 0.5 s of ticks; the socket
        # can answer much sooner (16.9 um was read once in CI, 20 ms after the first tick)
        end = time.monotonic() + 10.0
        while st["loop"]["ticks"] < 1000 and time.monotonic() < end:
            time.sleep(0.05)
            st = _request(sock, {"id": 1, "cmd": "status"})
        assert st["axes"]["1x"]["runout_um"] > 20      # uncontrolled
        # out of range: refused, naming the range; running value unchanged
        bad = _request(sock, {"id": 2, "cmd": "set", "key": "mu", "value": 5, "axis": "1x"})
        assert not bad["ok"] and "[0, 0.1]" in bad["error"]
        assert _request(sock, {"id": 3, "cmd": "get", "key": "mu", "axis": "1x"})["mu"]["1x"] == 0.01
        ok = _request(sock, {"id": 4, "cmd": "set", "key": "mu", "value": 0.02, "axis": "1x"})
        assert ok["ok"] and ok["axes"]["1x"] == {"old": 0.01, "new": 0.02}
        en = _request(sock, {"id": 5, "cmd": "enable"})
        assert en["ok"]
        end = time.monotonic() + 4.0
        while True:
            st = _request(sock, {"id": 6, "cmd": "status"})
            att = [st["axes"][a]["attenuation_db"] for a in ("1x", "1y", "2x", "2y")]
            if all(x is not None and x > 10 for x in att) or time.monotonic() > end:
                break
            time.sleep(0.1)
        assert all(st["axes"][a]["enabled"] for a in ("1x", "1y", "2x", "2y"))
        assert all(x is not None and x > 10 for x in att), (att, st["axes"])
        # SIGHUP with a good file: applied (the file's mu for 1y replaces the running one)
        good = (ROOT / "systemd" / "ambd-sim.yaml").read_text().replace(
            "  1y: {}", "  1y: {mu: 0.03}").replace("  1x: {}", "  1x: {mu: 0.02}")
        assert "mu: 0.03" in good
        cfg.write_text(good)
        proc.send_signal(signal.SIGHUP)
        end = time.monotonic() + 5
        while time.monotonic() < end:
            if _request(sock, {"id": 8, "cmd": "get", "key": "mu"})["mu"]["1y"] == 0.03:
                break
            time.sleep(0.05)
        mu = _request(sock, {"id": 9, "cmd": "get", "key": "mu"})["mu"]
        assert mu == {"1x": 0.02, "1y": 0.03, "2x": 0.01, "2y": 0.01}
        assert _request(sock, {"id": 10, "cmd": "get", "key": "enabled"})["enabled"]["2y"] is True
        # SIGHUP with a broken file: refused, still running with the old settings
        cfg.write_text("axes:\n  1x: {mu: -1}\n")
        proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        assert proc.poll() is None
        assert _request(sock, {"id": 7, "cmd": "get", "key": "mu", "axis": "1x"})["mu"]["1x"] == 0.02
        # SIGTERM: exit 0 within a bounded time
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        took = time.monotonic() - t0
        assert proc.returncode == 0, err[-2000:]
        assert took < 5.0
        lines = [json.loads(ln) for ln in out.splitlines() if ln.startswith("{")]
        events = [ln["event"] for ln in lines]
        assert any(ln["event"] == "reloaded" for ln in lines)
        refused = [ln for ln in lines if ln["event"] == "reload_refused"]
        assert refused and "axes.1x.mu: got -1" in refused[0]["reason"]
        assert "stopping" in events and "stopped" in events
        sets = [ln for ln in lines if ln["event"] == "set"]
        assert sets and sets[0]["old"] == 0.01 and sets[0]["new"] == 0.02 and "peer_pid" in sets[0]
        assert not os.path.exists(sock)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_log_pipeline_json_lines_and_stdlib_bridge():
    """structlog and stdlib loggers (python-can's ``can``, pyserial's ``serial``) come out of the
    same pipeline: one JSON object per line with level, logger and timestamp."""
    import io
    import logging

    import structlog

    from daemon import logsetup
    buf = io.StringIO()
    try:
        assert logsetup.configure("auto", "info", stream=buf) == "json"   # not a terminal
        structlog.get_logger("ambd").info("set", key="mu", old=0.01, new=0.02)
        logging.getLogger("can").warning("bus error %d", 5)
        logging.getLogger("serial").debug("not shown at info")
        lines = [json.loads(ln) for ln in buf.getvalue().splitlines()]
        assert [ln["event"] for ln in lines] == ["set", "bus error 5"]
        assert lines[0]["logger"] == "ambd" and lines[0]["level"] == "info" and lines[0]["new"] == 0.02
        assert lines[1]["logger"] == "can" and lines[1]["level"] == "warning"
        assert all("timestamp" in ln for ln in lines)
        buf2 = io.StringIO()
        assert logsetup.configure("console", "debug", stream=buf2) == "console"
        logging.getLogger("serial").debug("port opened")
        assert "port opened" in buf2.getvalue() and not buf2.getvalue().lstrip().startswith("{")
    finally:
        logsetup.configure("json", "warning", stream=io.StringIO())


def test_rate_limiter_one_line_per_period():
    from daemon.logsetup import RateLimiter
    r = RateLimiter(1.0)
    assert r.ready("overrun", now=10.0)
    assert not r.ready("overrun", now=10.5)
    assert r.ready("other", now=10.5)
    assert r.ready("overrun", now=11.0)


# ------------------------------------------------------------------------------------------
# loss of samples: a driver that goes silent, in the real loop process
# ------------------------------------------------------------------------------------------

def gappy_driver(**kw):
    """The sim driver (real time) that goes silent for a while, as a dead board would; it keeps
    the time and value of every command written (built in the loop process)."""
    import numpy as np

    from hil_sim.simdriver import SimDriver

    class Gappy(SimDriver):
        def __init__(self, **k):
            super().__init__(**k)
            self.n_reads = 0
            self.loss_from = int(os.environ["GAPPY_LOSS_FROM"])
            self.loss_reads = int(os.environ["GAPPY_LOSS_READS"])
            self.log = np.zeros((40000, 6))     # t_mono, silent?, cmd[4]
            self.n_log = 0
            self.silent = False

        def read_block(self, block, timeout_s):
            self.n_reads += 1
            self.silent = self.loss_from <= self.n_reads < self.loss_from + self.loss_reads
            if self.silent:
                # the link is dead (the board's samples never arrive): drop what it made meanwhile
                time.sleep(timeout_s)
                self._advance(time.monotonic())     # the board went on making them ...
                self._board.fifo.clear()            # ... and none arrived
                return 0
            return super().read_block(block, timeout_s)

        def write(self, cmd, ahead=None, rot=None, lead=1, *, seq=None):
            if self.n_log < len(self.log):
                row = self.log[self.n_log]
                row[0] = time.monotonic()
                row[1] = 1.0 if self.silent else 0.0
                row[2:6] = cmd
                self.n_log += 1
            super().write(cmd, ahead, rot, lead, seq=seq)

        def close(self):
            np.save(os.environ["GAPPY_OUT"], self.log[:self.n_log])
            super().close()

    return Gappy(**kw)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.needs_jit
def test_loss_of_samples_safe_state_and_recovery(tmp_path, monkeypatch, cpu_noise):
    import numpy as np

    from daemon import shm
    from daemon.config import build_config
    from daemon.supervisor import Supervisor

    out = tmp_path / "writes.npy"
    monkeypatch.setenv("GAPPY_OUT", str(out))
    monkeypatch.setenv("GAPPY_LOSS_FROM", "3000")     # 1.5 s in: the board goes silent ...
    monkeypatch.setenv("GAPPY_LOSS_READS", "20")      # ... for 20 read timeouts (200 ms)
    # link-quality holds off (a loaded test machine drops samples): this is about silence
    cfg = build_config({"loop": {"mlockall": False},
                        "safety": {"max_seq_gaps_per_s": 1e6},
                        "axes": {"default": {"enabled": True}}})
    sup = Supervisor(cfg, serve_control=False, driver_factory="test_daemon_e2e:gappy_driver")
    try:
        sup.start()
        seen_safe = False
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            if sup.api.status()["state"] == "safe":
                seen_safe = True
            time.sleep(0.002)
        st = sup.api.status()
        axes_end = {a: (v["state"], v["fault"]) for a, v in st["axes"].items()}
        assert seen_safe, "the safe state was never reported"
        assert st["state"] == "running", st["state"]            # recovered
        assert sup.life.status_blk.get(shm.S_SAMPLE_LOSS) == 1
        assert sup.life.status_blk.get(shm.S_TIMEOUT_TICKS) == 20
        sup.request_stop()
        sup.shutdown()
    finally:
        sup.close()
    log = np.load(out)
    # nothing is written while no sample comes (a command answers a sample; the board's
    # watchdog fades a silent PC out): the writes stop for the whole silence ...
    assert not np.any(log[:, 1] == 1.0), "a command was written while the board was silent"
    gaps = np.diff(log[:, 0])
    i0 = int(np.argmax(gaps)) + 1
    assert gaps[i0 - 1] >= 0.15, gaps.max()
    # ... before it the correction was live; after it the correction does not jump back: the
    # board tripped (silent > watchdog), the loop re-arms it and the correction fades in, and
    # it is live again at the end on the axes without a fault
    assert np.abs(log[i0 - 50:i0, 2:6]).max() > 0.01
    after = log[i0:]
    assert np.abs(after[:2, 2:6]).max() < 0.5 * np.abs(log[i0 - 50:i0, 2:6]).max()
    live = [i for i, a in enumerate(("1x", "1y", "2x", "2y")) if axes_end[a][1] is None]
    assert live, axes_end
    assert np.abs(after[-200:, [2 + i for i in live]]).max() > 0.01, axes_end


# ------------------------------------------------------------------------------------------
# real-time hygiene: one clear warning each when not permitted, keep running
# ------------------------------------------------------------------------------------------

_RT_PROBE = """
import json, sys
sys.path.insert(0, %r)
from daemon import rt
flags, warnings = rt.apply(80, [0], True)
import gc
print(json.dumps({"flags": flags, "warnings": warnings, "policy": rt.current_policy(),
                  "gc": gc.isenabled()}))
"""


def _rt_probe(prefix=()):
    r = subprocess.run(list(prefix) + [sys.executable, "-c", _RT_PROBE % str(ROOT)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_rt_setup_when_permitted():
    if os.geteuid() != 0:
        pytest.skip("needs CAP_SYS_NICE/CAP_IPC_LOCK (root here)")
    from daemon import rt
    res = _rt_probe()
    assert res["warnings"] == []
    assert res["flags"] == rt.RT_FIFO | rt.RT_AFFINITY | rt.RT_MLOCK | rt.RT_GC
    assert res["policy"] == ["SCHED_FIFO", 80] and res["gc"] is False


def test_rt_setup_not_permitted_warns_once_each_and_goes_on():
    import shutil
    if os.geteuid() != 0 or not shutil.which("setpriv"):
        pytest.skip("needs root and setpriv to drop to an unprivileged user")
    import stat
    d = ROOT.resolve()
    for p in (d, *d.parents):           # user nobody must be able to reach and import the tree
        if not os.stat(p).st_mode & stat.S_IXOTH:
            pytest.skip(f"{p} is not searchable by other users (a private clone): nobody cannot import it")
    from daemon import rt
    res = _rt_probe(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"])
    w = res["warnings"]
    assert len(w) == 2, w
    assert any("SCHED_FIFO 80 not permitted" in x and "CAP_SYS_NICE" in x for x in w)
    assert any("mlockall" in x and "CAP_IPC_LOCK" in x for x in w)
    assert res["flags"] == rt.RT_AFFINITY | rt.RT_GC          # the rest still applied
    assert res["policy"] == ["SCHED_OTHER", 0] and res["gc"] is False


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.needs_jit
def test_supervisor_notices_a_stopped_loop_within_50ms(cpu_noise):
    from daemon.config import build_config
    from daemon.supervisor import Supervisor

    # 50 ms, not the default (250 ms, longer than the board bridges): the bound is the setting
    cfg = build_config({"loop": {"mlockall": False, "stall_ms": 50.0}})
    sup = Supervisor(cfg, serve_control=False)
    try:
        sup.start()
        time.sleep(0.3)
        assert sup.api.status()["state"] == "running"
        pid = sup.life.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            while not sup.monitor.stalled and time.monotonic() - t0 < 2.0:
                time.sleep(0.001)
            took = time.monotonic() - t0
            print(f"stalled loop noticed after {took * 1000:.1f} ms")
            assert sup.monitor.stalled and sup.api.status()["state"] == "stalled"
            # loop.stall_ms (50), widened by what the supervisor's own (not real-time) thread
            # may wait for a core beside a busy process on each (65.9 ms seen once)
            assert took < 0.050 + 0.050
        finally:
            os.kill(pid, signal.SIGCONT)     # a failed assert must not leave the loop stopped
        t1 = time.monotonic()
        while sup.monitor.stalled and time.monotonic() - t1 < 2.0:
            time.sleep(0.001)
        assert not sup.monitor.stalled and sup.api.status()["state"] in ("running", "safe")
        sup.request_stop()
        sup.shutdown()
        assert sup.exit_code == 0
    finally:
        sup.close()


def test_the_uncontrolled_window_waits_for_the_records_up_to_the_enable_tick():
    """The summary's ``runout_um_before`` is the window of records just before the enable tick;
    a drain behind the loop (a loaded host) does not yet hold them at the enable, and then the
    window is taken when they come -- not from the few records already in hand (too few: the
    attenuation was null)."""
    import numpy as np

    from daemon.monitor import H_LEN, H_TICK, History

    h = History(64)
    rows = np.zeros((30, H_LEN))
    rows[:, H_TICK] = np.arange(30)
    h.add(rows)
    assert h.before(40, 10) is None                     # tick 40 not drained yet
    rows = np.zeros((30, H_LEN))
    rows[:, H_TICK] = np.arange(30, 60)
    h.add(rows)
    w = h.before(40, 10)
    assert w[:, H_TICK].tolist() == list(range(30, 40))
    assert h.before(5, 10)[:, H_TICK].tolist() == list(range(0, 5))
