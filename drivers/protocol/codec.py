"""Encode and decode single frames: sample and command, serial (with sync) and CAN FD (without).

Owns the frame codec of docs/protocol.md: :func:`encode_sample_into`,
:func:`encode_command_into` (versions 3, 2, 1), :func:`decode_sample_frame`,
:func:`decode_command_frame`, :func:`decode_sample_can`, :func:`decode_command_can`, and the
range checks a good CRC does not replace (a frame with a NaN or out-of-range value is
BAD_VALUE and writes nothing).  ``decode_sample_at`` / ``decode_command_at`` /
``decode_command_v1_at`` decode a frame whose CRC was already checked, for
:mod:`drivers.protocol.stream`.  All work on preallocated buffers (``struct.pack_into`` /
``unpack_from``, the C CRC): RT-safe.  Imports ``numpy``, ``drivers.sample`` and
``drivers.protocol.layout``, ``.crc``, ``.ahead``.
"""

from __future__ import annotations

import math

import numpy as np

from drivers import sample as S

from .ahead import ahead_to_raw
from .crc import crc16_fast
from .layout import (AHEAD_LSB_V, AHEAD_NONE, AHEAD_OFF, AHEAD_RAW_LIMIT, AHEAD_STRUCT,
                     BAD_CRC, BAD_LENGTH, BAD_SYNC, BAD_TYPE, BAD_VALUE, BAD_VERSION,
                     CAN_COMMAND_DLEN, CAN_COMMAND_V1_DLEN, CAN_SAMPLE_DLEN, CMD_AHEAD, CMD_CORR,
                     CMD_FLAGS, CMD_FLAGS_MASK, CMD_HEAD_NOSYNC_STRUCT, CMD_HEAD_STRUCT, CMD_LEAD,
                     CMD_ROT, CMD_SEQ, CMD_VERSION, CMD_WD_US, COMMAND_FRAME_LEN,
                     COMMAND_V1_FRAME_LEN, COMMAND_V1_NOSYNC_STRUCT, COMMAND_V1_STRUCT,
                     COMMAND_VERSION, COMMAND_VERSION_V1, COMMAND_VERSION_V2, COMMAND_VOLT_LIMIT,
                     CRC_STRUCT, EDGE_AGE_MAX_S, F32_STRUCT, MAX_LEAD, N_AHEAD, ROT_LIMIT,
                     ROT_OFF, SAMPLE_FRAME_LEN, SAMPLE_NOSYNC_STRUCT, SAMPLE_STRUCT,
                     SAMPLE_VERSION, SAMPLE_VOLT_LIMIT, SYNC_U16, TYPE_COMMAND, TYPE_SAMPLE, OK)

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
        SAMPLE_STRUCT.pack_into(buf, offset, SYNC_U16, SAMPLE_VERSION, TYPE_SAMPLE, seq, t_ns,
                                s0, s1, s2, s3, c0, c1, c2, c3, tach, _f32(edge_age),
                                edges, flags, 0)
        crc = crc16_fast(buf, offset + 2, offset + SAMPLE_FRAME_LEN - 2)
        CRC_STRUCT.pack_into(buf, offset + SAMPLE_FRAME_LEN - 2, crc)
        return SAMPLE_FRAME_LEN
    # CAN form: the same bytes without the sync word
    SAMPLE_NOSYNC_STRUCT.pack_into(buf, offset, SAMPLE_VERSION, TYPE_SAMPLE, seq, t_ns,
                                   s0, s1, s2, s3, c0, c1, c2, c3, tach, _f32(edge_age),
                                   edges, flags, 0)
    crc = crc16_fast(buf, offset, offset + SAMPLE_FRAME_LEN - 4)
    CRC_STRUCT.pack_into(buf, offset + SAMPLE_FRAME_LEN - 4, crc)
    return SAMPLE_FRAME_LEN - 2


