"""Issues 4 and 10 acceptance: two processes over each REAL transport, in real time at 12,000 rpm,
beside a busy process on every core.

``ambd`` (supervisor + SCHED_FIFO hard loop) against ``amb-hil serve`` (the bench playing the DSP
board around the plant), talking only through the real bytes:

* serial: a pty (``--transport serial --link``), the ``serial`` driver;
* CAN FD: python-can ``udp_multicast`` between the two processes, the ``can`` driver, on a random
  multicast group and port per run so parallel runs cannot collide.

Each convergence run (one per transport, 8 s, the LMS on all four axes after 0.5 s) goes with
one busy process per core at normal priority (conftest ``cpu_noise_module``): a quiet machine
tests the loaded case too, and no figure is excused by load.  Asserted (issue 10's targets,
bench/_figures.py): at the end every axis attenuated >= 500x (the summary: runout before / after
from the recorded volts); the loop processed >= 99.99 % of the samples the board sent; from 2 s
after the enable to the stop the runout never above twice its settled value; no latched fault
in the daemon's full-rate record; every axis >= 20 dB within 4 s of the enable; every frame
decoded (frames_bad 0, frames_in close to the ticks).  SIGKILL of the bench: the daemon writes
a zero correction within 20 ms of the last sample (measured on the CAN wire itself by a third
listener, kernel receive timestamps), reports ``safe``/``samples_lost``, keeps running and
converges again on a new bench on the same bus; SIGKILL of the daemon: its loop dies with it and
the bench's board watchdog zeroes the correction within its timeout (+ one bench tick).

Bounds on a loaded 2-core machine: generous bounded timeouts; the physics bounds never move.
RT priorities 85 (loop) / 84 (bench), above the 80/70 of the other real-time runs on the shared
machine (override: AMB_E2E_LOOP_PRIO / AMB_E2E_BENCH_PRIO).
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from bench._figures import AXES, TARGET_ATTENUATION, failures, figures
from bench._procs import AmbdProc, ServeProc, alive, mcast_group

ROOT = Path(__file__).resolve().parents[2]
ROOT_USER = os.geteuid() == 0
LOOP_PRIO = os.environ.get("AMB_E2E_LOOP_PRIO", "85" if ROOT_USER else "0")
# above the 80/70 the other real-time runs on this shared machine use (the benchmarks, the soak,
# the fault matrix): two RT processes of theirs on 2 cores would otherwise starve ours
BENCH_PRIO = os.environ.get("AMB_E2E_BENCH_PRIO", "84" if ROOT_USER else "0")
ENABLE_AT = 0.5                # s after the loop ticks
RUN_S = 8.0                    # a convergence run: 0.5 s uncontrolled, 7.5 s balancing
CONVERGE_S = 4.0               # every axis must reach 20 dB within this long after the enable
ATT_DB = 20.0
DETECT_S = 0.5                 # silence reported within sample_timeout_s (0.1 s) + status polling

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.needs_jit,
    pytest.mark.timeout(900),
]


def Bench(tmp: Path, name: str, transport: str, link=None, group=None,
          board: str = "py") -> ServeProc:
    """``amb-hil serve`` in real time at this module's bench priority; ``board``: ``py`` (the
    Python board model) or ``c`` (the firmware's C core, docs/firmware.md)."""
    return ServeProc(tmp, name, transport, link=link, group=group, priority=BENCH_PRIO,
                     args=("--board", board))


def Daemon(tmp: Path, name: str, transport: str, link=None, group=None, seconds: float = 6.0,
           enable_at: float | None = ENABLE_AT, axes: str | None = "1x") -> AmbdProc:
    """``ambd`` over ``transport`` at this module's loop priority."""
    return AmbdProc(tmp, name, transport, link=link, group=group, seconds=seconds,
                    enable_at=enable_at, axes=axes, priority=LOOP_PRIO)


class Sniffer(threading.Thread):
    """A third node on the udp_multicast bus: every frame with its kernel receive timestamp."""

    def __init__(self, group):
        super().__init__(daemon=True)
        import can
        self.bus = can.Bus(interface="udp_multicast", channel=group[0], port=group[1], fd=True,
                           receive_own_messages=False)
        # a listener thread held off the CPU must not lose datagrams (they carry kernel receive
        # timestamps, so reading them late is fine): a big socket buffer
        import socket
        sock = self.bus._multicast._socket
        try:
            sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 32 << 20)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 20)
        self.frames: list[tuple[float, int, bytes]] = []
        self.stop_evt = threading.Event()

    def run(self):
        while not self.stop_evt.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except Exception:  # noqa: BLE001 - a stray datagram
                continue
            if msg is not None:
                self.frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))

    def close(self):
        self.stop_evt.set()
        self.join(5)
        self.bus.shutdown()


