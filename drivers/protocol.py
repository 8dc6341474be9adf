"""The ambalance wire protocol: one place for frame layouts, encode/decode, CRC and the board watchdog.

Used by the PC-side drivers (``drivers.serialport``, ``drivers.canbus``) and by the HIL bench
(``hil_sim.serve``).  The byte-level specification for the board programmer is
``docs/protocol.md``; this module is its executable form, and the two must agree.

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
"""

from __future__ import annotations

import binascii
import math
import struct

import numpy as np
from numba import njit

from drivers import sample as S

# --- constants -----------------------------------------------------------------------------
SYNC = b"\xa5\x5a"              # on the wire in this order
SYNC_U16 = 0x5AA5               # the same two bytes read as little-endian uint16
SAMPLE_VERSION = 1
COMMAND_VERSION = 3             # what the encoders send (look-ahead block with a lead)
COMMAND_VERSION_V2 = 2          # still decoded: the v3 layout, lead fixed at 1
COMMAND_VERSION_V1 = 1          # still decoded: no look-ahead
VERSION = SAMPLE_VERSION        # the sample frame's version (kept name)
TYPE_SAMPLE = 0x53              # 'S'
TYPE_COMMAND = 0x43             # 'C'

SAMPLE_STRUCT = struct.Struct("<HBBIQ4f4fffHHH")
COMMAND_STRUCT = struct.Struct(f"<HBBI4fHH{S.AHEAD * S.N_AXES}hfH")  # versions 3 and 2
COMMAND_V1_STRUCT = struct.Struct("<HBBI4fHHH")                      # version 1
SAMPLE_FRAME_LEN = SAMPLE_STRUCT.size           # 62
COMMAND_FRAME_LEN = COMMAND_STRUCT.size         # 66 (versions 3 and 2)
COMMAND_V1_FRAME_LEN = COMMAND_V1_STRUCT.size   # 30 (version 1)
_CRC_STRUCT = struct.Struct("<H")
_CMD_HEAD = struct.Struct("<HBBI4fHH")          # serial command up to the look-ahead block
_CMD_HEAD_NOSYNC = struct.Struct("<BBI4fHH")
N_AHEAD = S.AHEAD * S.N_AXES                    # 16 look-ahead values
_AHEAD_STRUCT = struct.Struct(f"<{N_AHEAD}h")
_AHEAD_OFF = _CMD_HEAD.size                     # 28: look-ahead block offset in the serial frame
_F32_STRUCT = struct.Struct("<f")
_ROT_OFF = _AHEAD_OFF + 2 * N_AHEAD             # 60: rot (f32) offset in the serial frame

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

# command record layout (float64[COMMAND_REC_LEN]) produced by decode_command_into
CMD_SEQ = 0
CMD_CORR = 1                    # 1..4
CMD_FLAGS = 5                   # the flag bits (the field's low byte; the lead is CMD_LEAD)
CMD_WD_US = 6
CMD_VERSION = 7                 # the frame's version (1: no look-ahead, 2, 3)
CMD_AHEAD = 8                   # 8..23: look-ahead volts, row-major [row j][axis], NaN = no prediction
CMD_ROT = CMD_AHEAD + N_AHEAD   # 24: cos(2 pi f_rot / fs), NaN = unknown (and in version 1)
CMD_LEAD = CMD_ROT + 1          # 25: row j is for the period starting at seq + lead + j (v1, v2: 1)
COMMAND_REC_LEN = CMD_LEAD + 1  # 26


# --- CRC-16/CCITT-FALSE --------------------------------------------------------------------
def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
        table.append(crc)
    return tuple(table)


CRC16_TABLE = _make_table()
CRC16_CHECK = 0x29B1            # crc16_ccitt(b"123456789")


def crc16_ccitt(data, crc: int = 0xFFFF) -> int:
    """Reference table-driven CRC-16/CCITT-FALSE of ``data`` (bytes-like). Not RT-optimised."""
    tab = CRC16_TABLE
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ tab[((crc >> 8) ^ b) & 0xFF]
    return crc


def crc16_fast(buf, start: int, stop: int) -> int:
    """CRC-16/CCITT-FALSE of ``buf[start:stop]`` via the C ``binascii.crc_hqx`` (same algorithm).

    RT-safe (no buffer copy: a memoryview slice).
    """
    return binascii.crc_hqx(memoryview(buf)[start:stop], 0xFFFF)


# --- encode ----------------------------------------------------------------------------------
_F32_MAX = 3.4028234663852886e38


def _f32(v: float) -> float:
    """Saturate a finite value that float32 cannot hold to +-inf (NaN/inf pass unchanged)."""
    if v > _F32_MAX:
        return math.inf
    if v < -_F32_MAX:
        return -math.inf
    return v


def encode_sample_into(buf, sample, offset: int = 0, *, sync: bool = True) -> int:
    """Pack ``sample`` (float64[SAMPLE_LEN]) as a sample frame into ``buf`` at ``offset``.

    With ``sync=False`` the frame is written without its sync word (the CAN form: 60 bytes).
    Returns the number of bytes written.  Values beyond float32 are sent as +-inf (which the
    receiver rejects); NaN is sent as NaN.  RT-safe (no buffer allocation).
    """
    seq = int(sample[S.SEQ]) & 0xFFFFFFFF
    t = float(sample[S.T])
    t_ns = int(round(t * 1e9)) if math.isfinite(t) and t >= 0.0 else 0
    t_ns &= 0xFFFFFFFFFFFFFFFF
    edge_age = float(sample[S.TACH_EDGE_AGE])
    edges = int(sample[S.TACH_EDGES]) & 0xFFFF if math.isfinite(sample[S.TACH_EDGES]) else 0
    flags = int(sample[S.FLAGS]) & 0xFFFF if math.isfinite(sample[S.FLAGS]) else 0
    s0, s1, s2, s3 = (_f32(float(sample[S.SENSOR + i])) for i in range(4))
    c0, c1, c2, c3 = (_f32(float(sample[S.CONTROL + i])) for i in range(4))
    tach = _f32(float(sample[S.TACH]))
    if sync:
        SAMPLE_STRUCT.pack_into(buf, offset, SYNC_U16, VERSION, TYPE_SAMPLE, seq, t_ns,
                                s0, s1, s2, s3, c0, c1, c2, c3, tach, _f32(edge_age),
                                edges, flags, 0)
        crc = crc16_fast(buf, offset + 2, offset + SAMPLE_FRAME_LEN - 2)
        _CRC_STRUCT.pack_into(buf, offset + SAMPLE_FRAME_LEN - 2, crc)
        return SAMPLE_FRAME_LEN
    # CAN form: the same bytes without the sync word
    _SAMPLE_NOSYNC.pack_into(buf, offset, VERSION, TYPE_SAMPLE, seq, t_ns,
                             s0, s1, s2, s3, c0, c1, c2, c3, tach, _f32(edge_age),
                             edges, flags, 0)
    crc = crc16_fast(buf, offset, offset + SAMPLE_FRAME_LEN - 4)
    _CRC_STRUCT.pack_into(buf, offset + SAMPLE_FRAME_LEN - 4, crc)
    return SAMPLE_FRAME_LEN - 2


