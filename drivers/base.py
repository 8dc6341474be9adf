"""The driver base class: the public methods every backend shares (python-can style).

:class:`Driver` owns ``open``/``close``/``read``/``write``/``arm``/``disarm``/``health``, the
sequence bookkeeping (gaps, duplicates, out-of-order, restarts), the bad-frame counters and the
command sanitising; a backend (``sim``, ``serial``, ``can``) fills only the private hooks::

    _open()                         acquire the transport
    _recv_into(stage, deadline)     decode the next *valid* frame into ``stage`` by ``deadline``
                                    (``time.monotonic()`` seconds; :data:`DRAIN` (-inf) means
                                    "only what is already buffered, do not wait or produce");
                                    count damaged frames with ``self._bad(code)``; return False
                                    on timeout
    _send(seq, cmd, flags, wd_us, ahead, rot, lead)
                                    send one command frame (``cmd``: float64[4], already clean;
                                    ``ahead``: float64[AHEAD, 4] look-ahead volts, already
                                    clean, NaN = no prediction; ``rot``: a float, NaN or in
                                    [-1, 1], already clean; ``lead``: an int 1 .. 252, row j
                                    of ``ahead`` is for the period starting at seq + lead + j)
    _close()                        release the transport

Configuration: a driver's keyword-only constructor parameters *with a type annotation* are its
configuration keys (:meth:`Driver.config_keys`), and its signature is their one source: the
daemon's ``driver.<kind>`` section takes exactly these (types from the annotations, defaults
from the signature, the meaning from :attr:`Driver.config_doc`), and construction checks the
values.  An unannotated keyword (``plant=``, ``port=``, ``bus=``) is an object passed in code
(tests), not configuration.  A ``**kwargs`` parameter takes any further key (``can`` passes
them to python-can).  Construction only checks, stores and allocates: it acquires nothing and
compiles nothing (:meth:`open` does), so the daemon constructs a driver to validate its
configuration; :func:`config_number` is the numeric keyword check the backends share.

A driver never imports ``lms_core``, ``daemon`` or ``hil_sim`` (only this package).
"""

from __future__ import annotations

import inspect
import math
import time
import typing
from typing import Any, Mapping

import numpy as np

from drivers import protocol as P
from drivers import sample as S

_M32 = 0xFFFFFFFF
OUT_OF_ORDER_RESTART = 8     # this many consecutive "older" frames = the board restarted its count
DRAIN = -math.inf            # deadline for "only what is already buffered"
OUT_OF_ORDER_WINDOW = 64     # an older frame within this many of the last is late, not a restart


class DriverError(RuntimeError):
    """A driver could not do what was asked (open failed, closed, transport error)."""


class DriverConfigError(ValueError):
    """A driver configuration value is wrong; the message names it and what was expected."""


def config_number(name: str, value, conv, lo: float, hi: float, what: str, span: str):
    """A numeric driver keyword, checked: ``conv(value)`` (``int`` or ``float``) within
    ``lo .. hi`` (NaN is not), returned converted.  Else :class:`DriverConfigError`
    ``"<name>=<value>: expected <what>"`` when it does not convert, ``"...: expected <span>"``
    (the converted value) when out of range.  Set-up time only."""
    try:
        v = conv(value)
    except (TypeError, ValueError):
        raise DriverConfigError(f"{name}={value!r}: expected {what}") from None
    if not (lo <= v <= hi):
        raise DriverConfigError(f"{name}={v!r}: expected {span}")
    return v


