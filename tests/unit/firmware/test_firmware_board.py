"""The C firmware around a plant: hil_sim.board.Board vs CBoard (the same samples and summary),
the firmware glue (amb_fw.c) on the host HAL, the daemon's re-arm (an ARM frame followed at once
by a command) on both boards, and the sample FIFO on a stalled link against the model.
"""

from __future__ import annotations

import ctypes as ct
import math
import random

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S
from hil_sim import board as B
from hil_sim import cboard as C

from tests._firmware_cases import TOL_V, _COUNTERS, _rec


# --- the board around a plant: hil_sim.board.Board vs CBoard ----------------------------------
class _FakePlant:
    """Deterministic: the sensors follow the correction and a 200 Hz tone."""

    def __init__(self):
        self.k = 0

    def step(self, u, s):
        self.k += 1
        for i in range(4):
            s[S.SENSOR + i] = 0.5 * u[i] + 0.3 * math.sin(0.6283 * self.k + i)
            s[S.CONTROL + i] = u[i] + 0.1
        s[S.TACH] = 5.0 if self.k % 10 < 5 else 0.0
        s[S.TACH_EDGE_AGE] = (self.k % 10) * 5e-4
        s[S.TACH_EDGES] = self.k // 10
        s[S.FLAGS] = 0


def test_board_and_cboard_same_samples_and_summary():
    rng = random.Random(5)
    fs = 2000.0
    boards = [B.Board(_FakePlant(), fs), C.CBoard(_FakePlant(), fs)]
    assert isinstance(boards[1].wd, C.CWatchdog)
    frames = [[], []]
    buf = bytearray(66)
    silent = 0
    for k in range(1200):
        for b in boards:
            b.tick()
        sp, sc = boards[0].sample, boards[1].sample
        assert sp[S.FLAGS] == sc[S.FLAGS] and sp[S.SEQ] == sc[S.SEQ]
        np.testing.assert_allclose(sc, sp, atol=TOL_V)
        for i, (b, enc) in enumerate(zip(boards, (P.encode_sample_into, C.encode_sample_into))):
            fb = bytearray(62)
            enc(fb, b.sample)
            frames[i].append(bytes(fb))
        # the C encoder (amb-hil serve --board c frames its samples with it) makes the same
        # frame as the Python one from the same sample, every sample, serial and CAN layout
        for sync in (True, False):
            fp, fc = bytearray(62), bytearray(62)
            assert P.encode_sample_into(fp, sc, sync=sync) == C.encode_sample_into(fc, sc, sync=sync)
            assert fp == fc, f"sample {int(sc[S.SEQ])}"
        if silent:
            silent -= 1
            continue
        if rng.random() < 0.005:
            silent = rng.randint(10, 200)
            continue
        n = boards[0].n
        flags = P.CMD_ARM if k == 0 or rng.random() < 0.003 else 0
        ahead = np.array([[rng.uniform(-1, 1) for _ in range(4)] for _ in range(4)])
        P.encode_command_into(buf, n, *(rng.uniform(-1, 1) for _ in range(4)), flags=flags,
                              ahead=ahead, rot=0.8090169943749475, lead=rng.choice([1, 2, 37]))
        if rng.random() < 0.15:
            continue                                       # this answer is lost
        for b in boards:
            b.on_status(P.decode_command_frame(buf, b.rec), b.t + 0.0001)
    # the C encoder makes the same frame from the Python board's sample
    fp = bytearray(62)
    fc = bytearray(62)
    P.encode_sample_into(fp, boards[0].sample)
    C.encode_sample_into(fc, boards[0].sample)
    assert fp == fc
    wp, wc = boards[0].wd, boards[1].wd
    for key in _COUNTERS:
        assert getattr(wp, key) == getattr(wc, key), key
    assert wp.trips >= 1 and wp.periods_bridged and wp.periods_unbridged
    assert (boards[0].cmds_in, boards[0].answers, boards[0].cmds_stale) == \
           (boards[1].cmds_in, boards[1].answers, boards[1].cmds_stale)
    # frame for frame: equal where the float32 values are, which is everywhere the outputs
    # were fresh or predicted (the continuation differs in the last float32 bits)
    equal = sum(a == b for a, b in zip(*frames))
    print(f"board vs cboard: {equal}/{len(frames[0])} sample frames byte-identical, "
          f"trips {wp.trips}, bridged {wp.periods_bridged}, unbridged {wp.periods_unbridged}")
    assert equal > len(frames[0]) // 2