_SAMPLE_NOSYNC = struct.Struct("<BBIQ4f4fffHHH")
_COMMAND_NOSYNC = struct.Struct(f"<BBI4fHH{N_AHEAD}hfH")
_COMMAND_V1_NOSYNC = struct.Struct("<BBI4fHHH")
_NO_AHEAD_RAW = (AHEAD_NONE,) * N_AHEAD
_I16 = np.dtype("<i2")
_AHEAD_SCALE = 1.0 / AHEAD_LSB_V      # 2000 steps per volt


def ahead_to_raw(v: float) -> int:
    """One look-ahead value in volts -> its int16 wire value: NaN/inf -> :data:`AHEAD_NONE`
    (no prediction), beyond +-10 V clamped to +-10 V (+-20000), else round(v / 0.5 mV).  RT-safe."""
    if v != v or v == math.inf or v == -math.inf:
        return AHEAD_NONE
    r = int(round(v * _AHEAD_SCALE))
    if r > AHEAD_RAW_LIMIT:
        return AHEAD_RAW_LIMIT
    if r < -AHEAD_RAW_LIMIT:
        return -AHEAD_RAW_LIMIT
    return r


@njit(cache=True)
def _ahead_raw_kernel(src, raw):  # pragma: no cover - jitted
    """src float64[AHEAD, N_AXES] volts -> raw int16[AHEAD * N_AXES] wire values (row-major)."""
    nax = src.shape[1]
    for j in range(src.shape[0]):
        for i in range(nax):
            v = src[j, i]
            k = j * nax + i
            if v != v or v == np.inf or v == -np.inf:
                raw[k] = AHEAD_NONE
            elif v >= COMMAND_VOLT_LIMIT:
                raw[k] = AHEAD_RAW_LIMIT
            elif v <= -COMMAND_VOLT_LIMIT:
                raw[k] = -AHEAD_RAW_LIMIT
            else:
                raw[k] = np.int16(np.rint(v * 2000.0))


@njit(cache=True)
def _ahead_clean_kernel(src, lim, dst, counts):  # pragma: no cover - jitted
    """Sanitise src float64[AHEAD, N_AXES] into dst: NaN stays NaN (no prediction), +-inf ->
    NaN (counts[0] += 1 each), beyond +-lim clamped (counts[1] += 1 each)."""
    for j in range(src.shape[0]):
        for i in range(src.shape[1]):
            v = src[j, i]                # NaN fails every test below and stays NaN
            if v == np.inf or v == -np.inf:
                v = np.nan
                counts[0] += 1
            elif v > lim:
                v = lim
                counts[1] += 1
            elif v < -lim:
                v = -lim
                counts[1] += 1
            dst[j, i] = v


def ahead_to_raw_into(ahead, raw) -> None:
    """Convert a look-ahead ``float64[AHEAD, N_AXES]`` (volts, NaN = no prediction) into its
    16 int16 wire values in ``raw`` (``np.empty(N_AHEAD, np.int16)``), as :func:`ahead_to_raw`
    does per value.  RT-safe (one jitted call, no allocation); the caller keeps both arrays
    (no checks here: :meth:`drivers.base.Driver.write` has validated the shape)."""
    _ahead_raw_kernel(ahead, raw)


def ahead_clean_into(ahead, dst, counts) -> None:
    """Copy ``ahead`` (float64[AHEAD, N_AXES]) into ``dst`` sanitised for sending: NaN kept
    (no prediction), +-inf -> NaN (``counts[0]`` += 1 each), beyond +-10 V clamped (``counts[1]``
    += 1 each).  ``counts`` is an int64[2].  RT-safe (one jitted call, no allocation)."""
    _ahead_clean_kernel(ahead, COMMAND_VOLT_LIMIT, dst, counts)


def warmup() -> None:
    """Compile (or load from the numba cache) the look-ahead kernels.  Not RT-safe; the
    drivers call it at construction so that the first write in the loop does not compile."""
    a = S.new_ahead()
    a[0, 0] = 1.0
    a[0, 1] = 11.0
    a[0, 2] = math.inf
    strided = np.full((S.AHEAD, 2 * S.N_AXES), np.nan)[:, ::2]   # a non-contiguous view too
    for src in (a, strided):
        ahead_to_raw_into(src, np.empty(N_AHEAD, np.int16))
        ahead_clean_into(src, S.new_ahead(), np.zeros(2, np.int64))


def _ahead_raws(ahead):
    if ahead is None:
        return _NO_AHEAD_RAW
    flat = ahead.reshape(-1) if hasattr(ahead, "reshape") else ahead
    if len(flat) != N_AHEAD:
        raise ValueError(f"look-ahead of {len(flat)} values: expected {S.AHEAD} rows x "
                         f"{S.N_AXES} axes = {N_AHEAD} (float64[AHEAD, N_AXES] or flat)")
    return tuple([ahead_to_raw(float(flat[i])) for i in range(N_AHEAD)])