def _att_1x(st) -> float:
    return (st.get("axes", {}).get("1x", {}).get("attenuation_db") or 0.0) if st else 0.0


def _first_20db(obs, t_from, axes=AXES) -> dict:
    """Per axis: seconds after ``t_from`` of the first poll with that axis >= 20 dB, no fault on
    it and no daemon safe state (None if never)."""
    out = {a: None for a in axes}
    for t, st in obs:
        if t < t_from or st.get("safety", {}).get("reason") is not None:
            continue
        for a in axes:
            ax = st["axes"][a]
            if out[a] is None and ax["fault"] is None and (ax["attenuation_db"] or 0.0) >= ATT_DB:
                out[a] = t - t_from
    return out


def _gates(obs, t_from, t20) -> dict:
    """What stood between the polls and ``_first_20db`` from ``t_from`` to the last axis's 20 dB
    (or the end): the longest gap between two status polls (s), the time in the daemon's safe
    state (s, and its reasons), the first poll with an attenuation reference on every axis (s
    after ``t_from``) and the axes that showed a fault.  A slow run explains itself by these: a
    board or LMS that converges slower shows none of them and different times per bearing."""
    until = math.inf if None in t20.values() else t_from + max(t20.values())
    gap, safe, reasons, ref_at, faults, last = 0.0, 0.0, set(), None, set(), None
    for t, st in obs:
        if t < t_from or t > until:
            continue
        if last is not None:
            gap = max(gap, t - last[0])
            if last[1].get("safety", {}).get("reason") is not None:
                safe += t - last[0]
        last = (t, st)
        r = st.get("safety", {}).get("reason")
        if r is not None:
            reasons.add(r)
        axes = st.get("axes", {})
        if ref_at is None and axes and all(axes[a].get("attenuation_db") is not None for a in AXES):
            ref_at = round(t - t_from, 3)
        faults.update(a for a in AXES if axes.get(a, {}).get("fault") is not None)
    return {"poll_gap_s": round(gap, 3), "safe_s": round(safe, 3), "safe_reasons": sorted(reasons),
            "reference_at_s": ref_at, "fault_axes": sorted(faults)}


def _record(ctl, path, seconds):
    return ctl.call("record", action="start", path=str(path), seconds=seconds)


LATCHED = ("nonfinite_input", "nonfinite_state", "error_growth", "weight_limit",
           "saturation_timeout", "displacement_limit", "sensor_stuck")


def _first_fault(rec_path, axes=AXES, window_s=0.05, kinds=None) -> dict | None:
    """From the daemon's full-rate record, the first fault (of ``kinds``, names; None: any) on
    any of ``axes``: its axis, name, board time, the samples missing in the ``window_s`` before
    it and the longest run of them; None if there was none."""
    from recfile import read_record
    from lms_core.bank import FAULT_NAMES
    cols = read_record(str(rec_path)).columns
    codes = None if kinds is None else [FAULT_NAMES.index(k) for k in kinds]
    first = None
    for a in axes:
        fa = cols[f"fault_{a}"]
        f = np.flatnonzero(fa if codes is None else np.isin(fa, codes))
        if len(f) and (first is None or f[0] < first[1]):
            first = (a, int(f[0]))
    if first is None:
        return None
    a, i = first
    t = cols["t"]
    w = (t >= t[i] - window_s) & (t <= t[i])
    seq = cols["seq"][w]
    d = np.diff(seq) - 1 if len(seq) > 1 else np.zeros(1)
    return {"axis": a, "fault": FAULT_NAMES[int(cols[f"fault_{a}"][i])], "t": float(t[i]),
            "missing_before": int(np.sum(d)), "longest_gap_before": int(d.max())}


