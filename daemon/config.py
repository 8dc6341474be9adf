"""The ``ambd`` configuration: one YAML file → typed, frozen, fully validated dataclasses.

Load with :func:`load_config`; every problem is collected and raised together as one
:class:`daemon.errors.ConfigError` whose lines each name the key path (``axes.1x.mu``), the bad
value and what was expected.  Unknown keys are errors.  The configuration is validated whole
before the daemon starts and before a reload (SIGHUP) is accepted.

Precedence (highest first): command line > environment (``AMBD_*``, see :data:`ENV_VARS`) >
the YAML file > the defaults written in the dataclasses below.  ``docs/config.md`` is the
reference page; it is generated from this module (``python -m daemon.config --markdown``) and a
test checks the two agree.

Axes: the ``axes`` block takes a ``default`` entry and one entry per axis (``1x``, ``1y``,
``2x``, ``2y``); each axis is ``default`` with that axis's keys laid over it.

Nothing here is RT-safe (it parses, allocates and raises); the hard loop receives the finished,
frozen :class:`Config` object once, at start.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, get_args, get_origin, get_type_hints

import yaml

from daemon.errors import ConfigError

AXES = ("1x", "1y", "2x", "2y")


def opt(default: Any = dataclasses.MISSING, doc: str = "", *, lo: float | None = None,
        hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
        factory: Any = None, min_len: int | None = None, octal: bool = False):
    """A dataclass field carrying its documentation and allowed range."""
    md = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "hi_open": hi_open,
          "min_len": min_len, "octal": octal}
    if factory is not None:
        return field(default_factory=factory, metadata=md)
    return field(default=default, metadata=md)


# ------------------------------------------------------------------------------------------
# the schema
# ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SimConfig:
    """The embedded simulated rig (``hil_sim.simdriver``): the hil_sim plant runs in the loop process."""
    rpm: float = opt(12000.0, "Spindle speed, rpm.", lo=0.0, hi=60000.0)
    rpm_ramp: float = opt(0.0, "Speed ramp, rpm/s (0 = constant speed).", lo=-1e5, hi=1e5)
    rpm_end: float | None = opt(None, "Speed at which the ramp stops, rpm (null = never).",
                                lo=0.0, hi=60000.0)
    imbalance: Literal["paper", "natural"] = opt(
        "paper", "Imbalance preset of hil_sim: `paper` (75 µm runout at 12,000 rpm) or "
        "`natural` (5 µm).")
    seed: int = opt(0, "Seed of the plant's sensor-noise and tach-jitter generator.", lo=0,
                    hi=2**32 - 1)
    noise: bool = opt(True, "Sensor noise and tach jitter on.")
    mode: Literal["realtime", "lockstep"] = opt(
        "realtime", "`realtime`: each sample is delivered at its wall-clock instant; "
        "`lockstep`: the plant advances one period per read (as fast as the loop runs).")


@dataclass(frozen=True)
class SerialConfig:
    """A DSP board on the MBC500's BNC I/O over pyserial (`docs/protocol.md`)."""
    url: str = opt("/dev/ttyUSB0", "Any pyserial URL: a device, a pty, `socket://host:port`, "
                   "`loop://`.")
    baudrate: int = opt(3000000, "Line rate, baud (ignored by ptys and sockets).", lo=1200,
                        hi=20000000)
    exclusive: bool = opt(True, "Open the port exclusively (POSIX lock), as pyserial's "
                          "`exclusive=`.")


@dataclass(frozen=True)
class CanConfig:
    """A CAN DAQ over python-can.  `bus` is passed to `can.Bus(**bus)` unchanged, in
    python-can's own terms (`interface`, `channel`, `bitrate`, `receive_own_messages`, ...)."""
    bus: dict = opt(None, "python-can `Bus` keyword arguments (a mapping of scalars).",
                    factory=lambda: {"interface": "socketcan", "channel": "can0"})


@dataclass(frozen=True)
class DriverConfig:
    """Which DSP/DAQ driver the loop opens, and its transport."""
    kind: Literal["sim", "serial", "can"] = opt(
        "sim", "Driver by name, as `drivers.open_driver(kind, ...)`.")
    sim: SimConfig = opt(factory=SimConfig, doc="Settings of `kind: sim`.")
    serial: SerialConfig = opt(factory=SerialConfig, doc="Settings of `kind: serial`.")
    can: CanConfig = opt(factory=CanConfig, doc="Settings of `kind: can`.")


@dataclass(frozen=True)
class LoopConfig:
    """The hard-loop process: clocking and real-time hygiene (`daemon/rt.py`)."""
    clocking: Literal["driver", "timer"] = opt(
        "driver", "`driver`: each tick waits for the driver's next sample (the DSP/DAQ streams at "
        "fs); `timer`: absolute deadlines at fs, sleep then spin the last `spin_us`.")
    priority: int = opt(80, "SCHED_FIFO priority of the loop (1..99); 0 = leave the default "
                        "scheduler.", lo=0, hi=99)
    affinity: tuple[int, ...] | None = opt(None, "CPUs the loop may run on (null = any).",
                                           lo=0, hi=4095, min_len=1)
    mlockall: bool = opt(True, "Lock the loop's memory (`mlockall(MCL_CURRENT|MCL_FUTURE)`).")
    spin_us: float = opt(200.0, "Timer clocking: busy-wait the last this many µs before a "
                         "deadline.", lo=0.0, hi=5000.0)
    stall_ms: float = opt(250.0, "The supervisor notices a loop that stopped within this time "
                          "(it checks every 5 ms for stall_ms − 10 ms without a wake-up), stops "
                          "feeding the systemd watchdog and reports `stalled`.  Longer than the "
                          "board watchdog and its fade (50 + 20 ms): a shorter stop of an "
                          "ordinary host is bridged by the board and is not a stall.", lo=5.0,
                          hi=10000.0)
    horizon_ms: float = opt(20.0, "The board bridges a late PC for this long with the "
                            "predictions each command carries (protocol v3: the loop alternates "
                            "near rows and far rows reaching this far ahead); H = "
                            "round(horizon_ms·fs/1000) periods, kept within 4..254.  Longer "
                            "stalls run on the board's continuation, then its watchdog fade.",
                            lo=1.0, hi=1000.0)
    deadlines: Literal["auto", "on", "off"] = opt(
        "auto", "Count and report deadline misses (a command written after the next sample was "
        "due; the board bridges them): `auto` = not for the embedded rig in lockstep, where the "
        "plant waits for the loop, nor for a board whose clock runs > 5 % slower or faster than the host's "
        "while the loop waits for each sample (a lockstep bench over a real transport: "
        "recognised after ~1 s of samples, the count then restarts from 0 and stays off); "
        "`off`: never; `on`: always.")
    probe_host_s: float = opt(2.0, "At start-up, measure the host's wake-up latency for this "
                              "long (as cyclictest does) and warn when the horizon does not "
                              "cover its p99.9; 0 = skip.", lo=0.0, hi=60.0)
    ready_timeout_s: float = opt(300.0, "Longest wait for the loop to report ready (driver "
                                 "open, kernels compiled, ticking); a cold numba cache is slow.",
                                 lo=1.0, hi=3600.0)


