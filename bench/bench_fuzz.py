"""Fuzz the wire-frame parsers and the control-protocol request parser (issue 6, security).

A seeded, structure-aware random generator (reproducible: the seed is in the report) feeds at
least 100,000 inputs to each target (``quick``: 10,000):

* ``decode_sample_frame`` / ``decode_command_frame`` (serial, fixed size, at an offset) and
  ``decode_sample_can`` / ``decode_command_can`` (CAN FD data fields) of ``drivers.protocol``
  (command frames: 80 % version 3 with a random look-ahead block, rot and lead — edge leads 1,
  2, 251, 252 often —, 10 % version 2, 10 % version 1);
* ``StreamParser`` (the serial byte stream: good, corrupted, truncated, duplicated frames and
  garbage, arriving in arbitrary pieces through ``feed`` and ``writable``/``commit``);
* ``daemon.control.parse_request`` (request lines: mutated valid requests, bad types, bad UTF-8,
  deep nesting, huge numbers, NaN tokens, random bytes);
* the same lines through a live ``daemon.control.ControlServer`` on a Unix socket (a fake API
  that answers at once), pipelined 32 at a time on one connection.

Each input is checked against an oracle, not only for "did not raise":

* a decoder returns ``OK`` or one BAD_* code, and never anything else or an exception;
* 1-3 flipped bits or a burst of up to 16 bits inside the CRC-covered bytes is always rejected
  (CRC-16/CCITT detects all of them): an ``OK`` there is an *undetected corruption* failure,
  except the one case docs/protocol.md ("CRC") documents: on serial a version byte 3 or 2
  turned into 1 is checked as the 30-byte version-1 frame at its head (passes 1 in 65,536),
  counted as its own kind;
* frames with a good CRC but random payload values ("resealed": volts, look-ahead, rot, and the
  lead byte at random and edge values 0, 1, 250..255) are decoded exactly when every value is
  within the documented limits (an independent check with ``struct``: version 3 lead byte
  <= 251, versions 1 and 2 lead byte 0), an ``OK`` command record carries lead 1..252 (1 for
  versions 1 and 2), and an ``OK``
  frame never carries NaN/inf or an out-of-range value into the sample buffer; a rejected frame
  leaves the buffer untouched;
* the stream parser returns every good frame that was sent (none lost, none invented) whatever
  damage surrounds it, and its buffer stays within its capacity;
* ``parse_request`` returns a ``Request`` or raises ``RequestError`` with a non-empty message
  (the error it gets), and that error reply encodes to exactly one protocol line;
* the server answers every line with exactly one JSON reply, in order, carrying the id the
  parser reads and ``ok`` exactly when the parser accepts; afterwards a fresh client is still
  answered and an over-long line gets its error.

Reported per target: inputs, inputs/s, results by kind, slowest single input, failures, and
the resident memory after 10 % and after 100 % of the inputs (no growth = bounded memory), plus
the process's peak RSS before and after.  Hangs: each target runs under an interval timer.

``python -m bench.bench_fuzz [--quick] [--n N] [--seed S]`` (exit 1 on any failure);
in ``make bench`` through ``run(quick)``.  The small-budget versions of these fuzzers are the
hypothesis tests in ``tests/test_protocol.py`` and ``tests/test_control.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import resource
import shutil
import signal
import struct
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from daemon import control as C
from drivers import protocol as P
from drivers import sample as S

N_FULL = 100_000
N_QUICK = 10_000
TIME_LIMIT_S = 600.0        # per target; beyond it the target is reported as hung
MAX_EXAMPLES = 3            # failing inputs shown per target

_PAGE = os.sysconf("SC_PAGE_SIZE")
_clock = time.perf_counter


def rss_bytes() -> int:
    """Current resident set size of this process (from /proc/self/statm)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


class Hang(Exception):
    pass


@dataclass
class Result:
    name: str
    inputs: int = 0
    seconds: float = 0.0
    kinds: Counter = field(default_factory=Counter)
    failures: Counter = field(default_factory=Counter)
    examples: list = field(default_factory=list)
    slowest_us: float = 0.0
    parse_s: float = 0.0          # time inside the parser under test alone
    rss_10: int = 0
    rss_end: int = 0
    note: str = ""

    def fail(self, kind: str, data) -> None:
        self.failures[kind] += 1
        if len(self.examples) < MAX_EXAMPLES:
            text = data.hex() if isinstance(data, (bytes, bytearray, memoryview)) else repr(data)
            self.examples.append(f"{kind}: {text[:300]}")


