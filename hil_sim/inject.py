"""Fault injection for the HIL bench (`amb-hil serve --inject SPEC`, repeatable).

A SPEC is ``KIND@START[+DURATION][:KEY=VALUE[,KEY=VALUE...]]`` with times in seconds of plant
time (the sample timestamps).  Without ``+DURATION`` a fault lasts one sample (events like a mass
shed or a speed step are applied once at START).  Kinds:

================  ===========================================================================
``corrupt``       flip one random bit in each sent sample frame with probability ``rate`` (1)
``drop``          do not send a sample frame, probability ``rate`` (1)
``duplicate``     send a sample frame twice, probability ``rate`` (1)
``reorder``       hold a frame back and send it after the next one, probability ``rate`` (1)
``delay``         latency spike: hold every frame for ``ms`` (5) milliseconds of wall time, then
                  send the backlog
``stall``         send nothing (the plant keeps running): the link goes silent
``tach_dropout``  the tach stays low: level 0 V, edge count frozen, edge age growing
``tach_jitter``   add Gaussian noise of ``us`` (20) µs to the edge age
``sensor_nan``    the sensor voltage of ``axis`` (1x; or ``all``) is NaN
``sensor_spike``  add ``volts`` (3.0) to the sensor voltage of ``axis`` (1x; or ``all``)
``sensor_stuck``  the sensor voltage of ``axis`` (1x; or ``all``) stays at its value at START
``mass_shed``     at START, scale the imbalance by ``factor`` (0.5) (or set ``me`` kg m) and turn
                  its phase by ``phase_deg`` (0: a shed keeps the phase)
``speed_step``    at START, set the speed to ``rpm`` (required)
``die``           at START the bench kills itself with SIGKILL (no clean-up: like a crash)
================  ===========================================================================

Example: ``--inject corrupt@1+0.5:rate=0.1 --inject mass_shed@3:factor=0.3 --inject die@5``.
Random choices use a generator seeded from ``--seed`` (reproducible).  Not RT code (the bench
side only); the per-frame hooks do not allocate on the no-fault path beyond small objects.
"""

from __future__ import annotations

import math
import os
import re
import signal
import time
from dataclasses import dataclass, field

import numpy as np

from drivers import sample as S

FRAME_KINDS = {"corrupt", "drop", "duplicate", "reorder", "delay", "stall"}
SAMPLE_KINDS = {"tach_dropout", "tach_jitter", "sensor_nan", "sensor_spike", "sensor_stuck"}
EVENT_KINDS = {"mass_shed", "speed_step", "die"}
KINDS = FRAME_KINDS | SAMPLE_KINDS | EVENT_KINDS
_PARAMS = {"corrupt": {"rate"}, "drop": {"rate"}, "duplicate": {"rate"}, "reorder": {"rate"},
           "delay": {"ms"}, "stall": set(), "tach_dropout": set(), "tach_jitter": {"us"},
           "sensor_nan": {"axis"}, "sensor_spike": {"axis", "volts"}, "sensor_stuck": {"axis"},
           "mass_shed": {"factor", "me", "phase_deg"}, "speed_step": {"rpm"}, "die": set()}
_SPEC = re.compile(r"^(?P<kind>[a-z_]+)@(?P<start>[0-9.eE+-]+?)(?:\+(?P<dur>[0-9.eE+-]+))?(?::(?P<kv>.*))?$")


class InjectError(ValueError):
    """A bad ``--inject`` spec; the message names it and what was expected."""


@dataclass
class Fault:
    kind: str
    start: float
    duration: float
    params: dict = field(default_factory=dict)
    fired: bool = False
    count: int = 0

    def active(self, t: float, period: float) -> bool:
        return self.start <= t < self.start + max(self.duration, period)


