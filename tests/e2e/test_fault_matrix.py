"""The fault matrix (issue 6): every injectable fault through the REAL transport against the
REAL daemon.

One ``ambd --driver serial`` run (supervisor + hard loop, SCHED_FIFO where permitted) talks to
three successive ``amb-hil serve --transport serial`` benches on the same pty link:

* bench 0, lockstep (deterministic in plant time; a lost frame moves it on after 20 ms):
  tach dropout, tach jitter, a sensor spike beyond the displacement guard (latched; the test
  resets the axis), a mass shed, a speed step down and back up, corrupted / dropped /
  duplicated frames at a rate, a NaN sensor; it ends by killing itself (``die``);
* bench 1, real time (restarted on the same link; the daemon re-opens it): a latency spike and
  a stall; then the test SIGKILLs it (a crash from outside);
* bench 2, lockstep, restarted again: recovery after the operator's reset, then a stuck sensor
  (latched, reset, recovery).

The whole run goes with one busy process per core at normal priority beside it (conftest
``cpu_noise_module``).  The daemon runs with ``safety.sample_timeout_s: 0.1`` (and ``loop.stall_ms: 400``) so that a
frame lost in lockstep is a board sequence gap, not a loss of samples; the real-time cases are
longer than that.  One run of everything takes about 35 s on the shared 2-core machine with a
warm numba cache.

The test polls the control socket (``status``: daemon state, ``safety.reason``, per-axis state,
fault code, correction and attenuation, tagged with the board time ``t`` of the last record),
records full-rate telemetry through the daemon (``record``), and at the end asserts for each
fault: no crash (the daemon ran throughout and exits 0); the right fault within a bounded time;
the safe state (correction exactly zero in the record, or in ``status`` while samples are lost);
recovery (the fault clears, the axes are back to converging/locked and the attenuation is
re-established); the record complete (a row for every tick the loop ran, ``gap`` exactly where
the board sequence jumped).  Bounds are generous (a loaded 2-core machine), the behaviour is not:
a fault path that leaves a non-zero correction, a missing fault code or no recovery fails.
The run itself (the schedule, the benches, the poller, the ``matrix`` fixture and the accessors
of its results) is tests/_fault_matrix.py; this module holds the assertions.
"""

from __future__ import annotations

import json
import signal

import numpy as np
import pytest

from lms_core import bank as B

from tests._fault_matrix import (
    ATT_DB, AXES, D_DROPOUT, D_JITTER, SPIKE_FAULTS, T_CORRUPT, T_DELAY, T_DIE, T_DROP, T_DROPOUT,
    T_DUP, T_JITTER, T_NAN, T_SHED, T_SPIKE, T_STALL, T_STEP_DOWN, T_STEP_UP, T_STUCK, _att_rec,
    _corr, _fault, _first_t, _link_hold, _recovered, _seg, _state, _win, matrix)


pytestmark = [
    pytest.mark.realtime,
    pytest.mark.needs_jit,
    pytest.mark.timeout(600),
]


def test_no_crash_daemon_ran_throughout_and_exits_0(matrix):
    assert matrix["daemon_alive"]
    assert matrix["daemon_rc"] == 0
    assert sorted(matrix["enable_reply"]["axes"]) == sorted(AXES)    # switched on, not refused
    s = matrix["summary"]
    print(json.dumps(s["loop"]), json.dumps(s["driver"]))
    assert s["loop"]["ticks"] > 40000
    assert matrix["bench0_rc"] == -signal.SIGKILL          # die@: the bench killed itself
    events = [ln["event"] for ln in matrix["log"]]
    assert "loop_failed" not in events and "loop_stalled" not in events
    assert "stopped" in events


def test_tach_dropout_faults_fades_to_zero_and_recovers(matrix):
    seg = _seg(matrix, 0)
    t0, t1 = T_DROPOUT, T_DROPOUT + D_DROPOUT
    w = _win(seg, t0, t1)
    for a in AXES:
        ft = _first_t(seg, w & (_fault(seg, a) == B.FAULT_TACH_LOST))
        assert ft is not None, f"{a}: no tach_lost during the dropout"
        assert ft - t0 <= 0.03, (a, ft)           # 2 expected periods (10 ms) + margin
        assert np.all(_state(seg, a)[w & (seg["t"] >= ft)] == B.STATE_FAULTED)
    # the safe state: the correction faded out within fade_s (50 ms), then exactly zero
    held = _win(seg, t0 + 0.03 + 0.06, t1)
    assert held.sum() > 100 and np.all(_corr(seg)[held] == 0.0)
    before = _win(seg, t0 - 0.2, t0)
    assert np.abs(_corr(seg)[before]).max() > 0.05          # it was live before
    # recovery: the tach is back, the fault clears, the correction fades back in
    _recovered(seg, t1 + 0.5, T_JITTER)
    att = _att_rec(matrix, seg, t1 + 0.5, T_JITTER)
    assert np.all(att >= ATT_DB), att.round(1)