_NO_AHEAD_RAW = (AHEAD_NONE,) * N_AHEAD
_I16 = np.dtype("<i2")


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
            CRC_STRUCT.pack_into(buf, offset + COMMAND_V1_FRAME_LEN - 2, crc)
            return COMMAND_V1_FRAME_LEN
        COMMAND_V1_NOSYNC_STRUCT.pack_into(buf, offset, COMMAND_VERSION_V1, TYPE_COMMAND, seq,
                                           c0, c1, c2, c3, flags, wd_us, 0)
        crc = crc16_fast(buf, offset, offset + COMMAND_V1_FRAME_LEN - 4)
        CRC_STRUCT.pack_into(buf, offset + COMMAND_V1_FRAME_LEN - 4, crc)
        return COMMAND_V1_FRAME_LEN - 2
    if version != COMMAND_VERSION and version != COMMAND_VERSION_V2:
        raise ValueError(f"encode_command_into(version={version!r}): expected 1, 2 or 3")
    a0 = offset + (AHEAD_OFF if sync else AHEAD_OFF - 2)
    if ahead_raw is not None:
        if len(ahead_raw) != N_AHEAD or getattr(ahead_raw, "dtype", None) != _I16:
            raise ValueError(f"encode_command_into(ahead_raw={ahead_raw!r}): expected "
                             f"int16[{N_AHEAD}] wire values")
        buf[a0:a0 + 2 * N_AHEAD] = memoryview(ahead_raw).cast("B")
    else:
        AHEAD_STRUCT.pack_into(buf, a0, *_ahead_raws(ahead))
    F32_STRUCT.pack_into(buf, a0 + 2 * N_AHEAD, _f32(rot))
    if sync:
        CMD_HEAD_STRUCT.pack_into(buf, offset, SYNC_U16, version, TYPE_COMMAND, seq,
                                  c0, c1, c2, c3, flags, wd_us)
        crc = crc16_fast(buf, offset + 2, offset + COMMAND_FRAME_LEN - 2)
        CRC_STRUCT.pack_into(buf, offset + COMMAND_FRAME_LEN - 2, crc)
        return COMMAND_FRAME_LEN
    CMD_HEAD_NOSYNC_STRUCT.pack_into(buf, offset, version, TYPE_COMMAND, seq,
                                     c0, c1, c2, c3, flags, wd_us)
    crc = crc16_fast(buf, offset, offset + COMMAND_FRAME_LEN - 4)
    CRC_STRUCT.pack_into(buf, offset + COMMAND_FRAME_LEN - 4, crc)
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


def decode_sample_at(buf, p: int, out) -> int:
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


def decode_command_at(buf, p: int, out) -> int:
    """Version-3 or version-2 serial command frame at ``p`` (CRC checked)."""
    (_, version, _, seq, c0, c1, c2, c3, flags, wd_us) = CMD_HEAD_STRUCT.unpack_from(buf, p)
    raws = AHEAD_STRUCT.unpack_from(buf, p + AHEAD_OFF)
    rot = F32_STRUCT.unpack_from(buf, p + ROT_OFF)[0]
    return _store_command(seq, c0, c1, c2, c3, flags, wd_us, version, raws, out, rot)


def decode_command_v1_at(buf, p: int, out) -> int:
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
    return _check_and_decode(buf, offset, SAMPLE_FRAME_LEN, TYPE_SAMPLE, decode_sample_at, out)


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
        n, decoder = COMMAND_FRAME_LEN, decode_command_at
    elif v == COMMAND_VERSION_V1:
        n, decoder = COMMAND_V1_FRAME_LEN, decode_command_v1_at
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
    if crc16_fast(buf, p + 2, p + n - 2) != CRC_STRUCT.unpack_from(buf, p + n - 2)[0]:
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
    if crc16_fast(data, 0, m) != CRC_STRUCT.unpack_from(data, m)[0]:
        return BAD_CRC
    f = SAMPLE_NOSYNC_STRUCT.unpack_from(data, 0)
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
    if crc16_fast(data, 0, m) != CRC_STRUCT.unpack_from(data, m)[0]:
        return BAD_CRC
    if full:
        (_, _, seq, c0, c1, c2, c3, flags, wd_us) = CMD_HEAD_NOSYNC_STRUCT.unpack_from(data, 0)
        raws = AHEAD_STRUCT.unpack_from(data, AHEAD_OFF - 2)
        rot = F32_STRUCT.unpack_from(data, ROT_OFF - 2)[0]
        return _store_command(seq, c0, c1, c2, c3, flags, wd_us, v, raws, out, rot)
    (_, _, seq, c0, c1, c2, c3, flags, wd_us, _) = COMMAND_V1_NOSYNC_STRUCT.unpack_from(data, 0)
    return _store_command(seq, c0, c1, c2, c3, flags, wd_us, v, None, out)