# --- the firmware glue (amb_fw.c) on the host HAL ---------------------------------------------
def _lib():
    lib = C.load()
    lib.amb_fw_init.argtypes = [ct.c_void_p, ct.c_float, ct.c_int64, ct.c_float, ct.c_int,
                                ct.c_uint32]
    for f in ("amb_fw_on_sample_clock", "amb_fw_pump_tx"):
        getattr(lib, f).argtypes = [ct.c_void_p]
    lib.amb_fw_on_rx.argtypes = [ct.c_void_p, ct.c_char_p, ct.c_size_t]
    lib.amb_host_fw_health.argtypes = [ct.c_void_p, ct.c_void_p]
    return lib


def test_firmware_loop_on_the_host_hal():
    """amb_fw.c as the MCU runs it: sample clock -> frames out; command bytes in -> DAC; the PC
    silent -> trip, fade along the continuation, 0 V; health counters."""
    lib = _lib()
    fw = (ct.c_uint8 * lib.amb_host_sizeof(3))()
    fs = 2000.0
    lib.amb_fw_init(fw, fs, 50_000_000, 0.02, 0, 0x100)
    now = ct.c_int64.in_dll(lib, "amb_host_now_ns")
    adc = (ct.c_float * 9).in_dll(lib, "amb_host_adc")
    dac = (ct.c_float * 4).in_dll(lib, "amb_host_dac")
    txlen = ct.c_size_t.in_dll(lib, "amb_host_tx_len")
    tx = (ct.c_uint8 * 8192).in_dll(lib, "amb_host_tx")
    txlen.value = 0
    out = S.new_sample()
    buf = bytearray(66)
    rot = math.cos(2 * math.pi * 200 / fs)
    dacs, flags = [], []
    for n in range(300):
        now.value = int(n * 1e9 / fs)
        for i in range(9):
            adc[i] = 0.01 * i + 0.001 * n
        lib.amb_fw_on_sample_clock(fw)
        lib.amb_fw_pump_tx(fw)
        assert txlen.value == 62
        assert P.decode_sample_frame(bytes(tx[:62]), out) == P.OK
        txlen.value = 0
        assert out[S.SEQ] == n and out[S.T] == pytest.approx(n / fs)
        assert out[S.SENSOR] == pytest.approx(0.001 * n, abs=1e-6)
        flags.append(int(out[S.FLAGS]))
        if n < 100:                                   # answer, then go silent for good
            c = [math.sin(2 * math.pi * 200 * n / fs + k) for k in range(4)]
            P.encode_command_into(buf, n, *c, flags=P.CMD_ARM if n == 0 else 0, rot=rot)
            now.value += 100_000
            lib.amb_fw_on_rx(fw, bytes(buf), 66)
            np.testing.assert_allclose(list(dac), np.float32(c), atol=1e-6)
        dacs.append(list(dac))
    h = (ct.c_uint32 * 20)()
    lib.amb_host_fw_health(fw, h)
    assert h[0] == 300 and h[1] == 300 and h[3] == 100 and h[4] == 100 and h[7] == 1
    trip = next(i for i, f in enumerate(flags) if f & S.FLAG_WATCHDOG_TRIPPED)
    assert 99 + 100 <= trip <= 99 + 102                # 50 ms after the last command
    assert all(f & S.FLAG_UNBRIDGED for f in flags[101:trip])
    late = h[9 + 9]
    assert late == trip - 100                         # every armed period after the last answer
    amp = [max(abs(x) for x in d) for d in dacs]
    assert amp[trip + 40] == 0.0 and amp[trip + 20] < 0.6 * max(amp[trip - 5:trip])


