"""The one model of the DSP/DAQ board around the plant: its clock, its outputs, its sample FIFO.

Both the embedded ``sim`` driver (``hil_sim/simdriver.py``) and the HIL bench (``amb-hil serve``,
``hil_sim/serve.py``) run this model; they differ only in how samples leave the FIFO (handed to
the reader in-process, or framed onto a pty / CAN bus) and how commands come in.

The board owns time (docs/protocol.md, "The board owns time").  :meth:`Board.tick` is one period
of the board's sample clock: the watchdog is checked at that period's instant, the plant is
stepped over the period with the board's output for it (``drivers.protocol.BoardWatchdog``: the
fresh command, else the prediction an earlier command carried for that period, else the
continuation, else past the watchdog the fade), and the new sample goes into the FIFO, as a
UART or CAN controller queues a frame.  The plant never waits for a late PC: a caller that was
late itself (a loaded bench process) catches up by ticking every period it missed, each at its
own instant, and every one of those samples is queued and later sent.  Only a full FIFO loses a
sample (the oldest, counted ``fifo_overflow``; its sequence number was used, so the PC sees the
gap).

Not RT code for the daemon (it never runs in the daemon's hard loop except inside the ``sim``
driver, where it is the plant's transport): per tick it allocates nothing.
"""

from __future__ import annotations

import time

import numpy as np

from drivers import protocol as P
from drivers import sample as S

_M32 = 0xFFFFFFFF
_WD_BITS = (S.FLAG_WATCHDOG_ARMED | S.FLAG_WATCHDOG_TRIPPED    # the bits BoardWatchdog.flags()
            | S.FLAG_BRIDGED | S.FLAG_UNBRIDGED)         # sets; the plant owns the rest
LAT_BIN_S = 10e-6
LAT_BINS = 10000            # 0 .. 100 ms in 10 µs bins (last bin: beyond)
FIFO_S_DEFAULT = 1.0        # the sample FIFO holds this much time (at least FIFO_MIN samples)
FIFO_MIN = 64
LISTEN_S = 1.0              # no valid command for this long: nobody is listening on the link


class SampleFifo:
    """A fixed-capacity FIFO of samples (``float64[capacity, SAMPLE_LEN]``), oldest first.

    :meth:`push` copies a sample in; when full, the oldest is dropped to make room (counted
    ``overflow``; False): a reader that comes back after a long absence finds the newest
    ``capacity`` samples, contiguous up to now, and the sequence numbers show what it missed;
    :meth:`oldest` is a view of the oldest one;
    :meth:`pop_into` copies it out and removes it; :meth:`drop` removes it.  No allocation."""

    def __init__(self, capacity: int):
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f"sample FIFO capacity {capacity!r}: expected >= 1")
        self.capacity = capacity
        self.buf = np.zeros((capacity, S.SAMPLE_LEN))
        self.head = 0
        self.count = 0
        self.overflow = 0
        self.high_water = 0

    def __len__(self) -> int:
        return self.count

    def push(self, sample) -> bool:
        ok = True
        if self.count >= self.capacity:
            self.overflow += 1
            self.drop()
            ok = False
        i = self.head + self.count
        if i >= self.capacity:
            i -= self.capacity
        self.buf[i, :] = sample
        self.count += 1
        if self.count > self.high_water:
            self.high_water = self.count
        return ok

    def oldest(self):
        return self.buf[self.head]

    def drop(self) -> None:
        if self.count:
            self.head += 1
            if self.head >= self.capacity:
                self.head = 0
            self.count -= 1

    def pop_into(self, out) -> bool:
        if not self.count:
            return False
        np.copyto(out, self.buf[self.head])
        self.drop()
        return True

    def clear(self) -> None:
        self.head = 0
        self.count = 0


def fifo_capacity(fs: float, fifo_s: float = FIFO_S_DEFAULT) -> int:
    """Samples in a FIFO holding ``fifo_s`` seconds at ``fs`` (at least :data:`FIFO_MIN`)."""
    return max(FIFO_MIN, int(round(float(fs) * float(fifo_s))))


