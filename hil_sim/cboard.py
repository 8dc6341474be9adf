"""The board's C firmware core (firmware/core) on the host, through ctypes: ``--board c``.

``amb-hil serve --board c`` runs the very logic the board's firmware runs around the plant:
:class:`CWatchdog` is ``firmware/core/amb_board.c`` (the prediction queue, the continuation,
the watchdog and the trip fade, in float32) behind the interface of
``drivers.protocol.BoardWatchdog``; :class:`CStreamParser` is the command stream parser of
``firmware/core/amb_wire.c`` behind the interface of ``drivers.protocol.StreamParser("command")``;
:func:`decode_command_frame`, :func:`decode_command_can` and :func:`encode_sample_into` are the
core's codecs.  :class:`CBoard` is ``hil_sim.board.Board`` with the C watchdog.

The shared library is ``firmware/build/libambcore.so`` (``make -C firmware host``, part of
``make test``); :func:`load` builds it with the system C compiler when it is missing or older
than its sources.  Not RT code for the daemon; per call the wrappers allocate nothing but
CPython's transient objects.
"""

from __future__ import annotations

import ctypes as ct
import math
import os
import subprocess
import threading

import numpy as np

from drivers import protocol as P
from drivers import sample as S
from hil_sim import board as _board

FIRMWARE_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "firmware")
LIB_PATH = os.path.join(FIRMWARE_DIR, "build", "libambcore.so")
_SOURCES = ("core/amb_wire.c", "core/amb_wire.h", "core/amb_board.c", "core/amb_board.h",
            "core/amb_fw.c", "core/amb_fw.h", "core/amb_hal.h", "host/hal_host.c",
            "host/host_api.c", "Makefile")
_I64_MAX = (1 << 63) - 1
_WD_NINT, _WD_NFLT = 17, 13

_lib = None
_lock = threading.Lock()


class CBoardError(RuntimeError):
    pass


class _Cmd(ct.Structure):
    """``amb_cmd_t`` (firmware/core/amb_wire.h); its size is checked against the library's."""
    _fields_ = [("seq", ct.c_uint32), ("corr", ct.c_float * 4), ("flags", ct.c_uint8),
                ("version", ct.c_uint8), ("lead", ct.c_uint16), ("wd_us", ct.c_uint16),
                ("ahead", ct.c_int16 * 16), ("rot", ct.c_float)]


def _stale() -> bool:
    if not os.path.exists(LIB_PATH):
        return True
    t = os.path.getmtime(LIB_PATH)
    return any(os.path.getmtime(os.path.join(FIRMWARE_DIR, f)) > t for f in _SOURCES)


def build() -> None:
    """``make -C firmware host`` (the system C compiler); CBoardError with its output on failure."""
    r = subprocess.run(["make", "-s", "-C", FIRMWARE_DIR, "host"], capture_output=True, text=True)
    if r.returncode != 0:
        raise CBoardError(f"building {LIB_PATH} failed (make -C firmware host, exit "
                          f"{r.returncode}): {(r.stderr or r.stdout).strip()[-2000:]}")


def load():
    """The loaded library (built first when missing or stale).  Not RT-safe."""
    global _lib
    with _lock:
        if _lib is not None:
            return _lib
        if _stale():
            build()
        lib = ct.CDLL(LIB_PATH)
        vp, i64, u32, sz = ct.c_void_p, ct.c_int64, ct.c_uint32, ct.c_size_t
        sig = {
            "amb_host_sizeof": (sz, [ct.c_int]),
            "amb_wd_init": (None, [vp, i64, ct.c_int32]),
            "amb_wd_command": (None, [vp, vp, i64]),
            "amb_wd_check": (ct.c_int, [vp, i64]),
            "amb_wd_output_for": (ct.POINTER(ct.c_float), [vp, u32]),
            "amb_wd_flags": (ct.c_uint16, [vp]),
            "amb_wd_queued": (ct.c_int16, [vp, u32, ct.c_int]),
            "amb_host_wd_state": (None, [vp, vp, vp]),
            "amb_host_wd_set_last_feed": (None, [vp, i64]),
            "amb_host_cmd_from_rec": (None, [vp, vp]),
            "amb_cmd_to_rec": (None, [vp, vp]),
            "amb_parser_init": (None, [vp]),
            "amb_parser_reset": (None, [vp]),
            "amb_parser_writable": (vp, [vp, ct.POINTER(sz)]),
            "amb_parser_commit": (None, [vp, sz]),
            "amb_parser_feed": (sz, [vp, ct.c_char_p, sz]),
            "amb_parser_next": (ct.c_int, [vp, vp]),
            "amb_host_parser_state": (None, [vp, vp]),
            "amb_decode_command_serial": (ct.c_int, [vp, sz, vp]),
            "amb_decode_command_can": (ct.c_int, [vp, sz, vp]),
            "amb_host_encode_sample": (sz, [vp, u32, ct.c_uint64, vp, ct.c_float, ct.c_uint16,
                                            ct.c_uint16, ct.c_int]),
            "amb_crc16": (ct.c_uint16, [ct.c_char_p, sz]),
        }
        for name, (res, args) in sig.items():
            f = getattr(lib, name)
            f.restype = res
            f.argtypes = args
        if lib.amb_host_sizeof(2) != ct.sizeof(_Cmd):
            raise CBoardError(f"amb_cmd_t is {lib.amb_host_sizeof(2)} bytes in {LIB_PATH}, "
                              f"{ct.sizeof(_Cmd)} in hil_sim/cboard.py: rebuild (make -C firmware host)")
        _lib = lib
        return lib


