"""``sim``: the hil_sim plant embedded in the loop process (no hardware, no wire).

Two clocks:

* **real time** (``realtime=True``, the default): sample *k* is due at ``t0 + k/fs`` on the
  monotonic clock (absolute deadlines, no drift); :meth:`read` sleeps until it is due (and
  spins the last ``spin_us`` if asked).  A reader that is late by whole periods finds that the
  plant moved on without it: the missed samples are stepped and dropped, so the sequence shows
  the gap (counted ``seq_gaps``), never a burst.
* **lockstep** (``realtime=False``): each :meth:`write` advances the plant one period with the
  new correction and the next :meth:`read` returns that sample at once; a read with no write
  since the last one advances with the held correction (ZOH).  Deterministic, as fast as the
  loop runs.  ARM/DISARM frames act at once and do not advance the plant.

The board's watchdog is emulated exactly as on the wire (``drivers.protocol.BoardWatchdog``) on
the plant's clock: outputs are zero until :meth:`arm`, and fade to zero over ``trip_fade_ms``
(TRIPPED in the sample flags at once) when no write comes for ``watchdog_ms`` of plant time.  The look-ahead of each write
(``write(cmd, ahead)``) is applied as the board does: over a period whose command has not come
(a late reader in real time, or a read with no write in lockstep) the plant gets the predicted
correction for that period (``BoardWatchdog.output_for``); ``health()`` counts those periods
(``lookahead_used``) and the ones past the look-ahead horizon (``lookahead_exhausted``; of
those, ``extrapolated`` continued the 1x sinusoid with the write's ``rot``), and the trips that
faded out (``trip_fades``).  There is
no wire: corrections and predictions reach the plant unquantised (the wire rounds predictions to
0.5 mV and corrections to float32).

Config: ``fs``, ``rpm``, ``rpm_ramp``, ``rpm_end``, ``imbalance``, ``seed``, ``noise``,
``pid_enabled`` (as ``hil_sim.plant.Plant``), ``params`` (a loaded parameter set or None for
``hil_sim/params.yaml``), ``realtime`` (bool) or ``lockstep`` (bool, its opposite),
``spin_us`` (real time: busy-wait this long before each due instant, default 0),
``watchdog_ms``, ``trip_fade_ms`` (the board's fade-out at a watchdog trip, default 20 ms, 0 =
cut at once), and ``plant`` (an already built object with ``step(u, sample)``; for tests).
"""

from __future__ import annotations

import math
import time

import numpy as np

from drivers import protocol as P
from drivers import sample as S
from drivers.base import DRAIN, Driver, DriverConfigError

_M32 = 0xFFFFFFFF
_WD_BITS = S.FLAG_WATCHDOG_ARMED | S.FLAG_WATCHDOG_TRIPPED


