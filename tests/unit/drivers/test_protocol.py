"""Wire protocol: CRC, frame round trips (command v3 with the look-ahead and its lead, v2 and v1
still decoded), the stream parser under garbage, the board watchdog, its prediction queue and
the per-period flags, and the DBC file."""

from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers import protocol as P
from drivers import sample as S

DBC = Path(__file__).resolve().parents[3] / "drivers" / "ambalance.dbc"

volts = st.floats(-P.SAMPLE_VOLT_LIMIT, P.SAMPLE_VOLT_LIMIT, allow_nan=False, width=32)
corr = st.floats(-P.COMMAND_VOLT_LIMIT, P.COMMAND_VOLT_LIMIT, allow_nan=False, width=32)
rots = st.one_of(st.just(math.nan), st.floats(-1.0, 1.0, width=32))
ROT_200HZ = math.cos(2 * math.pi * 200 / 2000)     # 12,000 rpm at 2 kHz


def make_sample(seq=1, t=0.5, sensors=(0.1, -0.2, 0.3, -0.4), control=(1.0, -1.0, 0.5, -0.5),
                tach=5.0, age=1e-3, edges=3, flags=1):
    s = S.new_sample()
    s[S.SEQ] = seq
    s[S.T] = t
    s[S.SENSOR:S.SENSOR + 4] = sensors
    s[S.CONTROL:S.CONTROL + 4] = control
    s[S.TACH] = tach
    s[S.TACH_EDGE_AGE] = age
    s[S.TACH_EDGES] = edges
    s[S.FLAGS] = flags
    return s


def frame(s) -> bytes:
    b = bytearray(P.SAMPLE_FRAME_LEN)
    P.encode_sample_into(b, s)
    return bytes(b)


def test_crc_check_value_table_and_fast_agree():
    assert P.crc16_ccitt(b"123456789") == P.CRC16_CHECK == 0x29B1
    assert P.crc16_fast(b"123456789", 0, 9) == 0x29B1
    rng = random.Random(1)
    for n in (0, 1, 2, 61, 200):
        data = bytes(rng.randrange(256) for _ in range(n))
        assert P.crc16_ccitt(data) == P.crc16_fast(data, 0, n)


def test_layout_sizes_match_the_doc():
    assert P.SAMPLE_FRAME_LEN == 62 and P.COMMAND_FRAME_LEN == 66 and P.COMMAND_V1_FRAME_LEN == 30
    assert P.SAMPLE_FRAME_LEN - 2 <= P.CAN_SAMPLE_DLEN and P.COMMAND_FRAME_LEN - 2 == P.CAN_COMMAND_DLEN
    assert P.CAN_COMMAND_DLEN == 64 and P.CAN_COMMAND_V1_DLEN == 32
    assert S.AHEAD == 4 and S.new_ahead().shape == (4, 4) and np.all(np.isnan(S.new_ahead()))
    assert P.CMD_ROT == P.CMD_AHEAD + 16 and P.CMD_LEAD == P.CMD_ROT + 1
    assert P.COMMAND_REC_LEN == P.CMD_LEAD + 1 == 26
    assert P.COMMAND_VERSION == 3 and P.MAX_LEAD == 252 and P.QLEN == 256
    assert P.MAX_LEAD + S.AHEAD - 1 == P.QLEN - 1      # the farthest row still fits the queue
    assert (S.FLAG_BRIDGED, S.FLAG_UNBRIDGED) == (4, 8)
    bits = (S.FLAG_WATCHDOG_ARMED, S.FLAG_WATCHDOG_TRIPPED, S.FLAG_BRIDGED, S.FLAG_UNBRIDGED,
            S.FLAG_PID_OFF_1X)
    assert len({b for b in bits}) == 5 and all(b & (b - 1) == 0 for b in bits)


def test_worked_example_in_docs_is_what_the_encoder_produces():
    """docs/protocol.md prints this frame; keep the two identical."""
    s = make_sample(seq=7, t=0.0035, sensors=(0.1, -0.2, 0.3, -0.4), control=(1, 2, 3, 4),
                    tach=5.0, age=0.001, edges=3, flags=1)
    hexed = frame(s).hex(" ")
    doc = (Path(__file__).resolve().parents[3] / "docs" / "protocol.md").read_text().replace("\n", " ")
    assert hexed in doc
    a = S.new_ahead()
    a[0] = (0.4, -0.3, 0.0, 0.0)
    a[1] = (0.25, -0.35, 0.0, 0.0)
    c = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(c, 7, 0.5, -0.25, 0.0, 0.0, P.CMD_ARM, 50000, ahead=a, rot=ROT_200HZ)
    assert c.hex(" ") in doc
    assert struct.pack("<f", ROT_200HZ).hex(" ") == "bd 1b 4f 3f" and "`bd 1b 4f 3f`" in doc
    # the next tick's far rows: lead 37, rows for the periods of samples 45..48
    far = S.new_ahead()
    far[0] = (0.125, -0.5, 0.0, 0.0)
    far[1] = (0.0625, -0.4375, 0.0, 0.0)
    f = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(f, 8, 0.4, -0.3, 0.0, 0.0, ahead=far, rot=ROT_200HZ, lead=37)
    assert f.hex(" ") in doc and f[24:26] == b"\x00\x24"      # flags 0, lead - 1 = 36
    v2 = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(v2, 7, 0.5, -0.25, 0.0, 0.0, P.CMD_ARM, 50000, ahead=a, rot=ROT_200HZ,
                          version=2)
    assert v2.hex(" ") in doc
    v1 = bytearray(P.COMMAND_V1_FRAME_LEN)
    P.encode_command_into(v1, 7, 0.5, -0.25, 0.0, 0.0, P.CMD_ARM, 50000, version=1)
    assert v1.hex(" ") in doc
    assert f"CRC 0x{P.crc16_ccitt(frame(s)[2:60]):04X}" in doc
    for frm in (c, f, v2):
        assert f"CRC 0x{P.crc16_ccitt(frm[2:64]):04X}" in doc
    assert f"CRC 0x{P.crc16_ccitt(v1[2:28]):04X}" in doc
    assert [P.ahead_to_raw(v) for v in (0.125, -0.5, 0.0625, -0.4375)] == [250, -1000, 125, -875]
    # the raw values the doc spells out
    assert [P.ahead_to_raw(v) for v in (0.4, -0.3, 0.25, -0.35)] == [800, -600, 500, -700]
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_frame(c, rec) == P.OK
    np.testing.assert_allclose(rec[P.CMD_AHEAD:P.CMD_AHEAD + 8], [0.4, -0.3, 0, 0, 0.25, -0.35, 0, 0])
    assert np.all(np.isnan(rec[P.CMD_AHEAD + 8:P.CMD_ROT]))
    assert rec[P.CMD_ROT] == pytest.approx(ROT_200HZ, abs=1e-7)
    assert rec[P.CMD_LEAD] == 1 and rec[P.CMD_VERSION] == 3 and rec[P.CMD_FLAGS] == P.CMD_ARM
    assert P.decode_command_frame(f, rec) == P.OK and rec[P.CMD_LEAD] == 37 and rec[P.CMD_FLAGS] == 0
    assert P.decode_command_frame(v2, rec) == P.OK and rec[P.CMD_LEAD] == 1 and rec[P.CMD_VERSION] == 2


@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, 2**32 - 1), t_ns=st.integers(0, 2**53), s=st.lists(volts, min_size=4, max_size=4),
       c=st.lists(volts, min_size=4, max_size=4), tach=volts,
       age=st.one_of(st.just(math.nan), st.floats(0.0, P.EDGE_AGE_MAX_S, width=32)),
       edges=st.integers(0, 0xFFFF), flags=st.integers(0, 0xFFFF))
def test_sample_round_trip_serial_and_can(seq, t_ns, s, c, tach, age, edges, flags):
    src = make_sample(seq, t_ns * 1e-9, s, c, tach, age, edges, flags)
    out = S.new_sample()
    assert P.decode_sample_frame(frame(src), out) == P.OK
    can = bytearray(P.CAN_SAMPLE_DLEN)
    P.encode_sample_into(can, src, sync=False)
    out2 = S.new_sample()
    assert P.decode_sample_can(can, out2) == P.OK
    for o in (out, out2):
        assert o[S.SEQ] == seq
        assert abs(o[S.T] - src[S.T]) <= 1e-9 * max(1.0, src[S.T])
        np.testing.assert_array_equal(o[S.SENSOR:S.SENSOR + 4], s)   # float32 values: exact
        np.testing.assert_array_equal(o[S.CONTROL:S.CONTROL + 4], c)
        assert o[S.TACH] == tach and o[S.TACH_EDGES] == edges and o[S.FLAGS] == flags
        assert (math.isnan(age) and math.isnan(o[S.TACH_EDGE_AGE])) or o[S.TACH_EDGE_AGE] == age


# look-ahead values: anything, including NaN / inf (-> no prediction) and beyond +-10 V (clamped)
ahead_v = st.one_of(st.just(math.nan), st.just(math.inf), st.just(-math.inf),
                    st.floats(-10.0, 10.0), st.floats(-1e6, 1e6, allow_nan=False),
                    st.integers(-20000, 20000).map(lambda r: r * 0.0005))


def expected_ahead(v: float) -> float:
    """Independent of the codec: what the board gets for a look-ahead value sent as v."""
    if not math.isfinite(v):
        return math.nan
    v = min(max(v, -10.0), 10.0)
    q = v / 0.0005
    return round(q) * 0.0005


