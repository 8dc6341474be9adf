"""Shared memory between the supervisor and the hard-loop process (lock-free, no allocation
on the loop side).

Three blocks, each one ``multiprocessing.shared_memory.SharedMemory`` segment with numpy views:

* :class:`ParamBlock` — supervisor → loop.  A seqlock over one ``float64`` vector: the single
  writer bumps the sequence to odd, writes the whole vector, bumps it to even; the loop, at a
  tick boundary, copies the vector into its private buffer and keeps the copy only if the
  sequence was even and unchanged across the copy (otherwise it tries again next tick — it never
  waits).  After it has run a tick with the new block it writes the sequence back as its
  *acknowledgement*; the supervisor's :meth:`ParamBlock.publish` waits for that ack, so a ``set``
  returns only once the loop runs with it.
* :class:`TelemetryRing` — loop → supervisor.  Fixed-size ``float64`` records in a power-of-two
  ring with a 64-bit write counter.  Each record carries its write index at its start and end;
  the loop never waits for a reader and overwrites the oldest record.  A reader that falls
  behind loses the overwritten records and *sees* it: :meth:`TelemetryRing.read` returns how
  many were lost, the reader's lost count is kept in the ring header (``overruns``), and the
  records' tick sequence numbers jump.
* :class:`LoopStatus` — loop → supervisor.  Counters, heartbeat and the timing histograms
  (:mod:`daemon.timing`), plus one supervisor → loop word (``STOP``).

Memory ordering: the loop and the supervisor run on x86-64 (TSO): stores are seen in program
order and 8-byte aligned loads/stores are atomic; each numpy element access is an opaque call, so
the compiler does not reorder across it.  That is all the seqlock and the ring need.

RT-safety: methods marked RT-safe do no allocation of arrays, take no lock and never block.
Creating or attaching a block allocates (set-up only).
"""

from __future__ import annotations

import time
from multiprocessing import resource_tracker, shared_memory

import _posixshmem

import numpy as np
from numba import njit

from daemon import timing

# ------------------------------------------------------------------------------------------
# generic segment
# ------------------------------------------------------------------------------------------


class _Segment:
    """One shared-memory segment; subclasses lay numpy views over it."""

    def __init__(self, nbytes: int, name: str | None, create: bool):
        if create:
            self._shm = shared_memory.SharedMemory(name=name, create=True, size=max(nbytes, 8))
            _untrack(self._shm)
            np.frombuffer(self._shm.buf, dtype=np.uint8, count=nbytes)[:] = 0
        else:
            self._shm = shared_memory.SharedMemory(name=name, create=False)
            _untrack(self._shm)
            if self._shm.size < nbytes:
                raise ValueError(f"shared memory {name!r} is {self._shm.size} bytes, expected "
                                 f">= {nbytes}")
        self._owner = create

    @property
    def name(self) -> str:
        return self._shm.name

    def _view(self, dtype, offset: int, shape) -> np.ndarray:
        count = int(np.prod(shape))
        return np.frombuffer(self._shm.buf, dtype=dtype, count=count, offset=offset).reshape(shape)

    def close(self) -> None:
        """Drop the views and unmap (not RT-safe)."""
        for k, v in list(vars(self).items()):
            if isinstance(v, np.ndarray):
                setattr(self, k, None)
        try:
            self._shm.close()
        except BufferError:  # a view still alive somewhere: leave the mapping to process exit
            self._shm.close = lambda: None  # and keep SharedMemory.__del__ from complaining

    def unlink(self) -> None:
        """Remove the segment (the creator does this once, at shutdown)."""
        try:
            _posixshmem.shm_unlink(self._shm._name)
        except FileNotFoundError:
            pass