def _ns(t: float) -> int:
    """Board seconds -> the core's int64 ns (inf saturates)."""
    if t != t:
        raise ValueError(f"board time {t!r}: expected a number of seconds")
    if t >= 9.2e9:
        return _I64_MAX
    if t <= -9.2e9:
        return -_I64_MAX
    return int(round(t * 1e9))


def _buf(nbytes: int):
    return (ct.c_uint8 * nbytes)()


class CWatchdog:
    """``drivers.protocol.BoardWatchdog`` run by the C core (``amb_wd_t``), same interface for
    what ``hil_sim.board.Board`` and ``amb-hil serve`` use: :meth:`command_rec`,
    :meth:`command`, :meth:`check`, :meth:`output_for`, :meth:`flags`, :meth:`queued`, and the
    state and counters as attributes.  Times are board seconds (ns in the core)."""

    EXTRAP_MAX_STEPS = 1 << 16

    def __init__(self, default_timeout_s: float = P.WATCHDOG_DEFAULT_S,
                 fade_s: float = P.TRIP_FADE_DEFAULT_S, fs: float = 2000.0):
        self.fade_n = P.watchdog_fade_periods(default_timeout_s, fade_s, fs)
        lib = self._lib = load()
        self.default_timeout_s = float(default_timeout_s)
        self.fade_s = float(fade_s)
        self.fs = float(fs)
        self._wd = _buf(lib.amb_host_sizeof(0))
        self._p = ct.addressof(self._wd)
        self._cmd = _Cmd()
        self._pc = ct.addressof(self._cmd)
        self._ints = np.zeros(_WD_NINT, np.int64)
        self._flts = np.zeros(_WD_NFLT, np.float32)
        self._pi, self._pf = self._ints.ctypes.data, self._flts.ctypes.data
        self._rec_obj = None
        self._rec_ptr = 0
        self.trip_time = math.nan
        lib.amb_wd_init(self._p, _ns(self.default_timeout_s), self.fade_n)
        self.out = [0.0, 0.0, 0.0, 0.0]

    # --- state -------------------------------------------------------------------------------
    def _state(self):
        self._lib.amb_host_wd_state(self._p, self._pi, self._pf)
        return self._ints, self._flts

    def _i(self, k: int) -> int:
        return int(self._state()[0][k])

    armed = property(lambda self: bool(self._i(0)))
    tripped = property(lambda self: bool(self._i(1)))
    fading = property(lambda self: bool(self._i(2)))
    trips = property(lambda self: self._i(3))
    trip_fades = property(lambda self: self._i(4))
    periods_fresh = property(lambda self: self._i(5))
    periods_bridged = property(lambda self: self._i(6))
    periods_unbridged = property(lambda self: self._i(7))
    extrapolated = property(lambda self: self._i(8))
    timeout_s = property(lambda self: self._i(9) * 1e-9)
    cmd_seq = property(lambda self: self._i(11))
    lead = property(lambda self: self._i(12))
    lookahead_used = periods_bridged
    lookahead_exhausted = periods_unbridged

    @property
    def late_periods(self) -> int:
        i = self._state()[0]
        return int(i[6] + i[7])

    @property
    def last_feed(self) -> float:
        return self._i(10) * 1e-9

    @last_feed.setter
    def last_feed(self, t: float) -> None:
        self._lib.amb_host_wd_set_last_feed(self._p, _ns(t))

    @property
    def corr(self) -> list:
        return [float(x) for x in self._state()[1][4:8]]

    @property
    def rot(self) -> float:
        return float(self._state()[1][8])

    # --- behaviour ---------------------------------------------------------------------------
    def command_rec(self, rec, now: float) -> None:
        """A decoded command record (float64[COMMAND_REC_LEN]) received at ``now``."""
        ptr = self._rec_ptr
        if rec is not self._rec_obj:
            if (isinstance(rec, np.ndarray) and rec.dtype == np.float64
                    and rec.flags.c_contiguous and rec.size == P.COMMAND_REC_LEN):
                self._rec_obj = rec                  # the caller's fixed record: keep its address
                ptr = self._rec_ptr = rec.ctypes.data
            else:
                rec = np.ascontiguousarray(rec, np.float64)
                ptr = rec.ctypes.data
        self._lib.amb_host_cmd_from_rec(ptr, self._pc)
        self._lib.amb_wd_command(self._p, self._pc, _ns(now))
        self._sync_out()

    def command(self, c0, c1, c2, c3, flags, wd_us, now, seq=-1, ahead=None, rot=math.nan,
                lead=1) -> None:
        """:meth:`drivers.protocol.BoardWatchdog.command` for a command as it would arrive on
        the wire (``seq`` must be known: a frame always carries it; ``ahead`` volts are
        rounded to the wire's 0.5 mV)."""
        if seq < 0:
            raise ValueError(f"seq={seq!r}: the C board takes commands from frames, which always "
                             "carry the sample they answer (0 .. 2**32-1)")
        rec = np.full(P.COMMAND_REC_LEN, np.nan)
        rec[P.CMD_SEQ] = int(seq) & 0xFFFFFFFF
        rec[P.CMD_CORR:P.CMD_CORR + 4] = np.float32([c0, c1, c2, c3])
        rec[P.CMD_FLAGS] = int(flags) & 0xFF
        rec[P.CMD_WD_US] = int(wd_us) & 0xFFFF
        rec[P.CMD_VERSION] = 3 if ahead is not None else 1
        if ahead is not None:
            raw = np.empty(P.N_AHEAD, np.int16)
            P.ahead_to_raw_into(np.asarray(ahead, np.float64).reshape(S.AHEAD, S.N_AXES), raw)
            rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD] = np.where(raw == P.AHEAD_NONE, np.nan,
                                                                raw * P.AHEAD_LSB_V)
        rec[P.CMD_ROT] = np.float32(rot) if rot == rot and -1.0 <= rot <= 1.0 else np.nan
        rec[P.CMD_LEAD] = lead
        self.command_rec(rec, now)

    def check(self, now: float) -> bool:
        tripped = bool(self._lib.amb_wd_check(self._p, _ns(now)))
        if tripped:
            self.trip_time = now
            self._sync_out()
        return tripped

    def output_for(self, n: int) -> list:
        o = self._lib.amb_wd_output_for(self._p, int(n) & 0xFFFFFFFF)
        out = self.out
        out[0], out[1], out[2], out[3] = o[0], o[1], o[2], o[3]
        return out

    def _sync_out(self) -> None:
        f = self._state()[1]
        out = self.out
        out[0], out[1], out[2], out[3] = float(f[0]), float(f[1]), float(f[2]), float(f[3])

    def flags(self) -> int:
        return int(self._lib.amb_wd_flags(self._p))

    def queued(self, n: int, axis: int) -> float:
        r = int(self._lib.amb_wd_queued(self._p, int(n) & 0xFFFFFFFF, int(axis)))
        return math.nan if r == P.AHEAD_NONE else r / 2000.0