def test_tach_jitter_is_tolerated(matrix):
    seg = _seg(matrix, 0)
    _recovered(seg, T_JITTER, T_JITTER + D_JITTER)
    att = _att_rec(matrix, seg, T_JITTER + 0.3, T_JITTER + D_JITTER)
    assert np.all(att >= ATT_DB), att.round(1)


def test_sensor_spike_latches_displacement_limit_until_reset(matrix):
    seg = _seg(matrix, 0)
    assert matrix["reset_reply"]["axes"]["1x"]["reset"] is True
    t_reset0, t_reset = matrix["marks"]["reset_t0"], matrix["marks"]["reset_t"]
    assert t_reset is not None and T_SPIKE < t_reset0 <= t_reset < T_SHED - 1.0, t_reset
    latched = (B.FAULT_DISPLACEMENT_LIMIT, B.FAULT_ERROR_GROWTH)
    ft = _first_t(seg, _win(seg, T_SPIKE, T_SHED) & np.isin(_fault(seg, "1x"), latched))
    assert ft is not None and ft - T_SPIKE <= 0.005, ft    # at most 3 ticks beyond the limit
    code = _fault(seg, "1x")[np.searchsorted(seg["t"], ft)]
    print(f"spike: 1x {B.FAULT_NAMES[code]} at +{(ft - T_SPIKE) * 1e3:.1f} ms, reset at {t_reset0:.3f} s")
    # latched (the spike lasted 10 ms) until the operator's reset, correction zero meanwhile
    w = _win(seg, ft, t_reset0)
    assert np.all(_fault(seg, "1x")[w] == code)
    assert np.all(seg["correction_1x"][_win(seg, ft + 0.06, t_reset0)] == 0.0)
    # the other axes were not touched
    for a in ("1y", "2x", "2y"):
        assert np.all(_fault(seg, a)[_win(seg, T_SPIKE - 0.1, T_SHED)] == 0), a
    # after the reset: cleared, re-converged
    last = seg["t"][_win(seg, T_SPIKE, T_SHED) & (_fault(seg, "1x") != 0)].max()
    assert last < t_reset + 0.3          # status t lags the loop by a monitor drain or two
    _recovered(seg, t_reset + 0.8, T_SHED)
    att = _att_rec(matrix, seg, t_reset + 0.5, T_SHED)
    assert np.all(att >= ATT_DB), att.round(1)


def test_mass_shed_reconverges(matrix):
    seg = _seg(matrix, 0)
    w = _win(seg, T_SHED, T_STEP_DOWN)
    for a in AXES:       # no fault; the correction follows the new imbalance
        assert np.all(_fault(seg, a)[w] == 0), (a, np.unique(_fault(seg, a)[w]))
    c_before = np.abs(_corr(seg)[_win(seg, T_SHED - 0.3, T_SHED)]).max(axis=0)
    c_after = np.abs(_corr(seg)[_win(seg, T_STEP_DOWN - 0.3, T_STEP_DOWN)]).max(axis=0)
    print("mass shed: correction amplitude before", c_before.round(3), "after", c_after.round(3))
    # 0.7x the imbalance: the two axes that carry it (bearing 1) need visibly less
    assert np.all(c_after[:2] < 0.85 * c_before[:2]), (c_before, c_after)
    _recovered(seg, T_STEP_DOWN - 1.0, T_STEP_DOWN)
    att = _att_rec(matrix, seg, T_SHED + 0.8, T_STEP_DOWN)
    assert np.all(att >= ATT_DB), att.round(1)


def test_speed_step_relocks_at_the_new_speed(matrix):
    seg = _seg(matrix, 0)
    for lo, hi, rpm in ((T_STEP_DOWN, T_STEP_UP, 9000.0), (T_STEP_UP, T_CORRUPT, 12000.0)):
        w = _win(seg, hi - 0.5, hi)
        assert np.all(np.abs(seg["rpm"][w] - rpm) < 0.01 * rpm), (rpm, seg["rpm"][w].min())
        # any fault during the step is one that clears by itself, and it clears
        f = np.concatenate([_fault(seg, a)[_win(seg, lo, hi)] for a in AXES])
        assert set(np.unique(f)) <= {0, B.FAULT_TACH_LOST, B.FAULT_TACH_IMPLAUSIBLE}, np.unique(f)
        _recovered(seg, hi - 0.5, hi)
        att = _att_rec(matrix, seg, lo + 0.5, hi)
        assert np.all(att >= ATT_DB), (rpm, att.round(1))


