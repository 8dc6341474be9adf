"""The HIL bench `amb-hil serve` against the real drivers, through real bytes.

In process (a fake plant, python-can's virtual bus, lockstep): the wire round trip is exact.
Two processes (the real plant): serial over a pty in real time at 2 kHz (watchdog trip, SIGKILL
-> read timeout, SIGTERM -> clean exit), CAN over udp_multicast, and injected faults counted.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import drivers
from drivers import protocol as P
from drivers import sample as S
from hil_sim import serve
from tests._fakes import FakePlant

ROOT = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.timeout(120)
# the real plant steps in ~3 µs jitted but ~1.2 ms interpreted: 2 kHz real time needs the JIT
# (needs_jit, conftest.py); the real-time runs go with a busy process per core (cpu_noise)


def parse(argv):
    ap = __import__("argparse").ArgumentParser()
    serve._add_arguments(ap)
    return ap.parse_args(argv)


def start_thread(argv, **kw):
    ready = threading.Event()
    out = []
    rc = []
    th = threading.Thread(target=lambda: rc.append(serve.run_serve(parse(argv), ready=ready.set,
                                                                   bench_out=out, **kw)), daemon=True)
    th.start()
    assert ready.wait(10), "bench did not get ready"
    return th, out[0], rc


def test_bad_arguments_exit_2_with_one_line_naming_it():
    for argv, word in ((["--transport", "serial"], "--link"),
                       (["--transport", "can"], "--can-interface"),
                       (["--transport", "serial", "--link", "/tmp/x", "--inject", "melt@1"], "melt"),
                       (["--transport", "serial", "--link", "/tmp/x", "--fs", "-1"], "--fs"),
                       (["--transport", "serial", "--link", "/tmp/x", "--trip-fade-ms", "-1"],
                        "--trip-fade-ms"),
                       (["--transport", "ether"], "--transport")):
        r = subprocess.run([sys.executable, "-m", "hil_sim.serve", *argv], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (argv, r.stderr)
        assert word in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr


def test_can_virtual_lockstep_in_process_exact_round_trip():
    import can
    ch = f"amb-serve-{os.getpid()}"
    plant = FakePlant()
    bench_bus = can.Bus(interface="virtual", channel=ch)
    th, bench, rc = start_thread(["--transport", "can", "--can-interface", "virtual", "--can-channel", ch,
                                  "--lockstep", "--lockstep-timeout", "0.05"], plant=plant, bus=bench_bus)
    sample, cmd = S.new_sample(), S.new_command()
    try:
        with drivers.open_driver("can", interface="virtual", channel=ch) as drv:
            drv.arm()                       # ambd arms right after open, before any sample
            assert drv.read(sample, 1.0)
            first = int(sample[S.SEQ])
            assert first == 1 and not int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED
            seqs = []
            for k in range(300):
                cmd[:] = (0.25 * (k % 4), -0.5, 1.0, 0.125 * (k % 40))
                drv.write(cmd)
                assert drv.read(sample, 1.0)
                seqs.append(int(sample[S.SEQ]))
                # the plant stepped to this sample with exactly the command just written
                np.testing.assert_array_equal(plant.u_log[-1], cmd)
                assert int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_ARMED
            assert seqs == list(range(first + 1, first + 301))
            h = drv.health()
            assert h["frames_bad"] == 0 and h["seq_gaps"] == 0
            # stop answering: the bench starves (0.05 s) and trips the watchdog; the output
            # starts its 20 ms (40-period) fade along the held corr (no look-ahead, rot unknown)
            assert drv.read(sample, 1.0)
            assert int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED
            np.testing.assert_allclose(plant.u_log[-1], cmd * 39 / 40, rtol=0, atol=1e-6)
            assert drv.read(sample, 1.0)
            np.testing.assert_allclose(plant.u_log[-1], cmd * 38 / 40, rtol=0, atol=1e-6)
    finally:
        bench.stop()
        th.join(5)
        bench_bus.shutdown()
    assert rc == [0]
    s = bench.summary()
    assert s["commands"]["valid"] >= 302 and s["commands"]["bad"] == 0 and s["watchdog"]["trips"] == 1


def test_board_withheld_command_steps_the_plant_on_its_prediction():
    """The bench Board (what amb-hil serve runs per tick), commands through the real codec:
    a command withheld for one period -> the plant steps over that period with the look-ahead
    row for it; two withheld -> rows 0 and 1; a version-1 command -> corr is held."""
    plant = FakePlant()
    board = serve.Board(plant, 2000.0, watchdog_ms=5.0)
    buf = bytearray(P.COMMAND_FRAME_LEN)

    def send(seq, corr, ahead=None, flags=0, version=2):
        P.encode_command_into(buf, seq, *corr, flags, 0, ahead=ahead, version=version)
        board.on_status(P.decode_command_frame(buf, board.rec), board.t)

    def ahead_for(seq):
        a = S.new_ahead()
        for j in range(S.AHEAD):
            a[j] = (seq + 1 + j) * 0.01, -(seq + 1 + j) * 0.01, 0.5, 0.0
        return a

    send(0, (0, 0, 0, 0), flags=P.CMD_ARM)
    board.tick(board.t)                                   # sample 1
    applied = []
    for n in range(1, 12):
        assert board.n == n
        if n not in (4, 7, 8):                            # withheld: 4, then 7 and 8
            send(n, (n * 0.01, -n * 0.01, 0.5, 0.0), ahead_for(n))
        board.tick(board.t)
        applied.append(plant.u_log[-1].copy())
    # the prediction for period n made at n-1 (or n-2) equals the true corr of period n here
    for n, u in zip(range(1, 12), applied):
        np.testing.assert_allclose(u, [n * 0.01, -n * 0.01, 0.5, 0.0], rtol=0, atol=2.5e-4)
    wd = board.wd
    assert wd.lookahead_used == 3 and wd.lookahead_exhausted == 0 and wd.late_periods == 3
    assert board.cmds_bad == 0 and board.cmds_in == 1 + 8
    # a version-1 answer: no predictions of its own; the withheld periods after it get what the
    # queue holds for them (the v2 answer to 11 predicted 12..15), then the last value is held
    # (v2 held the v1 corr at once: the queue keeps earlier predictions, by design)
    send(12, (0.375, 0.375, 0.375, 0.375), version=1)
    board.tick(board.t)
    np.testing.assert_array_equal(plant.u_log[-1], [0.375] * 4)
    assert int(board.sample[S.FLAGS]) & (S.FLAG_BRIDGED | S.FLAG_UNBRIDGED) == 0
    for n in (13, 14, 15, 16):
        board.tick(board.t)
        m = min(n, 15)
        np.testing.assert_allclose(plant.u_log[-1], [m * 0.01, -m * 0.01, 0.5, 0.0], atol=2.5e-4)
        want = S.FLAG_BRIDGED if n <= 15 else S.FLAG_UNBRIDGED      # the board's report
        assert int(board.sample[S.FLAGS]) & (S.FLAG_BRIDGED | S.FLAG_UNBRIDGED) == want
    summ = serve.Bench(board, types_link()).summary()
    assert summ["lookahead"] == {"used": 6, "exhausted": 1, "extrapolated": 0, "late_periods": 7}
    assert summ["periods"] == {"fresh": 1 + 8 + 1, "bridged": 6, "unbridged": 1}


def types_link():
    class _Link:
        kind = "serial"
        frames_out = tx_dropped = 0

        def describe(self):
            return "none"
    return _Link()


def wait_ready(proc, link=None, timeout=90.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"bench exited early rc={proc.returncode}: {proc.stderr.read()}")
        if link is not None and os.path.islink(link):
            return
        if link is None:
            line = proc.stderr.readline()
            if "ready" in line:
                return
        time.sleep(0.02)
    raise AssertionError("bench never got ready")


def bench_proc(*argv):
    return subprocess.Popen([sys.executable, "-m", "hil_sim.serve", *argv, "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def bench():
    """``bench(*argv)`` starts ``amb-hil serve *argv --json`` in its own process and returns it
    once ready (the ``--link`` it was given is there, or it said ready); the test's benches that
    still run at its end are killed."""
    procs = []

    def start(*argv):
        procs.append(bench_proc(*argv))
        wait_ready(procs[-1], argv[argv.index("--link") + 1] if "--link" in argv else None)
        return procs[-1]
    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.fixture
def as_the_loop():
    """The test process plays ambd's hard loop against the bench: SCHED_FIFO 20 (above the
    bench's 10) for the test where permitted, as the loop runs; the default scheduler after."""
    from daemon import rt
    warning = rt.set_fifo(20)
    yield warning
    if warning is None:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def run_loop(drv, seconds, sample, cmd, value=0.01, timeout=0.05, rearm=None, armed=None):
    """Answer every sample for ``seconds``; re-arm after a trip (as the daemon would; once per
    20 ms, the samples already in flight still say TRIPPED) and count those in ``rearm`` (a
    list) -- a loaded 2-core machine can stall a non-RT process beyond 5 ms."""
    n = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if drv.read(sample, timeout):
            assert np.isfinite(sample[S.SENSOR:S.SENSOR + 4]).all()
            n += 1
            if armed is not None and int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_ARMED:
                armed.append(sample[S.T])
            if (rearm is not None and int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED
                    and (not rearm or sample[S.T] > rearm[-1] + 0.02)):
                rearm.append(sample[S.T])
                drv.arm()
            cmd[:] = value
            drv.write(cmd)
    return n