def _untrack(seg: shared_memory.SharedMemory) -> None:
    """Python 3.11 registers every segment (created *or attached*) with the multiprocessing
    resource tracker, which then unlinks or warns about it at exit — and dies with the process
    group on a terminal's or ``timeout``'s signal.  The blocks here have one owner that unlinks
    them explicitly (:meth:`_Segment.unlink`), so they are taken off the tracker at once."""
    try:
        resource_tracker.unregister(seg._name, "shared_memory")
    except Exception:  # noqa: BLE001 - tracking is a nicety, never a reason to fail
        pass


# ------------------------------------------------------------------------------------------
# parameter block: seqlock, supervisor -> loop
# ------------------------------------------------------------------------------------------

P_SEQ, P_ACK, P_N = 0, 1, 2
_P_HDR = 8


class ParamBlock(_Segment):
    """Seqlock-published parameter vector (``float64[n]``).

    One writer (the supervisor, serialised by its own lock), one reader (the loop).
    """

    def __init__(self, n: int, name: str | None = None, create: bool = True):
        super().__init__(_P_HDR * 8 + n * 8, name, create)
        self.hdr = self._view(np.int64, 0, (_P_HDR,))
        self.data = self._view(np.float64, _P_HDR * 8, (n,))
        if create:
            self.hdr[P_N] = n
        elif int(self.hdr[P_N]) != n:
            raise ValueError(f"parameter block {name!r} holds {int(self.hdr[P_N])} values, "
                             f"expected {n}")
        self.n = n
        self._last = 0       # reader: sequence of the block it runs with

    @classmethod
    def attach(cls, name: str, n: int) -> "ParamBlock":
        return cls(n, name=name, create=False)

    # --- writer (supervisor) -------------------------------------------------------------
    def publish(self, values: np.ndarray, wait_ack: bool = True, timeout: float = 1.0) -> int:
        """Write a whole new block; with ``wait_ack``, wait until the loop runs with it.

        Returns the block's sequence number.  Raises ``TimeoutError`` when the loop has not
        acknowledged within ``timeout`` (the block stays published: the loop picks it up when
        it ticks again).  Not RT-safe (may sleep); single writer only.
        """
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (self.n,):
            raise ValueError(f"parameter block takes float64[{self.n}], got {values.shape}")
        s = int(self.hdr[P_SEQ])
        self.hdr[P_SEQ] = s + 1          # odd: write in progress
        self.data[:] = values
        self.hdr[P_SEQ] = s + 2          # even: consistent
        seq = s + 2
        if wait_ack:
            self.wait_ack(seq, timeout)
        return seq

    def wait_ack(self, seq: int, timeout: float) -> None:
        """Wait until the reader acknowledged ``seq`` (not RT-safe)."""
        end = time.monotonic() + timeout
        while int(self.hdr[P_ACK]) < seq:
            if time.monotonic() > end:
                raise TimeoutError(f"the loop did not take parameter block {seq} within "
                                   f"{timeout:g} s (it runs with {int(self.hdr[P_ACK])})")
            time.sleep(0.0002)

    @property
    def seq(self) -> int:
        return int(self.hdr[P_SEQ])

    @property
    def acked(self) -> int:
        return int(self.hdr[P_ACK])

    def snapshot(self) -> np.ndarray:
        """A consistent copy of the published block (writer side; allocates)."""
        return self.data.copy()

    # --- reader (loop) -------------------------------------------------------------------
    def try_load(self, dst: np.ndarray) -> bool:
        """Copy a newly published, consistent block into ``dst``; False if there is none
        (or a write was in progress: try again next tick).  RT-safe: never waits."""
        return _try_load(self.hdr, self.data, dst, self)

    def ack(self) -> None:
        """Tell the writer the loop now runs with the block last loaded.  RT-safe."""
        self.hdr[P_ACK] = self._last


def _try_load(hdr, data, dst, blk) -> bool:
    s1 = hdr[P_SEQ]
    if s1 == blk._last or (s1 & 1):
        return False
    np.copyto(dst, data)
    if hdr[P_SEQ] != s1:
        return False                      # torn: writer was busy; next tick
    blk._last = int(s1)
    return True


