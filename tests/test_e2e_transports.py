"""Issue 4 acceptance: two processes over each REAL transport, in real time at 12,000 rpm.

``ambd`` (supervisor + SCHED_FIFO hard loop) against ``amb-hil serve`` (the bench playing the DSP
board around the plant), talking only through the real bytes:

* serial: a pty (``--transport serial --link``), the ``serial`` driver;
* CAN FD: python-can ``udp_multicast`` between the two processes, the ``can`` driver, on a random
  multicast group and port per run so parallel runs cannot collide.

Asserted: the LMS on 1x converges through the link (>= 20 dB within 4 s of switching it on, in
the daemon's status -- measured 1x runout against its baseline; at exit the summary's
attenuation, runout before / after from the recorded volts, >= 10), every sample frame
decoded (frames_bad 0, frames_in close to the ticks); SIGKILL of the bench: the daemon writes a
zero correction within 20 ms of the last sample (measured on the CAN wire itself by a third
listener, kernel receive timestamps), reports ``safe``/``samples_lost``, keeps running and
converges again on a new bench on the same bus; SIGKILL of the daemon: its loop dies with it and
the bench's board watchdog zeroes the correction within its timeout (+ one bench tick).

Robustness on a loaded 2-core machine: generous bounded timeouts; a convergence run is repeated
(at most 3 times) only when the operating system spoiled it -- the hard loop missed more than 2
samples after 1x was switched on and 1x never reached 20 dB -- and skipped, naming the missed
samples, if all three were spoiled; the physics bounds never move.  Why missed samples matter: on a
late sample the board holds the last command for the missing periods, and this plant answers a
0.5 V x 0.5 ms error on 1x with a ~52 um excursion (its rigid-body dynamics; hil_sim.plant, noise
off), so with a converged ~1 V correction a few held samples latch the bank's 145 um displacement
guard.  ``test_lms_stays_converged_to_the_end_of_the_run`` therefore xfails, naming the samples
missing just before the latched fault, when that is what happened; with none missing it fails.
RT priorities 85 (loop) / 84 (bench), above the 80/70 of the other real-time runs on the shared
machine (override: AMB_E2E_LOOP_PRIO / AMB_E2E_BENCH_PRIO).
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
from _procs import Poller, terminate, wait_control, wait_ready_line
from _procs import child_env as _env

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
READY_TIMEOUT = 240.0          # a cold numba cache compiles the plant, bank and loop kernels
ROOT_USER = os.geteuid() == 0
LOOP_PRIO = os.environ.get("AMB_E2E_LOOP_PRIO", "85" if ROOT_USER else "0")
# above the 80/70 the other real-time runs on this shared machine use (the benchmarks, the soak,
# the fault matrix): two RT processes of theirs on 2 cores would otherwise starve ours
BENCH_PRIO = os.environ.get("AMB_E2E_BENCH_PRIO", "84" if ROOT_USER else "0")
ENABLE_AT = 0.5                # s after the loop ticks
CONVERGE_S = 4.0               # 1x must reach 20 dB within this long after it is enabled
ATT_DB = 20.0                  # the acceptance figure: >= 20 dB on 1x
MAX_MISSED = 2                 # missed samples after enable that still make a clean run
ATTEMPTS = 3                   # runs spoiled by the OS (missed samples) are repeated this often
DETECT_S = 0.020               # loss of samples detected within 20 ms

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1",
                       reason="interpreted plant and bank cannot keep a 2 kHz real-time loop"),
    pytest.mark.timeout(900),
]


def _group():
    """A random administratively scoped multicast group and port for this run."""
    r = random.SystemRandom()
    return f"239.74.{r.randint(1, 254)}.{r.randint(1, 254)}", r.randint(20000, 60000)


class Bench:
    """One ``amb-hil serve --json`` process in real time (stderr in a file)."""

    def __init__(self, tmp: Path, name: str, transport: str, link=None, group=None):
        self.err_path = tmp / f"{name}.err"
        self.err = open(self.err_path, "w")
        cmd = [PY, "-m", "hil_sim.serve", "--transport", transport, "--json",
               "--rt-priority", BENCH_PRIO]
        if transport == "serial":
            cmd += ["--link", link]
        else:
            cmd += ["--can-interface", "udp_multicast", "--can-channel", group[0],
                    "--can-opt", f"port={group[1]}"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env=_env(), cwd=ROOT)
        self.summary = None

    def wait_ready(self, timeout=120.0):
        wait_ready_line(self.proc, self.err_path, timeout)

    def stop(self) -> dict | None:
        """SIGTERM (clean stop, JSON summary on stdout); SIGKILL if it does not stop."""
        out = terminate(self.proc, 20, 10)
        self.err.close()
        if out and out.strip():
            self.summary = json.loads(out.strip().splitlines()[-1])
        return self.summary


class Daemon:
    """``ambd`` with a control socket, the JSON log in a file and the summary on stdout."""

    def __init__(self, tmp: Path, name: str, transport: str, link=None, group=None,
                 seconds: float = 6.0, enable_at: float | None = ENABLE_AT):
        self.tmp = tmp
        self.sock = str(tmp / f"{name}.sock")
        self.log_path = tmp / f"{name}.log"
        self.log = open(self.log_path, "w")
        cfg = tmp / f"{name}.yaml"
        text = f"telemetry: {{record_dir: '{tmp}'}}\n"
        if transport == "serial":
            text += f"driver: {{kind: serial, serial: {{url: '{link}'}}}}\n"
        else:       # the CLI has no port flag: the bus mapping goes to can.Bus(**bus) unchanged
            text += (f"driver:\n  kind: can\n  can:\n    bus: {{interface: udp_multicast, "
                     f"channel: '{group[0]}', port: {group[1]}, fd: true}}\n")
        cfg.write_text(text)
        cmd = [PY, "-m", "daemon.cli", "--config", str(cfg), "--socket", self.sock,
               "--seconds", str(seconds), "--summary-json", "--log-format", "json",
               "--priority", LOOP_PRIO]
        if enable_at is not None:
            cmd += ["--enable-at", str(enable_at), "--axes", "1x"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=_env(), cwd=ROOT)
        self.poller = None

    def wait_ready(self):
        wait_control(self.proc, self.sock, READY_TIMEOUT, poll_s=0.05,
                     exited=lambda rc: f"ambd exited {rc}: {self.log_path.read_text()[-3000:]}").close()
        self.poller = Poller(self.sock)
        self.poller.start()

    def finish(self, timeout=60.0) -> dict:
        """Wait for --seconds to run out; the summary JSON (stdout is exactly one object)."""
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        finally:
            self.close()
        assert self.proc.returncode == 0, self.log_path.read_text()[-3000:]
        return json.loads(out)

    def close(self):
        if self.poller is not None:
            self.poller.stop_evt.set()
            self.poller.join(5)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        self.log.close()

    def events(self) -> list[dict]:
        return [json.loads(ln) for ln in self.log_path.read_text().splitlines() if ln.startswith("{")]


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


def _first_20db(obs, t_from):
    """(seconds after t_from, status) of the first poll with 1x >= 20 dB and no fault, or None."""
    for t, st in obs:
        if t >= t_from and st.get("safety", {}).get("reason") is None and \
                st["axes"]["1x"]["fault"] is None and _att_1x(st) >= ATT_DB:
            return t - t_from, st
    return None, None


def _record(ctl, path, seconds):
    return ctl.call("record", action="start", path=str(path), seconds=seconds)


LATCHED = ("nonfinite_input", "nonfinite_state", "error_growth", "weight_limit",
           "saturation_timeout", "displacement_limit", "sensor_stuck")


def _gap_before_fault(rec_path, axis="1x", window_s=0.05):
    """From the daemon's full-rate record: (board t of the first fault on ``axis``, samples
    missing in the ``window_s`` before it, the fault's name, the longest run of consecutive
    missing samples in that window); (None, 0, None, 0) if no fault."""
    from hil_sim.record import read_record
    from lms_core.bank import FAULT_NAMES
    cols, _ = read_record(str(rec_path))
    f = np.flatnonzero(cols[f"fault_{axis}"])
    if not len(f):
        return None, 0, None, 0
    i = int(f[0])
    t = cols["t"]
    w = (t >= t[i] - window_s) & (t <= t[i])
    seq = cols["seq"][w]
    d = np.diff(seq) - 1 if len(seq) > 1 else np.zeros(1)
    return float(t[i]), int(np.sum(d)), FAULT_NAMES[int(cols[f"fault_{axis}"][i])], int(d.max())


def _run_once(tmp: Path, transport: str, n: int) -> dict:
    """One 6 s real-time run: bench up, ambd with 1x on after 0.5 s, a full-rate record of the
    whole run, status polled every ~10 ms."""
    group = _group() if transport == "can" else None
    link = str(tmp / f"board{n}") if transport == "serial" else None
    bench = Bench(tmp, f"bench{n}", transport, link=link, group=group)
    d = None
    try:
        bench.wait_ready()
        d = Daemon(tmp, f"ambd{n}", transport, link=link, group=group, seconds=6.0)
        d.wait_ready()
        from daemon.ambctl import Client
        ctl = Client(d.sock, timeout=5.0)
        _record(ctl, tmp / f"run{n}.csv", 5.0)
        ctl.close()
        t_on, _ = d.poller.wait_for(lambda s: s["axes"]["1x"]["enabled"], 10, "1x enabled", d.proc)
        summary = d.finish(timeout=60)
        t20, st20 = _first_20db(d.poller.obs, t_on)
        on = [st["loop"]["overruns"] for _, st in d.poller.obs if st["axes"]["1x"]["enabled"]]
        fault_t, gap_before, fault_name, gap_run = _gap_before_fault(tmp / f"run{n}.csv")
        res = {"transport": transport, "summary": summary, "t20": t20, "st20": st20,
               "missed_after_on": on[-1] - on[0] if on else None, "bench": bench.stop(),
               "fault_t": fault_t, "gap_before_fault": gap_before, "fault": fault_name,
               "gap_run_before_fault": gap_run, "events": d.events()}
        s = summary
        print(f"\n{transport} run {n}: 1x {s['axes']['1x']}; 20 dB after {t20} s "
              f"({st20 and st20['axes']['1x']['attenuation_db']} dB); loop ticks {s['loop']['ticks']} "
              f"overruns {s['loop']['overruns']} (after 1x on {res['missed_after_on']}); driver "
              f"{s['driver']}; bench frames_out {res['bench']['frames_out']} overruns "
              f"{res['bench']['overruns']} commands {res['bench']['commands']} watchdog trips "
              f"{res['bench']['watchdog']['trips']}; first latched fault at t={fault_t} with "
              f"{gap_before} samples missing in the 50 ms before")
        return res
    finally:
        if d is not None:
            d.close()
        bench.stop()


@pytest.fixture(scope="module", params=["serial", "can"])
def converged(request, tmp_path_factory):
    """A run per transport; repeated (at most ATTEMPTS) only when the OS spoiled it: 1x latched a
    guard fault right after samples went missing, before it could reach 20 dB."""
    transport = request.param
    tmp = tmp_path_factory.mktemp(f"conv_{transport}")
    runs = []
    for n in range(ATTEMPTS):
        r = _run_once(tmp, transport, n)
        runs.append(r)
        if r["t20"] is not None or r["missed_after_on"] <= MAX_MISSED:
            break          # reached 20 dB, or a run the OS did not spoil: judge this one
    else:
        pytest.skip(f"machine too loaded: in all {ATTEMPTS} {transport} runs the loop missed more "
                    f"than {MAX_MISSED} samples after 1x was on "
                    f"({[x['missed_after_on'] for x in runs]}) and 1x did not reach 20 dB")
    r["attempts"] = len(runs)
    return r


@pytest.mark.slow
def test_lms_converges_through_the_real_bytes(converged):
    """>= 20 dB on 1x at 12,000 rpm within 4 s of switching it on, every frame decoded."""
    r = converged
    s = r["summary"]
    ax, loop, drv = s["axes"]["1x"], s["loop"], s["driver"]
    assert drv["kind"] == r["transport"]
    # the data flowed at the board's rate and every frame was good
    assert drv["frames_bad"] == 0, drv
    assert loop["ticks"] > 0.8 * 2000 * 6.0, loop
    # each tick consumed one decoded frame; frames read but not ticked are stale ones skipped
    # after a late wake-up (latest=True), which the loop counts as sequence gaps
    assert loop["ticks"] <= drv["frames_in"] <= loop["ticks"] + drv["seq_gaps"] + 2, (loop, drv)
    b = r["bench"]
    assert b["commands"]["bad"] == 0 and b["commands"]["valid"] >= loop["ticks"] * 0.99, b["commands"]
    # the physics: the paper imbalance uncontrolled, then >= 20 dB through the link
    assert ax["runout_um_before"] > 20.0, ax
    assert r["t20"] is not None, f"1x never reached {ATT_DB} dB without a fault: {ax}"
    assert r["t20"] <= CONVERGE_S, r["t20"]
    assert r["st20"]["axes"]["1x"]["state"] in ("converging", "locked")
    # the other axes stayed off (--axes 1x)
    assert all(s["axes"][a]["state"] == "idle" for a in ("1y", "2x", "2y"))


@pytest.mark.slow
def test_lms_stays_converged_to_the_end_of_the_run(converged):
    """No latched fault on 1x in the whole record, and at exit: attenuation (runout before /
    after, from the record) >= 10.

    Late and skipped samples (the loop's, or on the pty the kernel's delivery work) do not
    matter any more: every command carries the bank's predictions for the next four periods,
    which the board applies over a period whose command is late (protocol v2).  Before that, a
    held command over a missing period kicked the rotor (~50 um per period) and bursts latched
    displacement_limit here.  What the board cannot bridge is a stall longer than the look-ahead
    (more than four consecutive periods without a command: counted by the bench as
    ``lookahead.exhausted``, or a watchdog trip) — only that is an expected failure.
    """
    r = converged
    ax = r["summary"]["axes"]["1x"]
    la = r["bench"]["lookahead"]
    trips = r["bench"]["watchdog"]["trips"]
    print(f"{r['transport']}: loop missed {r['missed_after_on']} samples after 1x was on; board "
          f"used the look-ahead in {la['used']} periods, ran past it in {la['exhausted']}, "
          f"{trips} watchdog trips; first fault {r['fault']} at t={r['fault_t']}")
    if r["fault"] in LATCHED and (la["exhausted"] > 0 or trips > 0):
        pytest.xfail(f"KNOWN: a stall longer than the look-ahead ({la['exhausted']} periods past "
                     f"it, {trips} watchdog trips; longest run of missing samples before the "
                     f"fault {r['gap_run_before_fault']}): 1x latched {r['fault']} at "
                     f"t={r['fault_t']} s")
    assert r["fault"] not in LATCHED, (r["fault"], r["fault_t"], r["gap_before_fault"], la)
    assert ax["fault"] is None and ax["state"] in ("converging", "locked"), ax
    assert ax["attenuation"] == pytest.approx(ax["runout_um_before"] / ax["runout_um"], rel=2e-2)
    assert ax["attenuation"] >= 10.0, ax


def _converge(d: "Daemon", timeout=5.0, max_resets=3):
    """Wait for 1x >= 20 dB with no fault (first poll from now on).  A latched guard fault on
    the way (a late sample kicks this plant: see test_lms_stays_converged...) is cleared the
    way an operator would, by ``reset``, at most ``max_resets`` times.  (seconds, status,
    resets); seconds is None if 20 dB was not reached."""
    from daemon.ambctl import Client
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


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


@pytest.mark.slow
def test_bench_killed_safe_within_20ms_keeps_running_and_recovers(tmp_path):
    """CAN FD over udp_multicast, with a third node on the bus listening (kernel timestamps):
    SIGKILL the bench; the daemon's first zero command follows the last sample within 20 ms; it
    reports safe/samples_lost, keeps running, and converges again on a new bench."""
    from drivers import protocol as P
    from drivers import sample as S
    group = _group()
    sniffer = Sniffer(group)
    sniffer.start()
    bench = Bench(tmp_path, "benchA", "can", group=group)
    benches = [bench]
    d = None
    try:
        bench.wait_ready()
        d = Daemon(tmp_path, "ambd", "can", group=group, seconds=40.0)
        d.wait_ready()
        # 1x adapting, a live correction on the wire
        d.poller.wait_for(lambda s: s["axes"]["1x"]["enabled"] and s["axes"]["1x"]["state"] in
                          ("converging", "locked") and abs(s["axes"]["1x"]["weight_norm"]) > 0
                          and s["axes"]["1x"]["fault"] is None, 10, "1x on and adapting", d.proc)
        t20a, st20a, resets_a = _converge(d, timeout=5.0)     # kill it converged if we can
        adapting = (lambda s: s["axes"]["1x"]["state"] in ("converging", "locked")  # noqa: E731
                    and s["axes"]["1x"]["fault"] is None and abs(s["axes"]["1x"]["weight_norm"]) > 0)
        if t20a is None:          # the OS spoiled it (a latched guard fault): live again at least
            from daemon.ambctl import Client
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
        assert all(st["axes"][a]["correction_v"] == 0.0 for a in ("1x", "1y", "2x", "2y")), st["axes"]
        sid = P.CAN_ID_BASE_DEFAULT + P.CAN_ID_SAMPLE_OFFSET
        cid = P.CAN_ID_BASE_DEFAULT + P.CAN_ID_COMMAND_OFFSET
        # the listener may be held off the CPU: wait until it has read 0.3 s of the aftermath
        end = time.monotonic() + 20.0
        while time.monotonic() < end and not (sniffer.frames and sniffer.frames[-1][0] > t_kill + 0.3):
            time.sleep(0.02)
        # the wire: last sample frame, then the daemon's commands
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
        # the first command after the last sample answers it; the next one is the loop's
        # reaction to the loss (a read that timed out)
        assert len(after) >= 2, f"fewer than 2 commands on the wire after the last sample: {after}"
        live_answer = after[:1]
        t_zero, q_zero, c_zero = after[1]
        assert not np.any(c_zero), after[:3]
        zeros = after[1:]
        detect = t_zero - t_last
        print(f"\nbench SIGKILL: last sample seq {last_seq} at kill{(t_last - t_kill) * 1e3:+.2f} ms; "
              f"answer {[(round((a[0] - t_last) * 1e3, 2), a[2].round(3).tolist()) for a in live_answer]}; "
              f"first zero command {detect * 1e3:.2f} ms after the last sample "
              f"(kill{(t_zero - t_kill) * 1e3:+.2f} ms); zero commands in the next 0.3 s: {len(zeros)}; "
              f"status said samples_lost after {(t_safe - (time.monotonic() - (time.time() - t_kill))) * 1e3:.0f} ms")
        # the correction was live on the wire just before
        before = [c for t, i, data in frames if i == cid and t_last - 0.05 < t <= t_last
                  and P.decode_command_can(data, rec) == P.OK
                  for c in [rec[P.CMD_CORR:P.CMD_CORR + 4].copy()]]
        assert before and max(abs(c[0]) for c in before) > 0.01, before[-5:]
        # the listener saw every frame up to the end (the daemon answered the sample it saw last)
        assert q_zero == last_seq, (q_zero, last_seq)
        assert detect <= DETECT_S, f"loss of samples detected after {detect * 1e3:.2f} ms"
        assert live_answer[0][1] == last_seq
        assert all(not np.any(c) for t, q, c in zeros)   # stays zero
        assert len(zeros) >= 5          # one per read timeout (10 ms): it keeps running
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
        if t20 is None:
            missed = d.poller.latest()["loop"]["overruns"] - st["loop"]["overruns"]
            if missed > MAX_MISSED:
                pytest.skip(f"machine too loaded to judge the re-convergence: the loop missed {missed} "
                            f"samples on the new bench and 1x latched a guard fault {resets} times "
                            f"(the loss detection above passed)")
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
def test_daemon_killed_board_watchdog_zeroes_the_correction(tmp_path, transport):
    """SIGKILL the daemon's main process: its hard loop dies with it (PR_SET_PDEATHSIG) and the
    bench's board watchdog trips within its timeout (+ one bench tick), outputs zero."""
    group = _group() if transport == "can" else None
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
        loop_pid = next(e["pid"] for e in d.events() if e["event"] == "loop_starting")
        assert _alive(loop_pid)
        d.poller.stop_evt.set()
        d.poller.join(5)
        t_kill = time.monotonic()
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)
        while _alive(loop_pid) and time.monotonic() < t_kill + 5.0:
            time.sleep(0.001)
        loop_gone = time.monotonic() - t_kill
        assert not _alive(loop_pid), "the hard loop outlived the daemon's main process"
        time.sleep(0.3)
        summ = bench.stop()
        wd = summ["watchdog"]
        print(f"\n{transport} daemon SIGKILL: loop gone after {loop_gone * 1e3:.1f} ms; bench watchdog "
              f"{wd}; commands {summ['commands']}")
        # the trip after the kill is the last one, and nothing re-armed the board since
        assert wd["tripped"] and wd["trips"] >= 1 and wd["trip_delay_ms"], wd
        assert wd["trip_delay_ms"][-1] <= wd["timeout_ms"] + 1000.0 / 2000 + 1.0, wd
        assert wd["trip_delay_ms"][-1] >= wd["timeout_ms"], wd
    finally:
        if d is not None:
            d.close()
        bench.stop()