leads = st.one_of(st.sampled_from([1, 2, 37, P.MAX_LEAD]), st.integers(1, P.MAX_LEAD))


@settings(max_examples=200, deadline=None)
@given(seq=st.integers(0, 2**32 - 1), c=st.lists(corr, min_size=4, max_size=4),
       flags=st.integers(0, 0xFF), wd=st.integers(0, 0xFFFF),
       ahead=st.one_of(st.none(), st.lists(ahead_v, min_size=16, max_size=16)), rot=rots,
       lead=leads)
def test_command_round_trip_serial_and_can(seq, c, flags, wd, ahead, rot, lead):
    a = None if ahead is None else np.array(ahead).reshape(S.AHEAD, S.N_AXES)
    b = bytearray(P.COMMAND_FRAME_LEN)
    assert P.encode_command_into(b, seq, *c, flags, wd, ahead=a, rot=rot, lead=lead) == 66
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_frame(b, rec) == P.OK
    cb = bytearray(P.CAN_COMMAND_DLEN)
    assert P.encode_command_into(cb, seq, *c, flags, wd, sync=False, ahead=a, rot=rot,
                                 lead=lead) == 64
    rec2 = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_can(cb, rec2) == P.OK
    rec3 = np.zeros(P.COMMAND_REC_LEN)
    p = P.StreamParser("command")
    p.feed(bytes(b))
    assert p.next_into(rec3) == P.OK
    want = np.full(16, np.nan) if ahead is None else np.array([expected_ahead(v) for v in ahead])
    assert b[2] == 3 and b[24] == flags and b[25] == lead - 1      # the flags field's two bytes
    for r in (rec, rec2, rec3):
        assert r[P.CMD_SEQ] == seq and r[P.CMD_FLAGS] == flags and r[P.CMD_WD_US] == wd
        assert r[P.CMD_VERSION] == 3 and r[P.CMD_LEAD] == lead
        assert (math.isnan(rot) and math.isnan(r[P.CMD_ROT])) or r[P.CMD_ROT] == rot   # f32: exact
        np.testing.assert_array_equal(r[P.CMD_CORR:P.CMD_CORR + 4], c)
        got = r[P.CMD_AHEAD:P.CMD_AHEAD + 16]
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_allclose(got[~np.isnan(got)], want[~np.isnan(want)], rtol=0, atol=1e-12)
        assert np.all(np.abs(got[~np.isnan(got)]) <= 10.0)
    # the no-prediction sentinel on the wire is -32768 exactly
    raws = struct.unpack_from("<16h", b, 28)
    for v, raw in zip(ahead if ahead is not None else [math.nan] * 16, raws):
        assert (raw == -32768) == (not math.isfinite(v))


@settings(max_examples=200, deadline=None)
@given(vals=st.lists(ahead_v, min_size=16, max_size=16))
def test_ahead_kernels_equal_the_naive_per_value_versions(vals):
    """The jitted hot-path kernels (drivers' write/_send) against the plain per-value rules."""
    a = np.array(vals, dtype=np.float64).reshape(S.AHEAD, S.N_AXES)
    raw = np.zeros(16, np.int16)
    P.ahead_to_raw_into(a, raw)
    assert raw.tolist() == [P.ahead_to_raw(v) for v in vals]
    dst, counts = S.new_ahead(), np.zeros(2, np.int64)
    P.ahead_clean_into(a, dst, counts)
    want = [math.nan if not math.isfinite(v) else min(max(v, -10.0), 10.0) for v in vals]
    np.testing.assert_array_equal(dst.reshape(-1), want)
    assert counts[0] == sum(1 for v in vals if math.isinf(v))
    assert counts[1] == sum(1 for v in vals if math.isfinite(v) and abs(v) > 10.0)
    # the raw fast path of the encoder writes the same frame as the generic one
    b1, b2 = bytearray(P.COMMAND_FRAME_LEN), bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(b1, 3, 0.5, 0, 0, 0, ahead=a)
    P.encode_command_into(b2, 3, 0.5, 0, 0, 0, ahead_raw=raw)
    assert b1 == b2
    with pytest.raises(ValueError, match="int16"):
        P.encode_command_into(b2, 3, 0.5, 0, 0, 0, ahead_raw=raw.astype(np.int32))


def test_ahead_quantisation_is_half_a_millivolt():
    b = bytearray(P.COMMAND_FRAME_LEN)
    rec = np.zeros(P.COMMAND_REC_LEN)
    rng = np.random.default_rng(3)
    vals = rng.uniform(-10, 10, size=(S.AHEAD, S.N_AXES))
    P.encode_command_into(b, 1, 0, 0, 0, 0, ahead=vals)
    assert P.decode_command_frame(b, rec) == P.OK
    err = np.abs(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD].reshape(4, 4) - vals)
    assert err.max() <= 0.00025 + 1e-12 and err.max() > 1e-5   # rounded to the LSB, not exact


def test_ahead_wrong_shape_is_a_clear_error():
    b = bytearray(P.COMMAND_FRAME_LEN)
    with pytest.raises(ValueError, match="16"):
        P.encode_command_into(b, 1, 0, 0, 0, 0, ahead=np.zeros(5))
    with pytest.raises(ValueError, match="version-1"):
        P.encode_command_into(b, 1, 0, 0, 0, 0, ahead=np.zeros((4, 4)), version=1)
    with pytest.raises(ValueError, match="version=4"):
        P.encode_command_into(b, 1, 0, 0, 0, 0, version=4)


@pytest.mark.parametrize("lead", [1, 2, 37, 252])
def test_v3_lead_round_trip_on_every_decoder(lead):
    """The lead travels as lead - 1 in the flags field's high byte; ARM/DISARM stay in the low
    byte; serial, CAN and the stream parser all give it back."""
    a = S.new_ahead()
    a[3] = (1.0, -1.0, 0.5, -0.5)
    for flags in (0, P.CMD_ARM, P.CMD_DISARM):
        b = bytearray(P.COMMAND_FRAME_LEN)
        P.encode_command_into(b, 2**32 - 3, 0.25, 0, 0, 0, flags, 0, ahead=a, lead=lead)
        assert struct.unpack_from("<H", b, 24)[0] == flags | ((lead - 1) << 8)
        cb = bytearray(P.CAN_COMMAND_DLEN)
        P.encode_command_into(cb, 2**32 - 3, 0.25, 0, 0, 0, flags, 0, ahead=a, lead=lead, sync=False)
        recs = [np.zeros(P.COMMAND_REC_LEN) for _ in range(3)]
        assert P.decode_command_frame(b, recs[0]) == P.OK
        assert P.decode_command_can(cb, recs[1]) == P.OK
        p = P.StreamParser("command")
        p.feed(bytes(b))
        assert p.next_into(recs[2]) == P.OK
        for r in recs:
            assert r[P.CMD_LEAD] == lead and r[P.CMD_FLAGS] == flags and r[P.CMD_VERSION] == 3
            assert r[P.CMD_SEQ] == 2**32 - 3 and r[P.CMD_AHEAD + 12] == 1.0


def test_encoder_refuses_a_lead_it_cannot_send():
    b = bytearray(P.COMMAND_FRAME_LEN)
    for bad in (0, 253, -1, 1.5, math.nan):
        with pytest.raises(ValueError, match="lead="):
            P.encode_command_into(b, 1, 0, 0, 0, 0, lead=bad)
    with pytest.raises(ValueError, match="flags=256"):
        P.encode_command_into(b, 1, 0, 0, 0, 0, 0x100, lead=2)     # the high byte is the lead's
    for v in (1, 2):
        with pytest.raises(ValueError, match="only version 3 carries a lead"):
            P.encode_command_into(b, 1, 0, 0, 0, 0, version=v, lead=2)


def _resealed(version, hi, sync=True):
    """A command frame of ``version`` whose flags high byte is ``hi``, with a good CRC."""
    n = P.COMMAND_V1_FRAME_LEN if version == 1 else P.COMMAND_FRAME_LEN
    b = bytearray(n if sync else (P.CAN_COMMAND_V1_DLEN if version == 1 else P.CAN_COMMAND_DLEN))
    P.encode_command_into(b, 5, 0.25, 0, 0, 0, P.CMD_ARM, sync=sync, version=version)
    base = 2 if sync else 0
    b[base + 23] = hi
    end = base + (n - 4)
    struct.pack_into("<H", b, end, P.crc16_ccitt(bytes(b[base:end])))
    return b


@pytest.mark.parametrize("version,hi,ok", [(3, 0, True), (3, 1, True), (3, 251, True),
                                           (3, 252, False), (3, 254, False), (3, 255, False),
                                           (2, 0, True), (2, 1, False), (2, 255, False),
                                           (1, 0, True), (1, 36, False)])
def test_lead_byte_out_of_range_or_in_v2_v1_is_bad_value(version, hi, ok):
    """v3: lead = hi + 1 must be 1..252 (hi 252 = lead 253 and hi 255 = lead 0 or 256 are
    rejected); v2 and v1: the high byte is reserved, non-zero is BAD_VALUE; the record stays
    untouched; serial, CAN and the stream parser agree."""
    for sync in (True, False):
        b = _resealed(version, hi, sync)
        rec = np.full(P.COMMAND_REC_LEN, -7.0)
        st_ = P.decode_command_frame(b, rec) if sync else P.decode_command_can(b, rec)
        if ok:
            assert st_ == P.OK and rec[P.CMD_LEAD] == hi + 1 and rec[P.CMD_FLAGS] == P.CMD_ARM
        else:
            assert st_ == P.BAD_VALUE and np.all(rec == -7.0), (version, hi, sync, st_)
        if sync:
            p = P.StreamParser("command")
            p.feed(bytes(b))
            assert p.next_into(rec) == (P.OK if ok else P.BAD_VALUE)