def _run_target(name: str, n: int, one, rng: random.Random) -> Result:
    """Call ``one(rng, res)`` n times, timing each; catch anything escaping as a crash."""
    res = Result(name)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, TIME_LIMIT_S)
    t_start = time.perf_counter()
    mark = max(1, n // 10)
    slowest = 0.0
    try:
        for i in range(n):
            if i == mark:
                res.rss_10 = rss_bytes()
            t0 = time.perf_counter()
            try:
                one(rng, res)
            except Hang:
                raise
            except Exception as exc:  # a crash: the parser let an exception escape
                res.fail(f"crash {type(exc).__name__}: {str(exc)[:80]}", getattr(exc, "_input", b""))
            dt = time.perf_counter() - t0
            if dt > slowest:
                slowest = dt
            res.inputs += 1
    except Hang:
        res.failures["hang (time limit)"] += 1
        res.note = f"stopped after {TIME_LIMIT_S:.0f} s at input {res.inputs}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    res.seconds = time.perf_counter() - t_start
    res.slowest_us = slowest * 1e6
    res.rss_end = rss_bytes()
    if not res.rss_10:
        res.rss_10 = res.rss_end
    return res


def _alarm(signum, frame):
    raise Hang()


# ------------------------------------------------------------------------------------------
# wire frames
# ------------------------------------------------------------------------------------------

_F32 = struct.Struct("<f")
_INTERESTING_F32 = [0.0, -0.0, 1.0, -1.0, 11.99, 12.0, -12.0, 12.000001, -12.000001, 10.0,
                    -10.0, 10.000001, 59.9, 60.0, 60.00001, -1e-45, 1e-45, 3.4e38, -3.4e38,
                    math.inf, -math.inf, math.nan]


def _rand_f32_bits(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.35:
        return _F32.pack(rng.choice(_INTERESTING_F32))
    if r < 0.75:
        return _F32.pack(rng.uniform(-14.0, 14.0))
    if r < 0.85:  # NaN with a random payload / sign
        bits = 0x7F800000 | rng.randrange(1, 1 << 23) | (rng.getrandbits(1) << 31)
        return struct.pack("<I", bits)
    return rng.getrandbits(32).to_bytes(4, "little")


def _sample_values(rng: random.Random) -> np.ndarray:
    s = S.new_sample()
    s[S.SEQ] = rng.getrandbits(32)
    s[S.T] = rng.uniform(0.0, 1e6)
    for i in range(4):
        s[S.SENSOR + i] = rng.uniform(-10.0, 10.0)
        s[S.CONTROL + i] = rng.uniform(-10.0, 10.0)
    s[S.TACH] = rng.choice([0.0, 5.0])
    s[S.TACH_EDGE_AGE] = rng.choice([math.nan, rng.uniform(0.0, 0.05)])
    s[S.TACH_EDGES] = rng.getrandbits(16)
    s[S.FLAGS] = rng.getrandbits(2)
    return s


def good_sample_frame(rng: random.Random, sync: bool = True, seq: int | None = None
                      ) -> bytearray:
    buf = bytearray(P.SAMPLE_FRAME_LEN)
    s = _sample_values(rng)
    if seq is not None:
        s[S.SEQ] = seq
    n = P.encode_sample_into(buf, s, sync=sync)
    return buf[:n]


def _rand_ahead(rng: random.Random) -> np.ndarray:
    """A look-ahead block: rows of predictions, some "no prediction", some out of range
    (which the encoder clamps)."""
    a = S.new_ahead()
    for j in range(S.AHEAD):
        for i in range(S.N_AXES):
            r = rng.random()
            a[j, i] = (math.nan if r < 0.25 else rng.uniform(-12.0, 12.0) if r < 0.35
                       else rng.uniform(-10.0, 10.0))
    return a


def _rand_lead(rng: random.Random) -> int:
    """A valid lead: the edges (1, 2, 251, 252), the daemon's far lead at 2 kHz (37), or any."""
    r = rng.random()
    return rng.choice([1, 2, 37, P.MAX_LEAD - 1, P.MAX_LEAD]) if r < 0.4 else rng.randint(1, P.MAX_LEAD)


def good_command_frame(rng: random.Random, sync: bool = True) -> bytearray:
    buf = bytearray(P.COMMAND_FRAME_LEN)
    c = [rng.uniform(-10.0, 10.0) for _ in range(4)]
    r = rng.random()
    if r < 0.1:                             # a version-1 frame (no look-ahead), still accepted
        n = P.encode_command_into(buf, rng.getrandbits(32), *c, flags=rng.getrandbits(2),
                                  wd_us=rng.getrandbits(16), sync=sync, version=1)
    elif r < 0.2:                           # a version-2 frame (lead 1), still accepted
        n = P.encode_command_into(buf, rng.getrandbits(32), *c, flags=rng.getrandbits(2),
                                  wd_us=rng.getrandbits(16), sync=sync, ahead=_rand_ahead(rng),
                                  rot=_rand_rot(rng), version=2)
    else:
        n = P.encode_command_into(buf, rng.getrandbits(32), *c, flags=rng.getrandbits(2),
                                  wd_us=rng.getrandbits(16), sync=sync, ahead=_rand_ahead(rng),
                                  rot=_rand_rot(rng), lead=_rand_lead(rng))
    return buf[:n]


def _rand_rot(rng: random.Random) -> float:
    """A valid rot: NaN (tach not locked), a cosine, or exactly +-1."""
    r = rng.random()
    return math.nan if r < 0.3 else rng.choice([1.0, -1.0]) if r < 0.4 else rng.uniform(-1.0, 1.0)


def _reseal(buf: bytearray, crc_start: int) -> None:
    """Recompute the CRC (last two bytes) over buf[crc_start:-2]."""
    struct.pack_into("<H", buf, len(buf) - 2, P.crc16_ccitt(bytes(buf[crc_start:-2])))


# Value fields (offsets relative to the byte after the sync word) and their limits, taken
# from docs/protocol.md independently of the decoder's code.
_SAMPLE_VOLT_OFFS = [14 + 4 * i for i in range(9)]          # sensor x4, control x4, tach
_SAMPLE_AGE_OFF = 14 + 36
_COMMAND_VOLT_OFFS = [6 + 4 * i for i in range(4)]
_COMMAND_LEAD_OFF = 23                                      # u8 lead - 1 (v3: <= 251; v1, v2: 0)
_COMMAND_AHEAD_OFFS = [26 + 2 * i for i in range(16)]       # versions 2, 3: int16, 0.5 mV
_COMMAND_ROT_OFF = 58                                       # versions 2, 3: f32, NaN or |rot| <= 1
_INTERESTING_LEAD_BYTE = [0, 1, 36, 250, 251, 252, 253, 254, 255]
_INTERESTING_ROT = [1.0, -1.0, 1.0000001, -1.0000001, 0.0, 2.0, math.nan, math.inf, -math.inf]
_I16 = struct.Struct("<h")
_INTERESTING_I16 = [-32768, -32767, -20001, -20000, 0, 1, 20000, 20001, 32767]


def _rand_i16_bits(rng: random.Random) -> bytes:
    if rng.random() < 0.5:
        return _I16.pack(rng.choice(_INTERESTING_I16))
    return rng.getrandbits(16).to_bytes(2, "little")


def _expect_values_ok(buf, base: int, kind: str) -> bool:
    """Independent oracle: are all value fields of this (CRC-valid) frame within limits?"""
    if kind == "sample":
        for off in _SAMPLE_VOLT_OFFS:
            v = _F32.unpack_from(buf, base + off)[0]
            if not (-P.SAMPLE_VOLT_LIMIT <= v <= P.SAMPLE_VOLT_LIMIT):
                return False
        age = _F32.unpack_from(buf, base + _SAMPLE_AGE_OFF)[0]
        return math.isnan(age) or 0.0 <= age <= P.EDGE_AGE_MAX_S
    for off in _COMMAND_VOLT_OFFS:
        v = _F32.unpack_from(buf, base + off)[0]
        if not (-P.COMMAND_VOLT_LIMIT <= v <= P.COMMAND_VOLT_LIMIT):
            return False
    lead_byte = buf[base + _COMMAND_LEAD_OFF]
    if lead_byte > (P.MAX_LEAD - 1 if buf[base] == 3 else 0):
        return False                        # v3: lead 1..252; v1, v2: the byte is reserved
    if buf[base] in (2, 3):                 # -32768 (no prediction) or |raw| <= 20000
        for off in _COMMAND_AHEAD_OFFS:
            r = _I16.unpack_from(buf, base + off)[0]
            if r != -32768 and not (-20000 <= r <= 20000):
                return False
        rot = _F32.unpack_from(buf, base + _COMMAND_ROT_OFF)[0]
        if not (math.isnan(rot) or -1.0 <= rot <= 1.0):
            return False
    return True


def _check_decoded_sample(out: np.ndarray) -> bool:
    vals = out[S.SENSOR:S.TACH + 1]
    if not np.all(np.isfinite(vals)) or np.any(np.abs(vals) > P.SAMPLE_VOLT_LIMIT):
        return False
    age = out[S.TACH_EDGE_AGE]
    return bool(np.isnan(age) or 0.0 <= age <= P.EDGE_AGE_MAX_S)


def _check_decoded_command(rec: np.ndarray) -> bool:
    c = rec[P.CMD_CORR:P.CMD_CORR + 4]
    a = rec[P.CMD_AHEAD:P.CMD_AHEAD + 16]
    rot = rec[P.CMD_ROT]
    ok_a = np.all(np.isnan(a) | (np.abs(a) <= P.COMMAND_VOLT_LIMIT))   # NaN = no prediction
    ok_r = bool(np.isnan(rot) or -1.0 <= rot <= 1.0)                   # NaN = unknown
    v, lead = rec[P.CMD_VERSION], rec[P.CMD_LEAD]
    ok_l = bool(lead == int(lead) and 1 <= lead <= P.MAX_LEAD and (v == 3 or lead == 1)
                and 0 <= rec[P.CMD_FLAGS] <= 0xFF)
    return bool(np.all(np.isfinite(c)) and np.all(np.abs(c) <= P.COMMAND_VOLT_LIMIT) and ok_a
                and ok_r and ok_l and v in (1, 2, 3)
                and (v != 1 or (np.all(np.isnan(a)) and np.isnan(rot))))


MUTATIONS = ("random", "bitflip", "burst", "truncate", "extend", "resealed", "header", "good")


def _mutate(rng: random.Random, frame: bytearray, crc_start: int, kind: str,
            pad_to: int = 0, how: str | None = None) -> tuple[str, bytearray]:
    """One mutated frame and the name of the mutation.

    ``pad_to`` (CAN): the frame is zero-padded to this length after the CRC-respecting
    mutations (the padding is outside the CRC); truncate/extend/random act on the padded
    data field."""
    how = how or rng.choice(MUTATIONS)
    buf = bytearray(frame)
    if pad_to and how in ("random", "truncate", "extend"):
        buf += bytes(pad_to - len(buf))
    L = len(buf)
    if how == "random":
        buf = bytearray(rng.getrandbits(8) for _ in range(rng.randrange(0, 2 * L)))
        if buf and rng.random() < 0.5:     # often start with the sync word (serial) to go deeper
            buf[0:2] = P.SYNC
    elif how == "bitflip":                 # 1..3 bits inside the CRC-covered bytes
        for bit in rng.sample(range(crc_start * 8, L * 8), rng.randint(1, 3)):
            buf[bit // 8] ^= 1 << (bit % 8)
    elif how == "burst":                   # a burst of <= 16 bits (first and last flipped)
        width = rng.randint(2, 16)
        start = rng.randrange(crc_start * 8, L * 8 - width + 1)
        buf[start // 8] ^= 1 << (start % 8)
        end = start + width - 1
        buf[end // 8] ^= 1 << (end % 8)
        for bit in range(start + 1, end):
            if rng.random() < 0.5:
                buf[bit // 8] ^= 1 << (bit % 8)
    elif how == "truncate":
        buf = buf[:rng.randrange(0, L)]
    elif how == "extend":
        buf += bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40)))
    elif how == "resealed":                # good CRC, random value fields
        offs = (_SAMPLE_VOLT_OFFS + [_SAMPLE_AGE_OFF]) if kind == "sample" else _COMMAND_VOLT_OFFS
        for off in offs:
            if rng.random() < 0.4:
                buf[crc_start + off:crc_start + off + 4] = _rand_f32_bits(rng)
        if kind == "command" and rng.random() < 0.4:     # the lead byte (reserved in v1, v2)
            o = crc_start + _COMMAND_LEAD_OFF
            buf[o] = (rng.choice(_INTERESTING_LEAD_BYTE) if rng.random() < 0.6
                      else rng.getrandbits(8))
        if kind == "command" and buf[crc_start] in (2, 3):
            for off in _COMMAND_AHEAD_OFFS:
                if rng.random() < 0.2:
                    buf[crc_start + off:crc_start + off + 2] = _rand_i16_bits(rng)
            if rng.random() < 0.4:
                o = crc_start + _COMMAND_ROT_OFF
                buf[o:o + 4] = (_F32.pack(rng.choice(_INTERESTING_ROT)) if rng.random() < 0.5
                                else _rand_f32_bits(rng))
        _reseal(buf, crc_start)
    elif how == "header":                  # good CRC, random version / type byte
        buf[crc_start + rng.randint(0, 1)] = rng.getrandbits(8)
        _reseal(buf, crc_start)
    if pad_to and how not in ("random", "truncate", "extend"):
        buf += bytes(pad_to - len(buf))
    return how, buf


def _as_input(rng: random.Random, buf: bytearray):
    r = rng.random()
    if r < 0.4:
        return bytes(buf)
    if r < 0.8:
        return buf
    return memoryview(buf)


def _fixed_decoder_target(kind: str, transport: str):
    """A per-input function for one fixed-size decoder."""
    sync = transport == "serial"
    crc_start = 2 if sync else 0
    make = good_sample_frame if kind == "sample" else good_command_frame
    if kind == "sample":
        decode = P.decode_sample_frame if sync else P.decode_sample_can
        new_out, check = S.new_sample, _check_decoded_sample
        can_len = P.CAN_SAMPLE_DLEN
    else:
        decode = P.decode_command_frame if sync else P.decode_command_can
        new_out, check = (lambda: np.zeros(P.COMMAND_REC_LEN)), _check_decoded_command
        can_len = P.CAN_COMMAND_DLEN
    out = new_out()
    sentinel = np.full(out.shape, -777.0)
    valid_codes = (P.OK,) + P.BAD_CODES

    def one(rng: random.Random, res: Result) -> None:
        frame = make(rng, sync=sync)
        pad_to = can_len
        if kind == "command" and frame[crc_start] == 1:
            pad_to = P.CAN_COMMAND_V1_DLEN          # a version-1 command is a 32-byte CAN field
        how, buf = _mutate(rng, frame, crc_start, kind, pad_to=0 if sync else pad_to)
        offset = pad = 0
        if sync and rng.random() < 0.2:                   # decode at an offset inside a buffer
            pad = rng.randrange(0, 8)
            buf = bytearray(rng.getrandbits(8) for _ in range(pad)) + buf
            offset = pad if rng.random() < 0.9 else rng.randrange(0, len(buf) + 4)
        aligned = offset == pad                           # the decoder looks at the frame itself
        data = _as_input(rng, buf)
        out[:] = sentinel
        t0 = _clock()
        try:
            st = decode(data, out, offset) if sync else decode(data, out)
        except Exception as exc:
            exc._input = bytes(buf)
            raise
        finally:
            res.parse_s += _clock() - t0
        res.kinds[f"{how}: {P.STATUS_NAMES[st] if 0 <= st < len(P.STATUS_NAMES) else st}"] += 1
        if st not in valid_codes:
            res.fail(f"status {st!r} is not OK or a BAD_* code", bytes(buf))
            return
        if st == P.OK:
            if not check(out):
                res.fail("OK frame put a non-finite/out-of-range value in the buffer", bytes(buf))
            if how in ("bitflip", "burst"):
                if (kind == "command" and sync and frame[crc_start] != 1
                        and out[P.CMD_VERSION] == 1):
                    res.kinds["documented: a v3/v2 frame read as its v1 head (1 in 65,536)"] += 1
                else:
                    res.fail(f"undetected corruption ({how})", bytes(buf))
        elif not np.array_equal(out, sentinel):
            res.fail(f"rejected frame ({P.STATUS_NAMES[st]}) wrote into the buffer", bytes(buf))
        if not aligned:
            return
        if how in ("good", "extend") and st != P.OK and (sync or how == "good"):
            res.fail(f"{how} frame rejected as {P.STATUS_NAMES[st]}", bytes(buf))
        if how == "resealed":
            expected = P.OK if _expect_values_ok(buf, pad + crc_start, kind) else P.BAD_VALUE
            if st != expected:
                res.fail(f"resealed frame: got {P.STATUS_NAMES[st]}, independent check says "
                         f"{P.STATUS_NAMES[expected]}", bytes(buf))
        if how == "truncate" and st != P.BAD_LENGTH:
            res.fail(f"truncated frame got {P.STATUS_NAMES[st]}, expected bad_length", bytes(buf))
        if not sync and how == "extend" and st != P.BAD_LENGTH:
            res.fail(f"over-long CAN data field got {P.STATUS_NAMES[st]}, expected bad_length",
                     bytes(buf))

    return one


def _stream_target(capacity: int = 4096):
    """A per-input function: one stream segment (good/damaged frame or garbage) per input."""
    parser = P.StreamParser("sample", capacity=capacity)
    out = S.new_sample()
    state = {"expect": [], "sent_good": 0, "got_good": 0, "lost": 0}
    seq_counter = [0]

    def drain(res: Result) -> None:
        while True:
            t0 = _clock()
            st = parser.next_into(out)
            res.parse_s += _clock() - t0
            if st == P.NEED_MORE:
                return
            res.kinds[f"stream: {P.STATUS_NAMES[st]}"] += 1
            if st == P.OK:
                if not _check_decoded_sample(out):
                    res.fail("stream OK frame with a non-finite/out-of-range value", b"")
                seq = int(out[S.SEQ])
                exp = state["expect"]
                if seq in exp:
                    k = exp.index(seq)
                    state["lost"] += k        # good frames before it never came out
                    del exp[:k + 1]
                    state["got_good"] += 1
                elif (1 << 31) <= seq < (1 << 31) + (1 << 30):
                    res.kinds["stream: ok (a damaged segment that is still a valid frame)"] += 1
                elif seq >= (1 << 31) + (1 << 30):
                    res.fail("stream: undetected corruption (bit errors or truncation)", b"")
                else:
                    res.fail(f"stream accepted a frame that was never sent (seq {seq})", b"")
            elif st not in P.BAD_CODES:
                res.fail(f"stream status {st!r} is not a BAD_* code", b"")

    def push(rng: random.Random, data: bytes, res: Result) -> None:
        i = 0
        while i < len(data):
            k = rng.randint(1, 97)
            piece = data[i:i + k]
            if rng.random() < 0.5:
                n = parser.feed(piece)
                if n != len(piece):
                    res.fail("stream feed dropped bytes with the buffer drained", piece)
            else:
                w = parser.writable()
                m = min(len(w), len(piece))
                w[:m] = piece[:m]
                parser.commit(m)
                if m != len(piece):
                    res.fail("stream writable() smaller than one piece after draining", piece)
            i += k
            drain(res)
            if parser.buffered > parser.capacity:
                res.fail("stream buffer beyond its capacity", b"")

    def one(rng: random.Random, res: Result) -> None:
        r = rng.random()
        if r < 0.45:                                          # a good frame
            s = _sample_values(rng)
            seq_counter[0] = (seq_counter[0] + 1) % (1 << 31)
            s[S.SEQ] = seq_counter[0]
            buf = bytearray(P.SAMPLE_FRAME_LEN)
            P.encode_sample_into(buf, s)
            state["expect"].append(seq_counter[0])
            state["sent_good"] += 1
            if rng.random() < 0.05:                           # duplicated on the wire
                buf = buf + buf
                state["expect"].append(seq_counter[0])
                state["sent_good"] += 1
            kind = "good"
        else:
            how = rng.choice(MUTATIONS)
            if how == "good":
                how = "truncate"
            # Mark the damaged frame's seq, so an OK frame is attributable:
            # [2**31, 2**31 + 2**30) may decode (extend, resealed, header),
            # [2**31 + 2**30, 2**32) must never (bit errors, bursts, truncation).
            may_decode = how in ("extend", "resealed", "header")
            mark = (1 << 31) | (0 if may_decode else 1 << 30) | rng.getrandbits(30)
            how, buf = _mutate(rng, good_sample_frame(rng, seq=mark), 2, "sample", how=how)
            kind = how
        res.kinds[f"segment: {kind}"] += 1
        push(rng, bytes(buf), res)

    def finish(res: Result) -> None:
        drain(res)
        # What may legitimately still be pending: frames whose bytes are not all in yet.
        pending = len(state["expect"])
        lost = state["lost"]
        res.note = (f"good frames sent {state['sent_good']}, decoded {state['got_good']}, "
                    f"lost {lost}, still buffered at the end {pending}; "
                    f"bytes in {parser.bytes_in}, skipped {parser.bytes_skipped}")
        if lost:
            res.failures["good frames lost in damage"] += lost

    one.finish = finish
    return one


# ------------------------------------------------------------------------------------------
# control protocol requests
# ------------------------------------------------------------------------------------------

_FIELDS = ("key", "value", "axis", "axes", "rate_hz", "action", "path", "seconds")
_KEYS = ("mu", "leakage", "clamp", "clamp_v", "reference", "harmonics", "error", "slew_v_per_s",
         "enabled", "")
_STRINGS = ("1x", "1y", "2x", "2y", "all", "ALL", " 1x ", "3z", "", "start", "stop", "status",
            "../etc/passwd", "/var/lib/ambd/run.csv", "run.csv", "a\x00b", "µ", "\u2028",
            "\ud800", "x" * 300, "NaN", "Infinity")


def _rand_value(rng: random.Random, depth: int = 0):
    r = rng.random()
    if r < 0.15:
        return rng.choice([None, True, False])
    if r < 0.35:
        return rng.choice([0, 1, -1, 2 ** 31, 2 ** 64, -(2 ** 63), rng.randint(-10 ** 6, 10 ** 6)])
    if r < 0.55:
        return rng.choice([0.0, 0.02, -0.5, 1e308, -1e-320, 5e-324, rng.uniform(-1e3, 1e3),
                           math.nan, math.inf, -math.inf])
    if r < 0.8:
        return rng.choice(_STRINGS)
    if depth > 3:
        return None
    if r < 0.9:
        return [_rand_value(rng, depth + 1) for _ in range(rng.randint(0, 5))]
    return {rng.choice(_FIELDS + ("x", "id", "cmd")): _rand_value(rng, depth + 1)
            for _ in range(rng.randint(0, 4))}


def _rand_request_obj(rng: random.Random) -> dict:
    obj: dict = {}
    if rng.random() < 0.9:
        obj["id"] = (rng.choice([rng.randint(0, 10 ** 9), "req-7", None, 1.5, "é"])
                     if rng.random() < 0.85 else
                     rng.choice([True, [1], {"a": 1}, "i" * 300, math.nan, -0.0, 10 ** 30]))
    if rng.random() < 0.95:
        obj["cmd"] = (rng.choice(C.COMMANDS) if rng.random() < 0.8
                      else rng.choice(["STATUS", "stat", "", 7, None, "set ", "shutdown"]))
    cmd = obj.get("cmd")
    # mostly the right fields for the command, with plausible values; sometimes wrong ones
    if cmd == "set" or rng.random() < 0.2:
        obj["key"] = rng.choice(_KEYS) if rng.random() < 0.8 else _rand_value(rng)
        obj["value"] = (rng.uniform(-0.1, 0.3) if rng.random() < 0.5 else _rand_value(rng))
    if cmd in ("set", "get", "enable", "disable", "reset") or rng.random() < 0.1:
        r = rng.random()
        if r < 0.4:
            obj["axis"] = rng.choice(_STRINGS[:8]) if rng.random() < 0.8 else _rand_value(rng)
        elif r < 0.8:
            obj["axes"] = ([rng.choice(_STRINGS[:8]) for _ in range(rng.randint(0, 5))]
                           if rng.random() < 0.8 else _rand_value(rng))
    if cmd == "subscribe" or rng.random() < 0.05:
        obj["rate_hz"] = rng.choice([10, 0, -1, 1e9, "10", math.inf, 99999.9, None])
    if cmd == "record" or rng.random() < 0.05:
        obj["action"] = rng.choice(["start", "stop", "status", "pause", None, 1])
        if rng.random() < 0.7:
            obj["path"] = rng.choice(_STRINGS[8:16]) if rng.random() < 0.8 else _rand_value(rng)
        if rng.random() < 0.5:
            obj["seconds"] = rng.choice([10, 0.5, 0, -3, math.nan, "5", None])
        if rng.random() < 0.2:
            obj["mkdir"] = rng.choice([True, False, "yes", 1, None])
    if rng.random() < 0.1:
        obj[rng.choice(["extra", "mu", "Cmd", "id "])] = _rand_value(rng)
    return obj


def _rand_request_line(rng: random.Random) -> tuple[str, bytes]:
    r = rng.random()
    if r < 0.55:
        text = json.dumps(_rand_request_obj(rng), allow_nan=True, ensure_ascii=rng.random() < 0.5)
        return "request", text.encode("utf-8", "surrogatepass")
    if r < 0.8:                                              # textual mutation of a request
        text = json.dumps(_rand_request_obj(rng), allow_nan=True)
        chars = list(text)
        for _ in range(rng.randint(1, 4)):
            op = rng.random()
            pos = rng.randrange(0, len(chars) + 1)
            if op < 0.3 and chars:
                del chars[min(pos, len(chars) - 1)]
            elif op < 0.6:
                chars.insert(pos, rng.choice('{}[]",:0123456789eE.-+ \\ntfn\x00\u00e9'))
            elif op < 0.8:
                chars = chars[:pos]
            else:
                chars[pos:pos] = chars[rng.randrange(0, len(chars) + 1):][:20]
        return "mutated", "".join(chars).encode("utf-8", "surrogatepass")
    if r < 0.88:                                             # raw bytes (often invalid UTF-8)
        return "bytes", bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200)))
    if r < 0.93:                                             # deep nesting
        depth = rng.choice([10, 100, 1000, 5000, 50000])
        inner = "[" * depth + "]" * depth
        if rng.random() < 0.5:
            return "deep", ('{"id":1,"cmd":"set","key":"mu","value":' + inner + "}").encode()
        return "deep", inner.encode()
    if r < 0.97:                                             # huge numbers and tokens
        big = rng.choice(["9" * 5000, "1e99999", "-1e-99999", "NaN", "Infinity", "-Infinity",
                          "1" * 4300, "0." + "1" * 5000])
        return "numbers", ('{"id":' + big + ',"cmd":"set","key":"mu","value":' + big + "}"
                           ).encode()
    # long lines up to the server's default max_line (64 KiB), the longest it passes on
    n = rng.choice([1000, 20000, 65000])
    return "long", ('{"id":"' + "a" * n + '","cmd":"status"}').encode()