@dataclass(frozen=True)
class AxisConfig:
    """One LMS channel (paper eq. 11-12 and the lms_core extensions)."""
    enabled: bool = opt(False, "Adapt and output a correction from the start.")
    algorithm: Literal["paper", "fxlms", "sync"] = opt(
        "sync", "`paper`: eq. 11-12 FIR LMS; `fxlms`: filtered-x LMS with the secondary-path "
        "model; `sync`: synchronous quadrature canceller.")
    mu: float = opt(0.01, "Step size μ; must lie in [mu_min, mu_max].", lo=0.0)
    converge_s: float = opt(0.0, "`sync`: the time to 20 dB to schedule μ for over speed, s (the "
                            "path table picks μ and the per-axis or plane form; `mu` and the "
                            "bank's mimo are then not used); 0 = raw `mu` (docs/lms.md, "
                            "\"Convergence schedule\").", lo=0.0, hi=60.0)
    mu_min: float = opt(0.0, "Smallest μ a live `set` may choose.", lo=0.0)
    mu_max: float = opt(0.1, "Largest μ a live `set` may choose.", lo=0.0, lo_open=True)
    taps: int = opt(20, "FIR taps of `paper`/`fxlms` (paper: 20); one length for the whole bank, "
                    "so every axis must give the same; fixed while running.", lo=1, hi=512)
    leakage: float = opt(0.0, "Weight leakage per tick, w ← (1-leakage)·w − μ e x.", lo=0.0,
                         hi=1.0, hi_open=True)
    normalized: bool = opt(True, "Normalised step: NLMS μ/(ε+‖x‖²) for `paper`/`fxlms`; 1/Ĝ "
                           "instead of conj(Ĝ) for `sync`.")
    reference: Literal["pulse", "pulse-zero-mean", "sine", "sync"] = opt(
        "sine", "Reference from the tach: the paper's raw `pulse` train, `pulse-zero-mean`, "
        "phase-locked `sine`, or `sync` (sin/cos of the rotor angle).")
    harmonics: tuple[int, ...] = opt((1,), "Harmonics of the rotor speed to cancel (1 = 1×).",
                                     lo=1, hi=8, min_len=1)
    error: Literal["displacement", "force", "auto"] = opt(
        "displacement", "Error signal: sensor `displacement` (paper), the synchronous control "
        "voltage (`force` minimisation), or `auto` (`sync` only): per bearing, displacement while "
        "the 1× correction it needs fits `clamp_v` with a margin, force above it, bounded by "
        "`safety.orbit_limit_m` (docs/lms.md, \"Force mode, automatic\").  The default stays "
        "`displacement`: the paper's mode, and the switch-over has been measured on the "
        "simulated plant only.")
    clamp_v: float = opt(1.5, "Correction output clamp, ±V (always on).  1.5 V: the MBC500 "
                         "amplifier saturates at 2.46 V of control voltage (hil_sim/params.yaml), "
                         "leaving the PID about 1 V (lms_core default).", lo=0.0, hi=10.0,
                         lo_open=True)
    slew_v_per_s: float = opt(50000.0, "Correction slew-rate limit, V/s (always on).", lo=0.0,
                              hi=1e7, lo_open=True)
    fade_s: float = opt(0.05, "Bumpless fade of the correction on enable/disable/fault/stop, s.",
                        lo=0.0, hi=10.0)


@dataclass(frozen=True)
class AxesConfig:
    """Per-axis channels in the order 1x, 1y, 2x, 2y."""
    a1x: AxisConfig = opt(factory=AxisConfig, doc="Axis 1x (bearing 1, X).")
    a1y: AxisConfig = opt(factory=AxisConfig, doc="Axis 1y.")
    a2x: AxisConfig = opt(factory=AxisConfig, doc="Axis 2x.")
    a2y: AxisConfig = opt(factory=AxisConfig, doc="Axis 2y.")

    def __getitem__(self, axis: str) -> AxisConfig:
        return getattr(self, "a" + axis)

    def items(self):
        return [(a, self[a]) for a in AXES]


#: latched per-axis faults (lms_core.bank FAULT_NAMES) the supervisor may reset by itself
LATCHED_FAULTS = ("nonfinite_input", "nonfinite_state", "error_growth", "weight_limit",
                  "saturation_timeout", "displacement_limit", "sensor_stuck")
LatchedFault = Literal["nonfinite_input", "nonfinite_state", "error_growth", "weight_limit",
                       "saturation_timeout", "displacement_limit", "sensor_stuck"]


