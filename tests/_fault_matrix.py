"""The fault matrix's run (tests/e2e/test_fault_matrix.py asserts on it): the schedule of
injected faults over three successive ``amb-hil serve`` benches on one pty link against one
``ambd --driver serial`` run, the status poller, the ``matrix`` fixture that runs it all once per
module, and the accessors of its segments, windows, corrections, faults and states."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bench._procs import Poller as _Poller
from bench._procs import child_env as _env
from bench._procs import ambd_serial, wait_control, wait_ready_line

from lms_core import bank as B


ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
READY_TIMEOUT = 240.0          # a cold numba cache compiles the plant, bank and loop kernels

AXES = ("1x", "1y", "2x", "2y")
OK_STATES = ("converging", "locked")
F_SAFE = 1
LATCHED = (B.FAULT_NONFINITE_INPUT, B.FAULT_NONFINITE_STATE, B.FAULT_ERROR_GROWTH, B.FAULT_WEIGHT_LIMIT,
           B.FAULT_SATURATION_TIMEOUT, B.FAULT_DISPLACEMENT_LIMIT, B.FAULT_SENSOR_STUCK)
SPIKE_FAULTS = ("displacement_limit", "error_growth")   # latched guard faults of a spike
ATT_DB = 14.0                  # "attenuation re-established": runout at least 5x below baseline
BASELINE_ROWS = 600            # uncontrolled ticks recorded before the test enables the LMS (0.3 s)


# bench 0 (lockstep: deterministic in plant time), plant seconds
T_DROPOUT, D_DROPOUT = 3.0, 0.3
T_JITTER, D_JITTER = 5.0, 1.0
T_SPIKE = 6.5
T_SHED = 8.5
T_STEP_DOWN, T_STEP_UP = 11.0, 12.5
T_CORRUPT, T_DROP, T_DUP, T_NAN, T_DIE = 14.5, 17.5, 21.0, 22.5, 25.5
BENCH0 = [f"tach_dropout@{T_DROPOUT}+{D_DROPOUT}", f"tach_jitter@{T_JITTER}+{D_JITTER}:us=20",
          f"sensor_spike@{T_SPIKE}+0.01:axis=1x,volts=3", f"mass_shed@{T_SHED}:factor=0.7",
          f"speed_step@{T_STEP_DOWN}:rpm=9000", f"speed_step@{T_STEP_UP}:rpm=12000",
          f"corrupt@{T_CORRUPT}+0.5:rate=0.05", f"drop@{T_DROP}+1.0:rate=0.12",
          f"duplicate@{T_DUP}+0.5:rate=0.2", f"sensor_nan@{T_NAN}+0.03:axis=2y", f"die@{T_DIE}"]


# bench 1 (real time: the latency cases), plant seconds ~ wall seconds since it was ready;
# the test SIGKILLs it at T_END1 and bench 2 (lockstep, no faults) shows the recovery
T_DELAY, T_STALL, T_END1 = 1.0, 2.5, 4.0
BENCH1 = [f"delay@{T_DELAY}+0.1:ms=400", f"stall@{T_STALL}+0.3"]


# bench 2 (lockstep, after the reset): a stuck sensor
T_RESET2, T_STUCK, D_STUCK = 1.0, 4.0, 0.3
BENCH2 = [f"sensor_stuck@{T_STUCK}+{D_STUCK}:axis=2x"]


class Bench:
    """One ``amb-hil serve`` process on the pty link (stderr kept in a file)."""

    def __init__(self, tmp: Path, n: int, link: str, *args: str, inject=()):
        self.err_path = tmp / f"bench{n}.err"
        self.err = open(self.err_path, "w")
        cmd = [PY, "-m", "hil_sim.serve", "--transport", "serial", "--link", link, "--json",
               "--rt-priority", "70" if os.geteuid() == 0 else "0", *args]
        for spec in inject:
            cmd += ["--inject", spec]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env=_env(), cwd=ROOT)
        self.ready_mono = None

    def wait_ready(self, timeout=120.0):
        self.ready_mono = wait_ready_line(self.proc, self.err_path, timeout)

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        self.err.close()


class Poller(_Poller):
    """Polls ``status`` every 8 ms; keeps (monotonic time, status) observations."""

    def __init__(self, sock: str):
        super().__init__(sock, period_s=0.008)


def _segments(seq: np.ndarray) -> list[slice]:
    """Row ranges of each bench (its board sequence restarts from 1)."""
    cuts = [0] + [int(i) + 1 for i in np.flatnonzero(np.diff(seq) < 0)] + [len(seq)]
    return [slice(a, b) for a, b in zip(cuts[:-1], cuts[1:])]


def _runout_um(seg, w):
    """1× zero-to-peak runout per axis over the rows ``w``: sensor volts → metres by the exact
    inverse of eq. 7, projected on the rotor angle (as ambd's summary and amb-hil measure)."""
    from lms_core.measure import sensor_volts_to_metres, sync_amplitude
    return np.array([sync_amplitude(sensor_volts_to_metres(seg[f"sensor_{a}"][w]), seg["angle"][w], 1)[0]
                     for a in AXES]) * 1e6


def _att_rec(matrix, seg, t_lo, t_hi):
    """Attenuation (dB) per axis over the last 0.2 s before ``t_hi`` against the uncontrolled
    runout of bench 0 before the LMS was switched on (the same plant and imbalance)."""
    s0 = _seg(matrix, 0)
    idle = np.all(np.stack([_state(s0, a) == B.STATE_IDLE for a in AXES]), axis=0)
    base_rows = np.flatnonzero(idle)
    assert len(base_rows) >= BASELINE_ROWS, (
        f"{len(base_rows)} uncontrolled rows before the enable; the fixture waits for "
        f"{BASELINE_ROWS}")
    before = _runout_um(s0, base_rows[-400:])
    w = _win(seg, max(t_lo, t_hi - 0.2), t_hi)
    assert w.sum() > 100, (t_lo, t_hi)
    att = 20 * np.log10(before / _runout_um(seg, w))
    print(f"attenuation before t={t_hi:g} s: {att.round(1)} dB (uncontrolled {before.round(1)} um)")
    return att


@pytest.fixture(scope="module")
def matrix(tmp_path_factory, cpu_noise_module):
    """Run the whole schedule once, beside a busy process on every core (conftest); every test
    below asserts on its results."""
    tmp = tmp_path_factory.mktemp("faults")
    link = str(tmp / "board")
    sock = str(tmp / "ambd.sock")
    rec = str(tmp / "faults.csv")
    cfg = tmp / "ambd.yaml"
    # a 100 ms loss-of-samples threshold: a frame lost in lockstep (the bench moves on after
    # 20 ms) is a board sequence gap, not a loss of samples; the real-time cases below are
    # longer than 100 ms
    cfg.write_text(f"telemetry: {{record_dir: {tmp}}}\nloop: {{mlockall: false,"
                   "  stall_ms: 400}\nsafety: {sample_timeout_s: 0.1}\n")
    res: dict = {"tmp": tmp, "rec": rec, "marks": {}}
    benches = []
    # a lost frame: the lockstep bench starves (and trips the board watchdog) after 50 ms, still
    # inside the daemon's 100 ms read timeout; long enough that a loaded machine's slow answer
    # is rarely taken for a lost one (each starve zeroes a live correction for a tick or two)
    lockstep = ("--lockstep", "--lockstep-timeout", "0.05")
    b0 = Bench(tmp, 0, link, *lockstep, inject=BENCH0)
    benches.append(b0)
    daemon_err = open(tmp / "ambd.log", "w")
    poller = None
    d = None
    try:
        b0.wait_ready()
        d = ambd_serial(cfg, link, sock, daemon_err, "--seconds", "400")
        ctl = wait_control(d, sock, READY_TIMEOUT, poll_s=0.1,
                           exited=lambda rc: f"ambd exited {rc}: {(tmp / 'ambd.log').read_text()[-3000:]}")
        res["record_start"] = ctl.call("record", action="start", path=rec)
        poller = Poller(sock)
        poller.start()
        res["poller"] = poller
        b0.ready_mono = time.monotonic() - 1e3      # observations of bench 0 start at once
        # The LMS is switched on by the test, once the record holds BASELINE_ROWS uncontrolled
        # ticks (the baseline of every attenuation below) and the tach is locked.  A timed
        # `ambd --enable-at 0.3` raced both on a loaded machine: the wall-clock enable could
        # come before this record started (no uncontrolled rows in it), or before the tach had
        # locked (refused: `enable_at_failed`, and the LMS never on).  These are conditions,
        # not times, so no load can reorder them.
        _, st = poller.wait_for(lambda s: s.get("tach") == "locked", 60, "the tach locked")
        t_rec = time.monotonic()
        while ctl.call("record", action="status")["rows"] < BASELINE_ROWS:
            assert time.monotonic() - t_rec < 60, "the record holds no baseline after 60 s"
            time.sleep(0.02)
        res["enable_reply"] = ctl.call("enable")
        res["marks"]["enable_t"] = ctl.call("status")["t"]

        poller.wait_for(lambda s: s.get("t", 0) and s["t"] > T_DROPOUT - 1.0 and all(
            s["axes"][a]["enabled"] for a in AXES), 60, "the LMS on before the first fault")
        # the spike latches displacement_limit on 1x: the recovery is an operator reset
        _, st = poller.wait_for(lambda s: s["axes"]["1x"]["fault"] in SPIKE_FAULTS,
                                60, "1x latched guard fault after the sensor spike")
        res["marks"]["spike_seen_t"] = st["t"]
        for _ in range(50):
            if poller.latest().get("t", 0) >= T_SPIKE + 0.05:
                break
            time.sleep(0.01)
        res["marks"]["reset_t0"] = poller.latest().get("t")       # board time just before
        res["reset_reply"] = ctl.call("reset", axes=["1x"])      # acked once the loop ran it
        res["marks"]["reset_t"] = ctl.call("status")["t"]          # ... and just after
        # die@T_DIE: the bench kills itself; the daemon goes to its safe state
        b0.proc.wait(180)
        res["bench0_rc"] = b0.proc.returncode
        t_death = time.monotonic()
        t_safe, st = poller.wait_for(lambda s: s["safety"]["reason"] == "samples_lost", 10,
                                     "samples_lost after the bench died")
        res["death0"] = {"detect_s": t_safe - t_death, "status": st}
        cli = subprocess.run([PY, "-m", "daemon.ambctl", "--socket", sock, "status", "--json"],
                             capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=60)
        res["cli_status_safe"] = (cli.returncode, cli.stdout, cli.stderr)

        b1 = Bench(tmp, 1, link, inject=BENCH1)
        benches.append(b1)
        b1.wait_ready()
        # ticking again (on this shared machine the real-time bench may lose enough samples
        # to hold the link safe as well: link_degraded is fine here, samples_lost is not)
        t_back, st = poller.wait_for(lambda s: s["safety"]["reason"] != "samples_lost"
                                     and s["seq"] < 20000, 30, "samples back from bench 1")
        res["restart1_s"] = t_back - b1.ready_mono
        res["back1"] = t_back
        poller.wait_for(lambda s: s.get("t", 0) >= T_END1 and s["seq"] < 40000, 60,
                        "bench 1 through its schedule")
        # a crash from outside: SIGKILL, then a clean bench on the same link
        t_kill = time.monotonic()
        res["kill1"] = t_kill
        b1.proc.kill()
        b1.proc.wait(10)
        t_safe, st = poller.wait_for(lambda s: s["safety"]["reason"] == "samples_lost", 10,
                                     "samples_lost after SIGKILL of the bench")
        res["death1"] = {"detect_s": t_safe - t_kill, "status": st}
        b2 = Bench(tmp, 2, link, *lockstep, inject=BENCH2)
        benches.append(b2)
        b2.wait_ready()
        t_back, st = poller.wait_for(lambda s: s["safety"]["reason"] != "samples_lost"
                                     and s["t"] < 1.0, 30, "samples back from bench 2")
        res["restart2_s"] = t_back - b2.ready_mono
        # a restarted bench is a new plant: its start-up transient may trip the latched
        # displacement guard; the defined recovery of a latched fault is the operator's reset
        poller.wait_for(lambda s: s["t"] >= T_RESET2, 30, f"bench 2 at {T_RESET2} s")
        res["faults_before_reset2"] = {a: poller.latest()["axes"][a]["fault"] for a in AXES}
        # the operator resets the axes the start-up latched -- not the healthy ones: a reset
        # clears an axis's weights, and on a locked axis that steps its correction to zero (a
        # kick: 1x displacement_limit and 2x weight fault 20 ms later, seen on a clean-clone
        # run where bench 2 came up without a start-up fault)
        latched = [a for a, f in res["faults_before_reset2"].items() if f]
        if latched:
            ctl.call("reset", axes=latched)
        res["reset2_t"] = ctl.call("status")["t"]
        poller.wait_for(lambda s: s["t"] >= T_STUCK - 0.1, 30, "bench 2 before the stuck sensor")
        # the stuck sensor: latched sensor_stuck on 2x, the operator's reset, recovery
        _, st = poller.wait_for(lambda s: s["axes"]["2x"]["fault"] == "sensor_stuck", 30,
                                "2x sensor_stuck")
        res["stuck_seen"] = st
        poller.wait_for(lambda s: s["t"] >= T_STUCK + D_STUCK + 0.05, 30, "the stuck sensor back")
        res["stuck_reset_t0"] = poller.latest()["t"]
        ctl.call("reset", axes=["2x"])
        res["stuck_reset_t"] = ctl.call("status")["t"]
        poller.wait_for(lambda s: s["t"] > res["stuck_reset_t"] + 0.8 and all(
            s["axes"][a]["state"] in OK_STATES for a in AXES), 30,
            "recovery after the stuck sensor")
        res["daemon_alive"] = d.poll() is None
        res["record_stop"] = ctl.call("record", action="stop")
        res["final_status"] = poller.latest()
        poller.stop_evt.set()
        poller.join(5)
        ctl.close()
        d.send_signal(signal.SIGTERM)
        out, _ = d.communicate(timeout=60)
        res["daemon_rc"] = d.returncode
        res["summary"] = json.loads(out) if out.strip() else None
        res["benches"] = benches
        res["bench1_ready"] = b1.ready_mono
        res["bench2_ready"] = b2.ready_mono
        res["log"] = [json.loads(ln) for ln in (tmp / "ambd.log").read_text().splitlines()
                      if ln.startswith("{")]
        from recfile import read_record
        r = read_record(rec)
        res["cols"], res["side"] = r.columns, r.sidecar
        yield res
    finally:
        if poller is not None:
            poller.stop_evt.set()
        for b in benches:
            b.stop()
        if d is not None and d.poll() is None:
            d.kill()
            d.communicate()
        daemon_err.close()


def _require_usable_run(matrix):
    """The per-fault checks read plant-time windows of the record: the daemon must not have
    frozen (its loop did not wake for > loop.stall_ms) nor the supervisor fallen so far behind
    that the telemetry ring overran and rows are missing.  On any machine of this class, with
    the busy processes beside it: a failure here, named, is the finding."""
    lost = matrix["final_status"]["loop"]["telemetry_lost"]
    stalls = [ln for ln in matrix["log"] if ln["event"] == "loop_stalled"]
    assert not lost and not stalls, (
        f"the run is not usable: {lost} telemetry records lost, {len(stalls)} loop stalls "
        f"(longest {max([ln['ms_since_tick'] for ln in stalls] or [0])} ms)")


def _seg(matrix, n):
    _require_usable_run(matrix)
    cols = matrix["cols"]
    segs = _segments(cols["seq"])
    assert len(segs) == 3, f"expected 3 bench segments in the record, got {len(segs)}"
    return {k: v[segs[n]] for k, v in cols.items()}


def _win(seg, t0, t1):
    return (seg["t"] >= t0) & (seg["t"] < t1)


def _corr(seg):
    return np.stack([seg[f"correction_{a}"] for a in AXES], axis=1)


def _fault(seg, a):
    return seg[f"fault_{a}"].astype(int)


def _state(seg, a):
    return seg[f"state_{a}"].astype(int)


def _first_t(seg, mask):
    idx = np.flatnonzero(mask)
    return float(seg["t"][idx[0]]) if len(idx) else None


def _recovered(seg, t0, t1, axes=AXES):
    """Every row in [t0, t1) has no fault, the axes converging/locked, and a live correction."""
    w = _win(seg, t0, t1)
    assert w.sum() > 50, f"no record rows in [{t0}, {t1})"
    for a in axes:
        f = _fault(seg, a)[w]
        # no latched fault at all; a tach re-acquisition (a loaded machine's late answer ends in
        # a sample loss or a link hold, then a few ticks of tach_lost) in at most 5 % of the rows
        assert not np.isin(f, LATCHED).any(), (a, np.unique(f))
        assert np.mean(f != 0) <= 0.05, (a, np.unique(f), np.mean(f != 0))
        ok = np.isin(_state(seg, a)[w], (B.STATE_CONVERGING, B.STATE_LOCKED))
        assert np.all(ok | (f != 0)), (a, np.unique(_state(seg, a)[w]))
        assert np.abs(seg[f"correction_{a}"][w]).max() > 1e-4, a     # live (bearing 2 needs ~5 mV)


def _link_hold(matrix, t0, t_end_fault, t_next, why):
    """A link hold (F_SAFE rows) starting within ~1 s of the fault; in every held run the
    correction fades out (fade_s, 50 ms: never above where it was, no step) and is exactly zero
    from 60 ms in; status reporting link_degraded, then recovery before the next fault."""
    seg = _seg(matrix, 0)
    held = (seg["flags"].astype(int) & F_SAFE) != 0
    w = _win(seg, t0, t_end_fault + 2.1)
    ft = _first_t(seg, held & w)
    assert ft is not None, f"{why}: no link hold"
    assert ft - t0 <= 1.3, (why, ft)          # checked once a second
    c = _corr(seg)
    t = seg["t"]
    starts = np.flatnonzero(held & ~np.concatenate(([False], held[:-1])))
    for i0 in starts:
        run_end = i0 + int(np.argmin(held[i0:])) if not held[i0:].all() else len(held)
        run = np.arange(i0, run_end)
        before = np.abs(c[max(0, i0 - 40):i0]).max(axis=0) if i0 > 0 else np.zeros(4)
        fading = run[t[run] < t[i0] + 0.06]
        # (10 % margin: the sampled peaks of a 200 Hz sine at 2 kHz reach only cos 18° of it;
        # 10 mV for the axes whose correction is only noise-sized)
        assert np.all(np.abs(c[fading]) <= before * 1.1 + 0.01), \
            (why, float(t[i0]), before.round(4), np.abs(c[fading]).max(axis=0).round(4))
        # a fade, not a cut: over the first 10 ms a live correction is still more than half there
        early = run[t[run] < t[i0] + 0.01]
        live = before > 0.05
        if len(early) >= 10 and live.any():
            assert np.all(np.abs(c[early]).max(axis=0)[live] > 0.5 * before[live]), \
                (why, float(t[i0]), before.round(4), np.abs(c[early]).max(axis=0).round(4))
        assert np.all(c[run[t[run] >= t[i0] + 0.06]] == 0.0), (why, float(t[i0]))
    last = seg["t"][held & w].max()
    seen = [st for mono, st in matrix["poller"].obs if st.get("t") is not None and
            st["safety"]["reason"] == "link_degraded" and t0 <= st["t"] <= last + 0.1
            and mono < matrix["bench1_ready"]]
    assert seen, f"{why}: status never said link_degraded"
    assert all(st["state"] == "safe" for st in seen)
    _recovered(seg, last + 0.5, t_next)
    att = _att_rec(matrix, seg, last + 0.5, t_next)
    assert np.all(att >= ATT_DB), (why, att.round(1))
    return ft, last
