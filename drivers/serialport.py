"""``serial``: a DSP board on the MBC500's BNC I/O over pyserial (wire format: docs/protocol.md).

Any pyserial URL works (``serial.serial_for_url``): a device (``/dev/ttyUSB0``), a pty path
(``amb-hil serve --transport serial --link PATH``), ``socket://host:port``, ``loop://``.

Config: ``url`` (required), ``baudrate`` (default 3,000,000; ignored by ptys and sockets),
``exclusive`` (default True: POSIX ``flock`` as pyserial's ``exclusive=``, where the port
supports it), ``low_latency`` (default True: ask the kernel driver for low-latency mode via
``TIOCSSERIAL``; harmless where unsupported, reported in ``health()["low_latency"]``),
``rx_buffer`` (parser buffer, bytes, default 8192), ``reconnect_s`` (after a hang-up -- the
pty's bench died, the USB adapter was unplugged -- reads time out as silence and the URL is
re-opened every this many seconds, default 0.1; 0 = never), ``watchdog_ms``.

Receive path: for ports with a file descriptor (real serial ports and ptys) the driver waits
with a preregistered ``select.poll`` and reads with ``os.readv`` straight into the parser's
preallocated buffer (no per-read bytes object).  Ports without one (``loop://``,
``socket://``) go through ``Serial.read`` (which allocates; fine for tests and sockets).
"""

from __future__ import annotations

import errno
import os
import select
import time

import numpy as np

from drivers import protocol as P
from drivers.base import Driver, DriverConfigError, DriverError, config_number