@pytest.mark.needs_jit
@pytest.mark.realtime
@pytest.mark.usefixtures("cpu_noise", "as_the_loop")
def test_serial_pty_realtime_watchdog_and_bench_killed(tmp_path, bench):
    link = str(tmp_path / "board")
    proc = bench("--transport", "serial", "--link", link, "--seconds", "30", "--rt-priority", "10")
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("serial", url=link) as drv:
        assert drv.read(sample, 0.5)
        drv.arm()
        rearms, armed = [], []
        n = run_loop(drv, 1.0, sample, cmd, rearm=rearms, armed=armed)
        h = drv.health()
        print(f"\npty 2 kHz, 1 s: {n} samples, frames_bad {h['frames_bad']}, seq_gaps {h['seq_gaps']}, "
              f"timeouts {h['timeouts']}, watchdog trips re-armed {len(rearms)}")
        # a shared 2-core machine can stall the (non-RT) test process: thresholds leave room
        assert n >= 1000 and h["frames_bad"] == 0 and h["timeouts"] <= 2
        assert len(armed) > n // 2            # the board ran armed on our commands
        # stop answering: the board's watchdog zeroes the output (TRIPPED in the samples)
        seen = False
        for _ in range(200):
            if drv.read(sample, 0.05) and int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED:
                seen = True
                break
        assert seen
        # SIGTERM: clean exit, link removed, the bench reports when its watchdog fired
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        summ = json.loads(out.strip().splitlines()[-1])
        delay = summ["watchdog"]["trip_delay_ms"][-1]
        print(f"bench watchdog: output zeroed {delay} ms after the last valid command "
              f"(timeout {summ['watchdog']['timeout_ms']} ms, checked every tick); "
              f"command latency {summ['command_latency']}")
        wd_ms = P.WATCHDOG_DEFAULT_S * 1e3    # the driver's default, sent with its ARM
        assert summ["watchdog"]["timeout_ms"] == wd_ms == 50.0
        assert wd_ms < delay <= wd_ms + 2 * 0.5 + 1.0
        assert not os.path.lexists(link)
        t0 = time.monotonic()
        while drv.read(sample, 0.01):   # whatever was still in flight
            t0 = time.monotonic()
        assert time.monotonic() - t0 < 0.02
        # a new bench on the same link: the driver re-opens it and reads again
        # (a loaded machine may take a while to start Python)
        proc = bench("--transport", "serial", "--link", link, "--seconds", "30")
        t0 = time.monotonic()
        while not drv.read(sample, 0.01):
            if proc.poll() is not None:
                raise AssertionError(f"restarted bench exited rc={proc.returncode}: "
                                     f"{proc.stderr.read()[-2000:]}")
            assert time.monotonic() - t0 < 60, "no samples from the restarted bench"
        h = drv.health()
        print(f"restarted bench: samples again after {time.monotonic() - t0:.2f} s "
              f"(reopens {h['reopens']}, seq_restarts {h['seq_restarts']})")
        assert h["reopens"] >= 1 and h["seq_restarts"] >= 1
        run_loop(drv, 0.2, sample, cmd)
        # kill it: the driver's read (timeout 10 ms) reports the loss
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        t0 = time.monotonic()
        while drv.read(sample, 0.01):
            t0 = time.monotonic()
        dt = time.monotonic() - t0
        print(f"bench killed: read returned False {1e3 * dt:.1f} ms after the last sample")
        assert dt < 0.02


