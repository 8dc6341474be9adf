"""Wire protocol, the byte stream: the parser resyncs under garbage and reports each damaged
frame once; fuzzed frames never crash a decoder."""

from __future__ import annotations

import math
import struct

import numpy as np
from hypothesis import given, settings, strategies as st

from drivers import protocol as P
from drivers import sample as S

from tests._wire_cases import ahead_v, corr, frame, leads, make_sample, rots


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
