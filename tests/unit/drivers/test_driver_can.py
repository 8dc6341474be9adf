"""The CAN driver over python-can's virtual bus and UDP multicast: round trip, bad frames and
stray datagrams counted, not fatal.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

import drivers
from drivers import protocol as P
from drivers import sample as S


# --- CAN over python-can's virtual bus --------------------------------------------------------
def test_can_virtual_round_trip_and_bad_frames():
    import can
    ch = f"amb-test-{os.getpid()}"
    board = can.Bus(interface="virtual", channel=ch)
    sample = S.new_sample()
    rec = np.zeros(P.COMMAND_REC_LEN)

    def send(seq, sensor0=0.1, mutate=None, dlen=P.CAN_SAMPLE_DLEN, arb=0x101):
        s = S.new_sample()
        s[S.SEQ] = seq
        s[S.SENSOR] = sensor0
        data = bytearray(P.CAN_SAMPLE_DLEN)
        P.encode_sample_into(data, s, sync=False)
        if mutate:
            mutate(data)
        board.send(can.Message(arbitration_id=arb, is_extended_id=False, is_fd=True, data=data[:dlen]))

    try:
        with drivers.open_driver("can", interface="virtual", channel=ch) as drv:
            send(1)
            send(2, mutate=lambda d: d.__setitem__(30, d[30] ^ 1))   # CRC
            send(3, dlen=48)                                         # wrong length
            send(4, sensor0=math.inf)                                # value
            send(5, arb=0x123)                                       # someone else's frame
            send(6)
            send(6)                                                  # duplicate
            got = []
            while drv.read(sample, 0.02):
                got.append(int(sample[S.SEQ]))
                assert np.isfinite(sample[S.SENSOR])
            assert got == [1, 6]
            h = drv.health()
            assert h["bad_crc"] == 1 and h["bad_length"] == 1 and h["bad_value"] == 1
            assert h["duplicates"] == 1 and h["frames_bad"] == 3 and h["seq_gaps"] == 4
            drv.arm()
            ahead = S.new_ahead()
            ahead[0] = (0.75, -0.75, 0.0, 0.25)
            drv.write(np.array([1.0, -1.0, 0.5, -0.5]), ahead)
            msgs = [board.recv(0.1) for _ in range(2)]
            assert all(m is not None and m.arbitration_id == 0x100 and m.is_fd for m in msgs)
            assert all(len(m.data) == P.CAN_COMMAND_DLEN for m in msgs)
            assert P.decode_command_can(msgs[0].data, rec) == P.OK and rec[P.CMD_FLAGS] == P.CMD_ARM
            assert np.all(np.isnan(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD]))
            assert P.decode_command_can(msgs[1].data, rec) == P.OK and rec[P.CMD_SEQ] == 6
            np.testing.assert_array_equal(rec[P.CMD_CORR:P.CMD_CORR + 4], [1.0, -1.0, 0.5, -0.5])
            np.testing.assert_array_equal(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD], ahead.reshape(-1))
        m = board.recv(0.1)                          # close() sends a DISARM
        assert m is not None and P.decode_command_can(m.data, rec) == P.OK
        assert rec[P.CMD_FLAGS] == P.CMD_DISARM
    finally:
        board.shutdown()


def test_can_udp_multicast_stray_datagram_is_counted_not_fatal():
    pytest.importorskip("msgpack")
    import can
    import socket
    port = 44900 + os.getpid() % 90
    group = "239.74.163.2"
    board = can.Bus(interface="udp_multicast", channel=group, port=port)
    sample = S.new_sample()
    try:
        with drivers.open_driver("can", interface="udp_multicast", channel=group, port=port) as drv:
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            tx.sendto(b"\xc1 not msgpack at all", (group, port))
            tx.close()
            s = S.new_sample()
            s[S.SEQ] = 9
            data = bytearray(P.CAN_SAMPLE_DLEN)
            P.encode_sample_into(data, s, sync=False)
            time.sleep(0.01)
            board.send(can.Message(arbitration_id=0x101, is_extended_id=False, is_fd=True, data=data))
            assert drv.read(sample, 1.0) and sample[S.SEQ] == 9
            assert drv.health()["rx_errors"] >= 1
    finally:
        board.shutdown()