class SimDriver(Driver):
    """The embedded rig.  Construction builds the plant (allocates, may compile): not RT-safe."""

    kind = "sim"

    def __init__(self, *, fs: float = 2000.0, rpm: float = 12000.0, rpm_ramp: float = 0.0,
                 rpm_end: float | None = None, imbalance="paper", seed: int = 0,
                 noise: bool = True, pid_enabled=(True, True, True, True), params=None,
                 realtime: bool | None = None, lockstep: bool | None = None,
                 spin_us: float = 0.0, watchdog_ms: float = 5.0,
                 trip_fade_ms: float = P.TRIP_FADE_DEFAULT_S * 1e3, plant=None):
        super().__init__(watchdog_ms=watchdog_ms)
        try:
            fs = float(fs)
        except (TypeError, ValueError):
            raise DriverConfigError(f"fs={fs!r}: expected a sample rate in Hz") from None
        if not (math.isfinite(fs) and 1.0 <= fs <= 1e6):
            raise DriverConfigError(f"fs={fs!r}: expected 1 .. 1e6 Hz")
        if realtime is not None and lockstep is not None and bool(realtime) == bool(lockstep):
            raise DriverConfigError(f"realtime={realtime!r} and lockstep={lockstep!r} contradict "
                                    "each other: give one of them")
        if realtime is None:
            realtime = not lockstep if lockstep is not None else True
        try:
            fade = float(trip_fade_ms)
        except (TypeError, ValueError):
            raise DriverConfigError(f"trip_fade_ms={trip_fade_ms!r}: expected milliseconds") from None
        if not (0.0 <= fade <= 1000.0):
            raise DriverConfigError(f"trip_fade_ms={trip_fade_ms!r}: expected 0 .. 1000 ms "
                                    "(0 = cut to zero at a watchdog trip)")
        self.trip_fade_ms = fade
        if not (0.0 <= float(spin_us) <= 1e4):
            raise DriverConfigError(f"spin_us={spin_us!r}: expected 0 .. 10000 µs")
        self.fs = fs
        self.realtime = bool(realtime)
        self._spin_s = float(spin_us) * 1e-6
        self._plant_kwargs = dict(fs=fs, rpm=rpm, rpm_ramp=rpm_ramp, rpm_end=rpm_end,
                                  imbalance=imbalance, seed=seed, noise=noise,
                                  pid_enabled=tuple(pid_enabled))
        self._params = params
        self.plant = plant
        self._wd = P.BoardWatchdog(self._wd_us * 1e-6, fade * 1e-3, fs)
        self._u = np.zeros(S.N_AXES)
        self._pending = S.new_sample()
        self._has_pending = False
        self._scratch = S.new_sample()
        self._k = 0
        self._t0 = 0.0
        self._dropped = 0

    def _open(self) -> None:
        if self.plant is None:
            from hil_sim.plant import Plant   # the plant is the sim driver's transport
            self.plant = Plant(self._params, **self._plant_kwargs)
            if hasattr(self.plant, "warmup"):
                self.plant.warmup()            # compile before the first read
        self._k = 0
        self._wd = P.BoardWatchdog(self._wd.default_timeout_s, self._wd.fade_s, self.fs)
        self._step(self._pending)           # the first sample, at t_1, with zero output
        self._has_pending = True
        self._t0 = time.monotonic()

    def _close(self) -> None:
        self._has_pending = False

    def _step(self, buf: np.ndarray) -> None:
        """Advance the plant one period with the board's output for it (the answer to sample k,
        or its look-ahead when that has not come); sample k+1 into buf."""
        wd = self._wd
        wd.check(self._k / self.fs)
        o = wd.output_for(self._k)
        u = self._u
        u[0] = o[0]
        u[1] = o[1]
        u[2] = o[2]
        u[3] = o[3]
        self.plant.step(u, buf)
        self._k += 1
        buf[S.SEQ] = self._k & _M32
        buf[S.T] = self._k / self.fs
        f = buf[S.FLAGS]
        fi = int(f) if f == f else 0
        buf[S.FLAGS] = (fi & ~_WD_BITS) | wd.flags()

    def _recv_into(self, stage: np.ndarray, deadline: float) -> bool:
        if not self.realtime:
            if self._has_pending:
                self._has_pending = False
                np.copyto(stage, self._pending)
            elif deadline == DRAIN:         # read(latest=True): nothing more is "buffered"
                return False
            else:
                self._step(stage)
            return True
        fs = self.fs
        if self._has_pending:              # the sample stepped at open is due at t0 + 1/fs
            due = self._t0 + 1.0 / fs
        else:
            due = self._t0 + (self._k + 1) / fs
        now = time.monotonic()
        if due > deadline:
            if deadline > now:
                time.sleep(deadline - now)
            return False
        wait = due - now - self._spin_s
        if wait > 0.0:
            time.sleep(wait)
        while time.monotonic() < due:
            pass
        if self._has_pending:
            self._has_pending = False
            np.copyto(stage, self._pending)
            return True
        late = int((time.monotonic() - due) * fs)
        for _ in range(late):                # the plant does not wait for a late reader
            self._step(self._scratch)
            self._dropped += 1
        self._step(stage)
        return True

    def _send(self, seq: int, cmd: np.ndarray, flags: int, wd_us: int, ahead: np.ndarray,
              rot: float) -> bool:
        self._wd.command(float(cmd[0]), float(cmd[1]), float(cmd[2]), float(cmd[3]),
                         flags, wd_us, self._k / self.fs, seq, ahead, rot)
        if not self.realtime and not (flags & (P.CMD_ARM | P.CMD_DISARM)) and not self._has_pending:
            self._step(self._pending)
            self._has_pending = True
        return True

    def _health_extra(self) -> dict:
        return {"mode": "realtime" if self.realtime else "lockstep", "fs": self.fs,
                "plant_steps": self._k, "samples_dropped_late": self._dropped,
                "watchdog_trips": self._wd.trips,
                "lookahead_used": self._wd.lookahead_used,
                "lookahead_exhausted": self._wd.lookahead_exhausted,
                "extrapolated": self._wd.extrapolated,
                "trip_fades": self._wd.trip_fades,
                "late_periods": self._wd.late_periods}
