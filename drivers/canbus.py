"""``can``: a CAN (FD) DAQ over python-can (wire format: docs/protocol.md, drivers/ambalance.dbc).

The bus is whatever python-can opens from the config, in python-can's own terms: every key
this driver does not know is passed to ``can.Bus(**bus_config)`` unchanged, e.g.
``{"interface": "socketcan", "channel": "can0"}``, ``{"interface": "virtual", "channel": "x"}``,
``{"interface": "udp_multicast", "channel": "239.74.163.2"}``, ``{"interface": "pcan",
"channel": "PCAN_USBBUS1", "fd": True, ...}``.  ``fd=True`` is added unless given (the sample
frame is a 64-byte CAN FD frame).  A ``bus_config`` mapping may be given instead of / besides
the flat keys.

Driver keys: ``can_id_base`` (default 0x100: command = base + 0, sample = base + 1),
``watchdog_ms``, ``bus`` (an already open python-can bus object; for tests).

The receive side holds a late reader's backlog as the board's FIFO does: where the backend
reads a kernel socket (socketcan's ``socket``, udp_multicast's), its receive buffer is enlarged
to :data:`RX_BUFFER_BYTES` (``SO_RCVBUFFORCE`` as root, else ``SO_RCVBUF`` up to the kernel's
``net.core.rmem_max``).  The default (~208 KiB, and each datagram or CAN frame is charged about
1-2 KiB of it) overflowed after ~60 ms of samples at 2 kHz: a 100 ms stall of the PC lost
samples that the board had sent.  ``health()["rx_buffer_bytes"]`` says what the kernel gave
(None: no socket to size).

RT note: python-can builds a ``can.Message`` per received frame (allocation inside the
library, unavoidable through its API); the driver itself decodes from ``msg.data`` with
``unpack_from`` and sends by packing into one reused Message's data buffer.
"""

from __future__ import annotations

import time

import numpy as np

from drivers import protocol as P
from drivers.base import Driver, DriverConfigError, DriverError

#: the receive buffer asked for a kernel-socket backend: ~1 s of 2 kHz samples at ~2 KiB each
RX_BUFFER_BYTES = 4 << 20


def _bus_socket(bus):
    """The kernel socket under a python-can bus, where there is one (socketcan, udp_multicast),
    else None."""
    for obj in (bus, getattr(bus, "_multicast", None)):
        for name in ("socket", "_socket"):
            sock = getattr(obj, name, None)
            if sock is not None and hasattr(sock, "setsockopt"):
                return sock
    return None


def enlarge_rx_buffer(bus, size: int = RX_BUFFER_BYTES) -> int | None:
    """Ask for a ``size``-byte receive buffer on ``bus``'s kernel socket; returns the size the
    kernel reports (it doubles what it was asked for, for bookkeeping), or None without a socket.
    Never raises: a bus that cannot be sized keeps its default.  Not RT (called at open)."""
    import socket

    sock = _bus_socket(bus)
    if sock is None:
        return None
    force = getattr(socket, "SO_RCVBUFFORCE", None)
    for opt in ((force,) if force is not None else ()) + (socket.SO_RCVBUF,):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except (OSError, ValueError):
            continue
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except (OSError, ValueError):
        return None