def test_v1_command_frames_still_decoded_as_no_prediction():
    rec = np.full(P.COMMAND_REC_LEN, -7.0)
    b = bytearray(P.COMMAND_V1_FRAME_LEN)
    assert P.encode_command_into(b, 42, 0.5, -0.25, 1.0, -1.0, P.CMD_ARM, 2000, version=1) == 30
    assert P.decode_command_frame(b, rec) == P.OK
    assert rec[P.CMD_SEQ] == 42 and rec[P.CMD_VERSION] == 1 and rec[P.CMD_WD_US] == 2000
    assert rec[P.CMD_LEAD] == 1
    np.testing.assert_array_equal(rec[P.CMD_CORR:P.CMD_CORR + 4], [0.5, -0.25, 1.0, -1.0])
    assert np.all(np.isnan(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD])) and math.isnan(rec[P.CMD_ROT])
    cb = bytearray(P.CAN_COMMAND_V1_DLEN)
    assert P.encode_command_into(cb, 43, 0.5, 0, 0, 0, version=1, sync=False) == 28
    rec[:] = -7.0
    assert P.decode_command_can(cb, rec) == P.OK and rec[P.CMD_SEQ] == 43 and rec[P.CMD_VERSION] == 1
    assert np.all(np.isnan(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD]))
    # a v1 frame in a 64-byte CAN field, or a v2 frame in a 32-byte one: the length is wrong
    assert P.decode_command_can(bytes(cb) + bytes(32), rec) == P.BAD_LENGTH
    c2 = bytearray(P.CAN_COMMAND_DLEN)
    P.encode_command_into(c2, 1, 0, 0, 0, 0, sync=False)
    assert P.decode_command_can(c2[:32], rec) == P.BAD_LENGTH
    assert P.decode_command_can(c2[:40], rec) == P.BAD_LENGTH
    bad = bytearray(c2); bad[0] = 4
    assert P.decode_command_can(bad, rec) == P.BAD_VERSION
    # serial: a v2 header with only v1's worth of bytes is incomplete
    s2 = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(s2, 1, 0, 0, 0, 0)
    assert P.decode_command_frame(s2[:30], rec) == P.BAD_LENGTH
    assert P.decode_command_frame(s2[:29], rec) == P.BAD_LENGTH


def test_v1_v2_and_v3_commands_mixed_in_one_stream_with_damage():
    frames = []
    for i in range(12):
        if i % 3 == 0:
            b = bytearray(P.COMMAND_V1_FRAME_LEN)
            P.encode_command_into(b, i, 0.1 * i, 0, 0, 0, version=1)
        else:
            a = S.new_ahead()
            a[0, 0] = 0.01 * i
            b = bytearray(P.COMMAND_FRAME_LEN)
            if i % 3 == 1:
                P.encode_command_into(b, i, 0.1 * i, 0, 0, 0, ahead=a, version=2)
            else:
                P.encode_command_into(b, i, 0.1 * i, 0, 0, 0, ahead=a, lead=10 * i)
        frames.append(bytes(b))
    damaged = list(frames)
    b = bytearray(damaged[2]); b[40] ^= 0x08; damaged[2] = bytes(b)      # v2 CRC
    b = bytearray(damaged[3]); b[12] ^= 0x01; damaged[3] = bytes(b)      # v1 CRC
    damaged[7] = damaged[7][:45]                                         # v2 truncated
    b = bytearray(damaged[10]); b[2] = 7; damaged[10] = bytes(b)         # unknown version
    p = P.StreamParser("command")
    p.feed(b"".join(damaged))
    rec = np.zeros(P.COMMAND_REC_LEN)
    seqs, bad = [], []
    while (st_ := p.next_into(rec)) != P.NEED_MORE:
        if st_ == P.OK:
            i = int(rec[P.CMD_SEQ])
            seqs.append(i)
            assert rec[P.CMD_VERSION] == 1 + i % 3
            assert rec[P.CMD_LEAD] == (10 * i if i % 3 == 2 else 1)
            assert rec[P.CMD_CORR] == pytest.approx(0.1 * i, abs=1e-6)
            if i % 3:
                assert rec[P.CMD_AHEAD] == pytest.approx(0.01 * i, abs=0.00025)
        else:
            bad.append(st_)
    assert seqs == [0, 1, 4, 5, 6, 8, 9, 11]
    assert len(bad) == 4 and bad.count(P.BAD_CRC) >= 2 and P.BAD_VERSION in bad, \
        [P.STATUS_NAMES[c] for c in bad]


@pytest.mark.parametrize("field,value", [(S.SENSOR, math.nan), (S.SENSOR + 3, math.inf),
                                         (S.CONTROL + 1, 13.0), (S.TACH, -math.inf),
                                         (S.TACH_EDGE_AGE, -1e-3), (S.TACH_EDGE_AGE, 1e6),
                                         (S.SENSOR + 2, 1e39)])
def test_nan_and_out_of_range_are_bad_value_and_leave_out_untouched(field, value):
    src = make_sample()
    src[field] = value
    out = S.new_sample()
    out[:] = -7.0
    assert P.decode_sample_frame(frame(src), out) == P.BAD_VALUE
    assert np.all(out == -7.0)
    can = bytearray(P.CAN_SAMPLE_DLEN)
    P.encode_sample_into(can, src, sync=False)
    assert P.decode_sample_can(can, out) == P.BAD_VALUE
    assert np.all(out == -7.0)


def test_bad_command_values_rejected():
    b = bytearray(P.COMMAND_FRAME_LEN)
    rec = np.zeros(P.COMMAND_REC_LEN)
    for bad in (math.nan, math.inf, 10.5, -11.0):
        P.encode_command_into(b, 1, 0.0, bad, 0.0, 0.0)
        assert P.decode_command_frame(b, rec) == P.BAD_VALUE
        P.encode_command_into(b, 1, 0.0, bad, 0.0, 0.0, version=1)
        assert P.decode_command_frame(b, rec) == P.BAD_VALUE


@pytest.mark.parametrize("raw,ok", [(-32768, True), (-20000, True), (20000, True), (0, True),
                                    (20001, False), (-20001, False), (-32767, False), (32767, False)])
def test_ahead_raw_beyond_ten_volts_rejects_the_frame(raw, ok):
    """Raw look-ahead values are checked like corr's +-10 V; -32768 is the only exception."""
    rec = np.full(P.COMMAND_REC_LEN, -7.0)
    for sync in (True, False):
        b = bytearray(P.COMMAND_FRAME_LEN if sync else P.CAN_COMMAND_DLEN)
        P.encode_command_into(b, 5, 0.25, 0, 0, 0, sync=sync)
        base = 2 if sync else 0
        struct.pack_into("<h", b, base + 26 + 2 * 9, raw)               # row 2, axis 1y
        struct.pack_into("<H", b, base + 62, P.crc16_ccitt(bytes(b[base:base + 62])))
        st_ = P.decode_command_frame(b, rec) if sync else P.decode_command_can(b, rec)
        if ok:
            assert st_ == P.OK
            v = rec[P.CMD_AHEAD + 9]
            assert (math.isnan(v) if raw == -32768 else v == raw * 0.0005)
        else:
            assert st_ == P.BAD_VALUE and np.all(rec == -7.0)