def parse_spec(spec: str) -> Fault:
    m = _SPEC.match(spec.strip())
    if not m:
        raise InjectError(f"--inject {spec!r}: expected KIND@START[+DURATION][:KEY=VALUE,...], "
                          f"KIND one of {', '.join(sorted(KINDS))}")
    kind = m["kind"]
    if kind not in KINDS:
        raise InjectError(f"--inject {spec!r}: unknown kind {kind!r}; expected one of {', '.join(sorted(KINDS))}")
    try:
        start = float(m["start"])
        dur = float(m["dur"]) if m["dur"] else 0.0
    except ValueError:
        raise InjectError(f"--inject {spec!r}: START and DURATION must be seconds") from None
    if not (math.isfinite(start) and start >= 0 and math.isfinite(dur) and dur >= 0):
        raise InjectError(f"--inject {spec!r}: START and DURATION must be finite and >= 0 s")
    params: dict = {}
    if m["kv"]:
        for item in m["kv"].split(","):
            k, eq, v = item.partition("=")
            k = k.strip()
            if not eq or k not in _PARAMS[kind]:
                raise InjectError(f"--inject {spec!r}: parameter {item!r}; {kind} takes "
                                  f"{', '.join(sorted(_PARAMS[kind])) or 'no parameters'}")
            if k == "axis":
                v = v.strip()
                if v != "all" and v not in S.AXES:
                    raise InjectError(f"--inject {spec!r}: axis={v!r}; expected one of {', '.join(S.AXES)} or all")
                params[k] = v
            else:
                try:
                    params[k] = float(v)
                except ValueError:
                    raise InjectError(f"--inject {spec!r}: {k}={v!r} is not a number") from None
                if not math.isfinite(params[k]):
                    raise InjectError(f"--inject {spec!r}: {k}={v!r} must be finite")
    if "rate" in params and not (0.0 <= params["rate"] <= 1.0):
        raise InjectError(f"--inject {spec!r}: rate={params['rate']!r}; expected 0 .. 1")
    if kind == "speed_step" and "rpm" not in params:
        raise InjectError(f"--inject {spec!r}: speed_step needs rpm=VALUE")
    if kind == "speed_step" and not (0.0 <= params["rpm"] <= 60000.0):
        raise InjectError(f"--inject {spec!r}: rpm={params['rpm']!r}; expected 0 .. 60000")
    if kind == "mass_shed" and params.get("factor", 0.5) < 0:
        raise InjectError(f"--inject {spec!r}: factor must be >= 0")
    if kind == "mass_shed" and not (-360.0 <= params.get("phase_deg", 0.0) <= 360.0):
        raise InjectError(f"--inject {spec!r}: phase_deg={params['phase_deg']!r}; expected -360 .. 360")
    return Fault(kind, start, dur, params)


#: the kinds a bench-less run takes (``amb-hil simulate --inject``, ``driver.sim.inject``): the
#: plant events; ``die`` would kill the process that runs the plant (there: the daemon itself)
PLANT_EVENT_KINDS = EVENT_KINDS - {"die"}


def plant_event_problem(spec) -> str | None:
    """None if ``spec`` is a valid plant event (:data:`PLANT_EVENT_KINDS`), else what is wrong
    with it (one line, without the ``--inject SPEC:`` prefix of :class:`InjectError`)."""
    if not isinstance(spec, str):
        return "a spec string KIND@START[:KEY=VALUE,...]"
    try:
        f = parse_spec(spec)
    except InjectError as e:
        prefix = f"--inject {spec!r}: "
        msg = str(e)
        return msg[len(prefix):] if msg.startswith(prefix) else msg
    if f.kind not in PLANT_EVENT_KINDS:
        return (f"{f.kind!r} is not a plant event; expected one of "
                f"{', '.join(sorted(PLANT_EVENT_KINDS))}")
    return None


def _imbalance_phase(plant) -> float:
    """The plant's current imbalance phase (a mass shed keeps it)."""
    return float(getattr(plant, "imbalance_phase_rad", 0.0))   # 0 for a stand-in without one