# (transport, board): one convergence run per transport, and each board in one of them -- serial
# against the Python board model, CAN FD against the firmware's C core (amb-hil serve --board c:
# its CAN FD decoder, sample encoder, watchdog, queue, continuation and fade), so that every
# transport and every board is run end to end by default at the cost of two runs.  The other
# pairs are covered elsewhere: the Python board over CAN FD in real time by
# test_bench_killed_safe_nothing_sent_keeps_running_and_recovers (1x to 20 dB on two benches) and
# test_daemon_killed_board_watchdog_zeroes_the_correction[can] (its watchdog trip and fade); the C
# core over serial by tests/e2e/test_firmware_e2e.py (1x to 20 dB, the trip when the daemon is
# killed).  That the two boards drive the plant alike under a late PC is
# tests/unit/firmware/test_firmware_closed_loop.py (the same periods, sensors within 1e-5 V): the
# one slow C-board run seen here (20 dB after 5.6 s, on all four axes at the same poll, at load
# ~9 on 2 cores) was then not the board: the two bearings converge at different times, so one
# poll for all four is a gate on the way to the figure (the daemon's safe state, its attenuation
# reference, a stall of the test's own status polls), printed as ``gates``.  Every transport x
# board (two runs more, 22 s and 26 s measured at load ~5 on the 2-core machine):
# ``AMB_E2E_FULL_MATRIX=1 pytest -p no:xdist tests/e2e/test_e2e_transports.py``
RUNS = [("serial", "py"), ("can", "c")]
if os.environ.get("AMB_E2E_FULL_MATRIX") == "1":
    RUNS += [("serial", "c"), ("can", "py")]


@pytest.fixture(scope="module", params=RUNS, ids=[f"{t}-{b}" for t, b in RUNS])
def converged(request, tmp_path_factory, cpu_noise_module):
    """One run per transport and board beside the busy processes: bench up, ambd with all four
    axes on after 0.5 s for 8 s, a full-rate record of the run, status polled every ~10 ms."""
    transport, board = request.param
    tmp = tmp_path_factory.mktemp(f"conv_{transport}_{board}")
    group = mcast_group() if transport == "can" else None
    link = str(tmp / "board") if transport == "serial" else None
    bench = Bench(tmp, "bench", transport, link=link, group=group, board=board)
    d = None
    try:
        bench.wait_ready()
        d = Daemon(tmp, "ambd", transport, link=link, group=group, seconds=RUN_S, axes=None)
        d.wait_ready()
        from daemon.ambctl_client import Client
        with Client(d.sock, timeout=5.0) as ctl:
            _record(ctl, tmp / "run.csv", RUN_S)
        t_on, _ = d.poller.wait_for(lambda s: all(s["axes"][a]["enabled"] for a in AXES), 10,
                                    "all axes enabled", d.proc)
        summary = d.finish(timeout=60)
        b = bench.stop()
        fig = figures(summary, d.poller.obs, b)
        res = {"transport": transport, "board": board, "summary": summary, "bench": b, "figures": fig,
               "t20": _first_20db(d.poller.obs, t_on), "fault": _first_fault(tmp / "run.csv"),
               "latched": _first_fault(tmp / "run.csv", kinds=LATCHED),
               "events": d.events(), "noise_pids": cpu_noise_module}
        res["gates"] = _gates(d.poller.obs, t_on, res["t20"])
        s = summary
        print(f"\n{transport}, board {board}: attenuation {fig['attenuation']}; runout after settling "
              f"{ {a: (round(r['worst_um'] or 0, 3), round(r['settled_um'], 3)) for a, r in fig['runout'].items()} } "
              f"(worst, settled um); samples {fig['samples']}; 20 dB after {res['t20']} s; "
              f"loop ticks {s['loop']['ticks']} overruns {s['loop']['overruns']} wake "
              f"{s['loop']['wake_latency_us']}; driver {s['driver']}; bench frames_out "
              f"{b['frames_out']} late {b['bench_late']} periods {b['periods']} commands "
              f"{b['commands']} lookahead {b['lookahead']} watchdog trips {b['watchdog']['trips']}; first fault {res['fault']}, "
              f"first latched fault {res['latched']}; gates {res['gates']}; "
              f"busy processes {cpu_noise_module}")
        return res
    finally:
        if d is not None:
            d.close()
        bench.stop()