class CanDriver(Driver):
    """CAN driver.  Construction and :meth:`open` are not RT-safe; read/write are (see above)."""

    kind = "can"
    config_doc = {
        "bus_config": "python-can `Bus` keyword arguments as one mapping (the flat keys are "
                      "laid over it).",
        "can_id_base": "Command id = base + 0, sample id = base + 1 (0 .. 0x7FE).",
        "watchdog_ms": "Board watchdog timeout sent with arm, ms (0.001 .. 65.535; docs/safety.md).",
    }

    def __init__(self, *, bus_config: dict | None = None, can_id_base: int = P.CAN_ID_BASE_DEFAULT,
                 watchdog_ms: float = 50.0, bus=None, **bus_kwargs):
        super().__init__(watchdog_ms=watchdog_ms)
        cfg = dict(bus_config or {})
        cfg.update(bus_kwargs)
        if bus is None and not cfg.get("interface"):
            raise DriverConfigError(
                f"interface={cfg.get('interface')!r}: expected a python-can interface name "
                "(socketcan, virtual, udp_multicast, pcan, kvaser, vector, ...)")
        if not isinstance(can_id_base, int) or not (0 <= can_id_base <= 0x7FE):
            raise DriverConfigError(f"can_id_base={can_id_base!r}: expected an 11-bit id 0 .. 0x7FE")
        cfg.setdefault("fd", True)
        self.bus_config = cfg
        self.can_id_base = can_id_base
        self.sample_id = can_id_base + P.CAN_ID_SAMPLE_OFFSET
        self.command_id = can_id_base + P.CAN_ID_COMMAND_OFFSET
        self._bus = bus
        self._own_bus = bus is None
        self._msg = None
        self._other = 0
        self._errors = 0
        self._rx_buffer = None

    def _open(self) -> None:
        import can   # python-can

        if self._bus is None:
            try:
                self._bus = can.Bus(**self.bus_config)
            except Exception as e:
                raise DriverError(f"can driver: cannot open bus {self.bus_config!r}: {e}") from e
        try:
            self._bus.set_filters([{"can_id": self.sample_id, "can_mask": 0x7FF, "extended": False}])
        except Exception:
            pass                                         # software filtering below anyway
        self._rx_buffer = enlarge_rx_buffer(self._bus)
        self._msg = can.Message(arbitration_id=self.command_id, is_extended_id=False, is_fd=True,
                                bitrate_switch=True, data=bytearray(P.CAN_COMMAND_DLEN))
        while self._bus.recv(timeout=0) is not None:     # drop a backlog of stale samples
            pass

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None and self._own_bus:
            try:
                bus.shutdown()
            except Exception:
                pass

    def _recv_into(self, stage: np.ndarray, deadline: float) -> bool:
        bus = self._bus
        sid = self.sample_id
        polled = False
        while True:
            rem = deadline - time.monotonic()
            if polled and rem <= 0.0:
                return False            # a flood of foreign/bad frames must not outlast the deadline
            polled = True
            try:
                msg = bus.recv(timeout=rem if rem > 0.0 else 0.0)
            except Exception:
                # an undecodable message (e.g. a stray datagram on udp_multicast) or a bus error:
                # count it and keep listening; pause briefly so a dead bus cannot spin the CPU
                self._errors += 1
                if rem > 0.0:
                    time.sleep(min(0.0005, rem))
                if time.monotonic() >= deadline:
                    return False
                continue
            if msg is None:
                return False
            if msg.arbitration_id != sid or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                self._other += 1
                continue
            st = P.decode_sample_can(msg.data, stage)
            if st == P.OK:
                return True
            self._bad(st)

    def _send(self, seq: int, cmd: np.ndarray, flags: int, wd_us: int, ahead: np.ndarray,
              rot: float, lead: int) -> bool:
        msg = self._msg
        P.ahead_to_raw_into(ahead, self._ahead_raw)
        P.encode_command_into(msg.data, seq, cmd[0], cmd[1], cmd[2], cmd[3], flags, wd_us,
                              sync=False, ahead_raw=self._ahead_raw, rot=rot, lead=lead)
        try:
            self._bus.send(msg, timeout=0.001)
            return True
        except Exception:
            return False

    def _health_extra(self) -> dict:
        return {"interface": self.bus_config.get("interface"), "channel": self.bus_config.get("channel"),
                "sample_id": self.sample_id, "command_id": self.command_id,
                "frames_other": self._other, "rx_errors": self._errors,
                "rx_buffer_bytes": self._rx_buffer}