_KIND_PATTERNS = [
    (re.compile(r"^malformed JSON"), "malformed JSON"),
    (re.compile(r"not valid UTF-8"), "not UTF-8"),
    (re.compile(r"nests too deeply"), "nests too deeply"),
    (re.compile(r"not valid JSON \(values must be finite"), "NaN/Infinity token"),
    (re.compile(r"must be finite"), "non-finite value"),
    (re.compile(r"^request must be a JSON object"), "not an object"),
    (re.compile(r"^id "), "bad id"),
    (re.compile(r"^request needs cmd"), "missing cmd"),
    (re.compile(r"^unknown command"), "unknown command"),
    (re.compile(r"^unknown field"), "unknown field"),
    (re.compile(r"axis|axes"), "bad axis"),
    (re.compile(r"^set needs key|^key must"), "bad key"),
    (re.compile(r"needs a value"), "missing value"),
    (re.compile(r"^record"), "bad record"),
    (re.compile(r"^seconds|^rate_hz"), "bad number"),
]


def _error_kind(message: str) -> str:
    for pat, kind in _KIND_PATTERNS:
        if pat.search(message):
            return kind
    return "other: " + " ".join(message.split()[:3])


def _control_target():
    def one(rng: random.Random, res: Result) -> None:
        how, line = _rand_request_line(rng)
        t0 = _clock()
        try:
            req = C.parse_request(line)
        except C.RequestError as exc:
            res.parse_s += _clock() - t0
            msg = exc.message
            if not isinstance(msg, str) or not msg.strip():
                res.fail("RequestError without a message", line)
                return
            res.kinds[f"error: {_error_kind(msg)}"] += 1
            try:
                wire = C.encode(C.error_reply(exc.id, msg))
            except Exception as e2:
                res.fail(f"error reply does not encode: {type(e2).__name__}", line)
                return
            if wire.count(b"\n") != 1 or not wire.endswith(b"\n"):
                res.fail("error reply is not exactly one line", line)
            if len(msg) > 2000:
                res.fail(f"error message of {len(msg)} chars (echoes the input?)", line)
            return
        except Exception as exc:
            exc._input = line
            raise
        res.parse_s += _clock() - t0
        res.kinds[f"ok: {req.cmd}"] += 1
        if req.cmd not in C.COMMANDS or not isinstance(req.args, dict):
            res.fail(f"accepted request with cmd {req.cmd!r} / args {type(req.args)}", line)
        try:
            wire = C.encode(C.ok_reply(req.id, req.args))
        except Exception as e2:
            res.fail(f"ok reply does not encode: {type(e2).__name__}", line)
            return
        if wire.count(b"\n") != 1:
            res.fail("ok reply is not exactly one line", line)

    return one