@dataclass(frozen=True)
class AutoResetConfig:
    """Bounded automatic recovery (`daemon/supervisor.py`, docs/safety.md): when an axis latches
    one of `faults`, the supervisor waits `after_s` (the correction has faded to zero), then
    resets that axis as `ambctl reset AXIS` does (weights zeroed, fault cleared, it
    re-converges); at most `max_resets` per axis within a sliding `window_s`, after which the
    fault stays latched (`auto_reset_exhausted` in the log and in `status.safety`)."""
    faults: tuple[LatchedFault, ...] = opt(
        ("displacement_limit", "error_growth"), "Latched faults reset automatically ([] = none: "
        "every latched fault waits for `ambctl reset`).  Default: the two a single late or "
        "missed command on the real-time link can latch (the rotor kick, docs/safety.md).")
    after_s: float = opt(1.0, "Wait this long after the fault latched before the reset (loop "
                         "time, ticks/fs); at least every axis's `fade_s`, so the correction "
                         "has faded to zero.", lo=0.0, hi=3600.0)
    max_resets: int = opt(3, "At most this many automatic resets per axis within `window_s` "
                          "(0 = off); past that the fault stays latched until `ambctl reset`.",
                          lo=0, hi=1000)
    window_s: float = opt(600.0, "Sliding window of `max_resets`, s (loop time, ticks/fs).",
                          lo=0.0, lo_open=True, hi=7 * 86400.0)


@dataclass(frozen=True)
class SafetyConfig:
    """Fault thresholds (issue 6).  Output clamp and slew limit are always on (per axis)."""
    sample_timeout_s: float = opt(0.100, "No sample from the board for this long is loss of "
                                  "samples → safe status (weights frozen, nothing sent: the "
                                  "board's watchdog fades the correction out); the samples that "
                                  "come back are processed in order (a gap in their sequence "
                                  "is loss).  A late PC is not silence: its samples wait in the "
                                  "board's FIFO.",
                                  lo=0.0005, hi=1.0)
    max_seq_gaps_per_s: float = opt(100.0, "More samples lost on the link in one second than "
                                    "this (board sequence numbers that never arrived; a late loop "
                                    "loses nothing: its samples wait in the board's FIFO and the "
                                    "board bridges their periods) → link hold for the next second "
                                    "(weights frozen, correction faded out).", lo=0.0)
    max_bad_frame_rate: float = opt(0.01, "Fraction of bad (CRC, truncated) frames over one "
                                    "second above which → the same one-second safe state.", lo=0.0, hi=1.0)
    tach_loss_periods: float = opt(2.0, "Tach lost when no edge arrives within this many "
                                   "expected periods (corrections fade out, weights freeze).",
                                   lo=1.0, hi=100.0)
    rpm_min: float = opt(300.0, "Below this speed the tach is implausible: corrections fade "
                         "out, weights freeze.", lo=0.0, lo_open=True)
    rpm_max: float = opt(45000.0, "Above this speed the tach is implausible.", lo=0.0,
                         lo_open=True)
    error_growth_limit: float = opt(3.0, "Guard: an axis faults when its error rms exceeds "
                                    "this many times its value at enable.", lo=1.0, lo_open=True,
                                    hi=1e6)
    weight_limit: float = opt(1e4, "Guard: an axis faults when its weight norm exceeds this.",
                              lo=0.0, lo_open=True)
    displacement_limit_m: float = opt(145e-6, "Guard: an axis faults when its sensor leaves "
                                      "its value at enable by more than this (converted to volts "
                                      "by eq. 7; 145 µm, the backup bearing is at 200 µm).",
                                      lo=0.0, lo_open=True, hi=0.4e-3)
    orbit_limit_m: float = opt(80e-6, "`error: auto`: the 1× orbit (sensor runout, converted to "
                               "volts by eq. 7) force mode may reach; past it the bearing goes to "
                               "displacement error at the actuator's limit and the axes report "
                               "`orbit_limit`.  80 µm = 0.4 of the 200 µm touchdown clearance "
                               "(provenance: systemd/ambd-sim.yaml).", lo=0.0, lo_open=True,
                               hi=200e-6, hi_open=True)
    saturation_fault_s: float = opt(10.0, "An axis held at its clamp this long faults "
                                    "(`saturation_timeout`, latched: correction faded out); 0 = "
                                    "never (it stays `saturated`).  10 s: long enough for a run-up "
                                    "through a speed where the actuator runs out, short enough "
                                    "that a stuck canceller does not sit at `clamp_v` for minutes.",
                                    lo=0.0, hi=3600.0)
    auto_reset: AutoResetConfig = opt(factory=AutoResetConfig, doc="Bounded automatic recovery "
                                      "from latched axis faults.")
    shutdown_timeout_s: float = opt(3.0, "SIGTERM: fade, stop the loop and close the driver "
                                    "within this time, then exit regardless.", lo=0.1, hi=60.0)


@dataclass(frozen=True)
class ControlConfig:
    """The control socket (`daemon/control.py`, newline-delimited JSON)."""
    socket: str | None = opt(None, "Unix socket path; null = `$RUNTIME_DIRECTORY/control.sock` "
                             "under systemd, else `$XDG_RUNTIME_DIR/ambd/control.sock`, else "
                             "`/tmp/ambd-$UID/control.sock`.")
    mode: int = opt(0o660, "Socket file mode (an integer; YAML `0o660` or the string "
                    "`\"0660\"`).", lo=0, hi=0o777, octal=True)
    group: str | None = opt(None, "Group owning the socket (null = the daemon's group).")


@dataclass(frozen=True)
class TelemetryConfig:
    """Telemetry ring (loop → supervisor), subscriptions and recording."""
    ring_records: int = opt(8192, "Records in the shared-memory ring (a power of two).",
                            lo=64, hi=1 << 22)
    decimation: int = opt(1, "The loop publishes every Nth tick to the ring (1 = full rate; "
                          "records need 1).", lo=1, hi=10000)
    subscribe_max_hz: float = opt(100.0, "Highest rate a `subscribe` may ask for.", lo=0.0,
                                  lo_open=True, hi=10000.0)
    record_dir: str = opt("/tmp", "Directory `record` writes into: a relative record path is "
                          "relative to it (no `..`); paths outside it are refused.")