def test_corrupted_frames_over_the_rate_threshold_hold_the_link_safe(matrix):
    ft, last = _link_hold(matrix, T_CORRUPT, T_CORRUPT + 0.5, T_DROP, "corrupt")
    print(f"corrupt: hold from {ft:.3f} to {last:.3f} s")


def test_dropped_frames_hold_the_link_safe_and_are_marked_as_gaps(matrix):
    seg = _seg(matrix, 0)
    w = _win(seg, T_DROP, T_DROP + 1.0)
    jump = np.concatenate(([False], np.diff(seg["seq"]) > 1))
    assert (jump & w).sum() > 100                     # ~12 % of 2000 frames
    assert np.all(seg["gap"][jump] == 1)
    ft, last = _link_hold(matrix, T_DROP, T_DROP + 1.0, T_DUP, "drop")
    print(f"drop: hold from {ft:.3f} to {last:.3f} s")


def test_duplicated_frames_are_harmless(matrix):
    seg = _seg(matrix, 0)
    w = _win(seg, T_DUP, T_DUP + 0.5)
    assert np.all(np.diff(seg["seq"][w]) == 1)          # each sample once, none lost
    _recovered(seg, T_DUP, T_NAN)
    att = _att_rec(matrix, seg, T_DUP, T_NAN)
    assert np.all(att >= ATT_DB), att.round(1)


def test_nan_sensor_frames_are_rejected_and_hold_the_link_safe(matrix):
    ft, last = _link_hold(matrix, T_NAN, T_NAN + 0.03, T_DIE, "sensor_nan")
    seg = _seg(matrix, 0)
    assert np.all(np.isfinite(seg["sensor_2y"]))        # no NaN reached the loop
    print(f"nan: hold from {ft:.3f} to {last:.3f} s")


def test_bench_death_safe_state_and_restart_on_the_same_link(matrix):
    for key in ("death0", "death1"):
        d = matrix[key]
        st = d["status"]
        print(key, "samples_lost seen after", round(d["detect_s"], 3), "s")
        assert d["detect_s"] < 2.0
        assert st["state"] == "safe" and st["safety"]["reason"] == "samples_lost"
        assert all(st["axes"][a]["correction_v"] == 0.0 for a in AXES)
    rc, out, err = matrix["cli_status_safe"]
    assert rc == 0, err
    cli = json.loads(out)
    assert cli["state"] == "safe" and cli["safety"]["reason"] == "samples_lost"
    # the correction was live before the death; after the restart it starts from zero
    # (the tach re-locks first, then the bank fades it in)
    seg0 = _seg(matrix, 0)
    assert np.abs(_corr(seg0)[-200:]).max() > 0.05
    for n in (1, 2):
        seg = _seg(matrix, n)
        assert np.all(_corr(seg)[:10] == 0.0), _corr(seg)[:10]
    print("restart: samples back", round(matrix["restart1_s"], 3), round(matrix["restart2_s"], 3),
          "s after the bench was ready")
    assert matrix["restart1_s"] < 3.0 and matrix["restart2_s"] < 3.0
    # bench 2 (lockstep): after the reset, back to converging/locked with the attenuation
    # re-established
    print("faults on bench 2 before the reset:", matrix["faults_before_reset2"])
    seg2 = _seg(matrix, 2)
    assert matrix["reset2_t"] < T_STUCK - 1.0
    _recovered(seg2, T_STUCK - 0.5, T_STUCK)
    att = _att_rec(matrix, seg2, matrix["reset2_t"] + 0.5, T_STUCK)
    assert np.all(att >= ATT_DB), att.round(1)