def test_serial_lockstep_sigterm_removes_link_and_reports(tmp_path, bench):
    link = str(tmp_path / "board")
    proc = bench("--transport", "serial", "--link", link, "--lockstep")
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("serial", url=link) as drv:
        assert drv.read(sample, 1.0)
        drv.arm()
        t0 = time.monotonic()
        seqs = []
        for _ in range(2000):           # 1 s of plant time, faster than real time
            drv.write(cmd)
            assert drv.read(sample, 1.0)
            seqs.append(int(sample[S.SEQ]))
        wall = time.monotonic() - t0
        print(f"\nlockstep pty: 2000 ticks (1 s plant time) in {wall:.2f} s wall")
        assert np.all(np.diff(seqs) == 1)
        assert drv.health()["frames_bad"] == 0
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert not os.path.lexists(link)
    summ = json.loads(out.strip().splitlines()[-1])
    assert summ["mode"] == "lockstep" and summ["ticks"] >= 2001
    assert summ["commands"]["bad"] == 0 and summ["commands"]["arms"] == 1


@pytest.mark.needs_jit
@pytest.mark.realtime
@pytest.mark.usefixtures("cpu_noise", "as_the_loop")
def test_can_udp_multicast_two_processes(bench):
    pytest.importorskip("msgpack")
    port = str(random.Random(os.getpid()).randrange(43200, 44900))
    proc = bench("--transport", "can", "--can-interface", "udp_multicast",
                 "--can-channel", "239.74.163.2", "--can-opt", f"port={port}", "--seconds", "30",
                 "--rt-priority", "10")
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("can", interface="udp_multicast", channel="239.74.163.2",
                             port=int(port)) as drv:
        assert drv.read(sample, 1.0)
        drv.arm()
        rearms, armed = [], []
        n = run_loop(drv, 1.0, sample, cmd, value=0.02, rearm=rearms, armed=armed)
        h = drv.health()
        print(f"\nudp_multicast CAN FD 2 kHz, 1 s: {n} samples, frames_bad {h['frames_bad']}, "
              f"seq_gaps {h['seq_gaps']}, frames_other {h['frames_other']}, "
              f"watchdog trips re-armed {len(rearms)}")
        assert n >= 1000 and h["frames_bad"] == 0
        assert len(armed) > n // 2            # the board ran armed on our commands
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=10)
    summ = json.loads(out.strip().splitlines()[-1])
    assert proc.returncode == 0
    assert summ["commands"]["valid"] >= n and summ["commands"]["bad"] == 0
    print(f"bench: command latency {summ['command_latency']}")