@dataclass(frozen=True)
class LmsConfig:
    """The bank's secondary-path model and its identification on the running rig
    (`ambctl identify`, `daemon/identify.py`)."""
    secondary_path_file: str | None = opt(
        None, "The identified secondary-path table (JSON, `docs/lms.md`): `identify` writes it "
        "here and the bank loads it at start-up when it exists (otherwise the shipped "
        "`lms_core/secondary_path.json`); null = `secondary_path.json` in the daemon's "
        "persistent state directory: `$STATE_DIRECTORY` under systemd (`StateDirectory=ambd` → "
        "`/var/lib/ambd`), else `$XDG_STATE_HOME/ambd`, else `~/.local/state/ambd` (never a "
        "record directory in `/tmp`, which `PrivateTmp=` hides and reboots clear).")
    identify_points: int = opt(48, "Probe frequencies (log-spaced from `identify_fmin_hz` to "
                               "0.49·fs); each of the 4 axes is probed at each in turn.",
                               lo=2, hi=512)
    identify_fmin_hz: float = opt(5.0, "Lowest probe frequency, Hz (below 0.49·fs).",
                                  lo=0.0, lo_open=True)
    identify_amplitude_v: float = opt(0.05, "Probe amplitude up to 100 Hz, V (rising as "
                                      "(f/100 Hz)² above, at most 1 V).", lo=0.0, lo_open=True,
                                      hi=1.0)


@dataclass(frozen=True)
class SensorConfig:
    """Eddy-current sensor calibration, paper eq. 7: V = lin·X + cubic·X³ (X in metres)."""
    lin_v_per_m: float = opt(5000.0, "Linear coefficient, V/m (paper eq. 7).", lo=0.0,
                             lo_open=True)
    cubic_v_per_m3: float = opt(24e9, "Cubic coefficient, V/m³ (paper eq. 7).", lo=0.0)


@dataclass(frozen=True)
class LoggingConfig:
    """structlog output (`daemon/logsetup.py`)."""
    format: Literal["auto", "json", "console"] = opt(
        "auto", "`auto`: JSON lines when stdout is not a terminal (journald), console on a "
        "terminal.")
    level: Literal["debug", "info", "warning", "error"] = opt("info", "Lowest level logged.")


@dataclass(frozen=True)
class Config:
    """The whole ``ambd`` configuration."""
    fs: float = opt(2000.0, "Sample (tick) rate, Hz (paper: 2 kHz).", lo=100.0, hi=50000.0)
    driver: DriverConfig = opt(factory=DriverConfig, doc="Driver and transport.")
    loop: LoopConfig = opt(factory=LoopConfig, doc="Hard-loop clocking and real-time hygiene.")
    axes: AxesConfig = opt(factory=AxesConfig, doc="Per-axis LMS channels.")
    safety: SafetyConfig = opt(factory=SafetyConfig, doc="Safety thresholds.")
    control: ControlConfig = opt(factory=ControlConfig, doc="Control socket.")
    telemetry: TelemetryConfig = opt(factory=TelemetryConfig, doc="Telemetry and recording.")
    sensor: SensorConfig = opt(factory=SensorConfig, doc="Sensor calibration (eq. 7).")
    lms: LmsConfig = opt(factory=LmsConfig, doc="Secondary-path model and identification.")
    logging: LoggingConfig = opt(factory=LoggingConfig, doc="Logging.")

    @property
    def period(self) -> float:
        return 1.0 / self.fs

    def driver_kwargs(self) -> dict:
        """Keyword arguments for ``drivers.open_driver(self.driver.kind, **kwargs)``."""
        d = self.driver
        if d.kind == "sim":
            s = d.sim
            return {"fs": self.fs, "rpm": s.rpm, "rpm_ramp": s.rpm_ramp, "rpm_end": s.rpm_end,
                    "imbalance": s.imbalance, "seed": s.seed, "noise": s.noise,
                    "mode": s.mode}
        if d.kind == "serial":
            return {"url": d.serial.url, "baudrate": d.serial.baudrate,
                    "exclusive": d.serial.exclusive}
        return dict(d.can.bus)

    def secondary_path_file(self, environ: Mapping[str, str] | None = None) -> str:
        """Where ``identify`` stores the secondary-path table (and the bank loads it from):
        ``lms.secondary_path_file``, else ``secondary_path.json`` in :func:`default_state_dir`."""
        p = self.lms.secondary_path_file
        return p if p else os.path.join(default_state_dir(environ), "secondary_path.json")

    def to_dict(self) -> dict:
        """Plain nested dict in the file's own shape (axes keyed 1x..2y)."""
        return _to_plain(self)


# YAML keys that are not valid Python identifiers
_KEY_ALIAS = {AxesConfig: {"a" + a: a for a in AXES}}


def _yaml_key(cls, name: str) -> str:
    return _KEY_ALIAS.get(cls, {}).get(name, name)


def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {_yaml_key(type(obj), f.name): _to_plain(getattr(obj, f.name))
                for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(x) for x in obj]
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    return obj


# ------------------------------------------------------------------------------------------
# environment and command-line overrides
# ------------------------------------------------------------------------------------------

#: Environment variables read by :func:`load_config` (``AMBD_CONFIG`` names the file itself and
#: is read by ``ambd``'s command line).  Each maps to one key path.
ENV_VARS: dict[str, str] = {
    "AMBD_DRIVER": "driver.kind",
    "AMBD_FS": "fs",
    "AMBD_SIM_RPM": "driver.sim.rpm",
    "AMBD_SIM_MODE": "driver.sim.mode",
    "AMBD_SERIAL_URL": "driver.serial.url",
    "AMBD_CAN_INTERFACE": "driver.can.bus.interface",
    "AMBD_CAN_CHANNEL": "driver.can.bus.channel",
    "AMBD_LOOP_PRIORITY": "loop.priority",
    "AMBD_LOOP_AFFINITY": "loop.affinity",
    "AMBD_LOOP_CLOCKING": "loop.clocking",
    "AMBD_SOCKET": "control.socket",
    "AMBD_SOCKET_GROUP": "control.group",
    "AMBD_RECORD_DIR": "telemetry.record_dir",
    "AMBD_LOG_FORMAT": "logging.format",
    "AMBD_LOG_LEVEL": "logging.level",
}