# ------------------------------------------------------------------------------------------
# telemetry ring: loop -> supervisor
# ------------------------------------------------------------------------------------------

# record layout (float64[REC_LEN])
R_WSEQ = 0          # write index of this record (start marker)
R_TICK = 1          # loop tick number
R_BSEQ = 2          # board sequence number of the sample
R_T = 3             # board time of the sample, s
R_SENSOR = 4        # 4..7 sensor voltages, V
R_CONTROL = 8       # 8..11 control voltages (PID + correction) reported by the board, V
R_CORR = 12         # 12..15 correction voltages written this tick, V
R_TACH = 16         # tach level, V
R_RPM = 17          # speed estimate, rpm
R_ANGLE = 18        # rotor angle estimate, rad
R_STATE = 19        # 19..22 per-axis state code (lms_core.bank)
R_FAULT = 23        # 23..26 per-axis fault code
R_RUNOUT = 27       # 27..30 per-axis synchronous 1× sensor runout estimate, V (zero-to-peak)
R_WNORM = 31        # 31..34 per-axis weight norm
R_WAKE_NS = 35      # wake latency of this tick, ns
R_COMPUTE_NS = 36   # compute time (param pickup + bank.tick), ns
R_IO_NS = 37        # sample-in -> output-out latency, ns
R_FLAGS = 38        # loop flags (F_*)
R_TACH_STATE = 39   # tach state code (lms_core.bank)
R_MONO_NS = 40      # monotonic clock of the sample's arrival, ns
R_MODE = 41         # 41..44 per-axis error mode (lms_core.bank MODE_*: displacement, force, limit)
R_HEADROOM = 45     # 45..48 per-axis actuator headroom, 1 − needed 1× correction / clamp (NaN: not sync)
R_ORBIT_MARGIN = 49  # 49..52 per-axis orbit margin, 1 − 1× sensor runout / orbit limit
R_WSEQ_END = 53     # write index again (end marker: equal to R_WSEQ when the record is whole)
REC_LEN = 54

F_SAFE = 1          # loop in its safe state (no samples): correction zero, weights frozen
F_PARAM_NEW = 2     # a new parameter block was taken at this tick
F_SEQ_GAP = 4       # the board sequence jumped before this sample
F_DEADLINE_MISS = 8  # output written after the next sample was due
F_BRIDGED = 16      # board: the period ending at this sample was bridged by a prediction
F_UNBRIDGED = 32    # board: that period had no fresh command and no prediction