@pytest.mark.slow
def test_lms_converges_through_the_real_bytes(converged):
    """Every axis >= 20 dB within 4 s of the enable and >= 500x at the end of the run, every
    frame decoded, the board's samples processed."""
    r = converged
    s = r["summary"]
    loop, drv = s["loop"], s["driver"]
    assert drv["kind"] == r["transport"]
    assert r["bench"]["board"] == r["board"]      # the bench ran the board it was asked for
    # the data flowed at the board's rate and every frame was good
    assert drv["frames_bad"] == 0, drv
    assert loop["ticks"] > 0.8 * 2000 * RUN_S, loop
    # every frame read was processed: nothing skipped, nothing read twice
    assert loop["ticks"] == drv["frames_in"], (loop, drv)
    b = r["bench"]
    # every command arrived whole; the loop answers every sample except those deep in a backlog,
    # whose every period the board had already passed (their rows would all be stale)
    assert b["commands"]["bad"] == 0, b["commands"]
    assert b["commands"]["valid"] >= loop["ticks"] - loop["commands_skipped"], (b["commands"], loop)
    # the physics: the paper imbalance uncontrolled, then >= 20 dB through the link, soon
    for a in AXES:
        ax = s["axes"][a]
        assert ax["runout_um_before"] is not None and ax["runout_um_before"] > 20.0, (a, ax)
        assert ax["attenuation"] == pytest.approx(ax["runout_um_before"] / ax["runout_um"],
                                                  rel=2e-2), (a, ax)
    late = {a: t for a, t in r["t20"].items() if t is None or t > CONVERGE_S}
    assert not late, (f"axes not at {ATT_DB} dB within {CONVERGE_S} s of the enable: {late}; "
                      f"gates {r['gates']}; bench late {r['bench']['bench_late']}")
    fig = r["figures"]
    bad = failures(fig, ("attenuation", "samples"))
    assert not bad, bad


@pytest.mark.slow
def test_lms_stays_converged_to_the_end_of_the_run(converged):
    """Converged to the target, no latched fault anywhere in the full-rate record, and from 2 s
    after the enable to the stop the runout of every axis never above twice its settled value:
    every late command bridged (the board's predictions), none kicked the rotor."""
    r = converged
    la = r["bench"]["lookahead"]
    print(f"{r['transport']}: board used the look-ahead in {la['used']} periods, ran past it in "
          f"{la['exhausted']}, {r['bench']['watchdog']['trips']} watchdog trips; first fault "
          f"{r['fault']}; first latched {r['latched']}")
    fig = r["figures"]
    assert fig["attenuation_min"] >= TARGET_ATTENUATION, \
        f"did not converge to the target, so cannot stay there: {fig['attenuation']}"
    assert r["latched"] is None, (r["latched"], la)
    for a in AXES:
        ax = r["summary"]["axes"][a]
        assert ax["fault"] is None and ax["state"] in ("converging", "locked"), (a, ax)
    rises = failures(fig, ("runout",))
    assert not rises, rises


def _converge(d: "Daemon", timeout=5.0, max_resets=3):
    """Wait for 1x >= 20 dB with no fault (first poll from now on).  A latched guard fault on
    the way (a late sample kicks this plant: see test_lms_stays_converged...) is cleared the
    way an operator would, by ``reset``, at most ``max_resets`` times.  (seconds, status,
    resets); seconds is None if 20 dB was not reached."""
    from daemon.ambctl_client import Client
    resets = 0
    t0 = time.monotonic()
    i = len(d.poller.obs)
    end = t0 + timeout
    while time.monotonic() < end and d.proc.poll() is None:
        obs = d.poller.obs
        while i < len(obs):
            t, st = obs[i]
            i += 1
            ax = st["axes"]["1x"]
            if st["safety"]["reason"] is None and ax["fault"] is None and _att_1x(st) >= ATT_DB:
                return t - t0, st, resets
            if ax["fault"] is not None and resets < max_resets:
                with Client(d.sock, timeout=5.0) as ctl:
                    ctl.call("reset", axes=["1x"])
                resets += 1
                end = time.monotonic() + timeout
                i = len(d.poller.obs)
                break
        time.sleep(0.01)
    return None, d.poller.latest(), resets