class _Override(typing.NamedTuple):
    path: str          # dotted key path, e.g. "axes.1x.mu" or "axes.all.mu"
    value: Any         # a typed value, or text (parsed by the key's type)
    source: str        # "environment AMBD_FS", "command line --rpm"
    text: bool         # value is text to be parsed


def env_overrides(environ: Mapping[str, str] | None = None) -> list[_Override]:
    env = os.environ if environ is None else environ
    out = []
    for var, path in ENV_VARS.items():
        if var in env and env[var] != "":
            out.append(_Override(path, env[var], f"environment {var}", True))
    return out


def override(path: str, value: Any, source: str = "command line") -> _Override:
    """A command-line override of one key path (``axes.all.X`` sets X on every axis)."""
    return _Override(path, value, source, isinstance(value, str))


# ------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------

_BOOL_TEXT = {"1": True, "true": True, "yes": True, "on": True,
              "0": False, "false": False, "no": False, "off": False}


def _fmt(v) -> str:
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "..."


class _Errors:
    def __init__(self):
        self.items: list[str] = []

    def add(self, path: str, value, expected: str, source: str | None = None):
        where = f" (from {source})" if source else ""
        self.items.append(f"{path}: got {_fmt(value)}{where}; expected {expected}")

    def unknown(self, path: str, value, allowed, source: str | None = None):
        where = f" (from {source})" if source else ""
        self.items.append(f"{path}: unknown key (value {_fmt(value)}){where}; expected one of "
                          f"the keys allowed here: {', '.join(allowed)}")


_HINTS: dict[type, dict] = {}


def _hints(cls) -> dict:
    if cls not in _HINTS:
        _HINTS[cls] = get_type_hints(cls)
    return _HINTS[cls]


def _range_text(md, integer=False) -> str:
    lo, hi = md.get("lo"), md.get("hi")
    def f(x):
        if md.get("octal"):
            return f"0o{int(x):o}"
        if integer:
            return str(int(x))
        return f"{x:g}"
    if lo is not None and hi is not None:
        return (f"in {'(' if md['lo_open'] else '['}{f(lo)}, {f(hi)}"
                f"{')' if md['hi_open'] else ']'}")
    if lo is not None:
        return f"{'>' if md['lo_open'] else '>='} {f(lo)}"
    if hi is not None:
        return f"{'<' if md['hi_open'] else '<='} {f(hi)}"
    return ""


def _in_range(x, md) -> bool:
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and (x < lo or (md["lo_open"] and x == lo)):
        return False
    if hi is not None and (x > hi or (md["hi_open"] and x == hi)):
        return False
    return True


def _type_text(tp) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _type_text(args[0]) + " or null"
    if origin is tuple:
        inner = get_args(tp)[0]
        if get_origin(inner) is Literal:
            return "a list, each " + _type_text(inner)
        return "a list of " + {int: "integers", float: "numbers", str: "strings"}[inner]
    return {float: "a finite number", int: "an integer", bool: "true or false",
            str: "a string", dict: "a mapping"}.get(tp, getattr(tp, "__name__", str(tp)))


def _convert(tp, value, md, path, errs: _Errors, source, text: bool):
    """Convert/validate one leaf value; returns (ok, value)."""
    origin = get_origin(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None or (text and value.strip().lower() in ("null", "none", "")):
            return True, None
        return _convert(args[0], value, md, path, errs, source, text)
    if origin is Literal:
        choices = get_args(tp)
        if isinstance(value, str) and value in choices:
            return True, value
        errs.add(path, value, "one of " + ", ".join(repr(c) for c in choices), source)
        return False, None
    if origin is tuple:
        inner = get_args(tp)[0]
        if text:
            value = [p.strip() for p in value.split(",") if p.strip()]
            item_text = True
        else:
            item_text = False
        if not isinstance(value, (list, tuple)):
            errs.add(path, value, _type_text(tp), source)
            return False, None
        if md.get("min_len") and len(value) < md["min_len"]:
            errs.add(path, value, f"{_type_text(tp)}, at least {md['min_len']}", source)
            return False, None
        out, ok = [], True
        for i, v in enumerate(value):
            good, cv = _convert(inner, v, md, f"{path}[{i}]", errs, source, item_text)
            ok &= good
            out.append(cv)
        if ok and len(set(out)) != len(out):
            errs.add(path, value, "no repeated entries", source)
            return False, None
        return ok, tuple(out)
    if tp is bool:
        if text and value.strip().lower() in _BOOL_TEXT:
            return True, _BOOL_TEXT[value.strip().lower()]
        if isinstance(value, bool):
            return True, value
        errs.add(path, value, "true or false", source)
        return False, None
    if tp is int:
        if text:
            try:
                value = int(value.strip(), 0)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, int):
            rng = _range_text(md, True)
            errs.add(path, value, "an integer" + (f" {rng}" if rng else ""), source)
            return False, None
        if not _in_range(value, md):
            errs.add(path, value, f"an integer {_range_text(md, True)}", source)
            return False, None
        return True, value
    if tp is float:
        orig = value
        if text:
            try:
                value = float(value.strip())
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            rng = _range_text(md)
            errs.add(path, value, "a finite number" + (f" {rng}" if rng else ""), source)
            return False, None
        value = float(value)
        if not math.isfinite(value):
            rng = _range_text(md)
            errs.add(path, orig, "a finite number" + (f" {rng}" if rng else ""), source)
            return False, None
        if not _in_range(value, md):
            errs.add(path, orig, f"a number {_range_text(md)}", source)
            return False, None
        return True, value
    if tp is str:
        if isinstance(value, str) and value != "" and "\0" not in value:
            return True, value
        errs.add(path, value, "a non-empty string", source)
        return False, None
    if tp is dict:
        if not isinstance(value, Mapping):
            errs.add(path, value, "a mapping of python-can Bus keyword arguments", source)
            return False, None
        ok = True
        for k, v in value.items():
            if not isinstance(k, str) or not k.isidentifier():
                errs.add(f"{path}.{k}", k, "a keyword-argument name", source)
                ok = False
            elif v is not None and not isinstance(v, (str, int, float, bool)):
                errs.add(f"{path}.{k}", v, "a scalar (string, number, bool or null)", source)
                ok = False
        return ok, dict(value)
    raise TypeError(f"config schema: unsupported type {tp!r} at {path}")  # programming error