def encode_command_into(buf, seq: int, c0: float, c1: float, c2: float, c3: float,
                        flags: int = 0, wd_us: int = 0, offset: int = 0, *,
                        sync: bool = True, ahead=None, version: int = COMMAND_VERSION,
                        ahead_raw=None, rot: float = math.nan, lead: int = 1) -> int:
    """Pack a command frame (echoed ``seq``, four correction volts, flags, watchdog µs, and in
    versions 3 and 2 the look-ahead block and ``rot``).

    ``ahead``: the predictions, ``float64[AHEAD, N_AXES]`` volts (or a flat sequence of 16,
    row-major), NaN = no prediction; None = no prediction at all.  Each value goes through
    :func:`ahead_to_raw` (non-finite -> -32768, clamped to +-10 V).  ``ahead_raw`` instead: the
    16 wire values already converted (``int16[16]`` from :func:`ahead_to_raw_into`; the drivers'
    hot path), copied as they are.  ``rot``: cos(2 pi f_rot / fs), NaN = unknown, written as
    float32 as it is (the caller sanitises: a finite value outside [-1, 1] makes a frame the
    board rejects).  ``lead`` (version 3): row j of ``ahead`` is the prediction for the period
    that starts at sample ``seq + lead + j``; an int 1 .. :data:`MAX_LEAD`, sent as ``lead - 1``
    in the high byte of the flags field, so ``flags`` must fit in its low byte (0 .. 255).
    The caller passes corrections already checked (the drivers clamp and zero non-finite
    values; see :meth:`drivers.base.Driver.write`).

    ``version=2`` writes the same 66-byte layout with version byte 2 (lead must be 1; ``flags``
    goes out as the whole u16, so a test can send a version-2 frame with a non-zero high byte,
    which boards reject); ``version=1`` the old 30-byte frame without look-ahead (``ahead`` must
    be None, lead 1; ``rot`` is not sent).  For tests and old boards.  Returns bytes written
    (66, or 64 without sync; version 1: 30 / 28).  RT-safe (no buffer allocation; a small
    transient tuple of the 16 raw values).
    """
    seq &= 0xFFFFFFFF
    wd_us &= 0xFFFF
    if version == COMMAND_VERSION:
        if not 1 <= lead <= MAX_LEAD or lead != int(lead):
            raise ValueError(f"encode_command_into(lead={lead!r}): expected an integer "
                             f"1 .. {MAX_LEAD}")
        if not 0 <= flags <= CMD_FLAGS_MASK:
            raise ValueError(f"encode_command_into(flags={flags!r}): expected 0 .. 255 (in "
                             "version 3 the field's high byte carries lead - 1)")
        flags = flags | ((int(lead) - 1) << 8)
    elif lead != 1:
        raise ValueError(f"encode_command_into(version={version!r}, lead={lead!r}): only "
                         "version 3 carries a lead (versions 1 and 2: lead 1)")
    else:
        flags &= 0xFFFF
    if version == COMMAND_VERSION_V1:
        if ahead is not None:
            raise ValueError("encode_command_into(version=1): a version-1 frame has no look-ahead "
                             "(ahead must be None)")
        if sync:
            COMMAND_V1_STRUCT.pack_into(buf, offset, SYNC_U16, COMMAND_VERSION_V1, TYPE_COMMAND,
                                        seq, c0, c1, c2, c3, flags, wd_us, 0)
            crc = crc16_fast(buf, offset + 2, offset + COMMAND_V1_FRAME_LEN - 2)
            _CRC_STRUCT.pack_into(buf, offset + COMMAND_V1_FRAME_LEN - 2, crc)
            return COMMAND_V1_FRAME_LEN
        _COMMAND_V1_NOSYNC.pack_into(buf, offset, COMMAND_VERSION_V1, TYPE_COMMAND, seq,
                                     c0, c1, c2, c3, flags, wd_us, 0)
        crc = crc16_fast(buf, offset, offset + COMMAND_V1_FRAME_LEN - 4)
        _CRC_STRUCT.pack_into(buf, offset + COMMAND_V1_FRAME_LEN - 4, crc)
        return COMMAND_V1_FRAME_LEN - 2
    if version != COMMAND_VERSION and version != COMMAND_VERSION_V2:
        raise ValueError(f"encode_command_into(version={version!r}): expected 1, 2 or 3")
    a0 = offset + (_AHEAD_OFF if sync else _AHEAD_OFF - 2)
    if ahead_raw is not None:
        if len(ahead_raw) != N_AHEAD or getattr(ahead_raw, "dtype", None) != _I16:
            raise ValueError(f"encode_command_into(ahead_raw={ahead_raw!r}): expected "
                             f"int16[{N_AHEAD}] wire values")
        buf[a0:a0 + 2 * N_AHEAD] = memoryview(ahead_raw).cast("B")
    else:
        _AHEAD_STRUCT.pack_into(buf, a0, *_ahead_raws(ahead))
    _F32_STRUCT.pack_into(buf, a0 + 2 * N_AHEAD, _f32(rot))
    if sync:
        _CMD_HEAD.pack_into(buf, offset, SYNC_U16, version, TYPE_COMMAND, seq,
                            c0, c1, c2, c3, flags, wd_us)
        crc = crc16_fast(buf, offset + 2, offset + COMMAND_FRAME_LEN - 2)
        _CRC_STRUCT.pack_into(buf, offset + COMMAND_FRAME_LEN - 2, crc)
        return COMMAND_FRAME_LEN
    _CMD_HEAD_NOSYNC.pack_into(buf, offset, version, TYPE_COMMAND, seq,
                               c0, c1, c2, c3, flags, wd_us)
    crc = crc16_fast(buf, offset, offset + COMMAND_FRAME_LEN - 4)
    _CRC_STRUCT.pack_into(buf, offset + COMMAND_FRAME_LEN - 4, crc)
    return COMMAND_FRAME_LEN - 2


# --- decode (CRC already checked) -------------------------------------------------------------
_L = SAMPLE_VOLT_LIMIT


def _store_sample(fields, out) -> int:
    (seq, t_ns, s0, s1, s2, s3, c0, c1, c2, c3, tach, age, edges, flags) = fields
    if not (-_L <= s0 <= _L and -_L <= s1 <= _L and -_L <= s2 <= _L and -_L <= s3 <= _L
            and -_L <= c0 <= _L and -_L <= c1 <= _L and -_L <= c2 <= _L and -_L <= c3 <= _L
            and -_L <= tach <= _L):
        return BAD_VALUE
    if age != age:          # NaN: the board does not time-stamp edges (allowed)
        pass
    elif not (0.0 <= age <= EDGE_AGE_MAX_S):
        return BAD_VALUE
    out[S.SEQ] = seq
    out[S.T] = t_ns * 1e-9
    out[S.SENSOR] = s0
    out[S.SENSOR + 1] = s1
    out[S.SENSOR + 2] = s2
    out[S.SENSOR + 3] = s3
    out[S.CONTROL] = c0
    out[S.CONTROL + 1] = c1
    out[S.CONTROL + 2] = c2
    out[S.CONTROL + 3] = c3
    out[S.TACH] = tach
    out[S.TACH_EDGE_AGE] = age
    out[S.TACH_EDGES] = edges
    out[S.FLAGS] = flags
    out[14] = 0.0
    out[15] = 0.0
    return OK