class _FuzzAPI:
    """A ControlAPI that answers everything at once (the server's framing is under test)."""

    def status(self):
        return {"state": "running"}

    def get(self, key, axis):
        return {"key": key, "axis": axis, "value": 0.01}

    def set(self, key, value, axes, peer):
        return {"key": key, "axes": {}}

    def enable(self, axes, peer):
        return {"axes": axes}

    disable = reset = enable

    def identify(self, peer):
        return {"identified": False}

    def subscribe(self, rate_hz):
        from daemon.errors import ControlError
        raise ControlError("subscribe is not part of this fuzz run")

    def record(self, action, path, seconds, peer, mkdir=False, overwrite=False):
        return {"action": action}

    def version(self):
        return {"version": "fuzz"}


def _control_server_target(batch: int = 32):
    """Request lines through a live ControlServer on a Unix socket, pipelined ``batch`` at a
    time; each line must get exactly one reply, in order, with the id the parser reads."""
    import socket as _socket
    import tempfile

    d = tempfile.mkdtemp(prefix="ambfz", dir="/tmp")
    path = os.path.join(d, "control.sock")
    server = C.ControlServer(_FuzzAPI(), path, mode=0o600)
    server.start()
    state: dict = {}

    def connect() -> None:
        if state:
            state["rfile"].close()
            state["conn"].close()
        conn = _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM)
        conn.connect(path)
        conn.settimeout(30.0)
        state.update(conn=conn, rfile=conn.makefile("rb"))

    connect()
    pending: list[bytes] = []

    def expected(line: bytes):
        try:
            req = C.parse_request(line)
        except C.RequestError as exc:
            return False, exc.id, None
        return True, req.id, req.cmd

    def flush(res: Result) -> None:
        conn, rfile = state["conn"], state["rfile"]
        batch_lines = list(pending)
        pending.clear()
        try:
            conn.sendall(b"".join(ln + b"\n" for ln in batch_lines))
        except OSError as exc:
            res.fail(f"server dropped the connection ({type(exc).__name__})", batch_lines[0])
            connect()
            return
        for line in batch_lines:
            raw = rfile.readline()
            if not raw.endswith(b"\n"):
                res.fail("server closed the connection or sent a partial reply", line)
                connect()
                return
            try:
                reply = json.loads(raw)
            except ValueError:
                res.fail("reply is not JSON", raw)
                continue
            ok_exp, id_exp, cmd = expected(line)
            if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
                res.fail("reply without a boolean ok", raw)
                continue
            if reply["ok"] is False and not (isinstance(reply.get("error"), str)
                                             and reply["error"].strip()):
                res.fail("error reply without an error message", raw)
            if reply.get("id") != id_exp:
                res.fail(f"reply id {reply.get('id')!r} != request id {id_exp!r} (out of order?)",
                         line)
            if cmd not in ("subscribe", "unsubscribe") and reply["ok"] is not ok_exp:
                res.fail(f"reply ok={reply['ok']} but the parser says {ok_exp}", line)
            res.kinds[f"reply: {'ok' if reply['ok'] else 'error'}"] += 1

    def one(rng: random.Random, res: Result) -> None:
        while True:
            how, line = _rand_request_line(rng)
            line = line.replace(b"\n", b" ")
            if line.strip() and len(line) <= server.max_line:   # over-long: see finish()
                break
        res.kinds[f"input: {how}"] += 1
        pending.append(line)
        if len(pending) >= batch:
            t0 = _clock()
            try:
                flush(res)
            finally:
                res.parse_s += _clock() - t0

    def finish(res: Result) -> None:
        try:
            if pending:
                flush(res)
            # still healthy: a fresh client is answered, and an over-long line gets its error
            with _socket.socket(_socket.AF_UNIX, _socket.SOCK_STREAM) as c2:
                c2.connect(path)
                c2.settimeout(10.0)
                f2 = c2.makefile("rb")
                c2.sendall(b'{"id": "after", "cmd": "status"}\n')
                if json.loads(f2.readline()).get("id") != "after":
                    res.fail("server does not answer a fresh client after the fuzz", b"")
                c2.sendall(b"x" * (server.max_line + 10) + b"\n")
                last = json.loads(f2.readline())
                if last.get("ok") is not False or "longer than" not in last.get("error", ""):
                    res.fail("over-long line did not get its error", b"")
            res.note = f"server stats {server.stats}"
        finally:
            state["rfile"].close()
            state["conn"].close()
            server.stop()
            shutil.rmtree(d, ignore_errors=True)

    one.finish = finish
    return one


# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------

def _mb(n: int) -> str:
    return f"{n / 2 ** 20:.1f}"


def _summarise_kinds(kinds: Counter, limit: int = 12) -> str:
    items = [(k, v) for k, v in kinds.most_common() if v]
    shown = ", ".join(f"{k} {v}" for k, v in items[:limit])
    if len(items) > limit:
        shown += f", … ({len(items) - limit} more kinds)"
    return shown


def run(quick: bool = False, n: int | None = None, seed: int = 20261214) -> str:
    n = n or (N_QUICK if quick else N_FULL)
    rng = random.Random(seed)
    peak_before = peak_rss_bytes()
    targets = [
        ("decode_sample_frame (serial)", _fixed_decoder_target("sample", "serial")),
        ("decode_command_frame (serial)", _fixed_decoder_target("command", "serial")),
        ("decode_sample_can", _fixed_decoder_target("sample", "can")),
        ("decode_command_can", _fixed_decoder_target("command", "can")),
        ("StreamParser (serial stream)", _stream_target()),
        ("control parse_request", _control_target()),
        ("control server (live socket)", _control_server_target),
    ]
    results = []
    for name, one in targets:
        seed_i = rng.getrandbits(64)
        if name.startswith("control server"):
            one = one()                      # starts the server only when its turn comes
        res = _run_target(name, n, one, random.Random(seed_i))
        fin = getattr(one, "finish", None)
        if fin:
            fin(res)
        results.append(res)
    peak_after = peak_rss_bytes()

    total_fail = sum(sum(r.failures.values()) for r in results)
    lines = [
        "## Fuzz: wire-frame parsers and control requests (`bench/bench_fuzz.py`)",
        "",
        f"Seeded structure-aware random inputs (seed {seed}), {n:,} per target, each checked "
        "against an oracle (see the module docstring): decoders return OK or a BAD_* code, "
        "corruption of ≤3 bits or a ≤16-bit burst is always caught, CRC-valid frames are "
        "accepted exactly when an independent range check says so, no NaN/out-of-range value "
        "reaches the sample buffer, the stream parser loses and invents no good frame, every "
        "bad request gets a RequestError whose reply is one line, and the live control server "
        "answers every line once, in order, with the parser's id and verdict.",
        "",
        "`inputs/s` includes generating and checking each input; `parser µs/input` is the "
        "time inside the parser alone (for the stream: all `next_into` calls per segment). "
        "`slowest input` is wall time on a shared machine (scheduling noise included).",
        "",
        "| target | inputs | inputs/s | parser µs/input | slowest input (µs) | failures | "
        "RSS at 10 % → end (MiB) |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        rate = r.inputs / r.seconds if r.seconds else float("nan")
        per = r.parse_s / r.inputs * 1e6 if r.inputs else float("nan")
        lines.append(f"| {r.name} | {r.inputs:,} | {rate:,.0f} | {per:.2f} | "
                     f"{r.slowest_us:,.0f} | {sum(r.failures.values())} | "
                     f"{_mb(r.rss_10)} → {_mb(r.rss_end)} |")
    lines += ["", f"Peak RSS of the process: {_mb(peak_before)} MiB before, "
              f"{_mb(peak_after)} MiB after all targets.", ""]
    lines.append("Results by kind (mutation: status, or error kind):")
    lines.append("")
    for r in results:
        lines.append(f"- **{r.name}**: {_summarise_kinds(r.kinds)}")
        if r.note:
            lines.append(f"  - {r.note}")
        if r.failures:
            lines.append(f"  - FAILURES: {dict(r.failures)}")
            for ex in r.examples:
                lines.append(f"    - `{ex}`")
    lines.append("")
    lines.append(f"**Total failures (crashes, hangs, wrong answers): {total_fail}**"
                 + ("" if total_fail == 0 else " — FAILED"))
    lines.append("")
    lines.append(f"Reproduce: `python -m bench.bench_fuzz --n {n} --seed {seed}`")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_fuzz",
                                 description="fuzz the frame parsers and the control protocol")
    ap.add_argument("--quick", action="store_true", help=f"{N_QUICK:,} inputs per target")
    ap.add_argument("--n", type=int, default=None, help="inputs per target (overrides --quick)")
    ap.add_argument("--seed", type=int, default=20261214)
    args = ap.parse_args(argv)
    if args.n is not None and args.n < 1:
        ap.error(f"--n {args.n}: expected a positive number of inputs")
    text = run(quick=args.quick, n=args.n, seed=args.seed)
    print(text)
    return 0 if "**Total failures (crashes, hangs, wrong answers): 0**" in text else 1


if __name__ == "__main__":
    sys.exit(main())