def _build(cls, data, path: str, errs: _Errors, sources: dict, text_paths: set):
    """Build dataclass ``cls`` from mapping ``data`` (missing keys → defaults)."""
    prefix = path + "." if path else ""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        errs.add(path or "<top level>", data, f"a mapping of {cls.__name__} keys",
                 sources.get(path))
        return cls()
    hints = _hints(cls)
    by_key = {_yaml_key(cls, f.name): f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in by_key:
            errs.unknown(f"{prefix}{k}", data[k], list(by_key), sources.get(f"{prefix}{k}"))
    kwargs = {}
    for key, f in by_key.items():
        tp = hints[f.name]
        kpath = prefix + key
        if dataclasses.is_dataclass(tp):
            kwargs[f.name] = _build(tp, data.get(key), kpath, errs, sources, text_paths)
            continue
        if key not in data:
            continue
        ok, v = _convert(tp, data[key], f.metadata, kpath, errs, sources.get(kpath),
                         kpath in text_paths)
        if ok:
            kwargs[f.name] = v
    try:
        obj = cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - schema programming error
        raise ConfigError(f"{path}: {exc}") from None
    return obj


def _cross_checks(cfg: Config, errs: _Errors):
    for a, ax in cfg.axes.items():
        p = f"axes.{a}"
        if ax.mu_min > ax.mu_max:
            errs.add(f"{p}.mu_min", ax.mu_min, f"<= axes.{a}.mu_max ({ax.mu_max:g})")
        elif not (ax.mu_min <= ax.mu <= ax.mu_max):
            errs.add(f"{p}.mu", ax.mu, f"a number in [mu_min, mu_max] = "
                     f"[{ax.mu_min:g}, {ax.mu_max:g}]")
        if ax.error == "auto" and ax.algorithm != "sync":
            errs.add(f"{p}.error", ax.error, f"displacement or force with algorithm "
                     f"{ax.algorithm!r} (auto needs algorithm sync: its weight is the 1× correction)")
        nyq_h = cfg.fs / 2.0
        for h in ax.harmonics:
            if cfg.driver.kind == "sim" and h * cfg.driver.sim.rpm / 60.0 >= nyq_h:
                errs.add(f"{p}.harmonics", list(ax.harmonics),
                         f"harmonics below Nyquist: {h}× at {cfg.driver.sim.rpm:g} rpm is "
                         f"{h * cfg.driver.sim.rpm / 60.0:g} Hz >= fs/2 = {nyq_h:g} Hz")
    if cfg.safety.orbit_limit_m >= cfg.safety.displacement_limit_m:
        errs.add("safety.orbit_limit_m", cfg.safety.orbit_limit_m,
                 f"less than safety.displacement_limit_m ({cfg.safety.displacement_limit_m:g} m): "
                 "the orbit limit acts before the guard trips")
    if cfg.lms.identify_fmin_hz >= 0.49 * cfg.fs:
        errs.add("lms.identify_fmin_hz", cfg.lms.identify_fmin_hz,
                 f"a frequency below 0.49·fs = {0.49 * cfg.fs:g} Hz")
    taps = {cfg.axes[a].taps for a in AXES}
    if len(taps) > 1:
        t0 = cfg.axes["1x"].taps
        for a in AXES[1:]:
            if cfg.axes[a].taps != t0:
                errs.add(f"axes.{a}.taps", cfg.axes[a].taps,
                         f"the same taps on every axis (one FIR length for the bank; 1x has {t0})")
    fade = max(cfg.axes[a].fade_s for a in AXES)
    if cfg.safety.auto_reset.after_s < fade:
        errs.add("safety.auto_reset.after_s", cfg.safety.auto_reset.after_s,
                 f">= the longest axes.*.fade_s ({fade:g} s): the correction must have faded "
                 "out before an automatic reset")
    if cfg.safety.rpm_min >= cfg.safety.rpm_max:
        errs.add("safety.rpm_min", cfg.safety.rpm_min,
                 f"< safety.rpm_max ({cfg.safety.rpm_max:g})")
    if cfg.safety.sample_timeout_s < 1.0 / cfg.fs:
        errs.add("safety.sample_timeout_s", cfg.safety.sample_timeout_s,
                 f">= one sample period 1/fs = {1.0 / cfg.fs:g} s")
    n = cfg.telemetry.ring_records
    if n & (n - 1):
        errs.add("telemetry.ring_records", n, "a power of two (e.g. 8192)")
    if cfg.driver.kind == "can" and not cfg.driver.can.bus.get("interface"):
        errs.add("driver.can.bus.interface", cfg.driver.can.bus.get("interface"),
                 "a python-can interface name (socketcan, virtual, udp_multicast, pcan, ...)")
    if cfg.loop.affinity is not None and hasattr(os, "sched_getaffinity"):
        ncpu = os.cpu_count() or 1
        bad = [c for c in cfg.loop.affinity if c >= ncpu]
        if bad:
            errs.add("loop.affinity", list(cfg.loop.affinity),
                     f"CPU numbers below {ncpu} (this machine has CPUs 0..{ncpu - 1})")


def _set_path(raw: dict, parts: list[str], value, path: str, errs: _Errors, source: str):
    d = raw
    for i, p in enumerate(parts[:-1]):
        nxt = d.get(p)
        if nxt is None:
            nxt = {}
            d[p] = nxt
        elif not isinstance(nxt, dict):
            errs.add(".".join(parts[: i + 1]), nxt, "a mapping", source)
            return
        d = nxt
    d[parts[-1]] = value


def _expand_axes(raw: dict, errs: _Errors, inherited: set | None = None) -> dict:
    """``axes: {default: {...}, 1x: {...}}`` → one full mapping per axis.  ``inherited`` gets
    the (axis, key) pairs whose value came from ``default`` (errors name ``axes.default.KEY``,
    the key the user wrote)."""
    axes = raw.get("axes")
    if axes is None:
        return raw
    if not isinstance(axes, Mapping):
        errs.add("axes", axes, "a mapping with keys default, 1x, 1y, 2x, 2y")
        raw = dict(raw)
        raw.pop("axes")
        return raw
    axes = dict(axes)
    default = axes.pop("default", None) or {}
    if not isinstance(default, Mapping):
        errs.add("axes.default", default, "a mapping of axis keys")
        default = {}
    out = {}
    for k, v in axes.items():
        if k not in AXES:
            errs.unknown(f"axes.{k}", v, ("default",) + AXES)
            continue
        if v is None:
            v = {}
        if not isinstance(v, Mapping):
            errs.add(f"axes.{k}", v, "a mapping of axis keys")
            continue
        out[k] = {**default, **v}
    for a in AXES:
        out.setdefault(a, dict(default))
        if inherited is not None:
            inherited.update((a, key) for key in default if key not in (axes.get(a) or {}))
    raw = dict(raw)
    raw["axes"] = out
    return raw


def _normalise_mode(raw: dict):
    c = raw.get("control")
    if isinstance(c, dict) and isinstance(c.get("mode"), str):
        s = c["mode"].strip()
        try:
            c["mode"] = int(s, 8) if not s.lower().startswith("0o") else int(s, 0)
        except ValueError:
            pass  # left as a string: the validator names it


def build_config(raw: Mapping | None, overrides: list[_Override] = ()) -> Config:
    """Validate a raw mapping (the parsed YAML) plus overrides into a :class:`Config`.

    Overrides are applied in order, later ones winning (pass environment first, then the
    command line).  Raises :class:`ConfigError` listing every problem.  Not RT-safe.
    """
    errs = _Errors()
    import copy
    raw = copy.deepcopy(dict(raw or {})) if isinstance(raw, Mapping) or raw is None else raw
    if not isinstance(raw, dict):
        errs.add("<top level>", raw, "a mapping of top-level keys (fs, driver, loop, axes, ...)")
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(errs.items))
    inherited: set = set()
    raw = _expand_axes(raw, errs, inherited)
    sources: dict[str, str] = {}
    text_paths: set[str] = set()
    for ov in overrides:
        parts = ov.path.split(".")
        targets = [parts]
        if len(parts) >= 3 and parts[0] == "axes" and parts[1] == "all":
            targets = [["axes", a] + parts[2:] for a in AXES]
        for t in targets:
            if len(t) >= 3 and t[0] == "axes":
                inherited.discard((t[1], t[2]))     # this axis's value is the override's now
            p = ".".join(t)
            _set_path(raw, t, ov.value, p, errs, ov.source)
            sources[p] = ov.source
            if ov.text:
                text_paths.add(p)
            else:
                text_paths.discard(p)
    _normalise_mode(raw)
    cfg = _build(Config, raw, "", errs, sources, text_paths)
    # cross-key checks too, but none that involves a key already reported (it was defaulted)
    reported = {ln.split(":", 1)[0].split("[", 1)[0] for ln in errs.items}
    cross = _Errors()
    _cross_checks(cfg, cross)
    for ln in cross.items:
        path = ln.split(":", 1)[0]
        group = path.rsplit(".", 1)[0] if path.startswith("axes.") else path
        if not any(r == path or r.startswith(group + ".") for r in reported):
            errs.items.append(ln)
    if errs.items:
        raise ConfigError("invalid configuration:\n  "
                          + "\n  ".join(_name_defaults(errs.items, inherited)))
    return cfg


