"""The ``ambd`` configuration's schema: typed, frozen dataclasses, one per section.

Owns every key of the file except the driver sections' (``daemon.config_driver``: those are
the drivers' own constructor keywords): its type, default, allowed range and documentation
(:func:`opt`), the environment variables (:data:`ENV_VARS`) and the plain-dict form
(:meth:`Config.to_dict`).  ``daemon.config`` validates a file into these; ``daemon.config_doc``
prints them as docs/config.md.  Imports ``daemon.config_driver`` and the standard library.
Nothing here is RT-safe; the hard loop receives the finished, frozen :class:`Config` once.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from daemon.config_driver import DriverConfig, default_driver_config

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
    converge_s: float = opt(0.2, "`sync`: the time to 20 dB to schedule μ for over speed, s (the "
                            "path table picks μ and the per-axis or plane form; `mu` and the "
                            "bank's mimo are then not used; it also arms the mass-shed "
                            "detector); 0 = raw `mu`. An axis whose file gives `mu` and no "
                            "`converge_s` runs raw `mu`, and `ambctl set mu` switches the axes "
                            "it sets to raw `mu` (docs/lms.md, \"Convergence schedule\").",
                            lo=0.0, hi=60.0)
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
    driver: DriverConfig = opt(factory=default_driver_config, doc="Driver and transport.")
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
        """Keyword arguments for ``drivers.open_driver(self.driver.kind, **kwargs)``: the
        ``driver.<kind>`` keys as they are, and ``fs`` when the driver takes one."""
        return self.driver.kwargs(self.fs)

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
    if isinstance(obj, DriverConfig):
        return obj.to_plain()
    if dataclasses.is_dataclass(obj):
        return {_yaml_key(type(obj), f.name): _to_plain(getattr(obj, f.name))
                for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(x) for x in obj]
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    return obj


#: Environment variables read by :func:`load_config` (``AMBD_CONFIG`` names the file itself and
#: is read by ``ambd``'s command line).  Each maps to one key path.
ENV_VARS: dict[str, str] = {
    "AMBD_DRIVER": "driver.kind",
    "AMBD_FS": "fs",
    "AMBD_SIM_RPM": "driver.sim.rpm",
    "AMBD_SIM_MODE": "driver.sim.mode",
    "AMBD_SERIAL_URL": "driver.serial.url",
    "AMBD_CAN_INTERFACE": "driver.can.interface",
    "AMBD_CAN_CHANNEL": "driver.can.channel",
    "AMBD_LOOP_PRIORITY": "loop.priority",
    "AMBD_LOOP_AFFINITY": "loop.affinity",
    "AMBD_LOOP_CLOCKING": "loop.clocking",
    "AMBD_SOCKET": "control.socket",
    "AMBD_SOCKET_GROUP": "control.group",
    "AMBD_RECORD_DIR": "telemetry.record_dir",
    "AMBD_LOG_FORMAT": "logging.format",
    "AMBD_LOG_LEVEL": "logging.level",
}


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