def test_every_single_bit_flip_is_detected():
    good = frame(make_sample())
    out = S.new_sample()
    for i in range(len(good) * 8):
        b = bytearray(good)
        b[i // 8] ^= 1 << (i % 8)
        assert P.decode_sample_frame(b, out) != P.OK, f"bit {i} flip not detected"


def test_every_single_bit_flip_of_a_v2_command_is_detected():
    a = S.new_ahead()
    a[0] = (0.4, -0.3, 1.0, -1.0)
    a[1, :2] = (0.25, -0.35)
    rec = np.zeros(P.COMMAND_REC_LEN)
    good = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(good, 77, 0.5, -0.25, 0.125, 9.0, P.CMD_ARM, 5000, ahead=a, rot=ROT_200HZ)
    assert P.decode_command_frame(good, rec) == P.OK
    can = bytearray(P.CAN_COMMAND_DLEN)
    P.encode_command_into(can, 77, 0.5, -0.25, 0.125, 9.0, P.CMD_ARM, 5000, ahead=a, sync=False,
                          rot=ROT_200HZ)
    assert P.decode_command_can(can, rec) == P.OK
    for i in range(len(good) * 8):
        b = bytearray(good)
        b[i // 8] ^= 1 << (i % 8)
        assert P.decode_command_frame(b, rec) != P.OK, f"serial bit {i} flip not detected"
        p = P.StreamParser("command")
        p.feed(bytes(b))
        while (st_ := p.next_into(rec)) != P.NEED_MORE:
            assert st_ != P.OK, f"stream: serial bit {i} flip not detected"
    for i in range(64 * 8):               # the CRC-covered bytes and the CRC (no padding in v2)
        b = bytearray(can)
        b[i // 8] ^= 1 << (i % 8)
        assert P.decode_command_can(b, rec) != P.OK, f"CAN bit {i} flip not detected"


def test_can_length_version_type_checks():
    out = S.new_sample()
    can = bytearray(P.CAN_SAMPLE_DLEN)
    P.encode_sample_into(can, make_sample(), sync=False)
    assert P.decode_sample_can(can[:60], out) == P.BAD_LENGTH
    b = bytearray(can); b[0] = 2
    assert P.decode_sample_can(b, out) == P.BAD_VERSION
    b = bytearray(can); b[1] = P.TYPE_COMMAND
    assert P.decode_sample_can(b, out) == P.BAD_TYPE
    b = bytearray(can); b[20] ^= 0x10
    assert P.decode_sample_can(b, out) == P.BAD_CRC


def parse_all(parser, out_list):
    out = S.new_sample()
    codes = []
    while True:
        st_ = parser.next_into(out)
        if st_ == P.NEED_MORE:
            return codes
        codes.append(st_)
        if st_ == P.OK:
            out_list.append(int(out[S.SEQ]))


def test_stream_resyncs_and_reports_each_damaged_frame_once():
    frames = [frame(make_sample(seq=i)) for i in range(10)]
    damaged = list(frames)
    b = bytearray(damaged[2]); b[30] ^= 0x40; damaged[2] = bytes(b)        # CRC
    b = bytearray(damaged[4]); b[0] ^= 0x01; damaged[4] = bytes(b)         # sync
    damaged[6] = damaged[6][:40]                                           # truncated
    b = bytearray(damaged[8]); b[2] = 9; damaged[8] = bytes(b)             # version
    stream = b"\x00garbage\xa5" + b"".join(damaged)
    p = P.StreamParser("sample")
    p.feed(stream)
    seqs = []
    codes = parse_all(p, seqs)
    assert seqs == [0, 1, 3, 5, 7, 9]
    bad = [c for c in codes if c != P.OK]
    # the short leading garbage is a cut frame of a live stream (silent); the 4 damaged count once each
    assert len(bad) == 4, [P.STATUS_NAMES[c] for c in bad]
    assert P.BAD_CRC in bad and P.BAD_SYNC in bad and P.BAD_VERSION in bad
    assert p.bytes_skipped >= 9
    # but a whole frame's worth of junk before anything good (a wrong baud rate) is reported
    p = P.StreamParser("sample")
    p.feed(bytes(range(100)) + frames[0])
    codes = parse_all(p, seqs := [])
    assert codes == [P.BAD_SYNC, P.OK] and seqs == [0]


@settings(max_examples=300, deadline=None)
@given(junk=st.binary(max_size=600), cut=st.integers(0, 62), chunk=st.integers(1, 97))
def test_stream_fuzz_random_bytes_never_crash_and_recover(junk, cut, chunk):
    """Random garbage (possibly containing sync words) then a truncated frame, then good frames:
    no exception, no bogus frame accepted, and the good frames after the damage all come out."""
    good = [frame(make_sample(seq=100 + i)) for i in range(5)]
    stream = junk + good[0][:cut] + b"".join(good)
    p = P.StreamParser("sample", capacity=1024)
    seqs = []
    for i in range(0, len(stream), chunk):         # arrives in arbitrary pieces
        p.feed(stream[i:i + chunk])
        parse_all(p, seqs)
    assert seqs[-5:] == [100, 101, 102, 103, 104]
    # anything else accepted would have to be a CRC-valid frame hidden in the junk
    for s_ in seqs[:-5]:
        assert s_ == 100 and cut == 62 or junk.find(P.SYNC) >= 0


def _v3_frame(seq, c, ahead, sync=True, rot=math.nan, lead=1, version=3):
    b = bytearray(P.COMMAND_FRAME_LEN if sync else P.CAN_COMMAND_DLEN)
    P.encode_command_into(b, seq, *c, ahead=np.array(ahead).reshape(4, 4), sync=sync, rot=rot,
                          lead=lead, version=version)
    return b


@settings(max_examples=300, deadline=None)
@given(seq=st.integers(0, 2**32 - 1), c=st.lists(corr, min_size=4, max_size=4),
       ahead=st.lists(ahead_v, min_size=16, max_size=16), sync=st.booleans(),
       edits=st.lists(st.tuples(st.integers(0, 65), st.integers(0, 255)), max_size=6),
       lead_byte=st.one_of(st.none(), st.sampled_from([0, 1, 36, 250, 251, 252, 253, 255]),
                           st.integers(0, 255)),
       reseal=st.booleans(), cut=st.one_of(st.none(), st.integers(0, 66)), rot=rots,
       lead=leads, v2=st.booleans())
def test_fuzz_decoders_with_mutated_v3_commands(seq, c, ahead, sync, edits, lead_byte, reseal,
                                                cut, rot, lead, v2):
    """v3 (and v2) frames with random byte edits, the lead byte set to random and edge values
    (optionally re-sealed with a good CRC) and cuts: the decoders return OK or a BAD_* code,
    never raise, and an OK record holds only in-range values (lead 1..252, 1 for v1/v2) and a
    rejected frame leaves the record untouched; a re-sealed frame with an unedited body is OK
    exactly when its lead byte is allowed; the next good frame in a stream after it always
    comes out."""
    b = _v3_frame(seq, c, ahead, sync, rot, 1 if v2 else lead, 2 if v2 else 3)
    base = 2 if sync else 0
    if lead_byte is not None:
        b[base + 23] = lead_byte
    n = len(b)
    for pos, val in edits:
        if pos < n:
            b[pos] = val
    if reseal:
        struct.pack_into("<H", b, base + 62, P.crc16_ccitt(bytes(b[base:base + 62])))
    if cut is not None:
        b = b[:cut]
    rec = np.full(P.COMMAND_REC_LEN, -7.0)
    st_ = P.decode_command_frame(b, rec) if sync else P.decode_command_can(b, rec)
    assert st_ in (P.OK,) + P.BAD_CODES
    if st_ == P.OK:
        cr = rec[P.CMD_CORR:P.CMD_CORR + 4]
        ah = rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD]
        assert np.all(np.isfinite(cr)) and np.all(np.abs(cr) <= 10.0)
        assert np.all(np.isnan(ah) | (np.abs(ah) <= 10.0))
        assert math.isnan(rec[P.CMD_ROT]) or abs(rec[P.CMD_ROT]) <= 1.0
        assert rec[P.CMD_VERSION] in (1, 2, 3)
        assert 1 <= rec[P.CMD_LEAD] <= P.MAX_LEAD and rec[P.CMD_LEAD] == int(rec[P.CMD_LEAD])
        assert rec[P.CMD_VERSION] == 3 or rec[P.CMD_LEAD] == 1
        assert 0 <= rec[P.CMD_FLAGS] <= 0xFF
    else:
        assert np.all(rec == -7.0)
    if reseal and cut is None and not edits and lead_byte is not None:
        allowed = lead_byte < P.MAX_LEAD if not v2 else lead_byte == 0
        assert st_ == (P.OK if allowed else P.BAD_VALUE), (lead_byte, v2, st_)
        if allowed:
            assert rec[P.CMD_LEAD] == lead_byte + 1
    p = P.StreamParser("command")
    p.feed(bytes(b) + bytes(_v3_frame(seq ^ 1, c, ahead)))      # and the next good frame comes out
    got = []
    while (st_ := p.next_into(rec)) != P.NEED_MORE:
        if st_ == P.OK:
            got.append(int(rec[P.CMD_SEQ]))
    assert got and got[-1] == seq ^ 1


@settings(max_examples=200, deadline=None)
@given(data=st.binary(min_size=0, max_size=300))
def test_fuzz_fixed_decoders_never_crash(data):
    out = S.new_sample()
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_sample_frame(data, out) in (P.OK,) + P.BAD_CODES
    assert P.decode_command_frame(data, rec) in (P.OK,) + P.BAD_CODES
    assert P.decode_sample_can(data, out) in (P.OK,) + P.BAD_CODES
    assert P.decode_command_can(data, rec) in (P.OK,) + P.BAD_CODES
    p = P.StreamParser("command")
    p.feed(data)
    while p.next_into(rec) != P.NEED_MORE:
        pass


def test_watchdog_arm_feed_trip_rearm():
    wd = P.BoardWatchdog(fade_s=0.0)                     # the immediate cut (no trip fade)
    wd.command(1.0, 2.0, 3.0, 4.0, 0, 0, now=0.0)
    assert wd.out == [0.0] * 4 and not wd.armed          # not armed: outputs stay zero
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 2000, now=0.0)
    assert wd.armed and wd.timeout_s == pytest.approx(0.002)
    wd.command(1.0, 2.0, 3.0, 4.0, 0, 0, now=0.001)
    assert wd.out == [1.0, 2.0, 3.0, 4.0]
    assert not wd.check(0.0029)
    assert wd.check(0.0031) and wd.tripped and wd.out == [0.0] * 4
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.004)       # no auto re-arm
    assert wd.out == [0.0] * 4 and wd.flags() == S.FLAG_WATCHDOG_TRIPPED
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, now=0.005)
    assert wd.flags() == S.FLAG_WATCHDOG_ARMED and wd.timeout_s == P.WATCHDOG_DEFAULT_S


# --- the look-ahead rule (BoardWatchdog.output_for) ------------------------------------------
def armed_wd(timeout_us=5000):
    wd = P.BoardWatchdog()
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, timeout_us, now=0.0, seq=0)
    return wd


def true_corr(m):
    """A 200 Hz sinusoidal correction per axis at 2 kHz, for the period starting at sample m."""
    return np.array([0.96 * math.sin(2 * math.pi * 200 * m / 2000 + ph) for ph in (0, 1, 2, 3)])