# --- the daemon's re-arm: an ARM frame immediately followed by the command -------------------
def _daemon_rearm_bytes(newest: int, bseq: int, corr, ahead, rot: float, lead: int) -> bytes:
    """The bytes ambd's loop writes to a tripped (or restarted) board: daemon/hardloop.py ``write``
    with ``arm_pending`` calls ``drv.arm()`` and then ``drv.write(out, ahead, rot, lead,
    seq=bseq)``, back to back.  Made by the serial driver itself on a pty: ``newest`` is the
    newest sample it read (the ARM echoes it), ``bseq`` the sample the command answers."""
    import os
    import tty

    from drivers.serialport import SerialDriver
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    drv = SerialDriver(url=os.ttyname(slave), exclusive=False, low_latency=False)
    try:
        drv.open()
        s = S.new_sample()
        s[S.SEQ], s[S.T], s[S.FLAGS] = newest, newest / 2000.0, S.FLAG_WATCHDOG_TRIPPED
        s[S.SENSOR:S.TACH + 1] = 0.0
        s[S.TACH_EDGE_AGE], s[S.TACH_EDGES] = 0.001, 1
        f = bytearray(P.SAMPLE_FRAME_LEN)
        P.encode_sample_into(f, s)
        os.write(master, bytes(f))
        got = S.new_sample()
        assert drv.read(got, 2.0) and int(got[S.SEQ]) == newest
        drv.arm()
        drv.write(np.asarray(corr, np.float64), ahead, rot, lead, seq=bseq)
        out = b""
        while len(out) < 2 * P.COMMAND_FRAME_LEN:
            out += os.read(master, 4096)
    finally:
        drv._is_open = False             # no DISARM on close: the test reads only the pair
        drv._close()
        os.close(master)
        os.close(slave)
    assert len(out) == 2 * P.COMMAND_FRAME_LEN
    return out


def _tone(n: int, fs: float, g: float = 1.0):
    c = [g * 0.96 * math.sin(2 * math.pi * 200 * n / fs + k) for k in range(4)]
    ahead = np.array([[g * 0.96 * math.sin(2 * math.pi * 200 * (n + 1 + j) / fs + k)
                       for k in range(4)] for j in range(S.AHEAD)])
    return c, ahead


# (periods after the trip when the pair arrives, how many periods late it answers, lead,
#  the ARM's echo ahead of the command's seq (a backlog)); 10000: the board never armed
_REARM_CASES = [(5, 0, 1, 0), (5, 4, 3, 0), (5, 2, 3, 0), (12, 9, 3, 0), (20, 1, 1, 4),
                (60, 0, 1, 0), (10000, 0, 1, 0)]


@pytest.mark.parametrize("after_trip,late,lead,backlog", _REARM_CASES,
                         ids=["in-period", "late-bridged", "late-before-rows", "late-past-rows", "backlog",
                              "after-fade", "never-armed"])
