"""Conformance on randomized sequences: the C firmware core and the Python board model
(drivers.protocol.BoardWatchdog / StreamParser) on fresh, late and stale commands, look-ahead
rows at random leads, v1/v2/v3 frames, stalls past the watchdog, ARM/DISARM, re-evaluations and
skipped periods give the same flags and counters exactly and the same outputs within float32
rounding (the core computes in float32, the model in float64); the stream parser status for
status.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S
from hil_sim import cboard as C

from tests._firmware_cases import TOL_V, _COUNTERS, _rec, _same_rec


# --- randomized sequences against BoardWatchdog ------------------------------------------------
def _random_frame(rng: random.Random, seq: int, flags: int, wd_us: int) -> bytes:
    buf = bytearray(P.COMMAND_FRAME_LEN)
    c = [rng.uniform(-3.0, 3.0) for _ in range(4)]
    r = rng.random()
    if r < 0.08:
        n = P.encode_command_into(buf, seq, *c, flags=flags, wd_us=wd_us, version=1)
        return bytes(buf[:n])
    ahead = S.new_ahead()
    for j in range(S.AHEAD):
        for i in range(S.N_AXES):
            ahead[j, i] = math.nan if rng.random() < 0.2 else rng.uniform(-3.0, 3.0)
    rot = math.nan if rng.random() < 0.15 else rng.choice(
        [rng.uniform(-1.0, 1.0), math.cos(2 * math.pi * 200 / 2000), 1.0, -1.0, 0.99999])
    if r < 0.16:
        n = P.encode_command_into(buf, seq, *c, flags=flags, wd_us=wd_us, ahead=ahead, rot=rot,
                                  version=2)
    else:
        lead = rng.choice([1, 1, 2, 3, 37, 100, 251, 252, rng.randint(1, 252)])
        n = P.encode_command_into(buf, seq, *c, flags=flags, wd_us=wd_us, ahead=ahead, rot=rot,
                                  lead=lead)
    return bytes(buf[:n])


def _scenario(rng: random.Random, periods: int, fs: float):
    """Events per period n: ('check', t), ('out', n), ('cmd', frame, t).  The PC answers most
    samples, some late (1..6 periods), some stale, now and then a stall longer than the
    watchdog, an ARM (with a random wd_us or 0), a DISARM; and the board re-evaluates a period
    or skips a few."""
    ev = []
    n = 100 + rng.randrange(0, 1 << 20)
    if rng.random() < 0.2:
        n = (1 << 32) - 60 - rng.randrange(0, 40)          # the sequence wraps inside the run
    stall = 0
    pending = []                                           # (due period, frame)
    ev.append(("out", n))
    arm = _random_frame(rng, n & 0xFFFFFFFF, P.CMD_ARM, rng.choice([0, 5000, 20000]))
    ev.append(("cmd", arm, (n + 0.3) / fs))
    for _ in range(periods):
        step = 1 if rng.random() < 0.97 else rng.randint(2, 5)
        n += step
        t = n / fs
        ev.append(("check", t + rng.uniform(0.0, 0.2) / fs))
        ev.append(("out", n))
        if stall:
            stall -= 1
            continue
        r = rng.random()
        if r < 0.01:
            stall = rng.randint(5, 150)                    # 2.5 .. 75 ms at 2 kHz
            continue
        if r < 0.02:
            ev.append(("cmd", _random_frame(rng, n & 0xFFFFFFFF, P.CMD_ARM,
                                            rng.choice([0, 3000, 30000])), t + 0.4 / fs))
            continue
        if r < 0.025:
            ev.append(("cmd", _random_frame(rng, n & 0xFFFFFFFF, P.CMD_DISARM, 0), t + 0.4 / fs))
            continue
        if r < 0.2:
            pending.append((n + rng.randint(1, 6), _random_frame(rng, n & 0xFFFFFFFF, 0, 0)))
        elif r < 0.25:
            ev.append(("cmd", _random_frame(rng, (n - rng.randint(1, 300)) & 0xFFFFFFFF, 0, 0),
                       t + 0.5 / fs))
        else:
            ev.append(("cmd", _random_frame(rng, n & 0xFFFFFFFF, 0, 0), t + rng.uniform(0.3, 0.9) / fs))
            if rng.random() < 0.1:
                ev.append(("out", n))          # re-evaluate the running period
        for due, f in [p for p in pending if p[0] <= n]:
            ev.append(("cmd", f, t + 0.8 / fs))
        pending = [p for p in pending if p[0] > n]
    return ev


@pytest.mark.parametrize("seed", range(12))
def test_random_sequences_both_boards_agree(seed):
    rng = random.Random(1000 + seed)
    fs = rng.choice([2000.0, 2000.0, 10000.0, 500.0])
    timeout = rng.choice([0.05, 0.005, 0.02])
    fade = rng.choice([0.02, 0.0, 0.005])
    py, c = P.BoardWatchdog(timeout, fade, fs), C.CWatchdog(timeout, fade, fs)
    rec = _rec()
    worst = 0.0
    counts = {"cmd": 0, "out": 0, "trips": 0}
    for e in _scenario(rng, 3000, fs):
        if e[0] == "check":
            assert py.check(e[1]) == c.check(e[1])
        elif e[0] == "cmd":
            st = P.decode_command_frame(e[1], rec)
            assert st == P.OK
            py.command_rec(rec, e[2])
            c.command_rec(rec, e[2])
            counts["cmd"] += 1
        else:
            op, oc = list(py.output_for(e[1])), list(c.output_for(e[1]))
            d = max(abs(a - b) for a, b in zip(op, oc))
            worst = max(worst, d)
            assert d <= TOL_V, f"period {e[1]}: python {op} c {oc}"
            assert py.flags() == c.flags(), f"period {e[1]}"
            counts["out"] += 1
        for k in _COUNTERS:
            assert getattr(py, k) == getattr(c, k), k
    counts["trips"] = py.trips
    print(f"seed {seed}: fs {fs:g}, {counts}, fresh {py.periods_fresh} bridged "
          f"{py.periods_bridged} unbridged {py.periods_unbridged}; worst |py - c| {worst:.3g} V")
    assert py.periods_bridged and py.periods_unbridged and py.periods_fresh


def test_stall_continuation_and_fade_agree_within_float32():
    """A converged 200 Hz correction, the PC silent: predictions, then the continuation for
    the rest of the 50 ms, then the 20 ms fade to exactly 0 V, on both boards."""
    fs = 2000.0
    rot = math.cos(2 * math.pi * 200 / fs)
    py, c = P.BoardWatchdog(0.05, 0.02, fs), C.CWatchdog(0.05, 0.02, fs)
    rec = _rec()
    buf = bytearray(66)
    for n in range(0, 400):
        t = n / fs
        for w in (py, c):
            w.check(t)
        op, oc = py.output_for(n), c.output_for(n)
        assert max(abs(a - b) for a, b in zip(op, oc)) <= TOL_V
        assert py.flags() == c.flags()
        if n < 200:
            ahead = np.array([[0.96 * math.sin(2 * math.pi * 200 * (n + 1 + j) / fs + k)
                               for k in range(4)] for j in range(4)])
            P.encode_command_into(buf, n, *(0.96 * math.sin(2 * math.pi * 200 * n / fs + k)
                                            for k in range(4)),
                                  flags=P.CMD_ARM if n == 0 else 0, ahead=ahead, rot=rot)
            P.decode_command_frame(buf, rec)
            py.command_rec(rec, t + 0.0002)
            c.command_rec(rec, t + 0.0002)
    assert py.trips == c.trips == 1 and py.trip_fades == c.trip_fades == 1
    assert py.periods_bridged == c.periods_bridged == 199 + 4     # each answer came after its period's start
    assert py.periods_unbridged == c.periods_unbridged > 90
    assert list(c.out) == [0.0] * 4 and not c.fading


# --- the stream parser -------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_stream_parser_status_for_status(seed):
    rng = random.Random(77 + seed)
    py, c = P.StreamParser("command", capacity=C.CStreamParser.capacity), C.CStreamParser()
    ra, rb = _rec(), _rec()
    n_ok = 0
    for i in range(1500):
        f = bytearray(_random_frame(rng, rng.getrandbits(32), rng.getrandbits(2), 0))
        r = rng.random()
        if r < 0.15:
            f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
        elif r < 0.25:
            f = f[:rng.randrange(len(f))]
        elif r < 0.3:
            f = bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 90)))
        elif r < 0.33:
            f = bytes(f) + bytes(f)
        data = bytes(f)
        while data:
            k = rng.randint(1, 80)
            chunk, data = data[:k], data[k:]
            if rng.random() < 0.5:
                assert py.feed(chunk) == c.feed(chunk)
            else:
                for p in (py, c):
                    w = p.writable()
                    m = min(len(w), len(chunk))
                    w[:m] = chunk[:m]
                    p.commit(m)
            while True:
                sa, sb = py.next_into(ra), c.next_into(rb)
                assert sa == sb, f"input {i}"
                if sa == P.OK:
                    assert _same_rec(ra, rb)
                    n_ok += 1
                if sa == P.NEED_MORE:
                    break
            assert (py.bytes_in, py.bytes_skipped, py.buffered) == (c.bytes_in, c.bytes_skipped,
                                                                    c.buffered)
        if rng.random() < 0.01:
            py.reset()
            c.reset()
    assert n_ok > 800