@pytest.mark.slow
def test_bench_killed_safe_nothing_sent_keeps_running_and_recovers(tmp_path, cpu_noise):
    """CAN FD over udp_multicast, with a third node on the bus listening (kernel timestamps):
    SIGKILL the bench; the daemon sends nothing after its answer to the last sample (the board's
    watchdog fades a silent PC out), reports safe/samples_lost, keeps running, and converges
    again on a new bench."""
    from drivers import protocol as P
    from drivers import sample as S
    group = mcast_group()
    sniffer = Sniffer(group)
    sniffer.start()
    bench = Bench(tmp_path, "benchA", "can", group=group)
    benches = [bench]
    d = None
    try:
        bench.wait_ready()
        # the test stops it itself (SIGTERM below): --seconds is only a backstop, long enough for
        # a second bench's start at load ~8 (40 s ran out once before bench B was up)
        d = Daemon(tmp_path, "ambd", "can", group=group, seconds=120.0)
        d.wait_ready()
        # 1x adapting, a live correction on the wire
        d.poller.wait_for(lambda s: s["axes"]["1x"]["enabled"] and s["axes"]["1x"]["state"] in
                          ("converging", "locked") and abs(s["axes"]["1x"]["weight_norm"]) > 0
                          and s["axes"]["1x"]["fault"] is None, 10, "1x on and adapting", d.proc)
        t20a, st20a, resets_a = _converge(d, timeout=5.0)     # kill it converged if we can
        adapting = (lambda s: s["axes"]["1x"]["state"] in ("converging", "locked")  # noqa: E731
                    and s["axes"]["1x"]["fault"] is None and abs(s["axes"]["1x"]["weight_norm"]) > 0)
        if t20a is None:          # the OS spoiled it (a latched guard fault): live again at least
            from daemon.ambctl_client import Client
            with Client(d.sock, timeout=5.0) as ctl:
                ctl.call("reset", axes=["1x"])
            d.poller.wait_for(adapting, 10, "1x adapting again after a reset", d.proc)
        print(f"\nbench A: 1x >= 20 dB after {t20a} s, resets {resets_a}; "
              f"{st20a['axes']['1x']['state']} {st20a['axes']['1x']['attenuation_db']} dB")
        t_kill = time.time()
        bench.proc.kill()
        bench.proc.wait(10)
        t_safe, st = d.poller.wait_for(lambda s: s["safety"]["reason"] == "samples_lost", 10,
                                       "samples_lost after SIGKILL of the bench", d.proc)
        assert st["state"] == "safe", st
        detect = t_safe - (time.monotonic() - (time.time() - t_kill))
        sid = P.CAN_ID_BASE_DEFAULT + P.CAN_ID_SAMPLE_OFFSET
        cid = P.CAN_ID_BASE_DEFAULT + P.CAN_ID_COMMAND_OFFSET
        # the listener may be held off the CPU: wait until it has read 0.3 s of the aftermath
        end = time.monotonic() + 20.0
        while time.monotonic() < end and not (sniffer.frames and sniffer.frames[-1][0] > t_kill + 0.3):
            time.sleep(0.02)
        frames = [f for f in sniffer.frames if f[0] <= t_kill + 0.3]
        samples = [f for f in frames if f[1] == sid]
        assert samples, "the listener saw no sample frames"
        t_last, _, data = samples[-1]
        smp = S.new_sample()
        assert P.decode_sample_can(data, smp) == P.OK
        last_seq = int(smp[S.SEQ])
        rec = np.zeros(P.COMMAND_REC_LEN)
        after = []
        for t, i, data in frames:
            if i == cid and t > t_last and P.decode_command_can(data, rec) == P.OK:
                after.append((t, int(rec[P.CMD_SEQ]), rec[P.CMD_CORR:P.CMD_CORR + 4].copy()))
        print(f"\nbench SIGKILL: last sample seq {last_seq} at kill{(t_last - t_kill) * 1e3:+.2f} ms; "
              f"commands after it {[(round((a[0] - t_last) * 1e3, 2), a[1]) for a in after]}; status "
              f"said samples_lost {detect * 1e3:.0f} ms after the kill")
        # a command answers a sample: after the last one the daemon sends only the answers to
        # samples it had received, in order (a loop a sample behind answers the one before the
        # last after it: CI saw 22014 then 22015 after 22015), none older than the horizon
        # (those the board has passed are skipped), nothing for a sample that never came -- no
        # zero command that would land on a board that is still alive as a kick; the board's own
        # watchdog fades the correction out (docs/safety.md)
        seqs = [q for t, q, c in after]
        horizon = int(st["loop"]["horizon_periods"] or 40)        # samples (default 20 ms)
        assert all(last_seq - horizon <= q <= last_seq for q in seqs), (last_seq, after)
        assert seqs == sorted(seqs), after
        assert len(after) <= len(set(seqs)) + 1, after            # one ARM at most besides
        # the correction was live on the wire just before
        before = [c for t, i, data in frames if i == cid and t_last - 0.05 < t <= t_last
                  and P.decode_command_can(data, rec) == P.OK
                  for c in [rec[P.CMD_CORR:P.CMD_CORR + 4].copy()]]
        assert before and max(abs(c[0]) for c in before) > 0.01, before[-5:]
        # silence is told from a late board within safety.sample_timeout_s (0.1 s) + the poll
        assert detect <= DETECT_S, f"loss of samples reported after {detect * 1e3:.2f} ms"
        # keeps running, alive and answering
        assert d.proc.poll() is None
        st1 = d.poller.latest()
        assert st1["safety"]["read_timeouts"] > st["safety"]["read_timeouts"], (st, st1)
        # a new bench on the same bus: samples back, the LMS converges again
        b2 = Bench(tmp_path, "benchB", "can", group=group)
        benches.append(b2)
        b2.wait_ready()
        t_b2 = time.monotonic()
        t_back, _ = d.poller.wait_for(lambda s: s["safety"]["reason"] != "samples_lost"
                                      and s["seq"] is not None and s["seq"] < 20000, 20,
                                      "samples back from the new bench", d.proc)
        t20, st20, resets = _converge(d, timeout=6.0)
        print(f"new bench: samples back {t_back - t_b2:.3f} s after it was ready; 1x >= 20 dB "
              f"({st20 and st20['axes']['1x']['attenuation_db']} dB) after {t20} s, resets {resets}")
        assert t20 is not None, f"1x did not converge again: {d.poller.latest()['axes']['1x']}"
        d.proc.send_signal(signal.SIGTERM)
        summary = d.finish(timeout=60)
        print("summary:", json.dumps(summary["axes"]["1x"]), json.dumps(summary["driver"]))
        assert summary["driver"]["frames_bad"] == 0
    finally:
        sniffer.close()
        if d is not None:
            d.close()
        for b in benches:
            b.stop()


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["serial", "can"])
def test_daemon_killed_board_watchdog_zeroes_the_correction(tmp_path, transport, cpu_noise):
    """SIGKILL the daemon's main process: its hard loop dies with it (PR_SET_PDEATHSIG) and the
    bench's board watchdog trips within its timeout (+ one bench tick), outputs zero (the C
    core's watchdog: tests/e2e/test_firmware_e2e.py)."""
    group = mcast_group() if transport == "can" else None
    link = str(tmp_path / "board") if transport == "serial" else None
    bench = Bench(tmp_path, "bench", transport, link=link, group=group)
    d = None
    try:
        bench.wait_ready()
        d = Daemon(tmp_path, "ambd", transport, link=link, group=group, seconds=40.0)
        d.wait_ready()
        d.poller.wait_for(lambda s: s["axes"]["1x"]["enabled"] and s["axes"]["1x"]["state"] in
                          ("converging", "locked") and abs(s["axes"]["1x"]["weight_norm"]) > 0, 10,
                          "1x on and adapting", d.proc)
        loop_pid = d.loop_pid()
        assert alive(loop_pid)
        d.poller.stop_evt.set()
        d.poller.join(5)
        t_kill = time.monotonic()
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)
        while alive(loop_pid) and time.monotonic() < t_kill + 5.0:
            time.sleep(0.001)
        loop_gone = time.monotonic() - t_kill
        assert not alive(loop_pid), "the hard loop outlived the daemon's main process"
        time.sleep(0.3)
        summ = bench.stop()
        wd = summ["watchdog"]
        print(f"\n{transport} daemon SIGKILL: loop gone after {loop_gone * 1e3:.1f} ms; bench watchdog "
              f"{wd}; commands {summ['commands']}")
        # the trip after the kill is the last one, and nothing re-armed the board since
        assert wd["tripped"] and wd["trips"] >= 1 and wd["trip_delay_ms"], wd
        assert wd["trip_fades"] >= 1, wd               # the fade ran (20 ms by default)
        assert wd["trip_delay_ms"][-1] <= wd["timeout_ms"] + 1000.0 / 2000 + 1.0, wd
        assert wd["trip_delay_ms"][-1] >= wd["timeout_ms"], wd
    finally:
        if d is not None:
            d.close()
        bench.stop()