def test_lookahead_1_to_4_missed_commands_apply_the_predictions_then_hold_the_last_row():
    """A stream of commands each predicting the true next 4 corrections; the commands after
    sample 20 are withheld for `miss` periods: the board applies exactly the true corrections
    for 1..4 misses (to the 0.5 mV step) and holds the 4th prediction beyond."""
    for miss in range(1, 9):
        wd = armed_wd(timeout_us=60000)
        applied, want = [], []
        for n in range(1, 40):
            t = n / 2000.0
            assert not wd.check(t)
            if not (20 < n <= 20 + miss):          # the PC's answer to sample n arrives in time
                ahead = np.array([true_corr(n + 1 + j) for j in range(S.AHEAD)])
                c = true_corr(n)
                wd.command(*c, 0, 0, now=t, seq=n, ahead=ahead)
            applied.append(list(wd.output_for(n)))
            if 20 < n <= 20 + miss:
                want.append(true_corr(min(n, 20 + S.AHEAD)) if n - 20 > S.AHEAD else true_corr(n))
            else:
                want.append(true_corr(n))
        applied, want = np.array(applied), np.array(want)
        err = np.abs(applied - want).max()
        assert err <= 0.00025 + 1e-9, (miss, err)
        # and with the version-1 behaviour (no look-ahead) the same misses would hold corr(20)
        held = np.abs(true_corr(21) - true_corr(20)).max()
        assert held > 0.2                        # what the look-ahead avoids
        assert wd.lookahead_used == min(miss, S.AHEAD)
        assert wd.lookahead_exhausted == max(0, miss - S.AHEAD)
        assert wd.late_periods == miss


def test_lookahead_no_prediction_rows_continue_per_axis():
    """An element without a prediction (NaN) and nothing queued for it: that axis continues
    from the last two values it applied (rot unknown here: it holds the last one), the others
    take their rows.  v2 fell back to the newest earlier row, else corr, which with rot unknown
    is the same value; what changed is the count: a period with any axis on the continuation
    is unbridged (v2 counted it as "look-ahead used")."""
    wd = armed_wd()
    corr = (1.0, 2.0, 3.0, 4.0)
    a = np.array([[1.1, np.nan, 3.1, 4.1],
                  [np.nan, np.nan, 3.2, 4.2],
                  [np.nan, np.nan, 3.3, np.nan],
                  [1.4, np.nan, np.nan, np.nan]])
    wd.command(*corr, 0, 0, now=0.001, seq=100, ahead=a)
    assert wd.output_for(100) == [1.0, 2.0, 3.0, 4.0] and wd.flags() == S.FLAG_WATCHDOG_ARMED
    assert wd.output_for(101) == [1.1, 2.0, 3.1, 4.1]
    assert wd.flags() == S.FLAG_WATCHDOG_ARMED | S.FLAG_UNBRIDGED          # 1y continued
    assert wd.output_for(102) == [1.1, 2.0, 3.2, 4.2]       # 1x: held (row 1 has none)
    assert wd.output_for(103) == [1.1, 2.0, 3.3, 4.2]
    assert wd.output_for(104) == [1.4, 2.0, 3.3, 4.2]
    assert wd.output_for(109) == [1.4, 2.0, 3.3, 4.2]       # 105..109 stepped: held
    assert (wd.periods_fresh, wd.periods_bridged, wd.periods_unbridged) == (1, 0, 9)
    assert wd.late_periods == 9 and wd.extrapolated == 0    # rot unknown: held, not continued
    assert wd.output_for(99) == [1.0, 2.0, 3.0, 4.0]        # the command is ahead of the board
    # all none (a version-1 command, or ahead=None): nothing new queued, corr continues (held)
    wd.command(*corr, 0, 0, now=0.002, seq=110)
    assert wd.output_for(110) == [1.0, 2.0, 3.0, 4.0]       # 100..109 again: the command is ahead
    for n in (111, 115, 130):
        assert wd.output_for(n) == [1.0, 2.0, 3.0, 4.0]
        assert wd.flags() == S.FLAG_WATCHDOG_ARMED | S.FLAG_UNBRIDGED
    assert wd.periods_fresh == 1 + 1 + 11 and wd.periods_unbridged == 9 + 20
    # seq wraps at 2**32: the board's count n keeps going, the queue's keys wrap with seq
    wd.output_for(2**32 - 2)                                 # a jump: restarts there
    wd.command(*corr, 0, 0, now=0.003, seq=2**32 - 1, ahead=a)
    assert wd.output_for(2**32 - 1) == [1.0, 2.0, 3.0, 4.0]
    assert wd.output_for(2**32) == [1.1, 2.0, 3.1, 4.1]
    assert wd.output_for(2**32 + 1) == [1.1, 2.0, 3.2, 4.2]
    assert wd.queued(2**32 + 3, 0) == 1.4 and wd.queued(3, 0) == 1.4


def test_lookahead_from_a_decoded_record_equals_the_direct_call():
    a = S.new_ahead()
    a[0] = (0.5, -0.5, 0.25, -0.25)
    a[2, 1] = 1.5
    b = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(b, 9, 1.0, -1.0, 0.0, 0.0, P.CMD_ARM, 0, ahead=a)
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_frame(b, rec) == P.OK
    w1, w2 = P.BoardWatchdog(), P.BoardWatchdog()
    w1.command_rec(rec, 0.0)
    w2.command(1.0, -1.0, 0.0, 0.0, P.CMD_ARM, 0, 0.0, 9, a)
    for n in range(8, 16):
        assert w1.output_for(n) == w2.output_for(n)
    assert w1.output_for(12) == [0.5, 1.5, 0.25, -0.25]
    # a v1 record: no look-ahead
    v1 = bytearray(P.COMMAND_V1_FRAME_LEN)
    P.encode_command_into(v1, 20, 2.0, 0, 0, 0, version=1)
    assert P.decode_command_frame(v1, rec) == P.OK
    w1.command_rec(rec, 0.001)
    assert w1.output_for(23) == [2.0, 0.0, 0.0, 0.0]


def test_lookahead_does_not_change_the_watchdog():
    """Predictions never keep the outputs alive: the trip comes at the timeout as before, the
    outputs are zero while disarmed/tripped (here without the trip fade), and a command before
    ARM is ignored."""
    a = np.full((S.AHEAD, S.N_AXES), 0.7)
    wd = P.BoardWatchdog(fade_s=0.0)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.0, seq=1, ahead=a)
    assert wd.output_for(2) == [0.0] * 4 and not wd.armed
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 2000, now=0.0, seq=1)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.0005, seq=1, ahead=a)
    out = []
    for n in range(1, 12):
        t = n * 0.0005
        wd.check(t)
        out.append(wd.output_for(n)[0])
    # periods 2..4 on the predictions; the trip at the first check past 0.0005 + 2 ms (n = 6)
    assert out[:5] == [1.0, 0.7, 0.7, 0.7, 0.7] and out[5:] == [0.0] * 6
    assert wd.tripped and wd.trips == 1 and wd.trip_time == pytest.approx(0.003)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.004, seq=8, ahead=a)   # no auto re-arm
    assert wd.output_for(9) == [0.0] * 4
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_DISARM, 0, now=0.005, seq=9, ahead=a)
    assert wd.output_for(10) == [0.0] * 4 and wd.flags() == 0