def test_latency_spike_and_stall_zero_the_correction_and_recover(matrix):
    """Real time: the frames stop (held 400 ms, or not sent for 300 ms): the loop's read times
    out (safety.sample_timeout_s, 100 ms here), it writes zero and reports samples_lost; when they come back the correction
    restarts from zero and the daemon leaves its safe state."""
    seg = _seg(matrix, 1)
    # observations of bench 1 only: from its first sample to its kill (before that, status
    # still carries bench 0's last board time)
    obs = [st for mono, st in matrix["poller"].obs if matrix["back1"] <= mono < matrix["kill1"]
           and st.get("t") is not None]
    for t0, dur in ((T_DELAY, 0.4), (T_STALL, 0.3)):
        # the loop's read timed out (100 ms each) all through the silence
        before = [st["safety"]["read_timeouts"] for st in obs if st["t"] < t0 - 0.05]
        after = [st["safety"]["read_timeouts"] for st in obs if st["t"] > t0 + dur + 0.2]
        assert before and after and after[0] - before[-1] >= 2, (t0, before[-1:], after[:1])
        # no record rows while the frames were missing; the first row after is a marked gap
        w = _win(seg, t0, t0 + dur + 0.2)
        jump = np.concatenate(([False], np.diff(seg["seq"]) > 1)) & w
        assert jump.any() and np.all(seg["gap"][jump] == 1)
        # the loss ends with the samples (the loop ticks again)
        assert any(st["safety"]["reason"] != "samples_lost" for st in obs if st["t"] > t0 + dur + 0.3)
    stall_seen = [st for st in obs if st["safety"]["reason"] == "samples_lost"
                  and T_STALL - 0.01 <= st["t"] < T_STALL + 0.3]
    for st in stall_seen:
        assert all(st["axes"][a]["correction_v"] == 0.0 for a in AXES)
    print("stall: samples_lost seen in", len(stall_seen), "status polls")


def test_stuck_sensor_latches_sensor_stuck_until_reset(matrix):
    seg = _seg(matrix, 2)
    ft = _first_t(seg, (seg["t"] >= T_STUCK) & (_fault(seg, "2x") != 0))
    assert ft is not None and _fault(seg, "2x")[np.searchsorted(seg["t"], ft)] == B.FAULT_SENSOR_STUCK
    print(f"stuck: 2x sensor_stuck {(ft - T_STUCK) * 1e3:.1f} ms after the reading froze")
    assert ft - T_STUCK <= B.STUCK_S + 0.005
    t0 = matrix["stuck_reset_t0"]
    assert np.all(_fault(seg, "2x")[_win(seg, ft, t0)] == B.FAULT_SENSOR_STUCK)   # latched
    assert np.all(seg["correction_2x"][_win(seg, ft + 0.06, t0)] == 0.0)
    for a in ("1x", "1y", "2y"):
        assert np.all(_fault(seg, a)[_win(seg, T_STUCK - 0.5, t0)] == 0), a
    t_end = seg["t"][-1]
    last = seg["t"][_fault(seg, "2x") != 0].max()
    assert last < t_end - 0.2, (last, t_end)               # cleared by the reset
    _recovered(seg, last + 0.1, t_end + 1)


def test_record_complete_with_gaps_marked(matrix):
    cols, side = matrix["cols"], matrix["side"]
    tick, seq, gap = cols["tick"], cols["seq"], cols["gap"]
    d = np.diff(tick)
    ds = np.diff(seq)
    stop = matrix["record_stop"]
    lost = matrix["final_status"]["loop"]["telemetry_lost"]
    print(f"record: {len(tick)} rows, {int(gap.sum())} gap rows, ring lost {lost}, stop {stop}")
    # stopped, not time-limited: complete means no tick of it is missing (ring overruns)
    meta = side["metadata"]
    assert side["closed"] and meta["ended"] == "stopped" and stop["ended"] == "stopped"
    assert side["complete"] == (meta["missing_ticks"] == 0) == stop["complete"]
    assert meta["missing_ticks"] == int(np.sum(d - 1)) == stop["missing_ticks"]
    assert side["rows"] == len(tick) == stop["rows"]
    assert np.all(d >= 1)
    if lost == 0:        # a row for every tick the loop ran while recording
        assert np.all(d == 1) and len(tick) == tick[-1] - tick[0] + 1
    # gap rows exactly where ticks or the board sequence jumped (a bench restart included)
    assert np.array_equal(gap[1:] != 0, (d != 1) | (ds != 1))
    assert int(gap.sum()) == stop["gaps"]
    assert (ds < 0).sum() == 2                          # the two bench restarts


def test_faults_are_logged_raised_and_cleared(matrix):
    raised = [ln for ln in matrix["log"] if ln["event"] == "axis_fault"]
    cleared = [ln for ln in matrix["log"] if ln["event"] == "axis_fault_cleared"]
    kinds = {ln["fault"] for ln in raised}
    print("faults raised:", sorted(kinds), len(raised), "cleared:", len(cleared))
    assert {"tach_lost", "sensor_stuck"} <= kinds and kinds & set(SPIKE_FAULTS)
    assert all(ln["level"] == "error" for ln in raised)
    st = matrix["final_status"]["safety"]
    assert st["faults_raised"] == st["faults_cleared"]          # everything cleared
    assert st["link_holds"] >= 3 and st["sample_loss_events"] >= 4
    events = [ln for ln in matrix["log"] if ln["event"] == "loop_events" and ln.get("safe_state")]
    assert events