class CStreamParser:
    """``drivers.protocol.StreamParser("command")`` run by the core's parser (``amb_parser_t``,
    its buffer ``AMB_PARSER_CAP`` = 512 bytes): :meth:`writable` / :meth:`commit` (zero-copy
    into the C buffer) or :meth:`feed`, :meth:`next_into` (a decoded float64 record)."""

    frame_len = P.COMMAND_FRAME_LEN
    capacity = 512

    def __init__(self):
        lib = self._lib = load()
        self._mem = _buf(lib.amb_host_sizeof(1))
        self._p = ct.addressof(self._mem)
        self._cmd = _Cmd()
        self._pc = ct.addressof(self._cmd)
        self._room = ct.c_size_t(0)
        self._st = np.zeros(4, np.int64)
        self._scratch = _buf(4096)
        lib.amb_parser_init(self._p)

    def _state(self):
        self._lib.amb_host_parser_state(self._p, self._st.ctypes.data)
        return self._st

    bytes_in = property(lambda self: int(self._state()[0]))
    bytes_skipped = property(lambda self: int(self._state()[1]))

    @property
    def buffered(self) -> int:
        s = self._state()
        return int(s[3] - s[2])

    def reset(self) -> None:
        self._lib.amb_parser_reset(self._p)

    def writable(self) -> memoryview:
        addr = self._lib.amb_parser_writable(self._p, ct.byref(self._room))
        return memoryview((ct.c_uint8 * self._room.value).from_address(addr)).cast("B")

    def commit(self, n: int) -> None:
        self._lib.amb_parser_commit(self._p, n)

    def feed(self, data) -> int:
        return int(self._lib.amb_parser_feed(self._p, bytes(data), len(data)))

    def next_into(self, out) -> int:
        st = self._lib.amb_parser_next(self._p, self._pc)
        if st == P.OK:
            self._lib.amb_cmd_to_rec(self._pc, out.ctypes.data)
        return st