def test_dbc_loads_and_decodes_our_frames():
    cantools = pytest.importorskip("cantools")
    db = cantools.database.load_file(str(DBC))
    smsg = db.get_message_by_frame_id(P.CAN_ID_BASE_DEFAULT + P.CAN_ID_SAMPLE_OFFSET)
    cmsg = db.get_message_by_frame_id(P.CAN_ID_BASE_DEFAULT + P.CAN_ID_COMMAND_OFFSET)
    assert smsg.length == P.CAN_SAMPLE_DLEN and cmsg.length == P.CAN_COMMAND_DLEN
    assert smsg.is_fd and cmsg.is_fd
    src = make_sample(seq=123456, t=12.345678901, sensors=(0.25, -0.5, 1.5, -3.25),
                      control=(2.0, -2.5, 0.125, 7.75), tach=5.0, age=0.0025, edges=4242,
                      flags=S.FLAG_WATCHDOG_ARMED | S.FLAG_BRIDGED | S.FLAG_PID_OFF_1X << 2)
    data = bytearray(P.CAN_SAMPLE_DLEN)
    P.encode_sample_into(data, src, sync=False)
    d = smsg.decode(bytes(data))
    assert d["seq"] == 123456 and d["t_ns"] == 12345678901
    for i, ax in enumerate(S.AXES):
        assert d[f"sensor_{ax}"] == pytest.approx(src[S.SENSOR + i], abs=1e-7)
        assert d[f"control_{ax}"] == pytest.approx(src[S.CONTROL + i], abs=1e-7)
    assert d["tach"] == 5.0 and d["tach_edge_age"] == pytest.approx(0.0025, rel=1e-6)
    assert d["tach_edges"] == 4242 and d["version"] == P.SAMPLE_VERSION
    bits = ("wd_armed", "wd_tripped", "period_bridged", "period_unbridged", "pid_off_1x",
            "pid_off_1y", "pid_off_2x", "pid_off_2y")
    assert [d[b] for b in bits] == [1, 0, 1, 0, 0, 0, 1, 0] and d["flags_reserved"] == 0
    assert 1 << bits.index("period_bridged") == S.FLAG_BRIDGED
    assert 1 << bits.index("period_unbridged") == S.FLAG_UNBRIDGED
    assert 1 << bits.index("pid_off_1x") == S.FLAG_PID_OFF_1X
    assert d["crc"] == struct.unpack_from("<H", data, 58)[0]
    cdata = bytearray(P.CAN_COMMAND_DLEN)
    a = S.new_ahead()
    a[0] = (0.5, -0.25, 1.0, -9.5)
    a[2, 3] = 3.0005
    P.encode_command_into(cdata, 99, 0.5, -0.25, 1.0, -9.5, P.CMD_ARM, 5000, sync=False, ahead=a,
                          rot=ROT_200HZ, lead=37)
    d = cmsg.decode(bytes(cdata))
    assert d["seq"] == 99 and d["flags"] == P.CMD_ARM and d["wd_timeout_us"] == 5000
    assert d["version"] == P.COMMAND_VERSION == 3 and d["lead"] == 37
    assert [d[f"corr_{ax}"] for ax in S.AXES] == [0.5, -0.25, 1.0, -9.5]
    assert [d[f"ahead1_{ax}"] for ax in S.AXES] == pytest.approx([0.5, -0.25, 1.0, -9.5], abs=1e-12)
    assert d["ahead3_2y"] == pytest.approx(3.0005, abs=1e-12)
    for j in range(S.AHEAD):
        for i, ax in enumerate(S.AXES):
            if math.isnan(a[j, i]):
                assert str(d[f"ahead{j + 1}_{ax}"]) == "no_prediction"    # raw -32768
    assert d["rot"] == pytest.approx(ROT_200HZ, abs=1e-7)
    assert d["crc"] == struct.unpack_from("<H", cdata, 62)[0]
    # and the other way: cantools encodes, we decode
    enc = cmsg.encode({**d, "corr_1x": 1.25, "ahead2_1y": -0.75, "ahead4_2x": "no_prediction",
                       "rot": 0.5, "lead": 252})
    rec = np.zeros(P.COMMAND_REC_LEN)
    enc = bytearray(enc)
    assert len(enc) == P.CAN_COMMAND_DLEN
    struct.pack_into("<H", enc, 62, P.crc16_fast(enc, 0, 62))
    assert P.decode_command_can(enc, rec) == P.OK and rec[P.CMD_CORR] == 1.25
    assert rec[P.CMD_ROT] == 0.5 and rec[P.CMD_LEAD] == 252 and rec[P.CMD_FLAGS] == P.CMD_ARM
    got = rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD].reshape(S.AHEAD, S.N_AXES)
    want = a.copy()
    want[1, 1] = -0.75
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)     # NaN where NaN


# --- rot: the continuation past the look-ahead and the trip fade --------------------------------
@pytest.mark.parametrize("rot,ok", [(math.nan, True), (1.0, True), (-1.0, True), (0.0, True),
                                    (ROT_200HZ, True), (1.0000001, False), (-1.5, False),
                                    (math.inf, False), (-math.inf, False), (3e38, False)])
def test_rot_outside_minus_one_to_one_rejects_the_frame(rot, ok):
    """rot is a cosine: NaN (unknown) or in [-1, 1]; anything else (finite beyond, +-inf) makes
    the frame BAD_VALUE, on serial and CAN, and leaves the record untouched."""
    for sync in (True, False):
        b = bytearray(P.COMMAND_FRAME_LEN if sync else P.CAN_COMMAND_DLEN)
        P.encode_command_into(b, 5, 0.25, 0, 0, 0, sync=sync, rot=rot)
        rec = np.full(P.COMMAND_REC_LEN, -7.0)
        st_ = P.decode_command_frame(b, rec) if sync else P.decode_command_can(b, rec)
        if ok:
            assert st_ == P.OK
            r = rec[P.CMD_ROT]
            assert (math.isnan(rot) and math.isnan(r)) or r == pytest.approx(rot, abs=1e-7)
        else:
            assert st_ == P.BAD_VALUE and np.all(rec == -7.0), (rot, sync, st_)
        p = P.StreamParser("command")             # the stream parser applies the same rule
        if sync:
            p.feed(bytes(b))
            assert p.next_into(rec) == (P.OK if ok else P.BAD_VALUE)


def sinus(m, amp=(0.96, 0.96, 0.5, 0.5), ph=(0.0, 1.5707963, 0.3, 1.9), f=200.0, fs=2000.0):
    """The 1x correction per axis for the period starting at sample m (a closed form)."""
    return np.array([a * math.cos(2 * math.pi * f * m / fs + p) for a, p in zip(amp, ph)])


def fed_wd(s, rot, fade_s=0.02, timeout_us=60000, fs=2000.0, now=None):
    """An armed board whose newest command answers sample s with the true corr and the true
    predictions (passed as floats, so no wire rounding) and the given rot."""
    wd = P.BoardWatchdog(fade_s=fade_s, fs=fs)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, timeout_us, now=0.0, seq=0)
    ahead = np.array([sinus(s + 1 + j) for j in range(S.AHEAD)])
    wd.command(*sinus(s), 0, 0, now=s / fs if now is None else now, seq=s, ahead=ahead, rot=rot)
    return wd


def test_past_the_horizon_the_board_continues_the_sinusoid_with_rot():
    """6 (and 40) late periods with rot = cos(2 pi 200/2000): the board applies exactly the
    sinusoid the canceller would have sent (cos/sin closed form), not a held ahead[3]."""
    s = 20
    wd = fed_wd(s, ROT_200HZ)
    got = np.array([list(wd.output_for(n)) for n in range(s, s + 41)])
    want = np.array([sinus(n) for n in range(s, s + 41)])
    err = np.abs(got - want).max()
    print(f"\ncontinuation with rot over 40 late periods: max error {err:.2e} V "
          f"(holding ahead[3] would be off by {np.abs(want[5:] - want[4]).max():.3f} V)")
    assert err < 1e-9
    assert np.abs(want[5:7] - want[4]).max() > 0.3             # what the hold was
    assert wd.lookahead_used == 4 and wd.lookahead_exhausted == 36 and wd.extrapolated == 36
    assert wd.late_periods == 40
    # the same through the wire: quantised look-ahead (0.5 mV) and float32 rot
    b = bytearray(P.COMMAND_FRAME_LEN)
    ahead = np.array([sinus(s + 1 + j) for j in range(S.AHEAD)])
    P.encode_command_into(b, s, *sinus(s), ahead=ahead, rot=ROT_200HZ)
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_frame(b, rec) == P.OK
    w2 = P.BoardWatchdog()
    w2.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 60000, now=0.0, seq=0)
    w2.command_rec(rec, s / 2000.0)
    got2 = np.array([list(w2.output_for(n)) for n in range(s, s + 11)])
    err2 = np.abs(got2 - want[:11]).max()
    print(f"... through the wire (0.5 mV rows, f32 rot), 10 late periods: max error {err2:.2e} V")
    assert err2 < 3e-3


def test_past_the_horizon_with_rot_unknown_the_board_holds_the_last_value():
    s = 20
    wd = fed_wd(s, math.nan)
    got = np.array([list(wd.output_for(n)) for n in range(s + 1, s + 11)])
    np.testing.assert_array_equal(got[:4], [sinus(s + d) for d in range(1, 5)])
    np.testing.assert_array_equal(got[4:], np.tile(sinus(s + 4), (6, 1)))
    assert wd.extrapolated == 0 and wd.lookahead_exhausted == 6
    # a command out of [-1, 1] handed to the board directly is taken as unknown too
    w2 = fed_wd(s, 1.5)
    assert math.isnan(w2.rot)


def test_continuation_is_clamped_to_ten_volts():
    """rot = 1 continues a slope linearly; the board clamps each value to +-10 V."""
    wd = P.BoardWatchdog()
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 60000, now=0.0, seq=0)
    a = np.array([[1.0, -1.0, 0, 0], [2.0, -2.0, 0, 0], [3.0, -3.0, 0, 0], [4.0, -4.0, 0, 0]])
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=0, ahead=a, rot=1.0)
    got = [list(wd.output_for(n)[:2]) for n in range(1, 15)]
    assert [g[0] for g in got] == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 10, 10, 10, 10]
    assert [g[1] for g in got] == [-1, -2, -3, -4, -5, -6, -7, -8, -9, -10, -10, -10, -10, -10]


def test_trip_fades_to_zero_along_the_continuation_then_stays_zero():
    """Timeout 5 ms, fade 20 ms at 2 kHz: the flags change at the trip, the outputs follow the
    continued sinusoid times (N - k)/N for k = 1..N (N = 40), then exactly zero; a command
    without ARM changes nothing."""
    s, fs = 20, 2000.0
    t_cmd = s / fs + 1e-4
    wd = fed_wd(s, ROT_200HZ, fade_s=0.02, timeout_us=5000, fs=fs, now=t_cmd)
    assert wd.fade_n == 40
    out, flags, trip_n = [], [], None
    for n in range(s + 1, s + 80):
        if wd.check(n / fs):
            trip_n = n
        if n == s + 30:                         # a late command without ARM: ignored
            wd.command(5.0, 5.0, 5.0, 5.0, 0, 0, now=n / fs, seq=n, ahead=np.zeros((4, 4)), rot=0.0)
        out.append(list(wd.output_for(n)))
        flags.append(wd.flags())
    out = np.array(out)
    assert trip_n == s + 11                     # the first check more than 5 ms after t_cmd
    i = trip_n - (s + 1)
    arm, trip = S.FLAG_WATCHDOG_ARMED, S.FLAG_WATCHDOG_TRIPPED
    assert flags[:4] == [arm | S.FLAG_BRIDGED] * 4                 # the command's four rows
    assert flags[4:i] == [arm | S.FLAG_UNBRIDGED] * (i - 4)        # the continuation
    assert flags[i:i + 40] == [trip | S.FLAG_UNBRIDGED] * 40       # at once; the fade periods
    assert flags[i + 40:] == [trip] * (len(flags) - i - 40)        # zero by rule: neither bit
    gain = np.ones(len(out))
    k = np.arange(1, 41)
    gain[i:i + 40] = (40 - k) / 40
    gain[i + 40:] = 0.0
    want = np.array([sinus(n) for n in range(s + 1, s + 80)]) * gain[:, None]
    err = np.abs(out - want).max()
    print(f"\ntrip fade: {wd.fade_n} periods along the continuation, max error {err:.2e} V; "
          f"first faded period {np.abs(out[i]).max():.3f} V, last non-zero {np.abs(out[i + 38]).max():.4f} V")
    assert err < 1e-9
    assert np.all(out[i + 39:] == 0.0)          # period N of the fade and after: exactly zero
    assert np.abs(out[i + 38]).max() > 0.0
    assert wd.trips == 1 and wd.trip_fades == 1 and not wd.fading
    assert wd.output_for(s + 200) == [0.0] * 4