RECORD_FIELDS = (["wseq", "tick", "board_seq", "t"]
                 + [f"sensor_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"control_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"corr_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + ["tach", "rpm", "angle"]
                 + [f"state_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"fault_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"runout_v_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"wnorm_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + ["wake_ns", "compute_ns", "io_ns", "flags", "tach_state", "mono_ns"]
                 + [f"mode_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"headroom_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + [f"orbit_margin_{a}" for a in ("1x", "1y", "2x", "2y")]
                 + ["wseq_end"])
assert len(RECORD_FIELDS) == REC_LEN

T_WRITE, T_CAP, T_LEN, T_READ, T_OVERRUN = 0, 1, 2, 3, 4
_T_HDR = 8


@njit(cache=True)
def _ring_fill(data, w, rec):
    row = data[w & (data.shape[0] - 1)]
    row[R_WSEQ_END] = -1.0               # mark in progress
    row[R_WSEQ] = w
    for i in range(1, REC_LEN - 1):
        row[i] = rec[i]
    row[R_WSEQ_END] = w


def _ring_push(hdr, data, rec):
    # the counter is published after the jitted fill returns: the call boundary keeps the
    # compiler from moving the record's stores after it (and x86 keeps store order)
    w = int(hdr[T_WRITE])
    _ring_fill(data, w, rec)
    hdr[T_WRITE] = w + 1


class TelemetryRing(_Segment):
    """Single-producer ring of ``float64[REC_LEN]`` records."""

    def __init__(self, capacity: int = 8192, name: str | None = None, create: bool = True):
        if capacity <= 0 or capacity & (capacity - 1):
            raise ValueError(f"ring capacity must be a power of two, got {capacity}")
        super().__init__(_T_HDR * 8 + capacity * REC_LEN * 8, name, create)
        self.hdr = self._view(np.int64, 0, (_T_HDR,))
        self.data = self._view(np.float64, _T_HDR * 8, (capacity, REC_LEN))
        if create:
            self.hdr[T_CAP] = capacity
            self.hdr[T_LEN] = REC_LEN
        elif int(self.hdr[T_CAP]) != capacity or int(self.hdr[T_LEN]) != REC_LEN:
            raise ValueError(f"telemetry ring {name!r}: capacity/record length "
                             f"{int(self.hdr[T_CAP])}/{int(self.hdr[T_LEN])}, expected "
                             f"{capacity}/{REC_LEN}")
        self.capacity = capacity
        self.pos = 0          # reader position (write index of the next record to read)
        self.lost = 0         # this reader's lost records

    @classmethod
    def attach(cls, name: str, capacity: int) -> "TelemetryRing":
        return cls(capacity, name=name, create=False)

    # --- writer (loop) -------------------------------------------------------------------
    def push(self, rec: np.ndarray) -> None:
        """Append one record (``rec[R_WSEQ]`` and ``rec[R_WSEQ_END]`` are filled in).
        RT-safe: one jitted call and one counter store, never waits for a reader."""
        _ring_push(self.hdr, self.data, rec)

    @property
    def written(self) -> int:
        return int(self.hdr[T_WRITE])

    # --- reader (supervisor) -------------------------------------------------------------
    def read(self, out: np.ndarray, primary: bool = True) -> tuple[int, int]:
        """Copy the records not yet read into ``out[:n]`` (oldest first, at most
        ``len(out)``); returns ``(n, lost)`` where ``lost`` counts the records overwritten
        before this reader got to them (since the last call).  With ``primary`` the
        reader's position and total lost count are also written to the ring header.
        Not RT-safe (supervisor side)."""
        cap = self.capacity
        w = int(self.hdr[T_WRITE])
        r = self.pos
        lost = 0
        if w - r > cap:
            lost += w - cap - r
            r = w - cap
        n = min(w - r, len(out))
        if n > 0:
            i0 = r & (cap - 1)
            first = min(n, cap - i0)
            out[:first] = self.data[i0:i0 + first]
            if first < n:
                out[first:n] = self.data[: n - first]
            w2 = int(self.hdr[T_WRITE])
            # records with index <= w2 - cap may have been overwritten while we copied (the
            # writer may be filling index w2, whose slot held index w2 - cap)
            k = max(0, min(n, w2 - cap + 1 - r))
            # belt and braces: start/end markers must both equal the expected index
            idx = np.arange(r, r + n, dtype=np.float64)
            bad = (out[:n, R_WSEQ] != idx) | (out[:n, R_WSEQ_END] != idx)
            if bad.any():
                k = max(k, int(np.nonzero(bad)[0].max()) + 1)
            if k:
                out[: n - k] = out[k:n].copy()
                n -= k
                lost += k
            r = r + k + n
        self.pos = r
        self.lost += lost
        if primary:
            self.hdr[T_READ] = r
            self.hdr[T_OVERRUN] = self.lost
        return n, lost


# ------------------------------------------------------------------------------------------
# loop status / heartbeat
# ------------------------------------------------------------------------------------------

# int64 words
S_STATE = 0          # loop state code (LS_*)
S_PID = 1
S_TICKS = 2          # ticks run (samples answered)
S_DEADLINE_MISSES = 3
S_OVERRUNS = 4       # ticks skipped (timer clocking: periods jumped; driver: stale samples)
S_SEQ_GAPS = 5       # board sequence numbers missing
S_SAMPLE_LOSS = 6    # loss-of-samples events (read timeouts)
S_SAFE = 7           # 1 while in the safe state
S_HEARTBEAT_NS = 8   # time.monotonic_ns() at the last tick (or safe-state wake)
S_STOP = 10          # supervisor -> loop: 1 = stop now
S_FRAMES_IN = 11     # driver health, refreshed about once per second
S_FRAMES_BAD = 12
S_DRV_SEQ_GAPS = 13
S_START_NS = 14      # monotonic ns of the first tick
S_TIMEOUT_TICKS = 15  # read timeouts (each one safety.sample_timeout_s long)
S_RT_FLAGS = 16      # bit 0 SCHED_FIFO, bit 1 affinity, bit 2 mlockall, bit 3 gc frozen
S_ALIVE_NS = 18      # time.monotonic_ns() of the last wake-up (also while safe: alive, not ticking)
S_LINK_HOLDS = 19    # one-second safe holds for a degraded link (gaps / bad frames)
S_SAMPLES = 20       # samples processed (each board sample once, in order)
S_CMDS_LATE = 21     # board-reported: periods bridged by a prediction (FLAG_BRIDGED)
S_UNBRIDGED = 22     # board-reported: periods with neither (FLAG_UNBRIDGED: continuation / fade)
S_BACKLOGS = 23      # drains that found more than one sample (the loop woke late)
S_BACKLOG_MAX = 24   # the largest backlog taken at once, samples
S_DEADLINES_ON = 25  # 1: deadline misses are counted; 0: no deadline (lockstep)
S_HORIZON = 26       # the prediction horizon sent to the board, periods
S_REARMS = 27        # ARMs sent to a tripped or unarmed board
S_CMDS_SKIPPED = 28  # commands not sent: answering a sample deep in a backlog, all rows stale
N_INT = 32           # words 9 and 17 are free

# loop states
LS_STARTING, LS_WARMING, LS_TICKING, LS_SAFE, LS_STOPPING, LS_STOPPED, LS_FAILED = range(7)
LOOP_STATES = ("starting", "warming", "ticking", "safe", "stopping", "stopped", "failed")

H_WAKE, H_COMPUTE, H_IO = 0, 1, 2
N_HIST = 3


class LoopStatus(_Segment):
    """Counters, heartbeat and the three timing histograms."""

    def __init__(self, name: str | None = None, create: bool = True):
        n_i = N_INT * 8
        n_h = N_HIST * timing.N_BINS * 8
        n_s = N_HIST * timing.N_STATS * 8
        super().__init__(n_i + n_h + n_s, name, create)
        self.ints = self._view(np.int64, 0, (N_INT,))
        self.hist_counts = self._view(np.int64, n_i, (N_HIST, timing.N_BINS))
        self.hist_stats = self._view(np.float64, n_i + n_h, (N_HIST, timing.N_STATS))

    @classmethod
    def attach(cls, name: str) -> "LoopStatus":
        return cls(name=name, create=False)

    def histogram(self, h: int) -> timing.Histogram:
        return timing.Histogram(self.hist_counts[h], self.hist_stats[h])

    def get(self, word: int) -> int:
        return int(self.ints[word])

    @property
    def state(self) -> str:
        s = int(self.ints[S_STATE])
        return LOOP_STATES[s] if 0 <= s < len(LOOP_STATES) else f"unknown({s})"


def warmup() -> None:
    """Compile the ring kernel (before the loop reports ready)."""
    hdr = np.zeros(_T_HDR, dtype=np.int64)
    data = np.zeros((4, REC_LEN), dtype=np.float64)
    rec = np.zeros(REC_LEN, dtype=np.float64)
    for _ in range(6):
        _ring_push(hdr, data, rec)
