"""Conformance of the board's C firmware core (firmware/core, through hil_sim.cboard) with the
Python codecs and board watchdog on the worked examples of docs/protocol.md: the same CRC, the
same bytes, the same decoded records, the same queue after both commands.
"""

from __future__ import annotations

import random

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S
from hil_sim import cboard as C

from tests._firmware_cases import _rec, _same_rec


# the worked examples of docs/protocol.md (serial bytes)
SAMPLE_EX = bytes.fromhex(
    "a55a015307000000e067350000000000cdcccc3dcdcc4cbe9a99993ecdccccbe"
    "0000803f0000004000004040000080400000a0406f12833a030001009f7c")
CMD_EX1 = bytes.fromhex(
    "a55a0343070000000000003f000080be0000000000000000010050c32003a8fd"
    "00000000f40144fd0000000000800080008000800080008000800080bd1b4f3fbb73")
CMD_EX2 = bytes.fromhex(
    "a55a034308000000cdcccc3e9a9999be000000000000000000240000fa0018fc"
    "000000007d0095fc0000000000800080008000800080008000800080bd1b4f3f8f78")
CMD_EX_V2 = bytes.fromhex(
    "a55a0243070000000000003f000080be0000000000000000010050c32003a8fd"
    "00000000f40144fd0000000000800080008000800080008000800080bd1b4f3f6708")
CMD_EX_V1 = bytes.fromhex("a55a0143070000000000003f000080be0000000000000000010050c340a3")
CMD_EXAMPLES = (CMD_EX1, CMD_EX2, CMD_EX_V2, CMD_EX_V1)


# --- codec -------------------------------------------------------------------------------------
def test_crc_matches_the_reference():
    assert C.crc16(b"123456789") == P.CRC16_CHECK == 0x29B1
    rng = random.Random(1)
    for _ in range(200):
        data = bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 80)))
        assert C.crc16(data) == P.crc16_ccitt(data)


def test_worked_example_sample_frame_is_byte_identical():
    s = S.new_sample()
    s[S.SEQ], s[S.T] = 7, 0.0035
    s[S.SENSOR:S.SENSOR + 4] = [0.1, -0.2, 0.3, -0.4]
    s[S.CONTROL:S.CONTROL + 4] = [1, 2, 3, 4]
    s[S.TACH], s[S.TACH_EDGE_AGE], s[S.TACH_EDGES], s[S.FLAGS] = 5.0, 0.001, 3, 1
    bp, bc = bytearray(62), bytearray(62)
    assert P.encode_sample_into(bp, s) == C.encode_sample_into(bc, s) == 62
    assert bytes(bc) == bytes(bp) == SAMPLE_EX
    bp, bc = bytearray(62), bytearray(62)
    assert P.encode_sample_into(bp, s, sync=False) == C.encode_sample_into(bc, s, sync=False) == 60
    assert bytes(bc[:60]) == bytes(bp[:60]) == SAMPLE_EX[2:]


@pytest.mark.parametrize("frame", CMD_EXAMPLES, ids=("v3", "v3-lead37", "v2", "v1"))
def test_worked_example_commands_decode_identically(frame):
    a, b = _rec(), _rec()
    assert P.decode_command_frame(frame, a) == C.decode_command_frame(frame, b) == P.OK
    assert _same_rec(a, b)
    data = frame[2:] + bytes((64 if len(frame) == 66 else 32) - (len(frame) - 2))
    a2, b2 = _rec(), _rec()
    assert P.decode_command_can(data, a2) == C.decode_command_can(data, b2) == P.OK
    assert _same_rec(a2, b2) and _same_rec(a, a2)


def test_worked_example_queue_after_both_commands():
    """docs/protocol.md: after both answers the queue holds sample 9's row of the first and
    45, 46 of the second; the answer to 9 late -> BRIDGED in sample 10, on both boards."""
    res = []
    for wd in (P.BoardWatchdog(), C.CWatchdog()):
        rec = _rec()
        wd.output_for(7)
        P.decode_command_frame(CMD_EX1, rec)
        wd.command_rec(rec, 0.0036)
        wd.output_for(8)
        P.decode_command_frame(CMD_EX2, rec)
        wd.command_rec(rec, 0.0041)
        q = [[wd.queued(n, a) for a in range(4)] for n in (9, 45, 46, 47)]
        out9 = list(wd.output_for(9))
        res.append((q, out9, wd.flags()))
    (qp, op, fp), (qc, oc, fc) = res
    raw_p, raw_c = np.rint(np.array(qp) * 2000), np.rint(np.array(qc) * 2000)   # 0.5 mV steps
    np.testing.assert_array_equal(raw_p, raw_c)
    assert raw_p[0].tolist() == [500, -700, 0, 0] and raw_p[1][:2].tolist() == [250, -1000]
    assert raw_p[2][:2].tolist() == [125, -875] and np.all(np.isnan(raw_p[3]))
    assert fp == fc == S.FLAG_WATCHDOG_ARMED | S.FLAG_BRIDGED
    np.testing.assert_allclose(oc, op, atol=1e-7)