class Injector:
    """Applies a schedule of faults.  The bench calls three hooks:

    * :meth:`before_step` (plant events: mass shed, speed step, die),
    * :meth:`on_sample` (the sample values: tach, sensors) after the plant step,
    * :meth:`transmit` (the encoded frame: corrupt, drop, duplicate, reorder, delay, stall).
    """

    def __init__(self, specs=(), seed: int = 0, fs: float = 2000.0):
        self.faults = [parse_spec(s) if isinstance(s, str) else s for s in specs]
        self.rng = np.random.default_rng(seed)
        self.period = 1.0 / fs
        self._held: list[tuple[float, bytes]] = []     # delayed frames (release wall time, bytes)
        self._reorder: bytes | None = None
        self._reorder_fault: Fault | None = None
        self._tach_edges = math.nan
        self._tach_age0 = 0.0
        self._tach_t0 = 0.0
        self._stuck: dict[int, np.ndarray] = {}      # sensor_stuck: values held, per fault
        self.counts: dict[str, int] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _count(self, f: Fault) -> None:
        f.count += 1
        self.counts[f.kind] = self.counts.get(f.kind, 0) + 1

    def before_step(self, plant, t: float) -> None:
        for f in self.faults:
            if f.kind not in EVENT_KINDS or f.fired or t < f.start:
                continue
            f.fired = True
            self._count(f)
            if f.kind == "mass_shed":
                me = f.params.get("me")
                if me is None:
                    me = plant.mass_ecc_kg_m * f.params.get("factor", 0.5)
                plant.set_imbalance(me, _imbalance_phase(plant) + math.radians(f.params.get("phase_deg", 0.0)))
            elif f.kind == "speed_step":
                plant.set_speed(f.params["rpm"])
            elif f.kind == "die":
                os.kill(os.getpid(), signal.SIGKILL)

    def on_sample(self, sample: np.ndarray, t: float) -> None:
        dropout = False
        for f in self.faults:
            if f.kind not in SAMPLE_KINDS or not f.active(t, self.period):
                continue
            self._count(f)
            if f.kind == "tach_dropout":
                dropout = True
                if self._tach_edges != self._tach_edges:     # entering the dropout
                    self._tach_edges = sample[S.TACH_EDGES]
                    self._tach_age0 = sample[S.TACH_EDGE_AGE]
                    self._tach_t0 = t
                sample[S.TACH] = 0.0
                sample[S.TACH_EDGES] = self._tach_edges
                a0 = self._tach_age0
                sample[S.TACH_EDGE_AGE] = (a0 + t - self._tach_t0) if a0 == a0 else math.nan
            elif f.kind == "tach_jitter":
                a = sample[S.TACH_EDGE_AGE]
                if a == a:
                    sample[S.TACH_EDGE_AGE] = max(0.0, a + self.rng.normal() * f.params.get("us", 20.0) * 1e-6)
            else:
                ax = f.params.get("axis", "1x")
                idx = range(4) if ax == "all" else (S.AXES.index(ax),)
                if f.kind == "sensor_stuck":
                    held = self._stuck.get(id(f))
                    if held is None:
                        held = self._stuck[id(f)] = sample[S.SENSOR:S.SENSOR + S.N_AXES].copy()
                for i in idx:
                    if f.kind == "sensor_nan":
                        sample[S.SENSOR + i] = math.nan
                    elif f.kind == "sensor_stuck":
                        sample[S.SENSOR + i] = held[i]
                    else:
                        sample[S.SENSOR + i] += f.params.get("volts", 3.0)
        if not dropout:
            self._tach_edges = math.nan

    def transmit(self, frame, t: float, send) -> None:
        """Send ``frame`` (bytes-like) through ``send(bytes_like) -> bool`` with the active frame
        faults.  Corrupt/duplicate/reorder are counted only for frames that really went out."""
        now = time.monotonic()
        if self._held:
            while self._held and self._held[0][0] <= now:
                send(self._held.pop(0)[1])
        rng = self.rng
        dup = None
        bad = None
        for f in self.faults:
            if f.kind not in FRAME_KINDS or not f.active(t, self.period):
                continue
            rate = f.params.get("rate", 1.0)
            if f.kind == "stall":
                self._count(f)
                return
            if f.kind == "drop":
                if rng.random() < rate:
                    self._count(f)
                    return
            elif f.kind == "corrupt":
                if rng.random() < rate:
                    b = bytearray(frame)
                    bit = int(rng.integers(0, len(b) * 8))
                    b[bit // 8] ^= 1 << (bit % 8)
                    frame = b
                    bad = f
            elif f.kind == "duplicate":
                if rng.random() < rate:
                    dup = f
            elif f.kind == "reorder":
                if self._reorder is None and rng.random() < rate:
                    self._reorder = bytes(frame)
                    self._reorder_fault = f
                    return
            elif f.kind == "delay":
                self._count(f)
                self._held.append((now + f.params.get("ms", 5.0) * 1e-3, bytes(frame)))
                return
        if self._held:                      # keep the order behind a latency spike
            self._held.append((0.0, bytes(frame)))
            return
        ok = send(frame)
        if ok and bad is not None:
            self._count(bad)
        if ok and dup is not None and send(frame):
            self._count(dup)
        if self._reorder is not None:
            if send(self._reorder):
                self._count(self._reorder_fault)
            self._reorder = None