def _name_defaults(items: list[str], inherited: set) -> list[str]:
    """Errors about a value an axis took from ``axes.default`` are reported once, under
    ``axes.default.KEY`` (the key the user wrote), not once per axis; ``(for 1x, 2y)`` follows
    when the default applies to some axes only (the others give their own value)."""
    out: list[str | None] = []
    merged: dict[str, tuple[int, list[str]]] = {}
    for ln in items:
        path, sep, rest = ln.partition(":")
        parts = path.split(".")
        if sep and len(parts) >= 3 and parts[0] == "axes" and \
                (parts[1], parts[2].split("[", 1)[0]) in inherited:
            dpath = ".".join(["axes", "default"] + parts[2:])
            key = dpath + ":" + rest
            if key in merged:
                merged[key][1].append(parts[1])
            else:
                merged[key] = (len(out), [parts[1]])
                out.append(None)
            continue
        out.append(ln)
    for key, (i, axes) in merged.items():
        dpath, _, rest = key.partition(":")
        who = "" if len(axes) == len(AXES) else f" (for {', '.join(axes)})"
        out[i] = f"{dpath}{who}:{rest}"
    return [ln for ln in out if ln is not None]


def load_config(path: str | os.PathLike | None = None, overrides: list[_Override] = (),
                environ: Mapping[str, str] | None = None) -> Config:
    """Read ``path`` (YAML, safe-loaded; None = defaults only), apply the environment
    (:data:`ENV_VARS`) and then ``overrides`` (the command line), validate, return the frozen
    :class:`Config`.  Raises :class:`ConfigError` naming every bad key.  Not RT-safe."""
    raw: Any = {}
    if path is not None:
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
            dups = duplicate_keys(text)
            if dups:
                raise ConfigError(f"config file {os.fspath(path)!r}: "
                                  + ("; ".join(dups) if len(dups) == 1
                                     else "\n  " + "\n  ".join(dups)))
            raw = yaml.safe_load(text)
        except FileNotFoundError:
            raise ConfigError(f"config file {os.fspath(path)!r}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {os.fspath(path)!r}: cannot read: {exc}") from None
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            raise ConfigError(f"config file {os.fspath(path)!r}: not valid YAML{where}: "
                              f"{getattr(exc, 'problem', exc)}") from None
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise ConfigError(f"config file {os.fspath(path)!r}: top level: got {_fmt(raw)}; "
                              "expected a mapping of keys (fs, driver, loop, axes, ...)")
    return build_config(raw, list(env_overrides(environ)) + list(overrides))