@pytest.mark.needs_jit
@pytest.mark.realtime
@pytest.mark.usefixtures("cpu_noise", "as_the_loop")
def test_injected_faults_are_counted_and_never_reach_the_sample(tmp_path, bench):
    link = str(tmp_path / "board")
    proc = bench("--transport", "serial", "--link", link, "--seconds", "2.2", "--rt-priority", "10",
                 "--inject", "corrupt@0.6+0.2:rate=0.2", "--inject", "duplicate@0.8+0.2:rate=0.1",
                 "--inject", "reorder@1.0+0.2:rate=0.1", "--inject", "sensor_nan@1.2+0.05:axis=2y",
                 "--inject", "stall@1.4+0.05")
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("serial", url=link) as drv:
        assert drv.read(sample, 1.0)
        drv.arm()
        t_end = time.monotonic() + 5.0
        tripped_seen = False
        while time.monotonic() < t_end and proc.poll() is None:
            if drv.read(sample, 0.02):
                assert np.isfinite(sample[S.SENSOR:S.SENSOR + 4]).all()
                if int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED:
                    tripped_seen = True     # the stall starved it; re-arm and go on
                    drv.arm()
                drv.write(cmd)
        h = drv.health()
    out, _ = proc.communicate(timeout=10)
    inj = json.loads(out.strip().splitlines()[-1])["injected"]
    print(f"\ninjected {inj}; driver bad_crc+sync+version+type {h['frames_bad'] - h['bad_value']}, "
          f"bad_value {h['bad_value']}, duplicates {h['duplicates']}, out_of_order {h['out_of_order']}, "
          f"timeouts {h['timeouts']}")
    assert h["frames_bad"] - h["bad_value"] == inj["corrupt"] > 0
    assert h["bad_value"] == inj.get("sensor_nan", 0) > 0
    assert h["duplicates"] == inj["duplicate"] > 0
    assert h["out_of_order"] == inj["reorder"] > 0
    assert h["timeouts"] >= 1 and tripped_seen