def _decode_sample_at(buf, p: int, out) -> int:
    f = SAMPLE_STRUCT.unpack_from(buf, p)
    return _store_sample(f[3:17], out)


_C = COMMAND_VOLT_LIMIT
_NAN = math.nan


def _store_command(seq, c0, c1, c2, c3, flags, wd_us, version, raws, out,
                   rot: float = _NAN) -> int:
    """Range-check and store one command; ``flags`` = the whole u16 field (version 3: lead - 1
    in its high byte, at most MAX_LEAD - 1; versions 1 and 2: the high byte is reserved and must
    be 0); ``raws`` = the 16 look-ahead int16 values or None (version 1); ``rot`` NaN or in
    [-1, 1].  Nothing is written unless the whole frame is good."""
    if not (-_C <= c0 <= _C and -_C <= c1 <= _C and -_C <= c2 <= _C and -_C <= c3 <= _C):
        return BAD_VALUE
    if rot == rot and not (-ROT_LIMIT <= rot <= ROT_LIMIT):
        return BAD_VALUE
    hi = flags >> 8
    if version == COMMAND_VERSION:
        if hi >= MAX_LEAD:
            return BAD_VALUE
    elif hi:
        return BAD_VALUE
    if raws is not None:
        for r in raws:
            if r != AHEAD_NONE and not (-AHEAD_RAW_LIMIT <= r <= AHEAD_RAW_LIMIT):
                return BAD_VALUE
    out[CMD_SEQ] = seq
    out[CMD_CORR] = c0
    out[CMD_CORR + 1] = c1
    out[CMD_CORR + 2] = c2
    out[CMD_CORR + 3] = c3
    out[CMD_FLAGS] = flags & CMD_FLAGS_MASK
    out[CMD_WD_US] = wd_us
    out[CMD_VERSION] = version
    if raws is None:
        for i in range(N_AHEAD):
            out[CMD_AHEAD + i] = _NAN
    else:
        i = CMD_AHEAD
        for r in raws:
            out[i] = _NAN if r == AHEAD_NONE else r * AHEAD_LSB_V
            i += 1
    out[CMD_ROT] = rot
    out[CMD_LEAD] = hi + 1
    return OK


def _decode_command_at(buf, p: int, out) -> int:
    """Version-3 or version-2 serial command frame at ``p`` (CRC checked)."""
    (_, version, _, seq, c0, c1, c2, c3, flags, wd_us) = _CMD_HEAD.unpack_from(buf, p)
    raws = _AHEAD_STRUCT.unpack_from(buf, p + _AHEAD_OFF)
    rot = _F32_STRUCT.unpack_from(buf, p + _ROT_OFF)[0]
    return _store_command(seq, c0, c1, c2, c3, flags, wd_us, version, raws, out, rot)


def _decode_command_v1_at(buf, p: int, out) -> int:
    """Version-1 serial command frame at ``p`` (CRC checked): no look-ahead."""
    (_, _, _, seq, c0, c1, c2, c3, flags, wd_us, _) = COMMAND_V1_STRUCT.unpack_from(buf, p)
    return _store_command(seq, c0, c1, c2, c3, flags, wd_us, COMMAND_VERSION_V1, None, out)


def decode_sample_frame(buf, out, offset: int = 0) -> int:
    """Check and decode one complete 62-byte serial sample frame at ``buf[offset:]`` into ``out``.

    Returns :data:`OK` or the BAD_* code; ``out`` is written only on :data:`OK` (a frame with a
    NaN or out-of-range value, BAD_VALUE, leaves it untouched).  RT-safe.
    """
    if len(buf) - offset < SAMPLE_FRAME_LEN:
        return BAD_LENGTH
    return _check_and_decode(buf, offset, SAMPLE_FRAME_LEN, TYPE_SAMPLE, _decode_sample_at, out)


def decode_command_frame(buf, out, offset: int = 0) -> int:
    """Check and decode one complete serial command frame at ``buf[offset:]`` into ``out``
    (float64[COMMAND_REC_LEN]): version 3 or 2 (66 bytes, with look-ahead and rot; version 2
    stores lead 1) or version 1 (30 bytes, look-ahead and rot stored as NaN = no prediction /
    unknown, lead 1).  The version byte fixes the length; fewer bytes than that is BAD_LENGTH.
    ``out`` is written only on :data:`OK`.  RT-safe."""
    avail = len(buf) - offset
    if avail < COMMAND_V1_FRAME_LEN:
        return BAD_LENGTH
    if buf[offset] != 0xA5 or buf[offset + 1] != 0x5A:
        return BAD_SYNC
    v = buf[offset + 2]
    if v == COMMAND_VERSION or v == COMMAND_VERSION_V2:
        n, decoder = COMMAND_FRAME_LEN, _decode_command_at
    elif v == COMMAND_VERSION_V1:
        n, decoder = COMMAND_V1_FRAME_LEN, _decode_command_v1_at
    else:
        return BAD_VERSION
    if avail < n:
        return BAD_LENGTH
    return _check_and_decode(buf, offset, n, TYPE_COMMAND, decoder, out, v)


def _check_and_decode(buf, p, n, typ, decoder, out, version=SAMPLE_VERSION) -> int:
    if buf[p] != 0xA5 or buf[p + 1] != 0x5A:
        return BAD_SYNC
    if buf[p + 2] != version:
        return BAD_VERSION
    if buf[p + 3] != typ:
        return BAD_TYPE
    if crc16_fast(buf, p + 2, p + n - 2) != _CRC_STRUCT.unpack_from(buf, p + n - 2)[0]:
        return BAD_CRC
    return decoder(buf, p, out)


def decode_sample_can(data, out) -> int:
    """Check and decode the data field of a CAN FD sample frame (64 bytes) into ``out``. RT-safe."""
    n = len(data)
    if n != CAN_SAMPLE_DLEN:
        return BAD_LENGTH
    if data[0] != SAMPLE_VERSION:
        return BAD_VERSION
    if data[1] != TYPE_SAMPLE:
        return BAD_TYPE
    m = SAMPLE_FRAME_LEN - 4
    if crc16_fast(data, 0, m) != _CRC_STRUCT.unpack_from(data, m)[0]:
        return BAD_CRC
    f = _SAMPLE_NOSYNC.unpack_from(data, 0)
    return _store_sample(f[2:16], out)


