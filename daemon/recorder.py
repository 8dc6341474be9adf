"""The daemon's telemetry recorder: ring records -> a record file that is exactly what its
sidecar says (docs/record-format.md, "Telemetry records").

Runs in the supervisor (file I/O; never the hard loop).  The supervisor drains the telemetry
ring (``daemon/shm.py``) and hands every block to :meth:`TelemetryRecorder.add`, oldest first.

* **The span.**  A recording of ``seconds`` covers the loop ticks ``[first, first + N)``,
  ``N = round(seconds * fs)``, ``first`` = the first tick drained after the start (the
  oldest record the supervisor had not taken from the ring yet: up to a ring's worth before
  the request; the fault matrix's record relies on it to hold the ticks before its enable).  It ends at
  the span's end whether or not that tick's telemetry arrived: the first record drained at or
  past the end closes it.  Without ``seconds`` it runs until ``stop``.
* **Gaps.**  Ticks whose telemetry the ring lost (a slow supervisor: the tick numbers jump)
  are *missing ticks*; board samples the loop never received (the board sequence jumps by more
  than the tick) are *missed samples* — they were never ticks.  The row after either carries
  ``gap`` = 1.  Lost ticks at the span's end get an *end marker* row (``tick`` = the span's end,
  ``gap`` = 1, every other cell NaN).  The sidecar lists every run of missing ticks (tick range
  and count) and the totals.
* **complete** (sidecar and status) is true only if the recording reached its span's end and
  every tick of the span has its row.

Also :func:`resolve_path`, the rule for where a recording may be written, and
:class:`Recording`, the control API's ``record`` command: it owns the recording now (or last)
written and its lock, starts and stops it, and is the monitor's sink that feeds it.

May import: daemon.shm, daemon.config (``AXES``), daemon.errors, recfile.  It reads the running
configuration from the ``Settings`` it is given (``daemon/params.py``) and imports nothing else
of the supervisor.
"""

from __future__ import annotations

import math
import os
import threading

import numpy as np
import structlog

from daemon import shm
from daemon.config import AXES
from daemon.errors import ControlError
from recfile import Column, RecordError, RecordExists, RecordWriter

log = structlog.get_logger("ambd")
SEQ_MOD = 1 << 32            # the board sequence number is a uint32
MAX_LOST_RUNS = 10000        # runs of missing ticks listed in the sidecar (all are counted)

COLUMNS = (
    [Column("tick", "1", "loop tick number"),
     Column("seq", "1", "board sequence number of the sample (uint32)"),
     Column("t", "s", "board time of the sample")]
    + [Column(f"sensor_{a}", "V", f"sensor voltage {a} (eq. 7)") for a in AXES]
    + [Column(f"correction_{a}", "V", f"correction voltage written for {a}") for a in AXES]
    + [Column("tach", "V", "tach level"), Column("rpm", "rpm", "speed estimate"),
       Column("angle", "rad", "rotor angle estimate")]
    + [Column(f"state_{a}", "1", "axis state code (idle 0, converging 1, locked 2, saturated 3, "
                                 "faulted 4; lms_core.bank STATE_*)") for a in AXES]
    + [Column(f"fault_{a}", "1", "axis fault code (lms_core.bank FAULT_*, 0 = none)")
       for a in AXES]
    + [Column("flags", "1", "loop flags (daemon.shm F_*): 1 safe (link hold, correction zero), "
                            "2 new parameters, 4 board sequence gap, 8 deadline miss, 16 the "
                            "period was bridged by the board's prediction, 32 unbridged")]
)
_IDX = ([shm.R_TICK, shm.R_BSEQ, shm.R_T]
        + list(range(shm.R_SENSOR, shm.R_SENSOR + 4))
        + list(range(shm.R_CORR, shm.R_CORR + 4))
        + [shm.R_TACH, shm.R_RPM, shm.R_ANGLE]
        + list(range(shm.R_STATE, shm.R_STATE + 4))
        + list(range(shm.R_FAULT, shm.R_FAULT + 4)) + [shm.R_FLAGS])

ENDED_SPAN = "span end"
ENDED_STOP = "stopped"
ENDED_SHUTDOWN = "daemon stopped"
ENDED_ERROR = "write error"