def test_daemon_rearm_arm_then_command_both_boards_agree(after_trip, late, lead, backlog):
    """daemon/hardloop.py re-arms a tripped board with an ARM frame (zero correction, version 3
    with no rows, echoing the newest sample read) immediately followed by the command for the
    sample it processes.  Both boards take the pair the same way: armed again, TRIPPED
    cleared, the queue emptied by the ARM and then filled by the command's rows; the ARM's
    zero never reaches a period (the period the pair lands in is re-evaluated with the
    command); flags, counters and outputs equal (float32) over the trip, the fade, the pair
    and the periods after it.  Checked on the watchdogs (BoardWatchdog / CWatchdog) and on the
    firmware loop (amb_fw.c on the host HAL: both frames in one UART read, and as two CAN FD
    frames), in the order a board runs: the sample clock, then each command as it arrives."""
    fs = 2000.0
    rot = math.cos(2 * math.pi * 200 / fs)
    lib = _lib()
    fws = {}
    for link in (0, 1):                          # AMB_LINK_SERIAL, AMB_LINK_CAN
        fw = (ct.c_uint8 * lib.amb_host_sizeof(3))()
        lib.amb_fw_init(fw, fs, 50_000_000, 0.02, link, 0x100)
        fws[link] = fw
    now = ct.c_int64.in_dll(lib, "amb_host_now_ns")
    dac = (ct.c_float * 4).in_dll(lib, "amb_host_dac")
    txlen = ct.c_size_t.in_dll(lib, "amb_host_tx_len")
    lib.amb_fw_on_can.argtypes = [ct.c_void_p, ct.c_uint32, ct.c_char_p, ct.c_size_t]
    lib.amb_host_wd_state.argtypes = [ct.c_void_p, ct.c_void_p, ct.c_void_p]
    py, c = P.BoardWatchdog(0.05, 0.02, fs), C.CWatchdog(0.05, 0.02, fs)
    rec = _rec()
    buf = bytearray(P.COMMAND_FRAME_LEN)
    never = after_trip >= 10000
    feed_until = -1 if never else 100            # the PC answers 0 .. 99, then stalls
    t_pair = None
    pair_n = None
    worst = 0.0
    fw_ints, fw_flts = np.zeros(17, np.int64), np.zeros(13, np.float32)

    frames_in = 0
    stale = 0

    def deliver(frames: bytes, t: float, n: int) -> None:
        nonlocal worst, frames_in
        frames_in += len(frames) // P.COMMAND_FRAME_LEN
        now.value = int(round(t * 1e9))
        lib.amb_fw_on_rx(fws[0], frames, len(frames))
        dac_ser = list(dac)
        for k in range(0, len(frames), P.COMMAND_FRAME_LEN):
            fr = frames[k:k + P.COMMAND_FRAME_LEN]
            lib.amb_fw_on_can(fws[1], 0x100, fr[2:], len(fr) - 2)
            assert P.decode_command_frame(fr, rec) == P.OK
            for w in (py, c):
                w.command_rec(rec, t)
                w.output_for(n)                   # the board re-evaluates the running period
        op, oc = list(py.out), list(c.out)
        for o in (oc, dac_ser, list(dac)):
            d = max(abs(a - b) for a, b in zip(op, o))
            worst = max(worst, d)
            assert d <= TOL_V, f"period {n}: python {op}, c {oc}, fw serial {dac_ser}, fw can {list(dac)}"
        assert py.flags() == c.flags()

    trip_n = None
    for n in range(0, 400):
        t = n / fs
        now.value = int(round(t * 1e9))
        for fw in fws.values():
            lib.amb_fw_on_sample_clock(fw)
        txlen.value = 0
        for w in (py, c):
            w.check(t)
            w.output_for(n)
        if trip_n is None and py.tripped:
            trip_n = n
        assert py.flags() == c.flags(), f"period {n}"
        for o in (list(c.out), list(dac)):
            assert max(abs(a - b) for a, b in zip(py.out, o)) <= TOL_V, f"period {n}"
        if n < feed_until or (pair_n is not None and n > pair_n):
            cv, ahead = _tone(n, fs, 0.5 if pair_n is not None else 1.0)
            P.encode_command_into(buf, n, *cv, flags=P.CMD_ARM if n == 0 else 0, ahead=ahead,
                                  rot=rot, lead=1)
            deliver(bytes(buf), t + 0.0002, n)
        elif pair_n is None and (never and n == 50 or trip_n is not None and n == trip_n + after_trip):
            # the pair lands in period n; it answers sample n - late (the loop was late)
            bseq = n - late
            cv, ahead = _tone(bseq, fs, 0.5)      # the bank's output, faded down
            pair = _daemon_rearm_bytes(bseq + backlog, bseq, cv, ahead, rot, lead)
            a = np.zeros(P.COMMAND_REC_LEN)
            assert P.decode_command_frame(pair[:66], a) == P.OK
            assert a[P.CMD_FLAGS] == P.CMD_ARM and a[P.CMD_SEQ] == bseq + backlog
            assert a[P.CMD_VERSION] == 3 and np.all(np.isnan(a[P.CMD_AHEAD:P.CMD_AHEAD + 16]))
            assert list(a[P.CMD_CORR:P.CMD_CORR + 4]) == [0.0] * 4
            was = (py.armed, py.tripped, py.fading)
            before = max(abs(x) for x in py.out)
            assert was == (False, not never, not never and after_trip < 40), was
            deliver(pair, t + 0.0003, n)
            stale = (bseq + backlog != n) + (bseq != n)
            pair_n = n
            t_pair = t
            after = max(abs(x) for x in py.out)
            assert py.armed and c.armed and not py.tripped and not c.tripped and not c.fading
            # the ARM's zero never reached the period: it has the command's value (fresh), its
            # row for n (bridged), or the continuation (late past the rows)
            if late == 0:
                np.testing.assert_allclose(list(c.out), np.float32(cv), atol=1e-6)
                assert c.flags() == S.FLAG_WATCHDOG_ARMED
            elif late < lead + S.AHEAD and late >= lead:
                np.testing.assert_allclose(list(c.out), np.rint(ahead[late - lead] * 2000) / 2000,
                                           atol=1e-6)
                assert c.flags() == S.FLAG_WATCHDOG_ARMED | S.FLAG_BRIDGED
            else:
                assert c.flags() == S.FLAG_WATCHDOG_ARMED | S.FLAG_UNBRIDGED
            for m in range(n + 1, n + 5):         # the command's rows, nothing of the ARM's
                for ax in range(4):
                    j = m - bseq - lead
                    want = np.rint(ahead[j, ax] * 2000) / 2000 if 0 <= j < S.AHEAD else math.nan
                    for w in (py, c):
                        got = w.queued(m, ax)
                        assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want), \
                            (type(w).__name__, m, ax, got, want)
        for k in _COUNTERS:
            assert getattr(py, k) == getattr(c, k), k
        for fw in fws.values():
            lib.amb_host_wd_state(fw, fw_ints.ctypes.data, fw_flts.ctypes.data)
            assert (fw_ints[0], fw_ints[1], fw_ints[3], fw_ints[5], fw_ints[6], fw_ints[7]) == (
                py.armed, py.tripped, py.trips, py.periods_fresh, py.periods_bridged,
                py.periods_unbridged), f"period {n}"
    assert pair_n is not None and t_pair is not None
    assert py.trips == c.trips == (0 if never else 1)
    assert py.armed and c.armed and py.cmd_seq == c.cmd_seq == 399
    h = (ct.c_uint32 * 20)()
    for fw in fws.values():
        lib.amb_host_fw_health(fw, h)
        assert h[7] == (1 if never else 2)        # arms: the first, the daemon's re-arm
        assert h[3] == h[4] == frames_in                # every frame taken, every one live
        assert h[6] == stale                          # the pair's frames not for the running period
    print(f"re-arm after {after_trip} periods, {late} late, lead {lead}, backlog {backlog}: "
          f"max |out| {before:.3f} V in the period before the pair, {after:.3f} V in its period; "
          f"worst |py - c| {worst:.3g} V")