def decode_command_can(data, out) -> int:
    """Check and decode the data field of a CAN FD command frame: version 3 or 2 in 64 bytes,
    or version 1 in 32 bytes (look-ahead and rot stored as NaN); any other length, or a version
    whose length does not match, is BAD_LENGTH.  RT-safe."""
    n = len(data)
    if n != CAN_COMMAND_DLEN and n != CAN_COMMAND_V1_DLEN:
        return BAD_LENGTH
    v = data[0]
    full = v == COMMAND_VERSION or v == COMMAND_VERSION_V2
    if full:
        if n != CAN_COMMAND_DLEN:
            return BAD_LENGTH
        m = COMMAND_FRAME_LEN - 4
    elif v == COMMAND_VERSION_V1:
        if n != CAN_COMMAND_V1_DLEN:
            return BAD_LENGTH
        m = COMMAND_V1_FRAME_LEN - 4
    else:
        return BAD_VERSION
    if data[1] != TYPE_COMMAND:
        return BAD_TYPE
    if crc16_fast(data, 0, m) != _CRC_STRUCT.unpack_from(data, m)[0]:
        return BAD_CRC
    if full:
        (_, _, seq, c0, c1, c2, c3, flags, wd_us) = _CMD_HEAD_NOSYNC.unpack_from(data, 0)
        raws = _AHEAD_STRUCT.unpack_from(data, _AHEAD_OFF - 2)
        rot = _F32_STRUCT.unpack_from(data, _ROT_OFF - 2)[0]
        return _store_command(seq, c0, c1, c2, c3, flags, wd_us, v, raws, out, rot)
    (_, _, seq, c0, c1, c2, c3, flags, wd_us, _) = _COMMAND_V1_NOSYNC.unpack_from(data, 0)
    return _store_command(seq, c0, c1, c2, c3, flags, wd_us, v, None, out)


# --- stream parser (serial) -------------------------------------------------------------------
class StreamParser:
    """Finds, checks and decodes fixed-size frames in a byte stream, resynchronising on the sync word.

    ``kind`` is ``"sample"`` (the PC side) or ``"command"`` (the board/bench side; command frames
    of versions 3, 2 and 1 are all decoded, the version byte fixing the length, and
    :attr:`frame_len` is the longer one).  Bytes go
    into a preallocated buffer: either :meth:`writable` + :meth:`commit` (zero-copy, e.g.
    ``os.readv(fd, [parser.writable()])``) or :meth:`feed` (copies).  :meth:`next_into`
    returns :data:`OK` with the frame decoded into ``out``, :data:`NEED_MORE`, or a BAD_* code
    (the damaged bytes are consumed; call again).  Each damaged frame is reported once: errors
    found inside the span of a frame already reported are skipped silently, and so is a
    partial frame (shorter than one frame) before the first good frame after construction or
    :meth:`reset` (joining a live stream mid-frame is not an error; its bytes still count in
    ``bytes_skipped``).

    RT-safe after construction (no buffer allocation; the buffer is compacted in place).
    """

    def __init__(self, kind: str = "sample", capacity: int = 8192):
        # version byte -> (frame length, decoder)
        if kind == "sample":
            self._type = TYPE_SAMPLE
            self._versions = {SAMPLE_VERSION: (SAMPLE_FRAME_LEN, _decode_sample_at)}
        elif kind == "command":
            self._type = TYPE_COMMAND
            self._versions = {COMMAND_VERSION: (COMMAND_FRAME_LEN, _decode_command_at),
                              COMMAND_VERSION_V2: (COMMAND_FRAME_LEN, _decode_command_at),
                              COMMAND_VERSION_V1: (COMMAND_V1_FRAME_LEN, _decode_command_v1_at)}
        else:
            raise ValueError(f"StreamParser kind {kind!r}: expected 'sample' or 'command'")
        self.frame_len = max(n for n, _ in self._versions.values())
        if capacity < 4 * self.frame_len:
            raise ValueError(f"StreamParser capacity {capacity}: expected >= {4 * self.frame_len}")
        self.capacity = capacity
        self._buf = bytearray(capacity)
        self._mv = memoryview(self._buf)
        self._head = 0          # first unparsed byte
        self._tail = 0          # end of data
        self._base = 0          # absolute stream offset of _buf[0]
        self._quiet_until = 0   # absolute offset before which errors are not reported again
        self._fresh = True      # no good frame since reset: a cut frame at the start is expected
        self.bytes_in = 0
        self.bytes_skipped = 0

    def reset(self) -> None:
        """Drop everything buffered (e.g. after flushing the port).  RT-safe."""
        self._base += self._tail
        self._head = self._tail = 0
        self._quiet_until = self._base
        self._fresh = True

    @property
    def buffered(self) -> int:
        """Bytes received and not parsed yet.  RT-safe."""
        return self._tail - self._head

    def _compact(self) -> None:
        h, t = self._head, self._tail
        if h == 0:
            return
        n = t - h
        if n:
            self._buf[0:n] = self._mv[h:t]
        self._base += h
        self._head = 0
        self._tail = n

    def writable(self) -> memoryview:
        """The free space at the end of the buffer (compacts first when less than half is free).
        RT-safe (an in-place move; the returned memoryview is a small object)."""
        if self.capacity - self._tail < self.capacity // 2:
            self._compact()
        return self._mv[self._tail:]

    def commit(self, n: int) -> None:
        """Declare ``n`` bytes written into :meth:`writable`'s view.  RT-safe."""
        self._tail += n
        self.bytes_in += n

    def feed(self, data) -> int:
        """Copy bytes in; returns how many fitted (the rest is dropped and counted as skipped).
        RT-safe (copies into the preallocated buffer)."""
        n = len(data)
        if self.capacity - self._tail < n:
            self._compact()
        room = self.capacity - self._tail
        k = n if n <= room else room
        self._buf[self._tail:self._tail + k] = data[:k] if k < n else data
        self._tail += k
        self.bytes_in += n
        self.bytes_skipped += n - k
        return k

    def next_into(self, out) -> int:
        """Decode the next complete frame into ``out``: :data:`OK`, :data:`NEED_MORE` or a BAD_*
        code (call again after a BAD_*: the damaged bytes are consumed).  RT-safe."""
        buf = self._buf
        versions = self._versions
        while True:
            h, t = self._head, self._tail
            if t - h < 2:
                return NEED_MORE
            p = buf.find(SYNC, h, t)
            if p < 0:
                keep = 1 if buf[t - 1] == 0xA5 else 0
                end = t - keep
                if end > h:
                    st = self._error(BAD_SYNC, h, end - h)
                    self._head = end
                    if st != SILENT:
                        return st
                return NEED_MORE
            if p > h:
                st = self._error(BAD_SYNC, h, p - h)
                self._head = p
                if st != SILENT:
                    return st
                continue
            if t - p < 4:
                return NEED_MORE
            ent = versions.get(buf[p + 2])
            if ent is None:
                st = self._reject(BAD_VERSION, p, self.frame_len)
                if st != SILENT:
                    return st
                continue
            L = ent[0]
            if buf[p + 3] != self._type:
                st = self._reject(BAD_TYPE, p, L)
            elif t - p < L:
                return NEED_MORE
            elif crc16_fast(buf, p + 2, p + L - 2) != _CRC_STRUCT.unpack_from(buf, p + L - 2)[0]:
                st = self._reject(BAD_CRC, p, L)
            else:
                self._head = p + L
                self._quiet_until = self._base + p + L
                self._fresh = False
                return ent[1](buf, p, out)
            if st != SILENT:
                return st

    def _reject(self, code: int, p: int, length: int) -> int:
        """A bad frame candidate of ``length`` bytes at p: skip its sync and report it (once per
        damaged frame)."""
        self._head = p + 1
        self.bytes_skipped += 1
        a = self._base + p
        if a < self._quiet_until:
            return SILENT
        self._quiet_until = a + length
        return code

    def _error(self, code: int, start: int, n: int) -> int:
        self.bytes_skipped += n
        if self._fresh and n < self.frame_len:
            return SILENT        # joining a live stream: the tail of a cut frame is no error
        a = self._base + start
        if a + n <= self._quiet_until:
            return SILENT
        self._quiet_until = a + n
        return code


