"""The serial stream parser: fixed-size frames found, checked and decoded in a byte stream.

Owns :class:`StreamParser` (docs/protocol.md, "Serial framing"): the preallocated receive
buffer, resynchronisation on the sync word, and the rule that each damaged frame is reported
once.  Decoding a checked frame is :mod:`drivers.protocol.codec`'s.  RT-safe after
construction.  Imports ``drivers.protocol.layout``, ``.crc`` and ``.codec``.
"""

from __future__ import annotations

from .codec import decode_command_at, decode_command_v1_at, decode_sample_at
from .crc import crc16_fast
from .layout import (BAD_CRC, BAD_SYNC, BAD_TYPE, BAD_VERSION, COMMAND_FRAME_LEN,
                     COMMAND_V1_FRAME_LEN, COMMAND_VERSION, COMMAND_VERSION_V1,
                     COMMAND_VERSION_V2, CRC_STRUCT, NEED_MORE, SAMPLE_FRAME_LEN,
                     SAMPLE_VERSION, SILENT, SYNC, TYPE_COMMAND, TYPE_SAMPLE)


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
            self._versions = {SAMPLE_VERSION: (SAMPLE_FRAME_LEN, decode_sample_at)}
        elif kind == "command":
            self._type = TYPE_COMMAND
            self._versions = {COMMAND_VERSION: (COMMAND_FRAME_LEN, decode_command_at),
                              COMMAND_VERSION_V2: (COMMAND_FRAME_LEN, decode_command_at),
                              COMMAND_VERSION_V1: (COMMAND_V1_FRAME_LEN, decode_command_v1_at)}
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
            elif crc16_fast(buf, p + 2, p + L - 2) != CRC_STRUCT.unpack_from(buf, p + L - 2)[0]:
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