class Board:
    """The board's logic, independent of the transport: clock, watchdog/look-ahead outputs,
    fault injection, sample FIFO and command bookkeeping.

    ``plant``: an object with ``step(u, sample)`` (``hil_sim.plant.Plant``); ``fs``: the sample
    clock; ``watchdog_ms`` / ``trip_fade_ms``: the watchdog default timeout and trip fade
    (``drivers.protocol.BoardWatchdog``); ``injector``: ``hil_sim.inject.Injector`` or None;
    ``fifo``: FIFO capacity in samples (default one second, :func:`fifo_capacity`).

    ``n`` is the index of the newest sample made; the sample made by a tick has sequence number
    ``n`` and timestamp ``n / fs``.  Sample-level faults are applied as the sample is made.
    """

    def __init__(self, plant, fs: float, watchdog_ms: float = P.WATCHDOG_DEFAULT_S * 1e3,
                 injector=None, trip_fade_ms: float = P.TRIP_FADE_DEFAULT_S * 1e3,
                 fifo: int | None = None):
        self.plant = plant
        self.fs = float(fs)
        self.wd = P.BoardWatchdog(watchdog_ms * 1e-3, trip_fade_ms * 1e-3, self.fs)
        self.injector = injector
        self.sample = S.new_sample()
        self.fifo = SampleFifo(fifo if fifo is not None else fifo_capacity(self.fs))
        self.u = np.zeros(S.N_AXES)
        self.n = 0
        self.rec = np.zeros(P.COMMAND_REC_LEN)
        self.sent_seq = -1          # the newest sample handed to the link / reader ...
        self.sent_at = 0.0          # ... and the wall time it went
        self.samples_sent = 0       # samples that left the FIFO (sent on the link / read)
        self.unheard = 0            # samples dropped while nobody listened (no PC on the link)
        self.last_cmd_at = -1.0     # wall time of the newest valid command (-1: none yet)
        self.answered = False       # a plain command answering the newest sample arrived
        self.answers = 0
        self.cmds_in = 0
        self.cmds_bad = 0
        self.cmds_stale = 0
        self.cmds_unarmed = 0
        self.arms = 0
        self.lat_hist = np.zeros(LAT_BINS, dtype=np.int64)
        self.lat_max = 0.0
        self.trip_delays: list[float] = []

    @property
    def t(self) -> float:
        """Board time of the newest sample, s."""
        return self.n / self.fs

    def tick(self, board_now: float | None = None, queue: bool = True) -> np.ndarray:
        """One period of the board clock: check the watchdog at ``board_now`` (board seconds;
        default: the end of this period, ``(n + 1) / fs``), step the plant over the period that
        starts at sample ``n`` with the board's output for it, make sample ``n + 1`` (sample
        faults applied) and queue it in the FIFO (``queue=False``: only make it, for a
        caller that hands it out itself).  Returns the new sample (a view: copy it to keep it)."""
        wd = self.wd
        if board_now is None:
            board_now = (self.n + 1) / self.fs
        if wd.check(board_now):
            self.trip_delays.append(board_now - wd.last_feed)
        o = wd.output_for(self.n)
        u = self.u
        u[0], u[1], u[2], u[3] = o[0], o[1], o[2], o[3]
        inj = self.injector
        if inj:
            inj.before_step(self.plant, self.t)
        s = self.sample
        self.plant.step(u, s)
        self.n += 1
        s[S.SEQ] = self.n & _M32
        s[S.T] = self.n / self.fs
        f = s[S.FLAGS]
        s[S.FLAGS] = ((int(f) if f == f else 0) & ~_WD_BITS) | wd.flags()
        if inj:
            inj.on_sample(s, self.t)
        self.answered = False
        if queue:
            self.fifo.push(s)
        return s

    def listening(self) -> bool:
        """Whether a PC is on the link: a valid command came within :data:`LISTEN_S`."""
        return self.last_cmd_at >= 0.0 and time.monotonic() - self.last_cmd_at < LISTEN_S

    def mark_sent(self, sample) -> None:
        """Bookkeeping when ``sample`` leaves the FIFO (the command latency is timed from the
        newest sample sent)."""
        self.sent_seq = int(sample[S.SEQ])
        self.sent_at = time.monotonic()
        self.samples_sent += 1

    def on_status(self, st: int, board_now: float) -> None:
        """One decoded command (``self.rec``) or a bad frame code, at ``board_now``."""
        if st != P.OK:
            self.cmds_bad += 1
            return
        r = self.rec
        self.cmds_in += 1
        self.last_cmd_at = time.monotonic()
        seq = int(r[P.CMD_SEQ])
        flags = int(r[P.CMD_FLAGS])
        if flags & P.CMD_ARM:
            self.arms += 1
        if not (self.wd.armed or flags & P.CMD_ARM):
            self.cmds_unarmed += 1
        self.wd.command_rec(r, board_now)
        self._count_answer(seq, flags)

    def _count_answer(self, seq: int, flags: int) -> None:
        if seq == (self.n & _M32):
            if not (flags & (P.CMD_ARM | P.CMD_DISARM)) and not self.answered:
                self.answered = True
                self.answers += 1
                if seq == self.sent_seq:
                    lat = time.monotonic() - self.sent_at
                    b = int(lat / LAT_BIN_S)
                    self.lat_hist[b if b < LAT_BINS else LAT_BINS - 1] += 1
                    if lat > self.lat_max:
                        self.lat_max = lat
        else:
            self.cmds_stale += 1

    def latency_percentiles(self) -> dict:
        h = self.lat_hist
        n = int(h.sum())
        out = {"n": n}
        if n == 0:
            return out
        c = np.cumsum(h)
        for name, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
            out[name + "_us"] = round((int(np.searchsorted(c, q * n)) + 1) * LAT_BIN_S * 1e6, 1)
        out["max_us"] = round(self.lat_max * 1e6, 1)
        return out

    def counters(self) -> dict:
        """The board's own figures (what a real board reports in its health counters)."""
        return {"samples_made": self.n, "samples_sent": self.samples_sent,
                "fifo_overflow": self.fifo.overflow, "fifo_high_water": self.fifo.high_water,
                "fifo_capacity": self.fifo.capacity}