class PathError(ValueError):
    """A record path the rule refuses; the message names the path and the rule."""


def resolve_path(path, record_dir: str, mkdir: bool = False) -> str:
    """Where ``path`` may be written: the absolute path, or :class:`PathError`.

    The rule (docs/operating.md, "record and plot"): a relative path is relative to
    ``record_dir`` (never to a client's working directory) and has no ``..``; an absolute path
    must lie in ``record_dir``; either way, after symbolic links are resolved, the file is
    inside ``record_dir``.  Missing directories are created (inside ``record_dir``) only with
    ``mkdir``; otherwise the parent directory must exist.  An existing directory is refused.
    """
    if not isinstance(path, str) or not path or "\x00" in path:
        raise PathError(f"record path {path!r}: expected a file name, relative to "
                        f"telemetry.record_dir {record_dir}, or an absolute path inside it")
    base = os.path.realpath(record_dir)
    if not os.path.isdir(base):
        raise PathError(f"telemetry.record_dir {record_dir}: not an existing directory")
    if not os.path.isabs(path):
        if ".." in path.replace("\\", "/").split("/"):
            raise PathError(f"record path {path!r}: no '..' (relative paths are relative to "
                            f"telemetry.record_dir {base})")
        path = os.path.join(base, path)
    if path.endswith(("/", os.sep)) or os.path.basename(path) in ("", ".", ".."):
        raise PathError(f"record path {path!r} names a directory; expected a file name")
    full = os.path.realpath(path)
    if os.path.commonpath([base, full]) != base or full == base:
        raise PathError(f"record path {path!r} is outside telemetry.record_dir {base}")
    if os.path.isdir(full):
        raise PathError(f"record path {full} is a directory; expected a file name")
    parent = os.path.dirname(full)
    if not os.path.isdir(parent):
        if not mkdir:
            raise PathError(f"record path {full}: directory {parent} does not exist (ask for it "
                            "to be created: ambctl record --mkdir, or \"mkdir\": true)")
        try:
            os.makedirs(parent, exist_ok=True)
        except OSError as exc:
            raise PathError(f"record path {full}: cannot create {parent} ({exc.strerror})") from None
    return full