# --- the board-side watchdog (shared by drivers.sim and the HIL bench) -----------------------
_AHEAD = S.AHEAD
_NAX = S.N_AXES
_M32 = 0xFFFFFFFF
_QMASK = QLEN - 1
_FRESH, _BRIDGED, _UNBRIDGED = 1, 2, 3          # how an armed period was served (0: not counted)


class BoardWatchdog:
    """The board's end of the arm/watchdog contract, its prediction queue and the continuation
    where the queue is empty (docs/protocol.md, "The board watchdog" and "Look-ahead").

    Outputs are zero unless armed (or fading out after a trip, below).  A valid command with
    ``CMD_ARM`` arms (or re-arms, clearing TRIPPED) with the timeout it carries (``wd_us``,
    0 = :data:`WATCHDOG_DEFAULT_S`, 50 ms); ``CMD_DISARM`` disarms and zeroes the outputs at
    once.  ARM and DISARM both empty the prediction queue.  While armed, every valid command
    feeds the watchdog; when none arrives for longer than the timeout, :meth:`check` trips it:
    ARMED cleared and TRIPPED set at once, until an explicit re-arm.  Times are in seconds on
    the board's clock.

    Prediction queue: :data:`QLEN` (256) entries keyed by the absolute sample index (mod 2**32;
    each entry stores its index, so a slot left from 256 periods ago is recognised as stale),
    four axes each, NaN = no value.  A valid armed command answering sample ``s`` with lead
    ``L`` files its row ``j`` under index ``s + L + j`` (j = 0..3); a NaN element leaves that
    entry as it is, a value overwrites what an earlier command filed there (the newest command
    received wins).  Only indices from the period evaluated last to QLEN periods after it are
    filed (a stale command's rows for past periods must not evict predictions still to come).

    :meth:`output_for` ``(n)``: the correction over the period that starts at sample ``n``,
    per axis:

    (a) the newest command answers ``n`` (or its ``seq`` is ahead of ``n`` or unknown): its
        ``corr`` (the period is *fresh*);
    (b) else the queue holds a value for ``n``: that value (*bridged*: a prediction);
    (c) else the continuation of the 1x sinusoid from the last two values this axis applied
        (before any fade ramp): ``v(n) = 2 rot v(n-1) - v(n-2)``, clamped to +-10 V, with the
        newest command's ``rot``; ``rot`` NaN: hold ``v(n-1)`` (*unbridged*).

    An armed period is fresh, bridged (every axis from the queue) or unbridged (any axis on the
    continuation); :meth:`flags` reports ``FLAG_BRIDGED`` / ``FLAG_UNBRIDGED`` for the period
    last evaluated, and every period of a trip fade is unbridged.  Zero outputs by rule
    (disarmed, or tripped once the fade is over) set neither bit.

    Trip fade: on a trip the outputs do not drop to zero at once; they follow the rule above
    (with no new commands: the queue, then the continuation) multiplied by a linear ramp over
    ``fade_n = round(fade_s * fs)`` periods (period k = 1, 2, ... of the fade gets
    ``(fade_n - k) / fade_n``, so period ``fade_n`` and everything after it is exactly zero).
    ``fade_s = 0``: zero at once.  A command without ARM does not bring the outputs back; an
    ARM ends the fade (outputs = its corr); a DISARM zeroes at once.

    Call :meth:`output_for` once per period of the board's sample clock (``n`` + 1 each call).
    A call for the same ``n`` again re-evaluates that period (a real board does on a command
    that arrives inside it) without advancing the continuation, the fade or the counters; a
    jump of ``n`` steps through the periods in between (each a full period: counters, fade),
    at most :data:`EXTRAP_MAX_STEPS`; a longer jump, or ``n`` going backwards, restarts there
    (the last two applied values taken as the two before ``n``).

    Counters (armed periods): ``periods_fresh``, ``periods_bridged``, ``periods_unbridged``,
    ``extrapolated`` (unbridged periods continued with a known ``rot``), ``late_periods``
    (= bridged + unbridged), ``trips``, ``trip_fades`` (trips that started a fade).  Kept as
    aliases for older callers: ``lookahead_used`` (= ``periods_bridged``) and
    ``lookahead_exhausted`` (= ``periods_unbridged``).

    ``out`` (a list of 4) is the correction being applied: set to ``corr`` by a command, to the
    chosen value by :meth:`output_for`, to zero by a disarm (and by a trip with ``fade_s = 0``).
    Not RT-safe to construct; every method RT-safe (no allocation beyond CPython's transient
    floats).
    """

    EXTRAP_MAX_STEPS = 1 << 16     # a longer jump of n in one call restarts the continuation

    def __init__(self, default_timeout_s: float = WATCHDOG_DEFAULT_S,
                 fade_s: float = TRIP_FADE_DEFAULT_S, fs: float = 2000.0):
        if not (default_timeout_s > 0.0 and math.isfinite(default_timeout_s)):
            raise ValueError(f"watchdog default timeout {default_timeout_s!r} s: expected > 0")
        if not (fade_s >= 0.0 and math.isfinite(fade_s)):
            raise ValueError(f"watchdog trip fade {fade_s!r} s: expected >= 0 (0 = cut at once)")
        if not (fs > 0.0 and math.isfinite(fs)):
            raise ValueError(f"watchdog sample rate fs={fs!r} Hz: expected > 0")
        self.default_timeout_s = default_timeout_s
        self.timeout_s = default_timeout_s
        self.fade_s = float(fade_s)
        self.fs = float(fs)
        self.fade_n = int(round(self.fade_s * self.fs))   # fade length in periods (0: cut)
        self.armed = False
        self.tripped = False
        self.last_feed = 0.0
        self.trips = 0
        self.trip_fades = 0
        self.trip_time = math.nan
        self.out = [0.0, 0.0, 0.0, 0.0]       # the correction volts actually applied
        self.corr = [0.0, 0.0, 0.0, 0.0]      # the newest valid command's corr
        self.rot = math.nan                   # ... and its rot, NaN = unknown
        self.cmd_seq = -1                     # ... and the sample it answers (-1: unknown)
        self.lead = 1                         # ... and its lead (0: invalid, rows dropped)
        self._qkey = [-1] * QLEN              # the queue: index held by each slot (-1: none)
        self._qval = [math.nan] * (QLEN * _NAX)   # ... and its values [slot * 4 + axis]
        self._n = -1                          # the period output_for evaluated last (-1: none)
        self._v = [0.0, 0.0, 0.0, 0.0]        # v(_n): applied over it, before the fade ramp
        self._v1 = [0.0, 0.0, 0.0, 0.0]       # v(_n - 1)
        self._v2 = [0.0, 0.0, 0.0, 0.0]       # v(_n - 2)
        self._cls = 0                         # how period _n was counted (_FRESH, ...; 0: not)
        self._ext = False                     # ... and whether it counted in extrapolated
        self._pflags = 0                      # FLAG_BRIDGED / FLAG_UNBRIDGED of period _n
        self._fade_k = 0                      # periods of the fade done
        self.fading = False
        self.periods_fresh = 0
        self.periods_bridged = 0
        self.periods_unbridged = 0
        self.extrapolated = 0

    # the counters older callers read
    @property
    def late_periods(self) -> int:
        return self.periods_bridged + self.periods_unbridged

    @property
    def lookahead_used(self) -> int:
        return self.periods_bridged

    @property
    def lookahead_exhausted(self) -> int:
        return self.periods_unbridged

    def _take(self, c0: float, c1: float, c2: float, c3: float, flags: int, wd_us: int,
              now: float, seq: int, rot, lead) -> bool:
        """The command's effect except its rows; True when they are to be filed."""
        if flags & CMD_DISARM:
            self.armed = False
            self.tripped = False
            self.fading = False
            self._zero()
            self._clear_queue()
            self._pflags = 0
            return False
        if flags & CMD_ARM:
            self.armed = True
            self.tripped = False
            self.fading = False
            self.timeout_s = wd_us * 1e-6 if wd_us else self.default_timeout_s
            self._clear_queue()
            self._pflags = 0
        if not self.armed:
            return False
        self.last_feed = now
        o = self.out
        c = self.corr
        c[0] = o[0] = c0
        c[1] = o[1] = c1
        c[2] = o[2] = c2
        c[3] = o[3] = c3
        self.cmd_seq = int(seq) & _M32 if seq >= 0 else -1
        r = float(rot)
        self.rot = r if -ROT_LIMIT <= r <= ROT_LIMIT else math.nan
        ld = lead
        self.lead = int(ld) if 1 <= ld <= MAX_LEAD and ld == int(ld) else 0
        return self.cmd_seq >= 0 and self.lead > 0

    def command(self, c0: float, c1: float, c2: float, c3: float, flags: int, wd_us: int,
                now: float, seq: int = -1, ahead=None, rot=math.nan, lead=1) -> None:
        """Apply one valid command frame received at ``now`` (board seconds).

        ``seq``: the sample it answers (-1 = unknown: its corr applies whatever the period, and
        its rows cannot be filed); ``ahead``: its 16 look-ahead volts (a flat row-major sequence,
        or float64[AHEAD, N_AXES]), NaN = no prediction, None = none at all (a version-1
        command); ``rot``: cos(2 pi f_rot / fs), NaN = unknown (a value that is not finite or
        outside [-1, 1] is taken as unknown); ``lead``: row j predicts the period starting at
        ``seq + lead + j`` (1 .. MAX_LEAD; anything else: the rows are dropped).  RT-safe."""
        if not self._take(c0, c1, c2, c3, flags, wd_us, now, seq, rot, lead) or ahead is None:
            return
        if getattr(ahead, "ndim", 1) == 2:
            for j in range(_AHEAD):
                slot = self._slot(self.cmd_seq + self.lead + j)
                if slot >= 0:
                    q = self._qval
                    b = slot * _NAX
                    for k in range(_NAX):
                        x = float(ahead[j, k])
                        if x == x:
                            q[b + k] = x
        else:
            self._file(ahead, 0)

    def command_rec(self, rec, now: float) -> None:
        """:meth:`command` from a decoded command record (float64[COMMAND_REC_LEN]).  RT-safe."""
        if self._take(rec[CMD_CORR], rec[CMD_CORR + 1], rec[CMD_CORR + 2], rec[CMD_CORR + 3],
                      int(rec[CMD_FLAGS]), int(rec[CMD_WD_US]), now, int(rec[CMD_SEQ]),
                      rec[CMD_ROT], rec[CMD_LEAD]):
            self._file(rec, CMD_AHEAD)

    def _file(self, src, off: int) -> None:
        """File the 16 row-major look-ahead values ``src[off:off + 16]`` of the command just
        taken into the queue."""
        q = self._qval
        for j in range(_AHEAD):
            slot = self._slot(self.cmd_seq + self.lead + j)
            if slot < 0:
                continue
            b = slot * _NAX
            i = off + j * _NAX
            for k in range(_NAX):
                x = float(src[i + k])
                if x == x:
                    q[b + k] = x

    def _slot(self, index: int) -> int:
        """The queue slot for sample ``index`` (claimed for it, emptied if it held another
        index), or -1 when the index is before the period evaluated last (``_n``; on a board the
        running one) or more than QLEN after it.  (``_n + QLEN`` shares ``_n``'s slot: the
        models evaluate a period before its command can arrive, so ``_n`` is over by then, and
        a board's command answers a sample at most ``_n``, so its rows end at ``_n + 255``.)"""
        key = index & _M32
        if self._n >= 0 and ((key - self._n) & _M32) > QLEN:
            return -1
        slot = key & _QMASK
        if self._qkey[slot] != key:
            self._qkey[slot] = key
            q = self._qval
            b = slot * _NAX
            q[b] = q[b + 1] = q[b + 2] = q[b + 3] = math.nan
        return slot

    def _clear_queue(self) -> None:
        k = self._qkey
        for i in range(QLEN):
            k[i] = -1

    def queued(self, n: int, axis: int) -> float:
        """The queue's value for the period starting at sample ``n`` on ``axis`` (NaN: none).
        For tests and diagnostics.  RT-safe."""
        key = int(n) & _M32
        slot = key & _QMASK
        if self._qkey[slot] != key:
            return math.nan
        return self._qval[slot * _NAX + axis]

    def output_for(self, n: int) -> list:
        """The correction to apply over the period that starts at sample ``n`` (the newest
        sample the board sent), written into and returned as :attr:`out` (zero unless armed or
        fading).  Call once per period, after :meth:`check`.  RT-safe."""
        n = int(n)
        last = self._n
        if n == last:
            self._period(n, False)
        else:
            if last >= 0 and 1 < n - last <= self.EXTRAP_MAX_STEPS:
                for m in range(last + 1, n):     # periods the caller skipped: stepped through
                    self._period(m, True)
            self._period(n, True)
        return self.out

    def _period(self, n: int, advance: bool) -> None:
        """Evaluate period ``n``: a new one (``advance``: the history moves on, the fade
        advances, the counters count it) or ``_n`` again."""
        if advance:
            self._v2, self._v1, self._v = self._v1, self._v, self._v2
            self._n = n
            self._cls = 0
            self._ext = False
        elif self._cls:                          # re-evaluation: undo the period's count
            self._count(self._cls, self._ext, -1)
            self._cls = 0
            self._ext = False
        v = self._v
        o = self.out
        armed = self.armed
        if not armed and not self.fading:
            v[0] = v[1] = v[2] = v[3] = 0.0
            o[0] = o[1] = o[2] = o[3] = 0.0
            self._pflags = 0
            return
        s = self.cmd_seq
        key = n & _M32
        d = (key - s) & _M32 if s >= 0 else 0
        ext = False
        if d == 0 or d >= 0x80000000:            # answered (or the command is ahead / unknown)
            c = self.corr
            v[0], v[1], v[2], v[3] = c[0], c[1], c[2], c[3]
            cls = _FRESH
        else:
            slot = key & _QMASK
            hit = self._qkey[slot] == key
            b = slot * _NAX
            q = self._qval
            v1, v2 = self._v1, self._v2
            rot = self.rot
            cont = False
            for k in range(_NAX):
                x = q[b + k] if hit else math.nan
                if x != x:                       # nothing queued: the continuation
                    cont = True
                    if rot == rot:
                        x = 2.0 * rot * v1[k] - v2[k]
                        if x > COMMAND_VOLT_LIMIT:
                            x = COMMAND_VOLT_LIMIT
                        elif x < -COMMAND_VOLT_LIMIT:
                            x = -COMMAND_VOLT_LIMIT
                        ext = True
                    else:
                        x = v1[k]
                v[k] = x
            cls = _UNBRIDGED if cont else _BRIDGED
        o[0], o[1], o[2], o[3] = v[0], v[1], v[2], v[3]
        if armed:
            self._pflags = (0 if cls == _FRESH else
                            S.FLAG_BRIDGED if cls == _BRIDGED else S.FLAG_UNBRIDGED)
            ext = ext and cls == _UNBRIDGED
            self._count(cls, ext, 1)
            self._cls = cls
            self._ext = ext
            return
        # fading after a trip (no counters: the board is not armed)
        self._pflags = S.FLAG_UNBRIDGED
        if advance:
            self._fade_k += 1
        m = self.fade_n - self._fade_k
        if m <= 0:
            self.fading = False
            o[0] = o[1] = o[2] = o[3] = 0.0
        else:
            g = m / self.fade_n
            o[0] *= g
            o[1] *= g
            o[2] *= g
            o[3] *= g

    def _count(self, cls: int, ext: bool, k: int) -> None:
        if cls == _FRESH:
            self.periods_fresh += k
        elif cls == _BRIDGED:
            self.periods_bridged += k
        else:
            self.periods_unbridged += k
            if ext:
                self.extrapolated += k

    def check(self, now: float) -> bool:
        """Trip if armed and starved past the timeout; True when it tripped on this call.  The
        flags change at once; the outputs fade out over the next ``fade_n`` periods of
        :meth:`output_for` (or are zeroed now when ``fade_n`` is 0).  RT-safe."""
        if self.armed and now - self.last_feed > self.timeout_s:
            self.armed = False
            self.tripped = True
            self.trips += 1
            self.trip_time = now
            if self.fade_n > 0:
                self.fading = True
                self._fade_k = 0
                self.trip_fades += 1
            else:
                self._zero()
            return True
        return False

    def flags(self) -> int:
        """The sample flags the board sets: ARMED/TRIPPED now, and BRIDGED/UNBRIDGED for the
        period :meth:`output_for` evaluated last (the period that ends at the next sample).
        RT-safe."""
        return ((S.FLAG_WATCHDOG_ARMED if self.armed else 0)
                | (S.FLAG_WATCHDOG_TRIPPED if self.tripped else 0) | self._pflags)

    def _zero(self) -> None:
        o = self.out
        o[0] = o[1] = o[2] = o[3] = 0.0
