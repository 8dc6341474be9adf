"""The HIL bench's transports: the board's end of a serial pty or a python-can bus.

Owns :class:`PtyLink` (a pty whose slave is symlinked where the PC opens it) and
:class:`CanLink` (CAN FD frames on a python-can bus), the interface ``hil_sim.serve.Bench``
drives: ``kind``, ``publish()``, ``describe()``, ``ready()``, ``discard_pending()``,
``send(frame)``, ``poll(timeout, board, t0)`` (decode every command that arrived and hand its
status to ``board.on_status``), ``close()``, and the counters ``frames_out`` / ``tx_dropped``.
:class:`LinkError`: a link that cannot be set up (the message names the argument).  Imports
``drivers.protocol``, ``drivers.canbus`` (its receive-buffer helper) and ``hil_sim.board``;
python-can only when a :class:`CanLink` is made.
"""

from __future__ import annotations

import os
import select
import time

from drivers import protocol as P
from drivers.canbus import enlarge_rx_buffer
from hil_sim.board import Board


class LinkError(RuntimeError):
    pass


class PtyLink:
    """A pty whose slave is symlinked at ``path``; the bench is the master side."""

    kind = "serial"

    def __init__(self, path: str):
        import tty

        self.path = os.path.abspath(path)
        if os.path.lexists(self.path):
            if not os.path.islink(self.path):
                raise LinkError(f"--link {path!r}: exists and is not a symlink; refusing to replace it")
            os.unlink(self.path)        # a stale link of an earlier bench
        self.master, self.slave = os.openpty()
        tty.setraw(self.master)
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.slave_name = os.ttyname(self.slave)
        self.parser = P.StreamParser("command")
        self._pending = b""
        self.tx_dropped = 0
        self.frames_out = 0
        self._linked = False

    def publish(self) -> None:
        os.symlink(self.slave_name, self.path)
        self._linked = True

    def describe(self) -> str:
        return f"serial link {self.path} -> {self.slave_name}"

    def ready(self) -> bool:
        """Whether the link takes a frame now: the remainder of an earlier frame that the pty
        did not take is written first; while some of it is still pending, the next sample stays
        in the board's FIFO (a UART does not start a frame before the last one is out)."""
        if self._pending:
            try:
                n = os.write(self.master, self._pending)
                self._pending = self._pending[n:]
            except BlockingIOError:
                pass
            except OSError:               # EIO: no slave open; the frame is lost on the wire
                self._pending = b""
                self.tx_dropped += 1
        return not self._pending

    def discard_pending(self) -> bool:
        """Forget the unwritten rest of a frame (nobody is reading: it would only arrive, cut,
        at a PC that connects later).  True when there was a rest to forget."""
        had = bool(self._pending)
        self._pending = b""
        return had

    def send(self, data) -> bool:
        """Write one frame to the master (call after :meth:`ready`).  What the pty does not
        take now is kept and written first by the next :meth:`ready`; a frame is never dropped
        for a slow reader (the FIFO behind it holds the rest).  False when the pty is gone."""
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        except OSError:                 # EIO: no slave open at the moment
            self.tx_dropped += 1
            return False
        self.frames_out += 1
        if n < len(data):
            self._pending = bytes(data[n:])
        return True

    def poll(self, timeout: float, board: Board, t0: float) -> None:
        """Wait up to ``timeout`` s for command bytes; decode and apply every command."""
        try:
            r, _, _ = select.select((self.master,), (), (), timeout if timeout > 0 else 0)
        except InterruptedError:
            return
        if not r:
            return
        parser = self.parser
        try:
            n = os.readv(self.master, (parser.writable(),))
        except (BlockingIOError, InterruptedError):
            return
        except OSError:                 # EIO: no slave open at the moment
            time.sleep(min(max(timeout, 0.0), 0.001))
            return
        parser.commit(n)
        rec = board.rec
        while True:
            st = parser.next_into(rec)
            if st == P.NEED_MORE:
                return
            board.on_status(st, time.monotonic() - t0)

    def close(self) -> None:
        if self._linked:
            try:
                if os.path.islink(self.path) and os.readlink(self.path) == self.slave_name:
                    os.unlink(self.path)
            except OSError:
                pass
            self._linked = False
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class CanLink:
    """The board on a python-can bus (CAN FD frames, docs/protocol.md)."""

    kind = "can"

    def __init__(self, bus_config: dict, id_base: int = P.CAN_ID_BASE_DEFAULT, bus=None):
        import can

        cfg = dict(bus_config)
        cfg.setdefault("fd", True)
        self.bus_config = cfg
        self.bus = bus if bus is not None else can.Bus(**cfg)
        self._own = bus is None
        # a late bench holds the PC's commands as a CAN controller's FIFO would (the socket's
        # default buffer holds ~60 ms of them at 2 kHz)
        self.rx_buffer_bytes = enlarge_rx_buffer(self.bus)
        self.command_id = id_base + P.CAN_ID_COMMAND_OFFSET
        self.sample_id = id_base + P.CAN_ID_SAMPLE_OFFSET
        try:
            self.bus.set_filters([{"can_id": self.command_id, "can_mask": 0x7FF, "extended": False}])
        except Exception:
            pass
        self.msg = can.Message(arbitration_id=self.sample_id, is_extended_id=False, is_fd=True,
                               bitrate_switch=True, data=bytearray(P.CAN_SAMPLE_DLEN))
        self._can = can
        self.decode = P.decode_command_can   # --board c: the firmware core's (hil_sim/cboard.py)
        self.tx_dropped = 0
        self.frames_out = 0

    def publish(self) -> None:
        pass

    def describe(self) -> str:
        return f"can {self.bus_config.get('interface')}:{self.bus_config.get('channel')}"

    def ready(self) -> bool:
        return True

    def discard_pending(self) -> bool:
        return False

    def send(self, data) -> bool:
        msg = self.msg
        n = len(data)
        msg.data[:n] = data
        if n < P.CAN_SAMPLE_DLEN:
            msg.data[n:] = bytes(P.CAN_SAMPLE_DLEN - n)
        try:
            self.bus.send(msg, timeout=0.001)
            self.frames_out += 1
            return True
        except Exception:
            self.tx_dropped += 1
            return False

    def poll(self, timeout: float, board: Board, t0: float) -> None:
        end = time.monotonic() + max(timeout, 0.0)
        first = True
        while True:
            rem = end - time.monotonic()
            if rem <= 0 and not first:
                return
            first = False
            try:
                msg = self.bus.recv(timeout=rem if rem > 0 else 0.0)
            except Exception:
                return
            if msg is None:
                return
            if msg.arbitration_id != self.command_id or msg.is_extended_id or msg.is_error_frame:
                continue
            st = self.decode(msg.data, board.rec)
            board.on_status(st, time.monotonic() - t0)
            if board.answered:
                return

    def close(self) -> None:
        if self._own:
            try:
                self.bus.shutdown()
            except Exception:
                pass