class TelemetryRecorder:
    """One recording: ``add(block)`` per drained ring block, ``finish(why)``; ``status()``."""

    def __init__(self, path: str, seconds: float | None, fs: float, meta: dict | None = None,
                 overwrite: bool = False):
        self.seconds = seconds
        self.span_ticks = None if seconds is None else max(1, int(round(seconds * fs)))
        meta = {"source": "ambd", "fs_hz": fs, "asked_seconds": seconds,
                "asked_ticks": self.span_ticks, **(meta or {})}
        self.w = RecordWriter(path, COLUMNS, meta, overwrite=overwrite)   # RecordExists
        self.path = self.w.path
        self.first: int | None = None
        self.end: int | None = None
        self.rows = 0
        self.gaps = 0
        self.missing_ticks = 0
        self.missed_samples = 0
        self.seq_jumps = 0
        self.seq_restarts = 0
        self.lost_runs: list[dict] = []
        self.n_lost_runs = 0
        self.done = False
        self.ended: str | None = None
        self.error: str | None = None
        self.complete: bool | None = None
        self._last_tick: int | None = None
        self._last_seq: int | None = None

    # -- feeding -------------------------------------------------------------------------
    def add(self, blk: np.ndarray) -> None:
        """Rows drained from the ring (``shm.R_*`` columns, ticks increasing)."""
        if self.done or len(blk) == 0:
            return
        ticks = blk[:, shm.R_TICK].astype(np.int64)
        if self.first is None:
            self.first = int(ticks[0])
            if self.span_ticks is not None:
                self.end = self.first + self.span_ticks
        reached = False
        if self.end is not None:
            k = int(np.searchsorted(ticks, self.end))
            reached = k < len(ticks)
            blk, ticks = blk[:k], ticks[:k]
        if len(blk):
            self._write(blk, ticks)
        if reached or (self.end is not None and self._last_tick == self.end - 1):
            self.finish(ENDED_SPAN)

    def _write(self, blk: np.ndarray, ticks: np.ndarray) -> None:
        seq = blk[:, shm.R_BSEQ].astype(np.int64)
        prev_t = np.empty_like(ticks)
        prev_s = np.empty_like(seq)
        prev_t[1:], prev_s[1:] = ticks[:-1], seq[:-1]
        if self._last_tick is None:              # the first row: nothing before it to miss
            prev_t[0], prev_s[0] = ticks[0] - 1, seq[0] - 1
        else:
            prev_t[0], prev_s[0] = self._last_tick, self._last_seq
        dt = ticks - prev_t                      # >= 1: the ring keeps the order
        ds = (seq - prev_s) % SEQ_MOD            # a wrap of the uint32 counts as a step of 1
        restart = (ds == 0) | (ds >= SEQ_MOD // 2)   # backwards or repeated: the board restarted
        missed = np.where(~restart & (ds > dt), ds - dt, 0)
        gap = (dt != 1) | (ds != 1)
        for i in np.flatnonzero(dt > 1):
            self._lost(int(prev_t[i]) + 1, int(ticks[i]) - 1)
        self.missed_samples += int(missed.sum())
        self.seq_jumps += int(np.count_nonzero(ds != dt))
        self.seq_restarts += int(np.count_nonzero(restart))
        self.gaps += int(np.count_nonzero(gap))
        self.w.write_rows(blk[:, _IDX], gap.astype(np.float64))
        self.rows += len(blk)
        self._last_tick = int(ticks[-1])
        self._last_seq = int(seq[-1])

    def _lost(self, first: int, last: int) -> None:
        n = last - first + 1
        self.missing_ticks += n
        self.n_lost_runs += 1
        if len(self.lost_runs) < MAX_LOST_RUNS:
            self.lost_runs.append({"first_tick": first, "last_tick": last, "ticks": n})

    # -- ending --------------------------------------------------------------------------
    def finish(self, why: str, error: str | None = None) -> None:
        """End the recording (``ENDED_*``), write the sidecar's accounting, close.  Idempotent."""
        if self.done:
            return
        self.done = True
        self.ended = why
        self.error = error
        if why == ENDED_SPAN and self._last_tick is not None and self._last_tick < self.end - 1:
            # the telemetry of the span's last ticks was lost: count them, and end the file
            # at the span's end with a marker row (tick = end, gap = 1, nothing else)
            self._lost(self._last_tick + 1, self.end - 1)
            self.gaps += 1
            try:
                self.w.write_row([float(self.end)] + [float("nan")] * (len(COLUMNS) - 1),
                                 gap=True)
            except (OSError, RecordError) as exc:
                self.error = self.error or str(exc)
        if self.end is None or why != ENDED_SPAN:
            # unbounded, or ended early: the span is what was recorded
            recorded_end = self.first if self._last_tick is None else self._last_tick + 1
            span_end = recorded_end
        else:
            span_end = self.end
        reached = self.span_ticks is None or why == ENDED_SPAN
        self.complete = bool(reached and self.error is None and self.missing_ticks == 0
                             and self.rows > 0)
        self.w.metadata.update({
            "span": {"first_tick": self.first, "end_tick": span_end,
                     "ticks": None if self.first is None else span_end - self.first},
            "ended": why, "end_marker": self.w.rows > self.rows, "gaps": self.gaps,
            "missing_ticks": self.missing_ticks, "lost_runs": self.n_lost_runs,
            "lost": self.lost_runs, "missed_samples": self.missed_samples,
            "seq_jumps": self.seq_jumps, "seq_restarts": self.seq_restarts,
        })
        if self.error:
            self.w.metadata["error"] = self.error
        try:
            self.w.close(complete=self.complete)
        except (OSError, RecordError) as exc:
            self.error = self.error or str(exc)
            self.complete = False

    def status(self) -> dict:
        """The control API's record reply (docs/operating.md)."""
        out = {"active": not self.done, "path": str(self.path), "seconds": self.seconds,
               "rows": self.rows, "gaps": self.gaps, "missing_ticks": self.missing_ticks,
               "missed_samples": self.missed_samples, "span_ticks": self.span_ticks,
               "complete": self.complete, "ended": self.ended}
        if self.error:
            out["error"] = self.error
        return out


#: ``record status`` before the first recording
NO_RECORDING = {"active": False, "path": None, "seconds": None, "rows": 0, "gaps": 0,
                "missing_ticks": 0, "missed_samples": 0, "span_ticks": None,
                "complete": None, "ended": None}


class Recording:
    """The daemon's recording: at most one :class:`TelemetryRecorder` writing at a time.

    :meth:`command` is the control API's ``record``; :meth:`feed` is a monitor sink (every
    drained block); :meth:`finish` ends it at shutdown.  One lock serialises the three."""

    def __init__(self, settings):
        self._settings = settings
        self._lock = threading.Lock()
        self._rec: TelemetryRecorder | None = None

    def command(self, action: str, path: str | None, seconds, who: dict, mkdir: bool = False,
                overwrite: bool = False) -> dict:
        """``start`` (refused while a recording is active, and for an existing file unless
        ``overwrite``), ``stop``, ``status``: each returns the current or last recording
        (:meth:`TelemetryRecorder.status`).  ``who``: the log fields naming the peer."""
        with self._lock:
            if action == "status":
                return self._status()
            if action == "stop":
                r = self._rec
                if r is None:
                    raise ControlError("record stop: no record is being written")
                if not r.done:
                    r.finish(ENDED_STOP)
                    log.info("record_stopped", path=str(r.path), rows=r.rows,
                             missing_ticks=r.missing_ticks, **who)
                return self._status()
            if action != "start":
                raise ControlError(f"record action {action!r}: expected start, stop or status")
            self._start(path, seconds, who, mkdir, overwrite)
            return self._status()

    def _start(self, path, seconds, who: dict, mkdir: bool, overwrite: bool) -> None:
        cfg = self._settings.cfg
        if self._rec is not None and not self._rec.done:
            raise ControlError(f"record start: already writing {self._rec.path} "
                               "(ambctl record --stop ends it)")
        decim = cfg.telemetry.decimation
        if decim != 1:
            raise ControlError(f"record start: telemetry.decimation is {decim}; a record "
                               "needs every tick (1)")
        try:
            full = resolve_path(path, cfg.telemetry.record_dir, mkdir=bool(mkdir))
        except PathError as exc:
            raise ControlError(str(exc)) from None
        if seconds is not None:
            try:
                seconds = float(seconds)
            except (TypeError, ValueError):
                raise ControlError(f"seconds {seconds!r}: expected a number > 0") from None
            if not (math.isfinite(seconds) and seconds > 0):
                raise ControlError(f"seconds {seconds!r}: expected a finite number > 0")
        try:
            self._rec = TelemetryRecorder(full, seconds, cfg.fs, {"driver": cfg.driver.kind},
                                          overwrite=bool(overwrite))
        except RecordExists as exc:
            raise ControlError(f"record start: {exc.path} already exists; a record is never "
                               "overwritten unless asked (ambctl record --overwrite, or "
                               "\"overwrite\": true); nothing was written") from None
        except Exception as exc:  # noqa: BLE001 - RecordError, OSError
            raise ControlError(f"record start: {exc}") from None
        log.info("record_started", path=full, seconds=seconds, overwrite=bool(overwrite), **who)

    def _status(self) -> dict:
        return dict(NO_RECORDING) if self._rec is None else self._rec.status()

    def feed(self, blk: np.ndarray) -> None:
        """A drained block (a monitor sink): into the recording, if one is being written."""
        with self._lock:
            r = self._rec
            if r is None or r.done:
                return
            try:
                r.add(blk)
            except Exception as exc:  # noqa: BLE001 - RecordError, OSError
                log.error("record_failed", path=str(r.path), reason=str(exc))
                r.finish(ENDED_ERROR, error=str(exc))
            if r.done:
                log.info("record_done", path=str(r.path), rows=r.rows, gaps=r.gaps,
                         missing_ticks=r.missing_ticks, complete=r.complete, ended=r.ended)

    def finish(self, why: str = ENDED_SHUTDOWN) -> None:
        """End the recording being written, if any (the daemon stops)."""
        with self._lock:
            if self._rec is not None:
                self._rec.finish(why)