def duplicate_keys(text: str) -> list[str]:
    """Keys given twice in one YAML mapping, which ``yaml.safe_load`` would let pass (the last
    wins): ``"duplicate key axes.1x.mu at line 9 (first at line 4) ..."`` for each.  The text is
    composed (parsed into nodes, nothing constructed); a YAML syntax error is left for the
    loader to report."""
    try:
        loader = yaml.SafeLoader(text)
        try:
            root = loader.get_single_node()
        finally:
            loader.dispose()
    except yaml.YAMLError:
        return []
    out: list[str] = []
    seen_nodes: set[int] = set()

    def walk(node, path: str) -> None:
        if node is None or id(node) in seen_nodes:
            return
        seen_nodes.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first: dict[str, int] = {}
            for knode, vnode in node.value:
                if not isinstance(knode, yaml.ScalarNode):
                    continue
                key = knode.value
                if key == "<<":                 # a merge key: its mappings are walked alone
                    walk(vnode, path)
                    continue
                kpath = f"{path}.{key}" if path else key
                line = knode.start_mark.line + 1
                if key in first:
                    out.append(f"duplicate key {kpath} at line {line} (first at line "
                               f"{first[key]}); expected each key once in a mapping (YAML "
                               "would keep the last one silently)")
                else:
                    first[key] = line
                walk(vnode, kpath)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                walk(item, f"{path}[{i}]")

    walk(root, "")
    return out


def default_socket_path(environ: Mapping[str, str] | None = None) -> str:
    """The control socket when ``control.socket`` is null: ``$RUNTIME_DIRECTORY/control.sock``
    (systemd ``RuntimeDirectory=ambd`` → ``/run/ambd/control.sock``), else
    ``$XDG_RUNTIME_DIR/ambd/control.sock``, else ``/tmp/ambd-$UID/control.sock``."""
    env = os.environ if environ is None else environ
    rd = env.get("RUNTIME_DIRECTORY")
    if rd:
        return os.path.join(rd.split(":")[0], "control.sock")
    xdg = env.get("XDG_RUNTIME_DIR")
    if xdg:
        return os.path.join(xdg, "ambd", "control.sock")
    return f"/tmp/ambd-{os.getuid()}/control.sock"


def default_state_dir(environ: Mapping[str, str] | None = None) -> str:
    """The daemon's persistent state directory: ``$STATE_DIRECTORY`` (systemd
    ``StateDirectory=ambd`` → ``/var/lib/ambd``; the first entry when it lists several), else
    ``$XDG_STATE_HOME/ambd``, else ``~/.local/state/ambd``."""
    env = os.environ if environ is None else environ
    sd = env.get("STATE_DIRECTORY")
    if sd:
        return sd.split(":")[0]
    xdg = env.get("XDG_STATE_HOME")
    if xdg:
        return os.path.join(xdg, "ambd")
    home = env.get("HOME") or os.path.expanduser("~")
    return os.path.join(home, ".local", "state", "ambd")


# ------------------------------------------------------------------------------------------
# reference documentation (docs/config.md is generated from this)
# ------------------------------------------------------------------------------------------

def _default_text(f, tp) -> str:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        v = f.default_factory()
    else:
        v = f.default
    if dataclasses.is_dataclass(v):
        return ""
    if f.name == "mode" and tp is int:
        return f"`0o{v:o}`"
    if isinstance(v, tuple):
        v = list(v)
    return "`" + yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip() + "`"


def _rows(cls, prefix: str):
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = _yaml_key(cls, f.name)
        path = prefix + key
        if dataclasses.is_dataclass(tp):
            if cls is AxesConfig:
                continue
            yield from _rows(tp, path + ".")
            continue
        md = f.metadata
        integer = tp is int or (get_origin(tp) is tuple and get_args(tp)[0] is int)
        rng = _range_text(md, integer) if (md.get("lo") is not None or md.get("hi") is not None) \
            else ""
        yield path, _type_text(tp), _default_text(f, tp), rng, md.get("doc", "")


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_reference() -> str:
    """The key table of ``docs/config.md`` (generated; a test keeps the page in step)."""
    lines = ["| key | type | default | range | meaning |", "| --- | --- | --- | --- | --- |"]
    for path, tp, dflt, rng, doc in _rows(Config, ""):
        lines.append(f"| `{path}` | {tp} | {dflt} | {rng} | {_cell(doc)} |")
    for path, tp, dflt, rng, doc in _rows(AxisConfig, "axes.<axis>."):
        lines.append(f"| `{path}` | {tp} | {dflt} | {rng} | {_cell(doc)} |")
    env = ["| variable | key |", "| --- | --- |"]
    env += [f"| `{k}` | `{v}` |" for k, v in ENV_VARS.items()]
    return "\n".join(lines) + "\n\n" + "\n".join(env) + "\n"


def _main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m daemon.config",
                                 description="check an ambd config file or print the reference")
    ap.add_argument("file", nargs="?", help="config file to validate")
    ap.add_argument("--markdown", action="store_true", help="print the key reference table")
    args = ap.parse_args(argv)
    if args.markdown:
        sys.stdout.write(markdown_reference())
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    yaml.safe_dump(cfg.to_dict(), sys.stdout, sort_keys=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
