"""``sim``: the hil_sim plant embedded in the loop process (no hardware, no wire).

A driver like ``serial`` and ``can`` (``drivers.base.Driver``), but it lives with the plant it
embeds: ``drivers`` imports nothing of ``hil_sim``.  It registers itself under the name ``sim``
through the ``ambalance.drivers`` entry-point group (pyproject.toml), which ``drivers.open_driver``
looks up the way python-can finds its interfaces.  Imports ``drivers`` and (when opened)
``hil_sim.board`` and ``hil_sim.plant``.

The board is the one board model, ``hil_sim.board.Board`` (the same as ``amb-hil serve``'s):
its clock, its outputs (``drivers.protocol.BoardWatchdog``: the fresh command, else the
prediction an earlier command carried for the period, else the continuation, else past the
watchdog the fade) and its sample FIFO.  Two clocks:

* **real time** (``mode="realtime"``, the default): sample *k* is due at ``t0 + k/fs`` on the
  monotonic clock (absolute deadlines, no drift).  The board owns time: every period is stepped
  at its own instant whether or not the reader is there (lazily, when the reader next reads or
  writes: the plant depends only on the outputs, which change only with a command, so this is
  exact to the period), and every sample it makes waits in the FIFO until it is read, oldest
  first.  :meth:`read` sleeps until the next sample is due (and spins the last ``spin_us`` if
  asked); a late reader finds every sample it missed, in order (nothing is dropped unless the
  FIFO, ``fifo_s`` seconds deep, overflows: then the oldest go, and the sequence shows the gap).
  A command is applied at the instant it is written, after the periods that ended before it.
* **lockstep** (``mode="lockstep"``): each :meth:`write` advances the plant one period with the
  new correction and the next :meth:`read` returns that sample at once; a read with no write
  since the last one advances with the board's output for a late period (its prediction, or the
  continuation).  Deterministic, as fast as the loop runs.  ARM/DISARM frames act at once and do
  not advance the plant.

There is no wire: corrections and predictions reach the plant unquantised (the wire rounds
predictions to 0.5 mV and corrections to float32).  ``health()`` adds the board's counters
(``samples_made``, ``samples_read``, ``fifo_overflow``, ``fifo_high_water``) and the watchdog's
(``watchdog_trips``, ``trip_fades``, ``late_periods`` and the look-ahead counts).

Config (the constructor's keywords; :attr:`SimDriver.config_doc` says what each means, and the
daemon's ``driver.sim`` section takes exactly these): ``fs``, ``rpm``, ``rpm_ramp``,
``rpm_end``, ``imbalance``, ``seed``, ``noise``, ``pid_enabled`` (as ``hil_sim.plant.Plant``),
``mode`` (``realtime`` or ``lockstep``), ``spin_us``, ``watchdog_ms``, ``trip_fade_ms``,
``fifo_s``, ``inject`` (plant events as ``amb-hil serve --inject`` specs, ``mass_shed`` /
``speed_step`` only: the board's ``hil_sim.inject.Injector``, applied at their board time, to
rehearse a shed without a bench); and, in code only (not annotated, so not configuration), ``params`` (a loaded
parameter set or None for ``hil_sim/params.yaml``) and ``plant`` (an already built object with
``step(u, sample)``; for tests).
"""

from __future__ import annotations

import math
import time
from typing import Literal

import numpy as np

from drivers import protocol as P
from drivers.base import DRAIN, Driver, DriverConfigError, config_number


def _check_speed(rpm, ramp, end) -> None:
    """The speed keywords: rpm and end in 0 .. 60000 rpm (end may be None), ramp within
    ±100000 rpm/s."""
    for name, v, lo, hi, unit in (("rpm", rpm, 0.0, 60000.0, "rpm"),
                                  ("rpm_ramp", ramp, -1e5, 1e5, "rpm/s"),
                                  ("rpm_end", end, 0.0, 60000.0, "rpm")):
        if v is None and name == "rpm_end":
            continue
        ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) \
            and lo <= v <= hi
        if not ok:
            raise DriverConfigError(f"{name}={v!r}: expected {lo:g} .. {hi:g} {unit}"
                                    + (" or None (never stops)" if name == "rpm_end" else ""))


