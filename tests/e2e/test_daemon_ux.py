"""``ambd`` and the demo as an operator meets them (issue 11): the start-up lines (compiling,
then ready with the time and the socket), a lockstep run that neither counts nor logs a
deadline (``lockstep: no deadline`` in ``ambctl status``), ``enable`` refused at 0 rpm with the
reason, ``set taps`` saying that it needs a restart, ``ambctl version`` with the daemon's, and
the demo's non-zero exit when it did not balance.  Through the commands a user types."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench._procs import terminate

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
ENV = dict(os.environ, NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR",
                                                      str(ROOT / ".numba-cache")))
ENV.pop("NOTIFY_SOCKET", None)
READY_TIMEOUT = 300.0          # a cold numba cache on a busy 2-core machine


def ctl(sock, *argv):
    return subprocess.run([str(BIN / "ambctl"), "--socket", sock, *argv], capture_output=True,
                          text=True, timeout=60, env=ENV)


@pytest.fixture(scope="module")
def lockstep_at_0_rpm(tmp_path_factory):
    """``ambd --sim --lockstep --rpm 0``: a loop with no deadline and a rotor at rest."""
    tmp = tmp_path_factory.mktemp("ux")
    sock = str(tmp / "ambd.sock")
    (tmp / "ambd.yaml").write_text(f"loop:\n  ready_timeout_s: {READY_TIMEOUT:g}\n"
                                   f"telemetry:\n  record_dir: {tmp}\n")
    out, err = open(tmp / "ambd.log", "w"), open(tmp / "ambd.err", "w")
    proc = subprocess.Popen([str(BIN / "ambd"), "--config", str(tmp / "ambd.yaml"), "--sim",
                             "--lockstep", "--rpm", "0", "--socket", sock, "--priority", "0",
                             "--log-format", "json"], stdout=out, stderr=err, env=ENV, cwd=tmp)
    end = time.monotonic() + READY_TIMEOUT + 30
    while "loop ready" not in (tmp / "ambd.err").read_text():
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            pytest.fail(f"ambd did not get ready (exit {proc.poll()}):\n"
                        f"{(tmp / 'ambd.err').read_text()}{(tmp / 'ambd.log').read_text()[-3000:]}")
        time.sleep(0.05)
    t_ready = time.monotonic()
    try:
        yield {"tmp": tmp, "sock": sock, "proc": proc, "t_ready": t_ready,
               "err": (tmp / "ambd.err").read_text()}
    finally:
        terminate(proc, 20, 5)
        out.close()
        err.close()


def test_ambd_says_when_it_compiles_and_when_it_is_ready(lockstep_at_0_rpm):
    d = lockstep_at_0_rpm
    lines = d["err"].splitlines()
    print("\n".join(lines))
    assert lines[0].startswith("ambd: starting the loop (sim driver, 2000 Hz): opening the "
                               "driver and compiling the kernels")
    m = re.fullmatch(r"ambd: loop ready after (\d+\.\d) s; control socket (.+)", lines[1])
    assert m, lines
    # printed when the socket answers, not before
    assert m.group(2) == d["sock"]
    r = ctl(d["sock"], "status", "--json")
    assert r.returncode == 0, r.stderr


def test_lockstep_status_says_no_deadline_and_the_log_cries_no_wolf(lockstep_at_0_rpm):
    d = lockstep_at_0_rpm
    # a loop that pauses (here: SIGSTOP for 0.6 s, beyond loop.stall_ms) is no stall in
    # lockstep: the plant waits for it
    loop_pid = next(json.loads(ln)["pid"] for ln in (d["tmp"] / "ambd.log").read_text()
                    .splitlines() if '"loop_ready"' in ln)
    os.kill(loop_pid, signal.SIGSTOP)
    try:
        time.sleep(0.6)
        paused = json.loads(ctl(d["sock"], "status", "--json").stdout)["state"]
    finally:
        os.kill(loop_pid, signal.SIGCONT)
    assert paused == "running"
    # let the loop run a few of the monitor's one-second summaries
    time.sleep(max(0.0, 3.5 - (time.monotonic() - d["t_ready"])))
    r = ctl(d["sock"], "status")
    print(r.stdout)
    assert r.returncode == 0 and "lockstep: no deadline" in r.stdout
    assert "deadline misses" not in r.stdout
    st = json.loads(ctl(d["sock"], "status", "--json").stdout)
    assert st["loop"]["deadlines"] is False and st["loop"]["ticks"] > 2000
    events = [json.loads(ln) for ln in (d["tmp"] / "ambd.log").read_text().splitlines()
              if ln.startswith("{")]
    names = [e["event"] for e in events]
    assert "loop_stalled" not in names
    counted = [e for e in events if e["event"] == "loop_events"
               and ("deadline_misses" in e or "deadline_misses" in (e.get("totals") or {}))]
    assert not counted, counted[:2]


def test_enable_at_0_rpm_is_refused_with_the_reason(lockstep_at_0_rpm):
    d = lockstep_at_0_rpm
    r = ctl(d["sock"], "enable")
    print(r.stderr)
    assert r.returncode == 1 and r.stdout == ""
    assert "tach" in r.stderr and "0 rpm" in r.stderr and "spin the rotor up" in r.stderr
    st = json.loads(ctl(d["sock"], "status", "--json").stdout)
    assert not any(a["enabled"] for a in st["axes"].values())
    # disabling is always allowed
    assert ctl(d["sock"], "disable", "1x").returncode == 0


def test_set_taps_says_a_restart_is_needed(lockstep_at_0_rpm):
    d = lockstep_at_0_rpm
    r = ctl(d["sock"], "set", "taps", "10")
    print(r.stderr)
    assert r.returncode == 1 and "restart" in r.stderr and "axes.<axis>.taps" in r.stderr
    r = ctl(d["sock"], "set", "mu_max", "0.5")
    assert r.returncode == 1 and "reload" in r.stderr
    r = ctl(d["sock"], "set", "bogus", "1")
    assert r.returncode == 1 and "settable keys" in r.stderr and "restart" not in r.stderr


def test_ambctl_version_shows_the_daemons(lockstep_at_0_rpm):
    from importlib import metadata
    v = metadata.version("ambalance")
    r = ctl(lockstep_at_0_rpm["sock"], "version")
    assert r.returncode == 0
    assert r.stdout.splitlines()[0] == f"ambctl {v}"
    assert r.stdout.splitlines()[1].startswith(f"ambd ambd={v} ")


@pytest.mark.slow
@pytest.mark.realtime
def test_the_demo_exits_non_zero_when_it_did_not_balance(tmp_path):
    """μ = 0 on every axis (a config the demo takes): the LMS runs but never adapts, so the
    attenuation stays ~1×, far below the 500× target: exit 1, and the reasons on stderr."""
    cfg = tmp_path / "mu0.yaml"
    cfg.write_text("axes:\n  default:\n    mu: 0.0\n")
    r = subprocess.run([sys.executable, "-m", "daemon.demo", "--config", str(cfg), "--seconds",
                        "2", "--enable-at", "0.5", "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=READY_TIMEOUT + 120, env=ENV,
                       cwd=ROOT)
    print(r.stdout)
    print(r.stderr[-2000:])
    assert r.returncode == 1
    line = next(ln for ln in r.stderr.splitlines() if "NOT balanced" in ln)
    assert "target 500x on all four axes" in line
    assert "mu = 0 on 1x, 1y, 2x, 2y" in line
    assert re.search(r"below target: 1x \d+\.\dx, 1y", line)
    # the same with --json: the verdict is in the object, the exit status the same
    r = subprocess.run([sys.executable, "-m", "daemon.demo", "--config", str(cfg), "--seconds",
                        "2", "--enable-at", "0.5", "--out", str(tmp_path / "out"), "--json"],
                       capture_output=True, text=True, timeout=READY_TIMEOUT + 120, env=ENV,
                       cwd=ROOT)
    assert r.returncode == 1
    v = json.loads(r.stdout[r.stdout.index("{"):r.stdout.rindex("}") + 1])
    assert v["balanced"] is False and v["target"] == 500.0 and v["worst_attenuation"] < 2.0


def _can_lockstep_run(tmp_path, seconds: float, loop_opts: str = "", check=None):
    """``amb-hil serve --transport can --lockstep`` and ambd over CAN for ``seconds``;
    ``check(d)`` runs while the daemon is up.  Returns (summary, AmbdProc)."""
    from bench._procs import AmbdProc, ServeProc, mcast_group
    group = mcast_group()
    bench = ServeProc(tmp_path, "bench", "can", group=group, args=("--lockstep",))
    d = None
    try:
        bench.wait_ready()
        d = AmbdProc(tmp_path, "ambd", "can", group=group, seconds=seconds, enable_at=None,
                     priority="0", loop_opts=loop_opts)
        d.wait_ready()
        if check is not None:
            check(d)
        summary = d.finish(timeout=180)
    finally:
        if d is not None:
            d.close()
        bench.stop()
    print(json.dumps(summary["loop"])[:600])
    return summary, d


@pytest.mark.realtime
@pytest.mark.timeout(900)
def test_a_can_lockstep_bench_with_deadlines_off_counts_and_logs_no_deadline(tmp_path):
    """The issue's CAN lockstep run: ``amb-hil serve --transport can --lockstep`` and ambd over
    CAN.  The daemon cannot see that the bench waits for it; the documented setting for a
    lockstep bench over a real transport, ``loop.deadlines: off``, makes it count and log no
    deadline: no ``deadline_misses``, no ``loop_stalled``, ``lockstep: no deadline``."""
    def status_says_no_deadline(d):
        r = ctl(d.sock, "status")
        assert r.returncode == 0 and "lockstep: no deadline" in r.stdout, r.stdout + r.stderr

    summary, d = _can_lockstep_run(tmp_path, 6.0, "deadlines: 'off'", status_says_no_deadline)
    loop = summary["loop"]
    assert loop["deadlines"] is False and loop["deadline_misses"] is None
    assert loop["ticks"] > 500      # a lockstep bench beside busy cores: ~250 Hz seen
    events = d.events()
    assert not [e for e in events if e["event"] == "loop_stalled"]
    assert not [e for e in events if e["event"] == "loop_events"
                and ("deadline_misses" in e or "deadline_misses" in (e.get("totals") or {}))]


def test_a_can_lockstep_bench_is_recognised_by_its_clock_with_deadlines_auto(tmp_path):
    """The same CAN lockstep bench with the default ``loop.deadlines: auto``: its board clock
    does not run in real time (it makes the next sample when the PC has answered), which no
    real-time board can do, so after a second of host time (judged once a second) it counts no
    deadline any more -- the count restarts from zero and stays there, the summary's
    ``deadline_misses`` is null and the log stops reporting misses."""
    summary, d = _can_lockstep_run(tmp_path, 8.0)
    loop = summary["loop"]
    assert loop["ticks"] > 500      # a lockstep bench beside busy cores: ~200 Hz seen
    assert loop["deadlines"] is False and loop["deadline_misses"] is None, loop
    events = [e for e in d.events() if e["event"] == "loop_events" and "deadline_misses" in e]
    # the seconds before it was recognised (~1-2; a timing bound, widened for a loaded host)
    assert len(events) <= 3, [e["timestamp"] for e in events]
    assert not [e for e in d.events() if e["event"] == "loop_stalled"]