def test_arm_ends_the_fade_and_disarm_zeroes_at_once():
    s, fs = 20, 2000.0
    for how in ("arm", "disarm"):
        wd = fed_wd(s, ROT_200HZ, timeout_us=1000, now=s / fs + 1e-4)
        n = s + 1
        while not wd.check(n / fs):
            wd.output_for(n)
            n += 1
        for _ in range(5):                      # 5 periods into the fade
            wd.output_for(n)
            n += 1
        assert wd.fading and np.abs(wd.out).max() > 0.1 and wd.tripped
        if how == "arm":                        # Driver.arm(): zero corr, no look-ahead
            wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 5000, now=n / fs, seq=n)
            assert wd.out == [0.0] * 4 and wd.armed and not wd.tripped and not wd.fading
            assert wd.output_for(n) == [0.0] * 4 and wd.output_for(n + 1) == [0.0] * 4
            wd.command(0.3, 0.2, 0.1, 0.0, 0, 0, now=(n + 1) / fs, seq=n + 1)
            assert wd.output_for(n + 1) == [0.3, 0.2, 0.1, 0.0]   # armed again: corr applies
        else:
            wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_DISARM, 0, now=n / fs, seq=n)
            assert wd.out == [0.0] * 4 and not wd.fading and wd.flags() == 0
            assert wd.output_for(n) == [0.0] * 4


def test_fade_zero_is_the_old_immediate_cut_and_bad_arguments_are_errors():
    wd = fed_wd(20, ROT_200HZ, fade_s=0.0, timeout_us=1000, now=0.0101)
    n = 21
    while not wd.check(n / 2000.0):
        wd.output_for(n)
        n += 1
    assert wd.out == [0.0] * 4 and wd.output_for(n) == [0.0] * 4 and wd.trip_fades == 0
    for kw, word in ((dict(fade_s=-0.01), "fade"), (dict(fade_s=math.nan), "fade"),
                     (dict(fs=0.0), "fs"), (dict(fs=math.inf), "fs")):
        with pytest.raises(ValueError, match=word):
            P.BoardWatchdog(**kw)
    assert P.BoardWatchdog(fade_s=0.02, fs=10000.0).fade_n == 200


# --- v3: the prediction queue keyed by sample index, the lead, the per-period flags ------------
ARM, TRIP = S.FLAG_WATCHDOG_ARMED, S.FLAG_WATCHDOG_TRIPPED
BRIDGED, UNBRIDGED = S.FLAG_BRIDGED, S.FLAG_UNBRIDGED


def alternating_run(H, last, periods, rot=math.nan, wire=False, fs=2000.0, fade_s=0.02,
                    timeout_us=0):
    """The daemon's scheme: every sample n <= ``last`` is answered at n/fs + 0.1 ms with corr =
    the true 1x correction sinus(n) and four predicted rows, lead 1 on even n (rows n+1..n+4)
    and lead H-3 on odd n (rows n+H-3..n+H); then the PC is silent.  Returns the outputs and
    flags of periods 1..periods and the board (``wire``: through the codec, 0.5 mV rows)."""
    wd = P.BoardWatchdog(fade_s=fade_s, fs=fs)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, timeout_us, now=0.0, seq=0)
    buf, rec = bytearray(P.COMMAND_FRAME_LEN), np.zeros(P.COMMAND_REC_LEN)
    out, flags = [], []
    for n in range(1, periods + 1):
        wd.check(n / fs)
        if n <= last:
            lead = 1 if n % 2 == 0 else H - 3
            rows = np.array([sinus(n + lead + j) for j in range(S.AHEAD)])
            if wire:
                P.encode_command_into(buf, n, *sinus(n), ahead=rows, rot=rot, lead=lead)
                assert P.decode_command_frame(buf, rec) == P.OK
                wd.command_rec(rec, n / fs + 1e-4)
            else:
                wd.command(*sinus(n), 0, 0, now=n / fs + 1e-4, seq=n, ahead=rows, rot=rot,
                           lead=lead)
        out.append(list(wd.output_for(n)))
        flags.append(wd.flags())
    return np.array(out), flags, wd


@pytest.mark.parametrize("H,fs", [(8, 2000.0), (40, 2000.0), (255, 20000.0)])
def test_alternating_leads_bridge_a_stall_of_H_periods_exactly(H, fs):
    """Rows from alternating leads 1 and H-3 of a pure sinusoid: a stall of H periods after a
    far command (H-1 after a near one) gets exactly the sinusoid, every period flagged BRIDGED;
    the period after that is the first UNBRIDGED one.  rot is unknown here, so anything but the
    queue would hold a stale value.  (H = 255, the largest, at 20 kHz: 12.75 ms, inside the
    50 ms watchdog.)"""
    for last in (H + 301, H + 300):                # the last command a far one, then a near one
        reach = H if last % 2 else H - 1
        out, flags, wd = alternating_run(H, last, last + reach + 3, fs=fs)
        want = np.array([sinus(n) for n in range(1, last + reach + 1)])
        np.testing.assert_array_equal(out[:last + reach], want)    # fresh, then the queue
        assert flags[last:last + reach] == [ARM | BRIDGED] * reach
        assert flags[:last] == [ARM] * last
        assert flags[last + reach:] == [ARM | UNBRIDGED] * 3
        np.testing.assert_array_equal(out[last + reach:], np.tile(want[-1], (3, 1)))  # held
        assert (wd.periods_fresh, wd.periods_bridged, wd.periods_unbridged) == (last, reach, 3)
        assert wd.late_periods == reach + 3 and wd.lookahead_used == reach
        assert wd.lookahead_exhausted == 3 and wd.trips == 0


def test_alternating_leads_through_the_wire_bridge_to_half_a_millivolt():
    H, last = 40, 341
    out, flags, _ = alternating_run(H, last, last + H, rot=ROT_200HZ, wire=True)
    want = np.array([sinus(n) for n in range(1, last + H + 1)])
    err = np.abs(out[last:] - want[last:]).max()
    print(f"\n{H}-period stall bridged through the wire (0.5 mV rows): max error {err * 1e3:.3f} mV")
    assert err <= 0.00025 + 1e-9 and flags[last:] == [ARM | BRIDGED] * H


@pytest.mark.parametrize("wire", [False, True])
def test_longer_stall_continues_with_rot_then_fades_at_the_trip(wire):
    """H = 40 queued periods (20 ms at 2 kHz), then the 1x continuation with rot, then the trip
    at the 50 ms default timeout, the 20 ms fade along the continuation, then zero; the flags
    say which, period by period, and the counters agree."""
    H, last, fs = 40, 101, 2000.0
    out, flags, wd = alternating_run(H, last, last + 200, rot=ROT_200HZ, wire=wire)
    assert wd.timeout_s == P.WATCHDOG_DEFAULT_S == 0.05 and wd.fade_n == 40
    trip = last + 101                         # first check more than 50 ms after the command
    assert wd.trips == 1 and wd.trip_time == pytest.approx(trip / fs)
    k = np.arange(1, last + 201) - (trip - 1)
    gain = np.clip((40 - k) / 40, 0.0, 1.0)
    want = np.array([sinus(n) for n in range(1, last + 201)]) * gain[:, None]
    err = np.abs(out - want).max()
    # through the wire the seeds of the continuation are off by <= 0.25 mV each; the recurrence
    # with |rot| < 1 keeps that bounded by about (0.25 + 0.25) mV / sin(2 pi 200/2000) = 0.85 mV
    tol = 1e-9 if not wire else 1e-3
    print(f"\n{'wire' if wire else 'floats'}: 40 bridged + 60 continued + 40 faded periods, "
          f"max error {err:.2e} V")
    assert err < tol
    assert np.all(out[trip - 1 + 39:] == 0.0)
    i = last
    assert flags[i:i + H] == [ARM | BRIDGED] * H
    assert flags[i + H:trip - 1] == [ARM | UNBRIDGED] * (trip - 1 - i - H)
    assert flags[trip - 1:trip - 1 + 40] == [TRIP | UNBRIDGED] * 40
    assert flags[trip - 1 + 40:] == [TRIP] * (len(flags) - (trip - 1 + 40))
    assert (wd.periods_fresh, wd.periods_bridged, wd.periods_unbridged) == (last, H, 60)
    assert wd.extrapolated == 60 and wd.late_periods == 100 and wd.trip_fades == 1