def _readonly_addr(data, scratch):
    n = len(data)
    if n > len(scratch):
        raise ValueError(f"frame of {n} bytes: expected at most {len(scratch)}")
    ct.memmove(scratch, bytes(data), n)
    return ct.addressof(scratch)


_dec_cmd = None
_dec_scratch = None


def _decoder_state():
    global _dec_cmd, _dec_scratch
    if _dec_cmd is None:
        load()
        _dec_cmd, _dec_scratch = _Cmd(), _buf(4096)
    return _dec_cmd, _dec_scratch


def decode_command_frame(buf, out, offset: int = 0) -> int:
    """``drivers.protocol.decode_command_frame`` by the core (``amb_decode_command_serial``)."""
    lib = load()
    cmd, scratch = _decoder_state()
    data = bytes(buf)[offset:] if offset <= len(buf) else b""
    st = lib.amb_decode_command_serial(_readonly_addr(data, scratch), len(data), ct.addressof(cmd))
    if st == P.OK:
        lib.amb_cmd_to_rec(ct.addressof(cmd), out.ctypes.data)
    return st


def decode_command_can(data, out) -> int:
    """``drivers.protocol.decode_command_can`` by the core (``amb_decode_command_can``)."""
    lib = load()
    cmd, scratch = _decoder_state()
    st = lib.amb_decode_command_can(_readonly_addr(data, scratch), len(data), ct.addressof(cmd))
    if st == P.OK:
        lib.amb_cmd_to_rec(ct.addressof(cmd), out.ctypes.data)
    return st


_enc_vals = np.zeros(9, np.float32)
_enc_tmp = None


def encode_sample_into(buf, sample, offset: int = 0, *, sync: bool = True) -> int:
    """``drivers.protocol.encode_sample_into`` by the core (``amb_encode_sample``; the values
    as float32, as the board's ADC path holds them).  ``amb-hil serve --board c`` frames its
    samples with it; allocates nothing but CPython's transient ints and floats."""
    global _enc_tmp
    lib = load()
    if _enc_tmp is None:
        _enc_tmp = _buf(P.SAMPLE_FRAME_LEN)
    vals = _enc_vals
    vals[:] = sample[S.SENSOR:S.TACH + 1]
    t = float(sample[S.T])
    t_ns = int(round(t * 1e9)) if math.isfinite(t) and t >= 0.0 else 0
    e, f = sample[S.TACH_EDGES], sample[S.FLAGS]
    tmp = _enc_tmp
    n = lib.amb_host_encode_sample(ct.addressof(tmp), int(sample[S.SEQ]) & 0xFFFFFFFF,
                                   t_ns & 0xFFFFFFFFFFFFFFFF, vals.ctypes.data,
                                   float(sample[S.TACH_EDGE_AGE]),
                                   int(e) & 0xFFFF if e == e else 0,
                                   int(f) & 0xFFFF if f == f else 0, 1 if sync else 0)
    if isinstance(buf, bytearray) and len(buf) >= offset + n:
        ct.memmove((ct.c_char * n).from_buffer(buf, offset), tmp, n)
    else:
        buf[offset:offset + n] = bytes(tmp)[:n]
    return n


def crc16(data) -> int:
    return int(load().amb_crc16(bytes(data), len(data)))


class CBoard(_board.Board):
    """``hil_sim.board.Board`` whose watchdog, prediction queue, continuation and fade are the
    C core's (:class:`CWatchdog`)."""

    kind = "c"

    def __init__(self, plant, fs: float, watchdog_ms: float = P.WATCHDOG_DEFAULT_S * 1e3,
                 injector=None, trip_fade_ms: float = P.TRIP_FADE_DEFAULT_S * 1e3,
                 fifo: int | None = None):
        super().__init__(plant, fs, watchdog_ms, injector, trip_fade_ms, fifo)
        self.wd = CWatchdog(watchdog_ms * 1e-3, trip_fade_ms * 1e-3, self.fs)