class SimDriver(Driver):
    """The embedded rig.  Construction builds the plant (allocates, may compile): not RT-safe."""

    kind = "sim"
    config_doc = {
        "fs": "Sample rate, Hz (1 .. 1e6; the daemon passes its top-level `fs`).",
        "rpm": "Spindle speed, rpm (0 .. 60000).",
        "rpm_ramp": "Speed ramp, rpm/s (0 = constant speed; within ±100000).",
        "rpm_end": "Speed at which the ramp stops, rpm (0 .. 60000; null = never).",
        "imbalance": "Imbalance preset of hil_sim: `paper` (75 µm runout at 12,000 rpm), "
                     "`natural` (5 µm) or `none`.",
        "seed": "Seed of the plant's sensor-noise and tach-jitter generator (0 .. 2^32 - 1).",
        "noise": "Sensor noise and tach jitter on.",
        "pid_enabled": "The four analog PIDs on (1x, 1y, 2x, 2y).",
        "mode": "`realtime`: each sample is delivered at its wall-clock instant; `lockstep`: the "
                "plant advances one period per read (as fast as the loop runs).",
        "spin_us": "Real time: busy-wait the last this many µs before each sample is due (0 .. 10000).",
        "watchdog_ms": "Board watchdog timeout sent with arm, ms (0.001 .. 65.535; docs/safety.md).",
        "trip_fade_ms": "The board's fade-out at a watchdog trip, ms (0 .. 1000; 0 = cut at once).",
        "fifo_s": "Depth of the board's sample FIFO, s (0.001 .. 10; a late reader finds what it missed).",
        "inject": "Plant events to rehearse without a bench, as `amb-hil serve --inject`: "
                  "`mass_shed@T[:factor=F,me=M,phase_deg=P]`, `speed_step@T:rpm=R` (T: seconds of "
                  "board time; hil_sim/inject.py).  Link and sample faults are refused.",
    }

    def __init__(self, *, fs: float = 2000.0, rpm: float = 12000.0, rpm_ramp: float = 0.0,
                 rpm_end: float | None = None,
                 imbalance: Literal["paper", "natural", "none"] = "paper", seed: int = 0,
                 noise: bool = True, pid_enabled: tuple[bool, ...] = (True, True, True, True),
                 mode: Literal["realtime", "lockstep"] = "realtime", spin_us: float = 0.0,
                 watchdog_ms: float = P.WATCHDOG_DEFAULT_S * 1e3,
                 trip_fade_ms: float = P.TRIP_FADE_DEFAULT_S * 1e3, fifo_s: float = 1.0,
                 inject: tuple[str, ...] = (), params=None, plant=None):
        super().__init__(watchdog_ms=watchdog_ms)
        from hil_sim.inject import plant_event_problem
        for i, spec in enumerate(inject):
            problem = plant_event_problem(spec)
            if problem:
                raise DriverConfigError(f"inject[{i}]={spec!r}: {problem}")
        self._inject = tuple(inject)
        self._injector = None
        fs = config_number("fs", fs, float, 1.0, 1e6, "a sample rate in Hz", "1 .. 1e6 Hz")
        if mode not in ("realtime", "lockstep"):
            raise DriverConfigError(f"mode={mode!r}: expected 'realtime' or 'lockstep'")
        _check_speed(rpm, rpm_ramp, rpm_end)
        if imbalance not in ("paper", "natural", "none"):
            raise DriverConfigError(f"imbalance={imbalance!r}: expected 'paper', 'natural' or "
                                    "'none' (hil_sim.plant.IMBALANCE_PRESETS)")
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise DriverConfigError(f"seed={seed!r}: expected an integer 0 .. 4294967295")
        if len(tuple(pid_enabled)) != 4:
            raise DriverConfigError(f"pid_enabled={pid_enabled!r}: expected 4 flags (1x, 1y, "
                                    "2x, 2y)")
        realtime = mode == "realtime"
        self.trip_fade_ms = config_number("trip_fade_ms", trip_fade_ms, float, 0.0, 1000.0,
                                          "milliseconds",
                                          "0 .. 1000 ms (0 = cut to zero at a watchdog trip)")
        fifo_s = config_number("fifo_s", fifo_s, float, 0.001, 10.0, "seconds",
                               "0.001 .. 10 s of samples")
        if isinstance(spin_us, bool) or not isinstance(spin_us, (int, float)) \
                or not (0.0 <= float(spin_us) <= 1e4):
            raise DriverConfigError(f"spin_us={spin_us!r}: expected 0 .. 10000 µs")
        self.fs = fs
        self.realtime = realtime
        self.fifo_s = fifo_s
        self._spin_s = float(spin_us) * 1e-6
        self._plant_kwargs = dict(fs=fs, rpm=rpm, rpm_ramp=rpm_ramp, rpm_end=rpm_end,
                                  imbalance=imbalance, seed=seed, noise=noise,
                                  pid_enabled=tuple(pid_enabled))
        self._params = params
        self.plant = plant
        self._board = None
        self._wd = P.BoardWatchdog(self._wd_us * 1e-6, self.trip_fade_ms * 1e-3, fs)
        self._t0 = 0.0
        self._samples_read = 0

    def _open(self) -> None:
        from hil_sim.board import Board, fifo_capacity   # the plant and board are the transport
        if self.plant is None:
            from hil_sim.plant import Plant
            self.plant = Plant(self._params, **self._plant_kwargs)
            if hasattr(self.plant, "warmup"):
                self.plant.warmup()            # compile before the first read
        if self._inject and self._injector is None:     # one schedule for the plant's life
            from hil_sim.inject import Injector
            self._injector = Injector(self._inject, seed=self._plant_kwargs["seed"], fs=self.fs)
        self._board = Board(self.plant, self.fs, self._wd_us * 1e-3, self._injector,
                            self.trip_fade_ms, fifo=fifo_capacity(self.fs, self.fifo_s))
        self._wd = self._board.wd
        self._samples_read = 0
        if not self.realtime:
            self._board.tick(0.0)              # lockstep: the first sample, with zero output
        self._t0 = time.monotonic()            # real time: sample k is due at t0 + k/fs

    def _close(self) -> None:
        if self._board is not None:
            self._board.fifo.clear()

    def _advance(self, now: float) -> None:
        """Real time: tick every period that has ended by ``now`` (each at its own instant)."""
        b = self._board
        fs = self.fs
        k = b.n + 1
        t = (now - self._t0) * fs
        while k <= t:
            b.tick(k / fs)
            k += 1

    def _pop(self, stage: np.ndarray) -> bool:
        if self._board.fifo.pop_into(stage):
            self._samples_read += 1
            return True
        return False

    def _recv_into(self, stage: np.ndarray, deadline: float) -> bool:
        b = self._board
        if not self.realtime:
            if self._pop(stage):
                return True
            if deadline == DRAIN:         # nothing more is "buffered"
                return False
            b.tick(b.t)                   # a read with no write: the board's late-period output
            return self._pop(stage)
        self._advance(time.monotonic())
        if self._pop(stage):
            return True
        if deadline == DRAIN:
            return False
        due = self._t0 + (b.n + 1) / self.fs
        now = time.monotonic()
        if due > deadline:
            if deadline > now:
                time.sleep(deadline - now)
            self._advance(time.monotonic())
            return self._pop(stage)
        wait = due - now - self._spin_s
        if wait > 0.0:
            time.sleep(wait)
        while time.monotonic() < due:
            pass
        self._advance(time.monotonic())
        return self._pop(stage)

    def _send(self, seq: int, cmd: np.ndarray, flags: int, wd_us: int, ahead: np.ndarray,
              rot: float, lead: int) -> bool:
        b = self._board
        if self.realtime:
            now = time.monotonic()
            self._advance(now)            # the periods that ended before this command arrived
            t = now - self._t0
        else:
            t = b.t
        self._wd.command(float(cmd[0]), float(cmd[1]), float(cmd[2]), float(cmd[3]),
                         flags, wd_us, t, seq, ahead, rot, lead)
        if (not self.realtime and not (flags & (P.CMD_ARM | P.CMD_DISARM))
                and not b.fifo.count):
            b.tick(b.t)                   # lockstep: the answer advances the plant one period
        return True

    def _health_extra(self) -> dict:
        wd = self._wd
        h = {"mode": "realtime" if self.realtime else "lockstep", "fs": self.fs,
             "watchdog_trips": wd.trips, "trip_fades": wd.trip_fades,
             "late_periods": wd.late_periods}
        for name in ("lookahead_used", "lookahead_exhausted", "extrapolated", "periods_fresh",
                     "periods_bridged", "periods_unbridged"):
            if hasattr(wd, name):
                h[name] = getattr(wd, name)
        b = self._board
        if b is not None:
            h.update({"plant_steps": b.n, "samples_made": b.n, "samples_read": self._samples_read,
                      "samples_queued": b.fifo.count, "fifo_overflow": b.fifo.overflow,
                      "fifo_high_water": b.fifo.high_water, "fifo_capacity": b.fifo.capacity})
        return h