def test_firmware_sample_fifo_on_a_stalled_link_matches_the_model():
    """amb_fw.c's sample FIFO (amb_fifo_t, AMB_FIFO_LEN = 32) against the bench's
    hil_sim.board.SampleFifo of the same capacity: the link takes nothing for a while (a full
    UART ring), then everything.  Both keep the newest 32 samples, drop the oldest (counted),
    and send them oldest first, contiguous up to now; the frames carry the sequence numbers."""
    lib = _lib()
    fw = (ct.c_uint8 * lib.amb_host_sizeof(3))()
    fs = 2000.0
    lib.amb_fw_init(fw, fs, 50_000_000, 0.02, 0, 0x100)
    now = ct.c_int64.in_dll(lib, "amb_host_now_ns")
    txlen = ct.c_size_t.in_dll(lib, "amb_host_tx_len")
    limit = ct.c_size_t.in_dll(lib, "amb_host_tx_limit")
    tx = (ct.c_uint8 * 8192).in_dll(lib, "amb_host_tx")
    model = B.SampleFifo(32)
    s = S.new_sample()
    out = S.new_sample()
    sent_c, sent_py = [], []
    try:
        for n in range(200):
            now.value = int(n * 1e9 / fs)
            stalled = 20 <= n < 120 or 150 <= n < 170
            limit.value = 0 if stalled else 8192
            txlen.value = 0
            lib.amb_fw_on_sample_clock(fw)
            lib.amb_fw_pump_tx(fw)
            k = txlen.value
            assert k % 62 == 0
            for i in range(0, k, 62):
                assert P.decode_sample_frame(bytes(tx[i:i + 62]), out) == P.OK
                sent_c.append(int(out[S.SEQ]))
            s[S.SEQ] = n
            model.push(s)
            while not stalled and model.pop_into(out):
                sent_py.append(int(out[S.SEQ]))
    finally:
        limit.value = 8192
        txlen.value = 0
    h = (ct.c_uint32 * 20)()
    lib.amb_host_fw_health(fw, h)
    assert sent_c == sent_py
    # the 100-period stall: its 100 samples and the one made as it ends, 32 kept; the 20-period
    # stall (21 samples) fits
    assert h[2] == model.overflow == 101 - 32
    assert h[0] == 200 and h[1] == len(sent_c) == 200 - model.overflow
    assert sent_c[20:52] == list(range(120 - 31, 121))    # the newest 32, oldest first
