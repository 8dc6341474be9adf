"""The ambalance wire protocol: frame layouts, encode/decode, CRC, stream parser, board watchdog.

Used by the PC-side drivers (``drivers.serialport``, ``drivers.canbus``) and by the HIL bench
(``hil_sim.serve``).  The byte-level specification for the board programmer is
``docs/protocol.md``; this package is its executable form, and the two must agree.

Frames (all little-endian, fixed size)::

    sample  board -> PC, one per tick   62 bytes  sync A5 5A | ver | 'S' | seq u32 | t_ns u64 |
                                                  sensor f32 x4 | control f32 x4 | tach f32 |
                                                  edge_age f32 | edges u16 | flags u16 | crc u16
    command PC -> board, one per sample 66 bytes  sync A5 5A | ver 3 | 'C' | seq u32 |
                                                  correction f32 x4 | flags u8 | lead-1 u8 |
                                                  wd_us u16 | ahead i16 x (4 rows x 4 axes) |
                                                  rot f32 | crc u16

Command frames are version 3: the look-ahead block holds :data:`drivers.sample.AHEAD` rows of
predicted corrections (int16 at 0.5 mV per LSB, -32768 = no prediction), row ``j`` for the
period that starts at sample ``seq + lead + j``; ``lead`` (1 .. :data:`MAX_LEAD`) travels as
``lead - 1`` in the high byte of the u16 ``flags`` field.  The board files the rows in its
prediction queue (:data:`QLEN` periods keyed by sample index) and applies the queued value over
a period whose command is late; ``rot`` = cos(2 pi f_rot / fs), the rotation of the 1x tone
over one period (NaN = unknown), continues the correction where nothing is queued and fades it
out on a trip (see :class:`BoardWatchdog`).  Version 2 has the same layout with the high byte
of ``flags`` reserved (0): it decodes as ``lead`` 1.  Version 1 (30 bytes, no look-ahead, rot
NaN) is still decoded.  Encoders send version 3 unless asked otherwise.  Sample frames are
version 1.

The CRC is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor; check
value 0x29B1 over ``b"123456789"``) over every byte after the sync word up to the CRC.  On CAN
(FD) the frame is sent without its sync word and zero-padded to the next CAN FD length
(sample: 60 -> 64 bytes, command v3/v2: 64 bytes as it is, command v1: 28 -> 32 bytes).

Real-time notes: the ``*_into`` / ``encode_*`` functions and :class:`StreamParser` work on
preallocated ``bytearray``/``memoryview`` buffers with ``struct.Struct.pack_into`` /
``unpack_from`` and the C CRC (``binascii.crc_hqx``, proven equal to the table implementation
:func:`crc16_ccitt` in the tests); they allocate no buffers per frame (CPython still creates
small transient objects such as the unpacked tuple).  :func:`crc16_ccitt` is the reference
(pure-Python table) implementation and is not meant for the hot path.

This package is the public API (``from drivers import protocol as P``; every name in
``__all__`` is ``P.<name>``; what only the parts share -- the ``struct`` layouts, the internal
status ``SILENT``, the CRC table -- stays in its part).  Its parts, each one concern:

* :mod:`drivers.protocol.layout` -- the numbers: layouts, ranges, status codes, the record;
* :mod:`drivers.protocol.crc` -- CRC-16/CCITT-FALSE (reference and fast);
* :mod:`drivers.protocol.ahead` -- look-ahead volts <-> int16 wire values (jitted kernels);
* :mod:`drivers.protocol.codec` -- one frame encoded / decoded, serial and CAN FD;
* :mod:`drivers.protocol.stream` -- :class:`StreamParser`, frames found in a serial byte stream;
* :mod:`drivers.protocol.watchdog` -- :class:`BoardWatchdog`, the board side's reference model
  (its set-up check :func:`watchdog_fade_periods` serves the C core's too).

Each part imports only the standard library, numpy/numba, ``drivers.sample`` and the parts
listed above it; nothing here imports another package of ours.
"""