class EventPlant(FakePlant):
    mass_ecc_kg_m = 2e-6

    def __init__(self):
        super().__init__()
        self.events = []

    def set_imbalance(self, me, phase=0.0):
        self.events.append(("imbalance", me))

    def set_speed(self, rpm, ramp=0.0, end=None):
        self.events.append(("speed", rpm))


def test_injector_sample_and_plant_faults():
    from hil_sim.inject import InjectError, Injector
    inj = Injector(["tach_dropout@0.01+0.005", "sensor_spike@0.02:axis=all,volts=1.5",
                    "mass_shed@0.03:factor=0.25", "speed_step@0.04:rpm=9000"], fs=2000.0)
    plant = EventPlant()
    s = S.new_sample()
    edges_seen = []
    for n in range(1, 101):
        t = n / 2000.0
        inj.before_step(plant, t)
        s[S.SENSOR:S.SENSOR + 4] = 0.1
        s[S.TACH] = 5.0 if n % 4 == 0 else 0.0
        s[S.TACH_EDGES] = n // 4
        s[S.TACH_EDGE_AGE] = (n % 4) / 2000.0
        inj.on_sample(s, t)
        if 0.01 <= t < 0.015:
            assert s[S.TACH] == 0.0
            edges_seen.append(s[S.TACH_EDGES])
        if n == 40:
            np.testing.assert_array_equal(s[S.SENSOR:S.SENSOR + 4], 1.6)
    assert len(set(edges_seen)) == 1 and len(edges_seen) >= 9          # the count froze
    assert plant.events == [("imbalance", 0.5e-6), ("speed", 9000.0)]
    for bad in ("speed_step@1", "corrupt@1:rate=1.5", "sensor_nan@1:axis=3z", "drop@-1", "drop@1:x=2"):
        with pytest.raises(InjectError, match="--inject"):
            Injector([bad])


def test_injected_death_is_seen_as_loss(tmp_path, bench):
    link = str(tmp_path / "board")
    proc = bench("--transport", "serial", "--link", link, "--lockstep", "--inject", "die@0.05")
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("serial", url=link) as drv:
        assert drv.read(sample, 1.0)
        n = 0
        while True:
            drv.write(cmd)
            # a lockstep bench answers at once; the timeout only has to outlast a bench held
            # off the CPU (20 ms did not always, beside another test): the death is in ticks
            if not drv.read(sample, 0.5):
                break
            n += 1
    assert proc.wait(5) == -signal.SIGKILL
    assert 90 <= n <= 110                     # died at 0.05 s of plant time = tick 100


def test_injector_frame_faults_drop_delay_jitter():
    from hil_sim.inject import Injector
    sent = []

    def send(b):
        sent.append(b)
        return True

    inj = Injector(["drop@0.0+0.01:rate=1", "delay@0.02+0.002:ms=30", "tach_jitter@0.05+0.01:us=50"],
                   fs=2000.0, seed=1)
    for n in range(0, 80):
        inj.transmit(bytes([n]), n / 2000.0, send)
    got = [b[0] for b in sent]
    assert all(n not in got for n in range(0, 20))               # dropped for 10 ms
    assert got[:20] == list(range(20, 40)) and 40 not in got     # the spike holds 40.. (30 ms)
    time.sleep(0.035)
    inj.transmit(bytes([200]), 0.1, send)                 # released in order, then new
    got = [b[0] for b in sent]
    assert got[20:] == list(range(40, 80)) + [200]
    s = S.new_sample()
    ages = []
    for n in range(100, 120):
        s[S.TACH_EDGE_AGE] = 0.002
        inj.on_sample(s, n / 2000.0)
        ages.append(s[S.TACH_EDGE_AGE])
    assert np.std(ages) > 10e-6 and min(ages) >= 0.0             # jittered by ~50 µs