class SerialDriver(Driver):
    """Serial driver.  Construction and :meth:`open` are not RT-safe; read/write are."""

    kind = "serial"
    config_doc = {
        "url": "Any pyserial URL: a device, a pty, `socket://host:port`, `loop://` (required).",
        "baudrate": "Line rate, baud (1200 .. 20000000; ignored by ptys and sockets).",
        "exclusive": "Open the port exclusively (POSIX lock), as pyserial's `exclusive=`.",
        "low_latency": "Ask the kernel driver for low-latency mode (`TIOCSSERIAL`).",
        "rx_buffer": "The frame parser's buffer, bytes (at least 4 sample frames).",
        "reconnect_s": "After a hang-up, re-open the URL every this many seconds (0 .. 60; 0 = never).",
        "watchdog_ms": "Board watchdog timeout sent with arm, ms (0.001 .. 65.535; docs/safety.md).",
    }

    def __init__(self, *, url: str | None = None, baudrate: int = 3_000_000,
                 exclusive: bool = True, low_latency: bool = True, rx_buffer: int = 8192,
                 reconnect_s: float = 0.1, watchdog_ms: float = 50.0, port=None):
        super().__init__(watchdog_ms=watchdog_ms)
        if port is None and (not isinstance(url, str) or not url):
            raise DriverConfigError(f"url={url!r}: expected a pyserial URL or device path "
                                    "(/dev/ttyUSB0, a pty path, socket://host:port, loop://)")
        baudrate = config_number("baudrate", baudrate, int, 1200, 20_000_000,
                                 "an integer baud rate", "1200 .. 20000000")
        if not isinstance(rx_buffer, int) or rx_buffer < 4 * P.SAMPLE_FRAME_LEN:
            raise DriverConfigError(f"rx_buffer={rx_buffer!r}: expected an int >= {4 * P.SAMPLE_FRAME_LEN}")
        self.reconnect_s = config_number("reconnect_s", reconnect_s, float, 0.0, 60.0,
                                         "seconds (0 = never)", "0 .. 60 s (0 = never)")
        self._hangup = False
        self._next_reopen = 0.0
        self._reopens = 0
        self.url = url
        self.baudrate = baudrate
        self.exclusive = bool(exclusive)
        self.low_latency = bool(low_latency)
        self._port = port                  # an injected, already constructed port (tests)
        self._ser = None
        self._fd = -1
        self._poll = None
        self._parser = P.StreamParser("sample", rx_buffer)
        self._tx = bytearray(P.COMMAND_FRAME_LEN)
        self._txv = memoryview(self._tx)
        self._low_latency_ok = False
        self._rx_errors = 0

    def _open(self) -> None:
        self._open_port()
        self._hangup = False

    def _open_port(self) -> None:
        import serial   # pyserial

        if self._port is not None:
            ser = self._port
            if not ser.is_open:
                ser.open()
        else:
            try:
                ser = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0,
                                            write_timeout=0.05, exclusive=self.exclusive,
                                            do_not_open=True)
                ser.open()
            except (serial.SerialException, OSError, ValueError) as e:
                raise DriverError(f"serial driver: cannot open url={self.url!r}: {e}") from e
        self._ser = ser
        fd = getattr(ser, "fd", None)
        self._fd = fd if isinstance(fd, int) and fd >= 0 else -1
        if self._fd >= 0:
            if self.low_latency and hasattr(ser, "set_low_latency_mode"):
                try:
                    ser.set_low_latency_mode(True)
                    self._low_latency_ok = True
                except (OSError, ValueError, AttributeError):
                    self._low_latency_ok = False
            self._poll = select.poll()
            self._poll.register(self._fd, select.POLLIN | select.POLLERR | select.POLLHUP)
        try:
            ser.reset_input_buffer()       # drop a backlog of stale samples
        except Exception:
            pass
        self._parser.reset()

    def _close(self) -> None:
        self._close_port()

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        self._fd = -1
        self._poll = None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass

    def _lost_port(self, deadline: float) -> int:
        """The port hung up (pty master gone, USB adapter unplugged): behave like silence, and
        try to open the URL again every ``reconnect_s`` (a restarted bench re-links it)."""
        now = time.monotonic()
        if not self._hangup:
            self._hangup = True
            self._next_reopen = now + self.reconnect_s
        if self.reconnect_s > 0.0 and now >= self._next_reopen and self._port is None:
            self._next_reopen = now + self.reconnect_s
            self._close_port()
            try:
                self._open_port()
                self._hangup = False
                self._reopens += 1
                return 0
            except DriverError:
                pass
        rem = deadline - time.monotonic()
        if rem > 0.0:
            time.sleep(min(0.001, rem))
        return 0

    def _fill(self, deadline: float) -> int:
        """Wait for bytes until ``deadline`` and read what is there; 0 on timeout.  RT-safe (fd path)."""
        parser = self._parser
        if self._hangup or self._ser is None:
            return self._lost_port(deadline)
        if self._fd >= 0:
            rem = deadline - time.monotonic()
            ms = int(rem * 1000.0 + 0.999) if rem > 0.0 else 0
            if not self._poll.poll(ms):
                return 0
            try:
                n = os.readv(self._fd, (parser.writable(),))
            except BlockingIOError:
                return 0
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EINTR):
                    return 0
                self._rx_errors += 1
                if e.errno in (errno.EIO, errno.ENXIO, errno.ENODEV, errno.EBADF):
                    return self._lost_port(deadline)
                raise DriverError(f"serial driver: read from {self.url!r} failed: {e}") from e
            if n:
                parser.commit(n)
            elif rem > 0.0:                # EOF: the other end hung up
                return self._lost_port(deadline)
            return n
        ser = self._ser
        rem = deadline - time.monotonic()
        try:
            waiting = ser.in_waiting
            if waiting:
                ser.timeout = 0
                data = ser.read(waiting)
            else:
                ser.timeout = rem if rem > 0.0 else 0
                data = ser.read(1)
                if data and ser.in_waiting:
                    data += ser.read(ser.in_waiting)
        except Exception:                  # socket closed/reset, port gone: like a hang-up
            self._rx_errors += 1
            return self._lost_port(deadline)
        if data:
            parser.feed(data)
        return len(data)

    def _recv_into(self, stage: np.ndarray, deadline: float) -> bool:
        parser = self._parser
        filled = False
        while True:
            st = parser.next_into(stage)
            if st == P.OK:
                return True
            if st != P.NEED_MORE:
                self._bad(st)
                continue
            # everything received so far is parsed; a garbage flood must not outlast the deadline
            if filled and time.monotonic() >= deadline:
                return False
            n = self._fill(deadline)
            filled = True
            if n == 0 and time.monotonic() >= deadline:
                return False

    def _send(self, seq: int, cmd: np.ndarray, flags: int, wd_us: int, ahead: np.ndarray,
              rot: float, lead: int) -> bool:
        if self._hangup or self._ser is None:
            return False
        P.ahead_to_raw_into(ahead, self._ahead_raw)
        P.encode_command_into(self._tx, seq, cmd[0], cmd[1], cmd[2], cmd[3], flags, wd_us,
                              ahead_raw=self._ahead_raw, rot=rot, lead=lead)
        try:
            if self._fd >= 0:
                n = os.write(self._fd, self._txv)
                return n == P.COMMAND_FRAME_LEN
            return self._ser.write(self._tx) == P.COMMAND_FRAME_LEN
        except Exception:
            return False

    def _health_extra(self) -> dict:
        return {"url": self.url, "low_latency": self._low_latency_ok,
                "bytes_in": self._parser.bytes_in, "bytes_skipped": self._parser.bytes_skipped,
                "rx_errors": self._rx_errors, "hangup": self._hangup, "reopens": self._reopens}