from __future__ import annotations

from .ahead import ahead_clean_into, ahead_to_raw, ahead_to_raw_into, warmup
from .codec import (decode_command_can, decode_command_frame, decode_sample_can,
                    decode_sample_frame, encode_command_into, encode_sample_into)
from .crc import CRC16_CHECK, crc16_ccitt, crc16_fast
from .layout import (AHEAD_LSB_V, AHEAD_NONE, BAD_CODES, BAD_CRC, BAD_LENGTH, BAD_SYNC, BAD_TYPE,
                     BAD_VALUE, BAD_VERSION, CAN_COMMAND_DLEN, CAN_COMMAND_V1_DLEN,
                     CAN_ID_BASE_DEFAULT, CAN_ID_COMMAND_OFFSET, CAN_ID_SAMPLE_OFFSET,
                     CAN_SAMPLE_DLEN, CMD_AHEAD, CMD_ARM, CMD_CORR, CMD_DISARM, CMD_FLAGS, CMD_LEAD,
                     CMD_ROT, CMD_SEQ, CMD_VERSION, CMD_WD_US, COMMAND_FRAME_LEN, COMMAND_REC_LEN,
                     COMMAND_V1_FRAME_LEN, COMMAND_VERSION, COMMAND_VOLT_LIMIT, EDGE_AGE_MAX_S,
                     MAX_LEAD, N_AHEAD, NEED_MORE, OK, QLEN, ROT_LIMIT, SAMPLE_FRAME_LEN,
                     SAMPLE_VERSION, SAMPLE_VOLT_LIMIT, STATUS_NAMES, SYNC, TRIP_FADE_DEFAULT_S,
                     TYPE_COMMAND, WATCHDOG_DEFAULT_S, WATCHDOG_MAX_US)
from .stream import StreamParser
from .watchdog import BoardWatchdog, watchdog_fade_periods

__all__ = [
    # layout
    "AHEAD_LSB_V", "AHEAD_NONE", "BAD_CODES", "BAD_CRC", "BAD_LENGTH", "BAD_SYNC", "BAD_TYPE",
    "BAD_VALUE", "BAD_VERSION", "CAN_COMMAND_DLEN", "CAN_COMMAND_V1_DLEN", "CAN_ID_BASE_DEFAULT",
    "CAN_ID_COMMAND_OFFSET", "CAN_ID_SAMPLE_OFFSET", "CAN_SAMPLE_DLEN", "CMD_AHEAD", "CMD_ARM",
    "CMD_CORR", "CMD_DISARM", "CMD_FLAGS", "CMD_LEAD", "CMD_ROT", "CMD_SEQ", "CMD_VERSION",
    "CMD_WD_US", "COMMAND_FRAME_LEN", "COMMAND_REC_LEN", "COMMAND_V1_FRAME_LEN", "COMMAND_VERSION",
    "COMMAND_VOLT_LIMIT", "EDGE_AGE_MAX_S", "MAX_LEAD", "N_AHEAD", "NEED_MORE", "OK", "QLEN",
    "ROT_LIMIT", "SAMPLE_FRAME_LEN", "SAMPLE_VERSION", "SAMPLE_VOLT_LIMIT", "STATUS_NAMES", "SYNC",
    "TRIP_FADE_DEFAULT_S", "TYPE_COMMAND", "WATCHDOG_DEFAULT_S", "WATCHDOG_MAX_US",
    # crc
    "CRC16_CHECK", "crc16_ccitt", "crc16_fast",
    # ahead
    "ahead_clean_into", "ahead_to_raw", "ahead_to_raw_into", "warmup",
    # codec
    "decode_command_can", "decode_command_frame", "decode_sample_can", "decode_sample_frame",
    "encode_command_into", "encode_sample_into",
    # stream, watchdog
    "StreamParser", "BoardWatchdog", "watchdog_fade_periods",
]