class Driver:
    """Base class of every driver.  Subclasses set :attr:`kind` and fill the private hooks.

    Config common to all drivers: ``watchdog_ms`` (board watchdog timeout sent with arm,
    default 50.0 ms = ``protocol.WATCHDOG_DEFAULT_S``, 0.001..65.535 ms; docs/safety.md, "How
    long may the board continue").  Not RT-safe to construct (allocates the buffers).
    """

    kind = "base"
    #: configuration key -> one line saying what it means (the generated docs/config.md); a
    #: driver documents each of its :meth:`config_keys` here (tests/unit/daemon/test_config.py checks)
    config_doc: dict[str, str] = {}

    # --- configuration (class-level: no instance, nothing opened) --------------------------
    @classmethod
    def config_keys(cls) -> dict[str, tuple[Any, Any]]:
        """``{key: (type, default)}``: the keyword-only constructor parameters with a type
        annotation, in signature order (``inspect.Parameter.empty`` for no default)."""
        hints = typing.get_type_hints(cls.__init__)
        out = {}
        for name, p in inspect.signature(cls.__init__).parameters.items():
            if p.kind is p.KEYWORD_ONLY and name in hints:
                out[name] = (hints[name], p.default)
        return out

    @classmethod
    def takes_other_keys(cls) -> bool:
        """Whether the constructor takes further keys (a ``**kwargs`` parameter)."""
        return any(p.kind is p.VAR_KEYWORD
                   for p in inspect.signature(cls.__init__).parameters.values())

    @classmethod
    def check_keys(cls, config: Mapping, code: bool = False) -> None:
        """Refuse a key the driver does not take, naming the key, the driver and the keys it
        accepts (:class:`DriverConfigError`).  ``code=True``: the unannotated keywords (objects
        passed in code) are accepted too.  Not RT."""
        keys = list(cls.config_keys())
        params = inspect.signature(cls.__init__).parameters
        objects = [n for n, p in params.items() if p.kind is p.KEYWORD_ONLY and n not in keys]
        other = cls.takes_other_keys()
        for k in config:
            if k in keys or (code and k in objects):
                continue
            if k in objects:
                raise DriverConfigError(
                    f"{k}: the {cls.kind} driver takes {k}= only in code (an object, e.g. for "
                    f"tests), not from a configuration; expected one of its keys: "
                    f"{', '.join(keys)}" + (", or any other keyword" if other else ""))
            if other and isinstance(k, str) and k.isidentifier():
                continue
            raise DriverConfigError(
                f"{k!r}: unknown key of the {cls.kind} driver; expected one of its keys: "
                f"{', '.join(keys + (objects if code else []))}")

    def __init__(self, *, watchdog_ms: float = 50.0):
        try:
            wd = float(watchdog_ms)
        except (TypeError, ValueError):
            raise DriverConfigError(f"watchdog_ms={watchdog_ms!r}: expected a number of milliseconds") from None
        wd_us = int(round(wd * 1000.0)) if math.isfinite(wd) else -1
        if not (1 <= wd_us <= P.WATCHDOG_MAX_US):
            raise DriverConfigError(f"watchdog_ms={watchdog_ms!r}: expected 0.001 .. 65.535 ms")
        self.watchdog_ms = wd
        self._wd_us = wd_us
        self._stage = S.new_sample()
        self._cmd = np.zeros(S.N_AXES)
        self._zero_cmd = np.zeros(S.N_AXES)
        self._ahead = S.new_ahead()          # the sanitised look-ahead of the next write
        self._no_ahead = S.new_ahead()       # all NaN: "no prediction" (arm/disarm/close, ahead=None)
        self._ahead_raw = np.full(P.N_AHEAD, P.AHEAD_NONE, dtype=np.int16)   # wire values (backends)
        self._ahead_counts = np.zeros(2, dtype=np.int64)   # look-ahead: [non-finite, clamped]
        self._rot_bad = 0                    # write(rot): finite but outside [-1, 1], sent as NaN
        self._is_open = False
        self._last_seq = -1
        self._lost = True          # accept the next frame's sequence as it is
        self._ooo_run = 0
        self._bad_counts = [0] * (max(P.BAD_CODES) + 1)
        self._n_in = 0
        self._n_out = 0
        self._gaps = 0
        self._dups = 0
        self._ooo = 0
        self._timeouts = 0
        self._restarts = 0
        self._stale = 0
        self._clamped = 0
        self._nonfinite = 0
        self._tx_errors = 0
        self._last_flags = 0

    # --- lifecycle -----------------------------------------------------------------------
    def open(self) -> "Driver":
        """Acquire the transport (idempotent).  Not RT-safe (set-up)."""
        if not self._is_open:
            P.warmup()                       # the look-ahead kernels, before the first write
            self._open()
            self._is_open = True
            self._lost = True
        return self

    def close(self) -> None:
        """Release the transport (idempotent; sends a DISARM first when possible).  Not RT-safe."""
        if self._is_open:
            try:
                self._send(self._echo_seq(), self._zero_cmd, P.CMD_DISARM, self._wd_us,
                           self._no_ahead, math.nan, 1)
            except Exception:
                pass
            self._is_open = False
            self._close()

    @property
    def is_open(self) -> bool:
        """Whether the transport is open.  RT-safe."""
        return self._is_open

    def __enter__(self) -> "Driver":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # --- the hot path --------------------------------------------------------------------
    def read(self, sample: np.ndarray, timeout_s: float, latest: bool = False) -> bool:
        """Wait up to ``timeout_s`` for the next good sample and copy it into ``sample`` in place.

        ``sample`` is a preallocated ``float64[SAMPLE_LEN]`` (``drivers.sample.new_sample()``).
        Damaged frames (sync/CRC/version/type/length, NaN or out-of-range values), duplicates
        and out-of-order frames are counted and skipped: they never reach ``sample``.  With
        ``latest=True`` every further complete frame already buffered is read too and only the
        newest is kept (the skipped ones are counted as ``stale_skipped``): skip ahead after an
        overrun, never burst.  Returns False on timeout (``sample`` untouched).

        RT-safe: no buffer allocation (the serial and sim drivers; python-can itself allocates a
        Message per CAN frame), no logging, no locks.
        """
        if not self._is_open:
            raise DriverError(f"{self.kind} driver: read() on a closed driver")
        stage = self._stage
        deadline = time.monotonic() + timeout_s
        got = False
        while self._recv_into(stage, deadline):
            self._n_in += 1
            if self._accept(int(stage[S.SEQ])):
                if got:
                    self._stale += 1
                np.copyto(sample, stage)
                self._last_flags = int(stage[S.FLAGS])
                got = True
                if not latest:
                    return True
                deadline = DRAIN  # only what is already buffered
            elif deadline != DRAIN and time.monotonic() >= deadline:
                break             # a flood of duplicates must not stretch the timeout
        if got:
            return True
        self._timeouts += 1
        self._lost = True
        return False

    def read_block(self, block: np.ndarray, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for the next good sample, then take every further one
        already buffered, oldest first, into the rows of ``block`` (a preallocated
        ``float64[N, SAMPLE_LEN]``, e.g. ``drivers.sample.new_block(N)``), at most N.  Returns
        how many rows were filled (0 on timeout).  Nothing is skipped: a reader that was late
        gets every sample it missed, in order, over one or more calls (the board's FIFO and the
        transport hold them); only sequence numbers that never arrived count as loss
        (``seq_gaps``).  Damaged, duplicate and out-of-order frames are counted and skipped, as
        in :meth:`read`.

        RT-safe as :meth:`read` (no buffer allocation on the serial and sim drivers)."""
        if not self._is_open:
            raise DriverError(f"{self.kind} driver: read_block() on a closed driver")
        cap = block.shape[0]
        stage = self._stage
        deadline = time.monotonic() + timeout_s
        n = 0
        while n < cap and self._recv_into(stage, deadline):
            self._n_in += 1
            if self._accept(int(stage[S.SEQ])):
                np.copyto(block[n], stage)
                self._last_flags = int(stage[S.FLAGS])
                n += 1
                deadline = DRAIN          # then only what is already buffered
            elif deadline != DRAIN and time.monotonic() >= deadline:
                break                     # a flood of duplicates must not stretch the timeout
        if n == 0:
            self._timeouts += 1
            self._lost = True
        return n

    def _accept(self, seq: int) -> bool:
        last = self._last_seq
        if last < 0:
            self._lost = False
            self._last_seq = seq
            return True
        d = (seq - last) & _M32
        if d == 1:
            pass
        elif d == 0:
            self._dups += 1
            return False
        elif d < 0x80000000:
            self._gaps += d - 1
        elif self._lost and ((last - seq) & _M32) > OUT_OF_ORDER_WINDOW:
            self._restarts += 1          # much older, after silence: the board restarted its count
        else:
            self._ooo += 1
            self._ooo_run += 1
            if self._ooo_run < OUT_OF_ORDER_RESTART:
                return False
            self._restarts += 1
        self._lost = False
        self._ooo_run = 0
        self._last_seq = seq
        return True

    def write(self, cmd: np.ndarray, ahead: np.ndarray | None = None, rot=None, lead=1, *,
              seq: int | None = None) -> None:
        """Send the four correction volts ``cmd`` (float64[4]) answering sample ``seq`` (default:
        the newest sample read; a loop working through a backlog names the sample it answers),
        with the look-ahead ``ahead``: float64[AHEAD, 4] (``drivers.sample.new_ahead()``), row j
        the predicted correction for the period starting at sample seq + ``lead`` + j, NaN = no
        prediction for that axis and row; None = no prediction at all (the board keeps what it
        queued before, else continues ``cmd`` over late periods), ``rot`` = cos(2 pi f_rot / fs),
        the rotation of the 1x tone over one period, with which the board continues the
        correction where it holds no prediction and fades it out on a watchdog trip, and
        ``lead`` (protocol v3), the first period the rows are for, 1 .. ``protocol.MAX_LEAD``
        (252).

        ``rot``: a float, or a 1-element float64 array (``rot[0]`` is read: pass a view such as
        ``bank.rot``, nothing is allocated); None or NaN = unknown (the board holds).  A
        non-finite ``rot`` (+-inf) is sent as NaN (counted ``cmd_nonfinite``), a finite one
        outside [-1, 1] as NaN (counted ``cmd_rot_invalid``); a ``rot`` that is neither a
        number nor a 1-element array raises ValueError naming it.  ``lead``: an int or a
        1-element float64 array (``bank.lead``, read the same way); one that is not an integer
        in 1 .. 252 raises ValueError naming it (a wrong lead files the rows under the wrong
        periods: a bug, not a value to clean).

        Bad values never go out: a non-finite correction is sent as 0 V (counted
        ``cmd_nonfinite``), one beyond +-10 V is clamped (counted ``cmd_clamped``).  In the
        look-ahead, NaN is "no prediction" (not counted), +-inf is sent as "no prediction"
        (counted ``cmd_nonfinite``), beyond +-10 V is clamped (counted ``cmd_clamped``).
        A wrong ``ahead`` shape raises ValueError naming it.  RT-safe (no allocation: the
        values are copied into preallocated buffers).
        """
        if not self._is_open:
            raise DriverError(f"{self.kind} driver: write() on a closed driver")
        r = self._clean_rot(rot)
        ld = self._clean_lead(lead)
        c = self._cmd
        lim = P.COMMAND_VOLT_LIMIT
        for i in range(S.N_AXES):
            v = float(cmd[i])
            if v != v or v == math.inf or v == -math.inf:
                v = 0.0
                self._nonfinite += 1
            elif v > lim:
                v = lim
                self._clamped += 1
            elif v < -lim:
                v = -lim
                self._clamped += 1
            c[i] = v
        echo = self._echo_seq() if seq is None else int(seq) & _M32
        if ahead is None:
            self._send_counted(c, 0, self._no_ahead, r, ld, echo)
            return
        if getattr(ahead, "shape", None) != (S.AHEAD, S.N_AXES):
            raise ValueError(f"{self.kind} driver: write(ahead) of shape "
                             f"{getattr(ahead, 'shape', type(ahead).__name__)}: expected "
                             f"float64[{S.AHEAD}, {S.N_AXES}] (drivers.sample.new_ahead()) or None")
        if ahead.dtype != np.float64:
            raise ValueError(f"{self.kind} driver: write(ahead) of dtype {ahead.dtype}: expected "
                             "float64 (drivers.sample.new_ahead())")
        P.ahead_clean_into(ahead, self._ahead, self._ahead_counts)
        self._send_counted(c, 0, self._ahead, r, ld, echo)

    def _clean_lead(self, lead) -> int:
        """``write``'s lead as an int 1 .. MAX_LEAD, or ValueError.  RT-safe (small ints are
        cached objects)."""
        if type(lead) is int:
            if 1 <= lead <= P.MAX_LEAD:
                return lead
            v = lead
        else:
            if isinstance(lead, np.ndarray):
                if lead.size != 1:
                    raise ValueError(f"{self.kind} driver: write(lead) of shape {lead.shape}: "
                                     "expected an int or a 1-element float64 array (e.g. bank.lead)")
                x = lead.flat[0] if lead.ndim != 1 else lead[0]
            else:
                x = lead
            try:
                v = float(x)
            except (TypeError, ValueError):
                raise ValueError(f"{self.kind} driver: write(lead={lead!r}): expected an integer "
                                 f"1 .. {P.MAX_LEAD} (an int or a 1-element float64 array)") from None
            if 1.0 <= v <= P.MAX_LEAD and v == int(v):
                return int(v)
        raise ValueError(f"{self.kind} driver: write(lead={v!r}): expected an integer "
                         f"1 .. {P.MAX_LEAD} (row j is for the period starting at seq + lead + j)")

    def _clean_rot(self, rot) -> float:
        """``write``'s rot as a float: NaN (unknown) or in [-1, 1].  RT-safe."""
        if rot is None:
            return math.nan
        if isinstance(rot, np.ndarray):
            if rot.size != 1:
                raise ValueError(f"{self.kind} driver: write(rot) of shape {rot.shape}: expected "
                                 "a float or a 1-element float64 array (e.g. bank.rot)")
            v = float(rot.flat[0]) if rot.ndim != 1 else float(rot[0])
        else:
            try:
                v = float(rot)
            except (TypeError, ValueError):
                raise ValueError(f"{self.kind} driver: write(rot={rot!r}): expected "
                                 "cos(2 pi f_rot / fs) as a float, a 1-element float64 array, "
                                 "or None") from None
        if v != v:
            return v
        if v == math.inf or v == -math.inf:
            self._nonfinite += 1
            return math.nan
        if not (-P.ROT_LIMIT <= v <= P.ROT_LIMIT):
            self._rot_bad += 1
            return math.nan
        return v

    def arm(self) -> None:
        """Arm (or re-arm after a trip) the board watchdog: one command frame, zero correction,
        the ARM flag and this driver's ``watchdog_ms``.  The board's outputs are zero until armed
        and drop to zero again if no valid command arrives within the timeout.  RT-safe."""
        if not self._is_open:
            raise DriverError(f"{self.kind} driver: arm() on a closed driver")
        self._send_counted(self._zero_cmd, P.CMD_ARM, self._no_ahead, math.nan, 1)

    def disarm(self) -> None:
        """Disarm the board watchdog: outputs to zero now.  RT-safe."""
        if not self._is_open:
            raise DriverError(f"{self.kind} driver: disarm() on a closed driver")
        self._send_counted(self._zero_cmd, P.CMD_DISARM, self._no_ahead, math.nan, 1)

    def _echo_seq(self) -> int:
        return self._last_seq if self._last_seq >= 0 else 0

    def _send_counted(self, cmd, flags: int, ahead, rot: float, lead: int, seq: int = -1) -> None:
        if self._send(self._echo_seq() if seq < 0 else seq, cmd, flags, self._wd_us, ahead, rot,
                      lead):
            self._n_out += 1
        else:
            self._tx_errors += 1

    # --- health --------------------------------------------------------------------------
    def _bad(self, code: int) -> None:
        """Count one damaged frame (backends call this).  RT-safe."""
        self._bad_counts[code] += 1

    def health(self) -> dict:
        """Counters since open.  Allocates the dict: call from the supervisor side, not per tick
        (or rarely).  Keys: ``kind``, ``frames_in`` (valid frames decoded, including the
        duplicates and out-of-order ones), ``frames_bad`` (sum of ``bad_sync``, ``bad_version``,
        ``bad_type``, ``bad_crc``, ``bad_value``, ``bad_length``), ``seq_gaps`` (missing sequence
        numbers), ``duplicates``, ``out_of_order``, ``seq_restarts``, ``stale_skipped``,
        ``timeouts``, ``frames_out``, ``tx_errors``, ``cmd_clamped``, ``cmd_nonfinite``,
        ``cmd_rot_invalid``, ``last_seq``, ``board_armed``, ``board_tripped``, plus backend extras."""
        b = self._bad_counts
        h = {
            "kind": self.kind,
            "frames_in": self._n_in,
            "frames_bad": sum(b[c] for c in P.BAD_CODES),
            "seq_gaps": self._gaps,
            "duplicates": self._dups,
            "out_of_order": self._ooo,
            "seq_restarts": self._restarts,
            "stale_skipped": self._stale,
            "timeouts": self._timeouts,
            "frames_out": self._n_out,
            "tx_errors": self._tx_errors,
            "cmd_clamped": self._clamped + int(self._ahead_counts[1]),
            "cmd_nonfinite": self._nonfinite + int(self._ahead_counts[0]),
            "cmd_rot_invalid": self._rot_bad,
            "last_seq": self._last_seq,
            "board_armed": bool(self._last_flags & S.FLAG_WATCHDOG_ARMED),
            "board_tripped": bool(self._last_flags & S.FLAG_WATCHDOG_TRIPPED),
        }
        for c in P.BAD_CODES:
            h[P.STATUS_NAMES[c]] = b[c]
        h.update(self._health_extra())
        return h

    def link_counts(self, out) -> None:
        """``out[0:3]`` = frames in, bad frames, sequence numbers that never arrived (an int64
        array of at least 3; the hard loop's once-a-second link check).  RT-safe: no dict, no
        allocation (unlike :meth:`health`)."""
        b = self._bad_counts
        bad = 0
        for c in P.BAD_CODES:
            bad += b[c]
        out[0] = self._n_in
        out[1] = bad
        out[2] = self._gaps

    def _health_extra(self) -> dict:
        return {}

    # --- hooks ---------------------------------------------------------------------------
    def _open(self) -> None:
        raise NotImplementedError

    def _recv_into(self, stage: np.ndarray, deadline: float) -> bool:
        raise NotImplementedError

    def _send(self, seq: int, cmd: np.ndarray, flags: int, wd_us: int, ahead: np.ndarray,
              rot: float, lead: int) -> bool:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{type(self).__name__} kind={self.kind} open={self._is_open}>"
