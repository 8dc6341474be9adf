"""CRC-16/CCITT-FALSE of the wire frames (docs/protocol.md, "CRC").

Poly 0x1021, init 0xFFFF, no reflection, no final xor; check value 0x29B1 over
``b"123456789"``.  :func:`crc16_ccitt` is the reference (a pure-Python table, not for the hot
path); :func:`crc16_fast` is the same algorithm in C (``binascii.crc_hqx``) on a memoryview,
what the codec and the stream parser use.  The tests prove the two equal.  Imports only
``binascii``.
"""

from __future__ import annotations

import binascii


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