def test_lead_one_without_gaps_is_the_v2_rule():
    """Lead 1 on every command: rows for n+1..n+4 as in v2; 1..4 late periods get them, past
    that the continuation starts from the values of the 3rd and 4th rows (v2: v(3), v(4))."""
    s = 20
    wd = fed_wd(s, ROT_200HZ)
    got = np.array([list(wd.output_for(n)) for n in range(s, s + 11)])
    np.testing.assert_allclose(got, [sinus(n) for n in range(s, s + 11)], rtol=0, atol=1e-9)
    assert wd.cmd_seq == s and wd.lead == 1
    assert [wd.queued(s + 1 + j, 0) for j in range(4)] == [sinus(s + 1 + j)[0] for j in range(4)]
    assert math.isnan(wd.queued(s + 5, 0))


def test_a_nan_row_keeps_the_older_prediction_and_the_newest_value_wins():
    wd = armed_wd(60000)
    wd.output_for(10)
    a = np.full((S.AHEAD, S.N_AXES), 1.0)
    wd.command(0.5, 0.5, 0.5, 0.5, 0, 0, now=0.005, seq=10, ahead=a, lead=5)     # 15..18
    b = S.new_ahead()
    b[0, 1] = 2.0
    b[1] = 3.0
    wd.command(0.5, 0.5, 0.5, 0.5, 0, 0, now=0.0055, seq=11, ahead=b, lead=4)    # 15..18 again
    q = [[wd.queued(n, k) for k in range(4)] for n in range(15, 19)]
    assert q == [[1.0, 2.0, 1.0, 1.0], [3.0] * 4, [1.0] * 4, [1.0] * 4]
    assert all(math.isnan(wd.queued(n, 0)) for n in (11, 12, 13, 14, 19))
    outs = [list(wd.output_for(n)) for n in range(11, 20)]
    assert outs[0] == [0.5] * 4 and outs[4:8] == q                  # 11 fresh, 15..18 bridged
    assert outs[1] == outs[2] == outs[3] == [0.5] * 4               # nothing queued: held
    assert outs[8] == [1.0] * 4                                     # ... the last applied value
    # unbridged: 10 (only the ARM had come), 12..14, 19; fresh: 11
    assert wd.periods_bridged == 4 and wd.periods_unbridged == 5 and wd.periods_fresh == 1
    # a row arriving for a period the board already has a value for replaces it
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.01, seq=19, ahead=np.full((4, 4), -1.0), lead=1)
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.01, seq=19, ahead=np.full((4, 4), 7.0), lead=2)
    assert [wd.queued(n, 3) for n in (20, 21, 22, 23, 24)] == [-1.0, 7.0, 7.0, 7.0, 7.0]


def test_stale_slots_and_stale_commands_are_recognised():
    """The slot of sample i serves i + 256 too: it holds its index, so a prediction for i is
    never applied at i + 256; and a command that answers a sample long past cannot file rows
    for past periods over the slots of periods still to come."""
    wd = armed_wd(60000)
    wd.output_for(0)
    wd.command(0.25, 0.25, 0.25, 0.25, 0, 0, now=0.0, seq=0, ahead=np.full((4, 4), 5.0))
    for n in range(1, 257):                    # answered every period, no rows: fresh
        if n > 4:
            wd.command(0.25, 0.25, 0.25, 0.25, 0, 0, now=n / 2000.0, seq=n)
        wd.output_for(n)
    assert wd.queued(1, 0) == 5.0 and math.isnan(wd.queued(257, 0))
    assert wd.output_for(257) == [0.25] * 4 and wd.flags() == ARM | UNBRIDGED   # not 5.0
    # queue rows for 260..263, then a stale command answering 10 (rows 11..14 = slots 267..270
    # share with 11..14; and 260 - 256 = 4): nothing of it is filed
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.13, seq=257, ahead=np.full((4, 4), 0.75), lead=3)
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.13, seq=6, ahead=np.full((4, 4), 9.0), lead=1)
    assert [wd.queued(n, 0) for n in (260, 261, 262, 263)] == [0.75] * 4
    assert all(math.isnan(wd.queued(n, 0)) for n in (7, 8, 9, 10))
    # the stale command is the newest: its corr is not for these periods; the queue bridges
    wd.output_for(258)
    wd.output_for(259)
    assert wd.output_for(260) == [0.75] * 4 and wd.flags() == ARM | BRIDGED


def test_reevaluating_a_period_after_its_command_arrives_makes_it_fresh():
    """A real board re-evaluates the running period when a command arrives inside it: the
    same n again does not advance the continuation or count twice."""
    wd = armed_wd(60000)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.001, seq=4, rot=ROT_200HZ)
    wd.output_for(4)
    late = list(wd.output_for(5))              # the answer to 5 is late: continuation
    assert wd.flags() == ARM | UNBRIDGED and wd.periods_unbridged == 1
    assert late == pytest.approx([2 * ROT_200HZ - 0.0] * 4)         # v(4) = 1, v(3) = 0
    wd.command(0.5, 0.5, 0.5, 0.5, 0, 0, now=0.0026, seq=5, rot=ROT_200HZ)
    assert wd.output_for(5) == [0.5] * 4 and wd.flags() == ARM
    assert (wd.periods_fresh, wd.periods_unbridged) == (2, 0)
    assert wd.output_for(6) == pytest.approx([2 * ROT_200HZ * 0.5 - 1.0] * 4)   # from 1 and 0.5


def test_arm_and_disarm_empty_the_queue_and_the_period_bits():
    wd = armed_wd(60000)
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=1, ahead=np.full((4, 4), 0.5), lead=10)
    assert wd.queued(11, 2) == 0.5
    wd.output_for(2)
    assert wd.flags() == ARM | UNBRIDGED
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, now=0.001, seq=2)
    assert math.isnan(wd.queued(11, 2)) and wd.flags() == ARM
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.001, seq=2, ahead=np.full((4, 4), 0.5), lead=10)
    wd.output_for(3)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_DISARM, 0, now=0.002, seq=3)
    assert math.isnan(wd.queued(12, 2)) and wd.flags() == 0
    assert wd.output_for(12) == [0.0] * 4 and wd.flags() == 0      # disarmed: neither bit


def test_direct_command_with_a_bad_lead_files_no_rows():
    wd = armed_wd(60000)
    for bad in (0, 253, 2.5, math.nan):
        wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=1, ahead=np.full((4, 4), 0.5), lead=bad)
        assert wd.lead == 0 and all(math.isnan(wd.queued(n, 0)) for n in range(1, 260))
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=1, ahead=np.full((4, 4), 0.5), lead=252)
    assert wd.lead == 252 and wd.queued(253, 0) == wd.queued(256, 0) == 0.5


def test_stall_under_acceleration_drifts_by_pi_a_T_squared():
    """docs/safety.md, "How long may the board continue": the PC predicts at constant speed and
    the board continues at the last rot, so when the rotor accelerates by a (Hz/s) during a
    stall of T, the board's 1x correction lags the true one by pi a T^2: 7.5 deg at 1,000 rpm/s
    after the 50 ms default timeout.  A far row (lead 37, made ~18.5 ms before its period)
    carries the drift of its own age, ~1.0 deg.  Measured on the board model with the
    daemon's alternating leads, H = 40, both axes of one bearing (cos/sin: the phase is read
    with atan2)."""
    fs, f0, a, base = 2000.0, 200.0, 1000.0 / 60.0, 1000

    def phase(n):
        t = n / fs
        return 2 * math.pi * (f0 * t + a * t * t / 2)

    wd = P.BoardWatchdog(fs=fs)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, now=(base - 200) / fs, seq=base - 200)
    lag = {}
    for n in range(-200, 101):                 # the PC answers up to n = 0, then stalls
        k = base + n
        assert not wd.check(k / fs)
        if n <= 0:
            lead = 1 if n % 2 == 0 else 37
            f = f0 + a * n / fs                # the tach's speed now: predictions at constant f
            ph = [phase(n) + 2 * math.pi * f * (lead + j) / fs for j in range(S.AHEAD)]
            rows = np.array([[math.cos(p), math.sin(p), 0.0, 0.0] for p in ph])
            wd.command(math.cos(phase(n)), math.sin(phase(n)), 0.0, 0.0, 0, 0, now=k / fs + 1e-5,
                       seq=k, ahead=rows, rot=math.cos(2 * math.pi * f / fs), lead=lead)
        o = wd.output_for(k)
        d = phase(n) - math.atan2(o[1], o[0])
        lag[n] = math.degrees((d + math.pi) % (2 * math.pi) - math.pi)
        assert math.hypot(o[0], o[1]) == pytest.approx(1.0, abs=1e-3)   # rot and seeds: f(0), f(-1)
    want = math.degrees(math.pi * a * 0.05 ** 2)
    print(f"\n1,000 rpm/s: the board's correction lags by {lag[100]:.2f} deg after a 50 ms stall "
          f"(pi a T^2 = {want:.2f} deg); a far row 5 ms into it: {lag[10]:.2f} deg")
    assert want == pytest.approx(7.5, abs=0.01)
    assert lag[100] == pytest.approx(want, abs=0.2)
    assert lag[10] == pytest.approx(math.degrees(math.pi * a * (37.5 / fs) ** 2), abs=0.1)
    assert 2 * math.sin(math.radians(want) / 2) == pytest.approx(0.131, abs=0.001)   # 13 %
    assert math.sqrt(1 / (3 * a)) == pytest.approx(0.1414, abs=1e-4)    # 60 deg after 141 ms
