"""The wire protocol's numbers: frame layouts, value ranges, status codes, the command record.

Owns every constant of docs/protocol.md that the codec, the stream parser, the board watchdog,
the drivers and the firmware's conformance tests share: sync word, versions and types, the
``struct`` layouts of the serial frames and of their CAN (sync-less) forms, the command flags
and the look-ahead encoding, the value ranges a receiver enforces, the CAN ids and data
lengths, the decode status codes and the layout of the decoded command record
(``float64[COMMAND_REC_LEN]``).  Plain constants and ``struct.Struct`` objects, nothing that
runs.  Imports only ``struct`` and ``drivers.sample``.
"""

from __future__ import annotations

import struct

from drivers import sample as S

# --- constants -----------------------------------------------------------------------------
SYNC = b"\xa5\x5a"              # on the wire in this order
SYNC_U16 = 0x5AA5               # the same two bytes read as little-endian uint16
SAMPLE_VERSION = 1
COMMAND_VERSION = 3             # what the encoders send (look-ahead block with a lead)
COMMAND_VERSION_V2 = 2          # still decoded: the v3 layout, lead fixed at 1
COMMAND_VERSION_V1 = 1          # still decoded: no look-ahead
TYPE_SAMPLE = 0x53              # 'S'
TYPE_COMMAND = 0x43             # 'C'

# the serial frames; their CAN FD form is the same bytes without the sync word (*_NOSYNC_*)
SAMPLE_STRUCT = struct.Struct("<HBBIQ4f4fffHHH")
COMMAND_STRUCT = struct.Struct(f"<HBBI4fHH{S.AHEAD * S.N_AXES}hfH")  # versions 3 and 2
COMMAND_V1_STRUCT = struct.Struct("<HBBI4fHHH")                      # version 1
SAMPLE_FRAME_LEN = SAMPLE_STRUCT.size           # 62
COMMAND_FRAME_LEN = COMMAND_STRUCT.size         # 66 (versions 3 and 2)
COMMAND_V1_FRAME_LEN = COMMAND_V1_STRUCT.size   # 30 (version 1)
SAMPLE_NOSYNC_STRUCT = struct.Struct("<BBIQ4f4fffHHH")
COMMAND_V1_NOSYNC_STRUCT = struct.Struct("<BBI4fHHH")
CRC_STRUCT = struct.Struct("<H")
# command versions 3 and 2 in three pieces: head, look-ahead block, rot (then the CRC)
CMD_HEAD_STRUCT = struct.Struct("<HBBI4fHH")    # serial command up to the look-ahead block
CMD_HEAD_NOSYNC_STRUCT = struct.Struct("<BBI4fHH")
N_AHEAD = S.AHEAD * S.N_AXES                    # 16 look-ahead values
AHEAD_STRUCT = struct.Struct(f"<{N_AHEAD}h")
AHEAD_OFF = CMD_HEAD_STRUCT.size                # 28: look-ahead block offset in the serial frame
F32_STRUCT = struct.Struct("<f")
ROT_OFF = AHEAD_OFF + 2 * N_AHEAD               # 60: rot (f32) offset in the serial frame

# command flags: the low byte of the u16 field (its high byte carries lead - 1 in version 3)
CMD_ARM = 0x0001                # arm / re-arm the board watchdog (clears TRIPPED)
CMD_DISARM = 0x0002             # disarm: outputs to zero, watchdog off
CMD_FLAGS_MASK = 0x00FF         # the flag bits; version 3: (lead - 1) << 8 above them
MAX_LEAD = 252                  # lead 1..252: the last row (lead + 3) stays within QLEN - 1
QLEN = 256                      # the board's prediction queue: periods, keyed by sample index

# sample flags (u16) are the drivers.sample FLAG_* bits
# value ranges: anything outside is not a measurement and the frame is rejected as bad
SAMPLE_VOLT_LIMIT = 12.0        # |sensor|, |control|, |tach| <= 12 V (the +-10 V analog range + 20 %)
EDGE_AGE_MAX_S = 60.0           # 0 <= edge age <= 60 s, or NaN (board does not time-stamp edges)
COMMAND_VOLT_LIMIT = 10.0       # |correction| <= 10 V (board rejects frames beyond; PC clamps)
AHEAD_LSB_V = 0.0005            # look-ahead: 0.5 mV per int16 step (range +-16.3835 V on the wire)
AHEAD_NONE = -32768             # look-ahead raw value "no prediction" (the board holds)
AHEAD_RAW_LIMIT = 20000         # |raw| <= 20000 (= the +-10 V corr rule); beyond: frame rejected
ROT_LIMIT = 1.0                 # |rot| <= 1 (a cosine) or NaN (unknown); beyond: frame rejected
WATCHDOG_DEFAULT_S = 0.050      # board default when a command carries wd_us == 0
TRIP_FADE_DEFAULT_S = 0.020     # a watchdog trip fades the outputs to zero over this long
WATCHDOG_MAX_US = 0xFFFF

# CAN
CAN_ID_BASE_DEFAULT = 0x100
CAN_ID_COMMAND_OFFSET = 0       # PC -> board, the higher priority of the two
CAN_ID_SAMPLE_OFFSET = 1        # board -> PC
CAN_SAMPLE_DLEN = 64            # CAN FD data length (DLC 15)
CAN_COMMAND_DLEN = 64           # CAN FD data length (DLC 15), command versions 3/2 (no padding)
CAN_COMMAND_V1_DLEN = 32        # CAN FD data length (DLC 13) of a version-1 command (still decoded)

# decode status codes (0 = a good frame); the drivers count each kind
OK = 0
NEED_MORE = 1                   # stream parser: no complete frame buffered yet
BAD_SYNC = 2                    # bytes skipped looking for the sync word
BAD_VERSION = 3
BAD_TYPE = 4
BAD_CRC = 5
BAD_VALUE = 6                   # NaN / inf / out-of-range value in a frame whose CRC was good
BAD_LENGTH = 7                  # CAN: data length not the frame's
SILENT = 8                      # internal: an error inside an already counted damaged frame
STATUS_NAMES = ("ok", "need_more", "bad_sync", "bad_version", "bad_type", "bad_crc",
                "bad_value", "bad_length", "silent")
BAD_CODES = (BAD_SYNC, BAD_VERSION, BAD_TYPE, BAD_CRC, BAD_VALUE, BAD_LENGTH)

# the decoded command record (float64[COMMAND_REC_LEN]) that decode_command_frame / _can fill
CMD_SEQ = 0
CMD_CORR = 1                    # 1..4
CMD_FLAGS = 5                   # the flag bits (the field's low byte; the lead is CMD_LEAD)
CMD_WD_US = 6
CMD_VERSION = 7                 # the frame's version (1: no look-ahead, 2, 3)
CMD_AHEAD = 8                   # 8..23: look-ahead volts, row-major [row j][axis], NaN = no prediction
CMD_ROT = CMD_AHEAD + N_AHEAD   # 24: cos(2 pi f_rot / fs), NaN = unknown (and in version 1)
CMD_LEAD = CMD_ROT + 1          # 25: row j is for the period starting at seq + lead + j (v1, v2: 1)
COMMAND_REC_LEN = CMD_LEAD + 1  # 26
