"""Wire protocol, one frame: CRC, the layout against the doc, sample and command round trips
(command v3 with the look-ahead and its lead, v2 and v1 still decoded), bad values, bit flips,
CAN FD checks, rot, and the DBC file."""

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

from tests._wire_cases import ROT_200HZ, ahead_v, corr, frame, leads, make_sample, rots


DBC = Path(__file__).resolve().parents[3] / "drivers" / "ambalance.dbc"

volts = st.floats(-P.SAMPLE_VOLT_LIMIT, P.SAMPLE_VOLT_LIMIT, allow_nan=False, width=32)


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


def expected_ahead(v: float) -> float:
    """Independent of the codec: what the board gets for a look-ahead value sent as v."""
    if not math.isfinite(v):
        return math.nan
    v = min(max(v, -10.0), 10.0)
    q = v / 0.0005
    return round(q) * 0.0005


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
