"""Structure-aware fuzz inputs and targets for the wire parsers (part of ``bench/bench_fuzz.py``).

Good sample and command frames from random values (interesting float32 bit patterns, leads,
rotations), the mutations (random, bit flips, bursts, truncation, extension, a resealed CRC,
header damage, good), and the targets: the fixed-length decoders (serial and CAN FD, sample and
command) and the serial ``StreamParser``; each checks that a decoded frame's values are in the
protocol's ranges and that a bad frame writes nothing.  ``tests/unit/firmware/test_firmware_fuzz.py`` feeds the
same inputs to the C parsers."""

from __future__ import annotations

import math
import random
import struct

import numpy as np

from bench.fuzz_harness import Result, _clock
from drivers import protocol as P
from drivers import sample as S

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


