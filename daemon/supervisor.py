"""The ``ambd`` supervisor: owns the config, the hard-loop process, the shared memory, the
control API (``docs/architecture.md``), telemetry fan-out, recording, systemd notification and
signals.

Threads (all in the supervisor process, never in the hard loop):

* the main thread: start-up, signals (SIGTERM/SIGINT → fade and stop; SIGHUP → reload), and
  timed actions (``--enable-at``, ``--seconds``);
* the monitor (every 5 ms): drains the telemetry ring (subscribers, recorder, the runout
  history), watches the loop's heartbeat (a loop that stops ticking is noticed within
  ``loop.stall_ms``), feeds the systemd watchdog only while the loop ticks, writes the
  loop's events to the log — rate-limited, one summary line per second at most — and resets
  axes whose latched fault ``safety.auto_reset`` lists, within its bounds;
* the control server's threads (``daemon/control.py``) calling the ControlAPI methods below.

Changes (set/enable/disable/reset) are serialised by one lock, validated against the configured
ranges, published whole through the seqlock parameter block and acknowledged only once the loop
has run a tick with them.  Nothing here is RT-safe; none of it runs in the hard loop.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import platform
import queue
import signal
import threading
import time
from typing import Any, get_type_hints

import numpy as np
import structlog

from daemon import recorder as R
from daemon import shm
from daemon.config import AXES, AxisConfig, Config, ConfigError, _convert, _Errors, \
    default_socket_path, load_config
from daemon.errors import ControlError
from daemon.logsetup import RateLimiter
from daemon.loop import N_AXES, loop_main, param_layout
from cliutil.args import package_version
from recfile import RecordExists

try:  # written by the service engineer; the daemon runs without it
    from daemon import notify as _notify
except Exception:  # pragma: no cover - missing module
    _notify = None

log = structlog.get_logger("ambd")

VERSION = package_version()     # pyproject.toml, through the installed package metadata
RUNOUT_WINDOW_S = 0.2

#: settable key -> AxisConfig field (aliases as the control protocol names them)
SETTABLE = {
    "mu": "mu", "leakage": "leakage", "leak": "leakage", "clamp": "clamp_v", "clamp_v": "clamp_v",
    "slew": "slew_v_per_s", "slew_v_per_s": "slew_v_per_s", "fade_s": "fade_s", "fade": "fade_s",
    "reference": "reference", "harmonics": "harmonics", "error": "error",
    "algorithm": "algorithm", "normalized": "normalized", "normalised": "normalized",
    "converge_s": "converge_s",
}
#: keys that need a restart (they size the loop's memory or pick its hardware)
RESTART_KEYS = ("fs", "driver", "loop", "telemetry.ring_records", "telemetry.decimation",
                "control", "axes.taps")


def _why_not_settable(key) -> str:
    """What to do instead for a key ``set`` does not take live ('' for an unknown key)."""
    if not isinstance(key, str):
        return ""
    k = key.removeprefix("axes.").split(".")[-1] if key.startswith("axes.") else key
    if k == "taps" or any(key == r or key.startswith(r + ".") for r in RESTART_KEYS):
        where = f"axes.<axis>.{k}" if k == "taps" else key
        return (f": it is fixed while ambd runs (it sizes the loop's memory or picks its "
                f"hardware); change {where} in the config file and restart ambd "
                "(systemctl restart ambd)")
    if k in ("mu_min", "mu_max"):
        return (f": the range a live set may choose comes from the config; change "
                f"axes.<axis>.{k} in the file and reload (systemctl reload ambd, or SIGHUP)")
    if k == "enabled":
        return ": use enable / disable"
    return ""


def _axes_arg(axes) -> list[str]:
    if axes is None or axes == "all":
        return list(AXES)
    if isinstance(axes, str):
        axes = [axes]
    out = []
    for a in axes:
        if a == "all":
            return list(AXES)
        if a not in AXES:
            raise ControlError(f"unknown axis {a!r}; expected one of 1x, 1y, 2x, 2y or all")
        if a not in out:
            out.append(a)
    if not out:
        raise ControlError("no axes given; expected one or more of 1x, 1y, 2x, 2y or all")
    return out


def settings_block(cfg: Config, axes_cfg: dict[str, AxisConfig], enabled: dict[str, bool]):
    """The bank settings block [4, N_SETTINGS] for these axis configs (allocates)."""
    from lms_core import bank as B
    s = np.empty((N_AXES, B.N_SETTINGS))
    s[:] = B.DEFAULT_SETTINGS
    for i, a in enumerate(AXES):
        ax = axes_cfg[a]
        s[i, B.SET_ENABLE] = 1.0 if enabled[a] else 0.0
        s[i, B.SET_ALGORITHM] = B.ALGORITHM_NAMES.index(ax.algorithm)
        s[i, B.SET_MU] = ax.mu
        s[i, B.SET_CONVERGE_S] = ax.converge_s
        s[i, B.SET_LEAK] = ax.leakage
        s[i, B.SET_NORMALISE] = 1.0 if ax.normalized else 0.0
        s[i, B.SET_CLAMP_V] = ax.clamp_v
        s[i, B.SET_SLEW_V_PER_S] = ax.slew_v_per_s
        s[i, B.SET_REFERENCE] = B.REFERENCE_NAMES.index(ax.reference)
        s[i, B.SET_HARMONICS] = float(sum(1 << (h - 1) for h in ax.harmonics))
        s[i, B.SET_ERROR] = B.ERROR_NAMES.index(ax.error)
        s[i, B.SET_FADE_S] = ax.fade_s
        s[i, B.SET_GROWTH_LIMIT] = cfg.safety.error_growth_limit
        s[i, B.SET_WEIGHT_LIMIT] = cfg.safety.weight_limit
        s[i, B.SET_SAT_FAULT_S] = cfg.safety.saturation_fault_s
        if hasattr(B, "SET_DISP_LIMIT_V"):
            x = cfg.safety.displacement_limit_m      # eq. 7: V = lin·X + cubic·X³
            s[i, B.SET_DISP_LIMIT_V] = cfg.sensor.lin_v_per_m * x + cfg.sensor.cubic_v_per_m3 * x ** 3
        x = cfg.safety.orbit_limit_m
        s[i, B.SET_ORBIT_LIMIT_V] = cfg.sensor.lin_v_per_m * x + cfg.sensor.cubic_v_per_m3 * x ** 3
    problems = B.validate_settings(s)
    if problems:  # the config validator should make this impossible
        raise ConfigError("settings rejected by the bank: " + "; ".join(problems))
    return s


def _runs(ok: np.ndarray, carry: int) -> tuple[np.ndarray, int]:
    """Length of the run of True ending at each row of ``ok`` (a run ``carry`` rows long was
    going on before the first row); returns (runs, the run at the last row)."""
    n = len(ok)
    if n == 0:
        return np.zeros(0, dtype=np.int64), carry
    idx = np.arange(1, n + 1)
    last_false = np.maximum.accumulate(np.where(ok, 0, idx))
    run = idx - last_false
    run = np.where(last_false == 0, run + carry, run)
    return run, int(run[-1])


def _finite_round(v, nd: int = 3):
    """JSON-safe: a rounded float, or None for NaN/inf (headroom of a non-sync axis)."""
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


class StopRequested(RuntimeError):
    """A stop signal arrived while the daemon was starting."""


class Subscription:
    """A decimated telemetry stream: ``get(timeout) -> dict | None``; ``close()``.

    The supervisor's monitor puts messages; a full queue drops the oldest (counted)."""

    def __init__(self, sup: "Supervisor", rate_hz: float, maxsize: int = 256):
        self._sup = sup
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.next_t = 0.0
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.closed = False

    def put(self, msg: dict) -> None:
        try:
            self.q.put_nowait(msg)
        except queue.Full:
            try:
                self.q.get_nowait()
            except queue.Empty:
                pass
            self.dropped += 1
            try:
                self.q.put_nowait(msg)
            except queue.Full:
                pass

    def get(self, timeout: float | None = None) -> dict | None:
        if self.closed:
            raise ControlError("subscription ended: the daemon is stopping")
        try:
            return self.q.get(timeout=timeout) if timeout else self.q.get_nowait()
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed = True
        self._sup._unsubscribe(self)


#: _History columns: tick, t, sensor V ×4, angle, correction V ×4, tach state, loop flags
H_TICK, H_T, H_SENSOR, H_ANGLE, H_CORR, H_TACH, H_FLAGS, H_LEN = 0, 1, 2, 6, 7, 11, 12, 13


class _History:
    """The last few seconds of records (``H_*`` columns) for the runout figures."""

    def __init__(self, n: int):
        self.buf = np.zeros((n, H_LEN))
        self.n = n
        self.w = 0

    def add(self, rows: np.ndarray) -> None:
        m = len(rows)
        if m >= self.n:
            rows = rows[-self.n:]
            m = self.n
        i = self.w % self.n
        first = min(m, self.n - i)
        self.buf[i:i + first] = rows[:first]
        if first < m:
            self.buf[:m - first] = rows[first:]
        self.w += m

    def last(self, k: int) -> np.ndarray:
        k = min(k, self.w, self.n)
        idx = (np.arange(self.w - k, self.w)) % self.n
        return self.buf[idx].copy()

    def before(self, tick: int, k: int) -> np.ndarray | None:
        """The last ``k`` records (at most) of ticks before ``tick``, or None while no record of
        ``tick`` or later has arrived yet (the drain is behind the loop)."""
        rows = self.last(self.n)
        if not len(rows) or rows[-1, H_TICK] < tick:
            return None
        return rows[rows[:, H_TICK] < tick][-k:]


class Supervisor:
    """Start with :meth:`start`, run with :meth:`run`, stop with :meth:`shutdown`.

    Implements the ControlAPI of ``docs/architecture.md``.  ``config_path`` and ``overrides``
    are kept for SIGHUP reloads (the same command-line overrides apply again)."""

    def __init__(self, cfg: Config, config_path: str | None = None, overrides=(),
                 socket_path: str | None = None, serve_control: bool = True,
                 driver_factory: str | None = None):
        self.cfg = cfg
        self.config_path = config_path
        self.overrides = list(overrides)
        self.socket_path = socket_path or cfg.control.socket or default_socket_path()
        self.serve_control = serve_control
        self.driver_factory = driver_factory     # "module:callable" instead of open_driver (tests)
        self.state = "starting"
        self._lock = threading.RLock()          # serialises changes
        self._axes = {a: cfg.axes[a] for a in AXES}
        self._enabled = {a: cfg.axes[a].enabled for a in AXES}
        self._reset_counts = np.zeros(N_AXES)
        # automatic recovery (safety.auto_reset): per axis, the tick and name of the fault now
        # in the records, the ticks of the automatic resets (sliding window), the tick of the
        # last one, whether the budget ran out for the latch now held
        self._fault_tick = {a: 0 for a in AXES}
        self._fault_code = {a: 0 for a in AXES}
        self.reconverge_events = {a: 0 for a in AXES}   # entries into state "reconverging"
        self._state_prev = np.zeros(N_AXES)
        self._ar_ticks: dict[str, list[int]] = {a: [] for a in AXES}
        self._ar_total = {a: 0 for a in AXES}
        self._ar_reset_tick = {a: -1 for a in AXES}
        self._ar_exhausted: dict[str, int | None] = {a: None for a in AXES}   # its latch tick
        self._ar_last: dict[str, dict | None] = {a: None for a in AXES}
        # attenuation_db's reference: the settled 1× runout with no correction (see
        # _track_open_loop); NaN until one was measured (or estimated from the path model)
        self._baseline_v = {a: math.nan for a in AXES}
        self._baseline_src: dict[str, str | None] = {a: None for a in AXES}
        self._lock_run = 0
        self._open_run = 0
        self._path_model = None
        self._before: dict[str, np.ndarray] = {}
        self._before_at: dict[str, int] = {}    # axis -> enable tick whose window is awaited
        self._proc = None
        self._conn = None
        self._server = None
        self._stop_evt = threading.Event()
        self._reload_evt = threading.Event()
        self._monitor = None
        self._monitor_stop = threading.Event()
        self._subs: list[Subscription] = []
        self._subs_lock = threading.Lock()
        self._recorder = None
        self._rec_lock = threading.Lock()
        self._last = np.zeros(shm.REC_LEN)
        self._have_last = False
        self._hist = _History(max(1024, int(cfg.fs * 2.0)))
        self._stalled = False
        self._loop_failed = None
        self.exit_code = 0
        self._limiter = RateLimiter(1.0)
        self._prev_counts: dict[str, int] = {}
        self._ready_t = None
        self._feeder = None
        self._final = None
        self.ring = None
        self.status_blk = None
        self.params = None
        self._lost_telemetry = 0
        from lms_core import bank as B
        self._B = B
        self._roff, self._plen = param_layout(B.N_SETTINGS)
        # secondary-path identification (daemon/identify.py)
        self._ident_blk = None
        self._ident_busy = threading.Lock()     # one identification at a time
        self._identifying = False
        self._ident_phase: str | None = None    # status.identify: fading/probing/fitting/loading
        self._loop_cfg = cfg                     # the config the loop (and its probe) runs with
        self.path_file = None                    # the table the bank runs with (None: shipped)
        self._path_mismatch = None               # why the LMS may not be enabled (path fs)
        self.host_probe = None                   # the loop's start-up host latency probe

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Create the shared memory, start the loop process, wait until it ticks, start the
        control server, then tell systemd READY=1.  Raises RuntimeError with the loop's reason
        when it cannot start."""
        cfg = self.cfg
        self._notify("status", f"starting: {cfg.driver.kind} driver, compiling kernels")
        self.status_blk = shm.LoopStatus()
        self.ring = shm.TelemetryRing(cfg.telemetry.ring_records)
        self.params = shm.ParamBlock(self._plen)
        self._publish(wait=False)
        names = {"status": self.status_blk.name, "ring": self.ring.name,
                 "ring_records": cfg.telemetry.ring_records, "params": self.params.name,
                 "params_len": self._plen, "driver_factory": self.driver_factory}
        names.update(self._ident_setup(cfg))
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        self._conn = parent
        self._proc = ctx.Process(target=_loop_entry, args=(cfg, names, child), name="ambd-loop",
                                 daemon=True)
        self._proc.start()
        child.close()
        log.info("loop_starting", pid=self._proc.pid, driver=cfg.driver.kind, fs=cfg.fs,
                 clocking=cfg.loop.clocking)
        deadline = time.monotonic() + cfg.loop.ready_timeout_s
        msg = None
        while time.monotonic() < deadline:
            if self._stop_evt.is_set():
                self._kill_loop()
                raise StopRequested("stopped by a signal during start-up")
            if parent.poll(0.1):
                try:
                    msg = parent.recv()
                except EOFError:
                    msg = ("error", f"loop process exited (code {self._proc.exitcode}) before "
                                    "it was ready", "")
                break
            if not self._proc.is_alive():
                msg = ("error", f"loop process exited (code {self._proc.exitcode}) before it was "
                                "ready", "")
                break
        if msg is None:
            self._kill_loop()
            raise RuntimeError(f"the loop did not become ready within {cfg.loop.ready_timeout_s:g} "
                               "s (loop.ready_timeout_s)")
        if msg[0] != "ready":
            self._kill_loop()
            log.error("loop_failed", reason=msg[1], traceback=msg[2] if len(msg) > 2 else None)
            raise RuntimeError(f"the loop could not start: {msg[1]}")
        info = msg[1]
        for w in info.get("warnings", []):
            log.warning("loop_rt", message=w)
        host = info.get("host")
        self.host_probe = host
        if host:
            # a horizon shorter than the host's p99.9 wake-up latency: the board will run its
            # continuation (or fade) in the stalls it cannot bridge
            (log.info if host.get("covers") else log.warning)(
                "host_latency", message=host.get("message"), latency_us=host.get("latency_us"),
                horizon_ms=host.get("horizon_ms"), seconds=host.get("seconds"))
        # ticking?
        end = time.monotonic() + 5.0
        while self.status_blk.get(shm.S_TICKS) < 10:
            if time.monotonic() > end or not self._proc.is_alive():
                self._kill_loop()
                raise RuntimeError("the loop opened the driver but is not receiving samples "
                                   f"(state {self.status_blk.state}; no sample within 5 s)")
            time.sleep(0.005)
        self._ready_t = time.monotonic()
        log.info("loop_ready", pid=info["pid"], policy=info["policy"], priority=info["priority"],
                 rt_flags=info["rt_flags"])
        if self.serve_control:
            self._start_control()
        if _notify is not None and hasattr(_notify, "WatchdogFeeder"):
            try:
                self._feeder = _notify.WatchdogFeeder()
            except Exception as exc:  # noqa: BLE001
                log.warning("watchdog_feeder_unavailable", reason=str(exc))
        self._monitor = threading.Thread(target=self._monitor_main, name="ambd-monitor",
                                         daemon=True)
        self._monitor.start()
        self.state = "running"
        self._notify("ready", status=self._status_line())
        log.info("ready", socket=self.socket_path if self._server else None)

    def _start_control(self) -> None:
        try:
            from daemon.control import ControlServer
        except ImportError as exc:
            log.warning("control_socket_unavailable", reason=str(exc))
            return
        c = self.cfg.control
        self._server = ControlServer(self, self.socket_path, c.mode, c.group)
        self._server.start()
        log.info("control socket listening", path=self.socket_path)

    def run(self, seconds: float | None = None, enable_at: float | None = None,
            enable_axes=None) -> int:
        """Main-thread loop: signals, reloads and timed actions until stopped.  Returns the
        exit code (0 after a normal stop)."""
        self._install_signals()
        t0 = self._ready_t or time.monotonic()
        enabled_done = enable_at is None
        while not self._stop_evt.is_set():
            now = time.monotonic() - t0
            if not enabled_done and now >= enable_at:
                enabled_done = True
                try:
                    self.enable(enable_axes, {"uid": os.getuid(), "pid": os.getpid(),
                                              "gid": os.getgid(), "via": "--enable-at"})
                except ControlError as exc:
                    log.error("enable_at_failed", reason=str(exc))
            if seconds is not None and now >= seconds:
                log.info("run_time_elapsed", seconds=seconds)
                break
            if self._reload_evt.is_set():
                self._reload_evt.clear()
                self.reload()
            if self._loop_failed:
                self.exit_code = 1
                break
            wait = 0.05
            if not enabled_done:
                wait = min(wait, max(0.0, enable_at - now))
            if seconds is not None:
                wait = min(wait, max(0.0, seconds - now))
            self._stop_evt.wait(wait)
        if self._loop_failed:
            log.error("loop_failed_exit", reason=self._loop_failed, exit_code=1)
            self.exit_code = 1          # a dead loop is a failure: Restart=on-failure acts
        self.shutdown()
        return self.exit_code

    def install_signals(self) -> None:
        """SIGTERM/SIGINT → stop (fade first), SIGHUP → reload.  Call before :meth:`start` so a
        signal during start-up is handled too."""
        self._install_signals()

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        signal.signal(signal.SIGTERM, lambda *_: self._stop_evt.set())
        signal.signal(signal.SIGINT, lambda *_: self._stop_evt.set())
        signal.signal(signal.SIGHUP, lambda *_: self._reload_evt.set())

    def request_stop(self) -> None:
        self._stop_evt.set()

    def shutdown(self) -> None:
        """Fade the corrections to zero, stop the loop, close the driver (in the loop), stop
        the control server, free the shared memory.  Bounded by safety.shutdown_timeout_s."""
        if self.state in ("stopped",):
            return
        t_end = time.monotonic() + self.cfg.safety.shutdown_timeout_s
        if self._proc is not None and self.ring is not None:
            try:
                self._drain()
                self._final = self.summary()     # the figures as they were, before the fade
            except Exception as exc:  # noqa: BLE001
                log.warning("summary_failed", reason=str(exc))
        self.state = "stopping"
        self._notify("stopping", status="stopping: fading corrections to zero")
        log.info("stopping")
        alive = self._proc is not None and self._proc.is_alive()
        if alive and any(self._enabled.values()) and not self._loop_failed:
            try:
                with self._lock:
                    for a in AXES:
                        self._enabled[a] = False
                    self._publish(timeout=max(0.05, min(1.0, t_end - time.monotonic())))
                fade = max(ax.fade_s for ax in self._axes.values())
                time.sleep(min(fade + 5.0 / self.cfg.fs, max(0.0, t_end - time.monotonic())))
            except ControlError as exc:
                log.warning("fade_out_incomplete", reason=str(exc))
        if self._server is not None:
            try:
                self._server.stop()
            except Exception as exc:  # noqa: BLE001
                log.warning("control_stop_failed", reason=str(exc))
        self._monitor_stop.set()
        if self._monitor is not None:
            self._monitor.join(1.0)
        self._drain()              # the last records (summary, recorder)
        with self._rec_lock:
            if self._recorder is not None:
                self._recorder.finish(R.ENDED_SHUTDOWN)
        self._stop_loop(t_end)
        for sub in list(self._subs):
            sub.closed = True
        self.state = "stopped"
        log.info("stopped", exit_code=self.exit_code)

    def _stop_loop(self, t_end: float) -> None:
        if self._proc is None:
            return
        try:
            self.status_blk.ints[shm.S_STOP] = 1
        except Exception:
            pass
        self._proc.join(max(0.1, t_end - time.monotonic()))
        if self._proc.is_alive():
            log.error("loop_did_not_stop", action="terminate")
            self._kill_loop()

    def _kill_loop(self) -> None:
        if self._proc is None:
            return
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)

    def close(self) -> None:
        """Free the shared memory (after shutdown)."""
        import gc
        self._monitor_stop.set()
        if self._monitor is not None:
            self._monitor.join(2.0)
        gc.collect()
        for blk in ("params", "ring", "status_blk", "_ident_blk"):
            b = getattr(self, blk, None)
            if b is not None:
                b.close()
                b.unlink()
                setattr(self, blk, None)

    # ------------------------------------------------------------------ reload
    def reload(self) -> bool:
        """SIGHUP: re-read and validate the config file; refuse a bad one (logged with the
        reason), keep the running one.  Keys that size or pick the loop's resources need a
        restart and are refused too.  Returns True when applied."""
        self._notify("reloading", status="reloading configuration")
        try:
            new = load_config(self.config_path, self.overrides)
        except ConfigError as exc:
            log.error("reload_refused", reason=str(exc), kept="running configuration")
            self._notify("ready", status=self._status_line())
            return False
        changed = self._restart_only_changes(self.cfg, new)
        if self._identifying:
            changed = ["(an identification is running; reload when it is done)"]
        if changed:
            log.error("reload_refused", reason="these keys need a restart: " + ", ".join(changed),
                      kept="running configuration")
            self._notify("ready", status=self._status_line())
            return False
        try:
            with self._lock:
                old_axes, old_en = dict(self._axes), dict(self._enabled)
                self._axes = {a: new.axes[a] for a in AXES}
                self._enabled = {a: new.axes[a].enabled or self._enabled[a] for a in AXES}
                self.cfg = new
                try:
                    self._publish()
                except ControlError:
                    self._axes, self._enabled = old_axes, old_en
                    raise
        except ControlError as exc:
            log.error("reload_refused", reason=str(exc), kept="running configuration")
            return False
        try:
            from daemon import logsetup
            logsetup.configure(new.logging.format, new.logging.level)
        except Exception as exc:  # noqa: BLE001 - the reload stands; say why logging did not follow
            log.warning("logging_reconfigure_failed", reason=f"{type(exc).__name__}: {exc}",
                        kept="previous logging set-up")
        log.info("reloaded", path=self.config_path)
        self._notify("ready", status=self._status_line())
        return True

    @staticmethod
    def _restart_only_changes(old: Config, new: Config) -> list[str]:
        out = []
        for k in ("fs", "driver", "loop", "control", "lms"):
            if getattr(old, k) != getattr(new, k):
                out.append(k)
        if old.telemetry.ring_records != new.telemetry.ring_records:
            out.append("telemetry.ring_records")
        if old.telemetry.decimation != new.telemetry.decimation:
            out.append("telemetry.decimation")
        if old.axes["1x"].taps != new.axes["1x"].taps:
            out.append("axes.*.taps")
        if (old.safety.rpm_min, old.safety.rpm_max, old.safety.tach_loss_periods,
                old.safety.sample_timeout_s) != (new.safety.rpm_min, new.safety.rpm_max,
                                                 new.safety.tach_loss_periods,
                                                 new.safety.sample_timeout_s):
            out.append("safety (tach limits / sample timeout)")
        return out

    # ------------------------------------------------------------------ parameter path
    def _publish(self, wait: bool = True, timeout: float = 1.0) -> None:
        """Build and publish the whole parameter block; with ``wait``, return only once the loop
        runs with it.  Caller holds ``_lock`` (or is the start-up)."""
        s = settings_block(self.cfg, self._axes, self._enabled)
        vec = np.zeros(self._plen)
        vec[:self._roff] = s.ravel()
        vec[self._roff:self._roff + N_AXES] = self._reset_counts
        try:
            self.params.publish(vec, wait_ack=wait, timeout=timeout)
        except TimeoutError as exc:
            raise ControlError(f"the loop did not take the change: {exc}") from None

    def _peer_fields(self, peer) -> dict:
        peer = peer or {}
        return {"peer_uid": peer.get("uid"), "peer_pid": peer.get("pid")}

    # ------------------------------------------------------------------ ControlAPI
    def status(self) -> dict:
        """The documented status object (issue 5 / docs/operating.md)."""
        B = self._B
        st = self.status_blk
        rec = self._last if self._have_last else None
        axes = {}
        for i, a in enumerate(AXES):
            ax = self._axes[a]
            if rec is not None:
                code = int(rec[shm.R_STATE + i])
                fcode = int(rec[shm.R_FAULT + i])
                runout_um = self._v_to_um(rec[shm.R_RUNOUT + i])
                corr = float(rec[shm.R_CORR + i])
                wn = float(rec[shm.R_WNORM + i])
                mcode = int(rec[shm.R_MODE + i])
                head = _finite_round(rec[shm.R_HEADROOM + i])
                omarg = _finite_round(rec[shm.R_ORBIT_MARGIN + i])
            else:
                code, fcode, runout_um, corr, wn = 0, 0, None, 0.0, 0.0
                mcode, head, omarg = 0, None, None
            base = self._baseline_v[a]
            att = None
            if self._enabled[a] and rec is not None and base == base and base > 0:
                now_v = float(rec[shm.R_RUNOUT + i])
                if now_v > 0:
                    att = round(20 * math.log10(base / now_v), 2)
            ref = None
            if base == base and base > 0:
                ref = {"runout_um": round(self._v_to_um(base), 3),
                       "source": self._baseline_src[a]}
            axes[a] = {
                "enabled": bool(self._enabled[a]),
                "algorithm": ax.algorithm,
                "mu": ax.mu,
                "state": B.STATE_NAMES[code] if 0 <= code < len(B.STATE_NAMES) else str(code),
                "fault": B.FAULT_NAMES[fcode] if 0 <= fcode < len(B.FAULT_NAMES) else fcode,
                "runout_um": None if runout_um is None else round(runout_um, 3),
                "attenuation_db": att,
                "attenuation_ref": ref,
                "correction_v": round(corr, 5),
                "weight_norm": round(wn, 5),
                "error": ax.error,
                "mode": B.MODE_NAMES[mcode] if 0 <= mcode < len(B.MODE_NAMES) else str(mcode),
                "headroom": head,
                "orbit_margin": omarg,
                "reconverge_events": self.reconverge_events[a],
            }
        from lms_core.tach import TACH_STATE_NAMES
        tcode = int(rec[shm.R_TACH_STATE]) if rec is not None else 0
        safety = self._safety_status()
        if safety["reason"] == "samples_lost":
            # the loop writes a zero command while it has no samples (and logs no record):
            # report what is on the wire, not the last record's correction
            for a in AXES:
                axes[a]["correction_v"] = 0.0
        return {
            "state": self._daemon_state(),
            "safety": safety,
            "t": round(float(rec[shm.R_T]), 6) if rec is not None else None,
            "seq": int(rec[shm.R_BSEQ]) if rec is not None else None,
            "driver": self._driver_status(),
            "rpm": round(float(rec[shm.R_RPM]), 2) if rec is not None else None,
            "tach": TACH_STATE_NAMES[tcode] if 0 <= tcode < len(TACH_STATE_NAMES) else str(tcode),
            "axes": axes,
            "loop": self.loop_stats(),
            "identify": self._identify_status(),
        }

    def _identify_status(self) -> dict:
        """``status.identify``: whether an identification runs, its phase and the probe ticks
        the loop has recorded (its own count, ``H_PROGRESS``) of the schedule's total."""
        from daemon import identify as I
        blk, phase = self._ident_blk, self._ident_phase
        if blk is None:
            return {"running": False, "phase": None, "ticks": 0, "ticks_total": 0,
                    "probe_s": None}
        done = {"probing": int(blk.hdr[I.H_PROGRESS]), "fitting": blk.ticks,
                "loading": blk.ticks}.get(phase, 0)
        return {"running": phase is not None, "phase": phase, "ticks": min(done, blk.ticks),
                "ticks_total": blk.ticks, "probe_s": round(blk.ticks / self._loop_cfg.fs, 3)}

    def _safety_status(self) -> dict:
        """The daemon-level safe state and why (docs/safety.md): ``samples_lost`` (reads time
        out: zero written, weights frozen) or ``link_degraded`` (sequence gaps or bad frames
        over their one-second thresholds: the same, held for a second); None when not safe."""
        st = self.status_blk
        reason = None
        if st.get(shm.S_SAFE):
            reason = "samples_lost" if st.get(shm.S_STATE) == shm.LS_SAFE else "link_degraded"
        return {"reason": reason, "sample_loss_events": st.get(shm.S_SAMPLE_LOSS),
                "read_timeouts": st.get(shm.S_TIMEOUT_TICKS), "link_holds": st.get(shm.S_LINK_HOLDS),
                "seq_gaps": st.get(shm.S_SEQ_GAPS), "frames_bad": st.get(shm.S_FRAMES_BAD),
                "faults_raised": dict(getattr(self, "faults_raised", {a: 0 for a in AXES})),
                "faults_cleared": dict(getattr(self, "faults_cleared", {a: 0 for a in AXES})),
                "auto_reset": self._auto_reset_status()}

    # ------------------------------------------------------------------ automatic recovery
    def _auto_reset_status(self) -> dict:
        """``status.safety.auto_reset``: the policy and, per axis, ``auto_resets`` (since start),
        ``in_window`` (within the sliding window), ``exhausted`` (the latch now held stays:
        the budget is spent), ``pending`` (the fault waiting for its automatic reset) and
        ``last`` (fault, loop time of the last automatic reset)."""
        ar = self.cfg.safety.auto_reset
        now = int(self._last[shm.R_TICK]) if self._have_last else 0
        win = int(round(ar.window_s * self.cfg.fs))
        names = self._B.FAULT_NAMES
        axes = {}
        for a in AXES:
            code = self._fault_code[a]
            name = names[code] if 0 < code < len(names) else None
            exhausted = code != 0 and self._ar_exhausted[a] == self._fault_tick[a]
            pending = (name if name in ar.faults and self._enabled[a] and not exhausted
                       and self._fault_tick[a] > self._ar_reset_tick[a] and ar.max_resets > 0
                       else None)
            axes[a] = {"auto_resets": self._ar_total[a],
                       "in_window": sum(1 for t in self._ar_ticks[a] if t > now - win),
                       "exhausted": exhausted, "pending": pending,
                       "last": self._ar_last[a]}
        return {"faults": list(ar.faults), "after_s": ar.after_s, "max_resets": ar.max_resets,
                "window_s": ar.window_s, "axes": axes}

    def _auto_reset_poll(self) -> None:
        """Called by the monitor after each drain (never the hard loop).  An axis whose records
        show a latched fault listed in ``safety.auto_reset.faults`` is reset through
        :meth:`reset` — the path of ``ambctl reset AXIS`` — once ``after_s`` of loop time has
        passed since the fault latched (the correction has faded out), unless the operator
        disabled it, the daemon is in a safe state (``samples_lost``/``link_degraded``: wait
        until it ends), stalled or stopping, or an identification runs.  At most ``max_resets``
        per axis in a sliding ``window_s``; past that the fault stays latched and one error line
        ``auto_reset_exhausted`` says so."""
        if not self._have_last or self.state != "running":
            return
        ar = self.cfg.safety.auto_reset
        fs = self.cfg.fs
        now = int(self._last[shm.R_TICK])
        names = self._B.FAULT_NAMES
        for a in AXES:
            code = self._fault_code[a]
            if code == 0:
                continue
            name = names[code] if code < len(names) else None
            if (name not in ar.faults or ar.max_resets <= 0
                    or self._ar_exhausted[a] == self._fault_tick[a]
                    or self._fault_tick[a] <= self._ar_reset_tick[a]):
                continue        # not ours, off, given up, or records from before our reset
            if now - self._fault_tick[a] < ar.after_s * fs:
                continue        # the correction is still fading out
            if self._daemon_state() != "running" or self._identifying:
                continue        # safe state / stalled: wait until it ends
            win = int(round(ar.window_s * fs))
            with self._lock:
                if not self._enabled[a] or self._identifying:
                    continue    # the operator disabled it meanwhile: theirs now
                ticks = [t for t in self._ar_ticks[a] if t > now - win]
                self._ar_ticks[a] = ticks
                if len(ticks) >= ar.max_resets:
                    self._ar_exhausted[a] = self._fault_tick[a]     # this latch stays
                    log.error("auto_reset_exhausted", axis=a, fault=name, count=len(ticks),
                              max_resets=ar.max_resets, window_s=ar.window_s,
                              action="fault stays latched until `ambctl reset " + a + "`")
                    continue
                n = len(ticks) + 1
                try:
                    self.reset([a], {"uid": os.getuid(), "gid": os.getgid(), "pid": os.getpid(),
                                     "via": "auto_reset"})
                except ControlError as exc:
                    if self._limiter.ready("auto_reset_failed_" + a):
                        log.warning("auto_reset_failed", axis=a, fault=name, reason=str(exc))
                    continue
                self._ar_reset_tick[a] = now
                self._ar_ticks[a].append(now)
                self._ar_total[a] += 1
                t = round(float(self._last[shm.R_T]), 4)
                self._ar_last[a] = {"fault": name, "t": t, "tick": now}
            log.warning("axis_auto_reset", axis=a, fault=name, attempt=n, of=ar.max_resets,
                        window_s=ar.window_s,
                        waited_s=round((now - self._fault_tick[a]) / fs, 4), t=t)

    def _daemon_state(self) -> str:
        if self.state != "running":
            return self.state
        if self._loop_failed:
            return "failed"
        if self._stalled:
            return "stalled"
        if self.status_blk.get(shm.S_SAFE):
            return "safe"
        return "running"

    def _driver_status(self) -> dict:
        st = self.status_blk
        return {"kind": self.cfg.driver.kind, "frames_in": st.get(shm.S_FRAMES_IN),
                "frames_bad": st.get(shm.S_FRAMES_BAD), "seq_gaps": st.get(shm.S_SEQ_GAPS)}

    def loop_stats(self) -> dict:
        st = self.status_blk
        ticks = st.get(shm.S_TICKS)
        start = st.get(shm.S_START_NS)
        last = st.get(shm.S_HEARTBEAT_NS)
        rate = None
        if ticks > 1 and last > start:
            rate = round((ticks - 1) / ((last - start) * 1e-9), 2)
        deadlines = bool(st.get(shm.S_DEADLINES_ON)) if ticks else True
        processed = st.get(shm.S_SAMPLES)
        lost = st.get(shm.S_SEQ_GAPS)
        horizon = st.get(shm.S_HORIZON)
        return {"rate_hz": rate, "ticks": ticks,
                "deadline_misses": st.get(shm.S_DEADLINE_MISSES) if deadlines else None,
                "deadlines": deadlines,
                "samples_sent": processed + lost, "samples_processed": processed,
                "samples_lost": lost, "commands_late": st.get(shm.S_CMDS_LATE),
                "periods_unbridged": st.get(shm.S_UNBRIDGED),
                "backlogs": st.get(shm.S_BACKLOGS), "backlog_max": st.get(shm.S_BACKLOG_MAX),
                "board_rearms": st.get(shm.S_REARMS),
                "commands_skipped": st.get(shm.S_CMDS_SKIPPED),
                "horizon_periods": horizon,
                "host_latency_us": (self.host_probe or {}).get("latency_us"),
                "horizon_ms": round(horizon * 1e3 / self.cfg.fs, 3) if horizon else None,
                "overruns": st.get(shm.S_OVERRUNS), "sample_loss_events": st.get(shm.S_SAMPLE_LOSS),
                "telemetry_lost": int(self.ring.hdr[shm.T_OVERRUN]) if self.ring else 0,
                "wake_latency_us": st.histogram(shm.H_WAKE).summary_us(),
                "compute_us": st.histogram(shm.H_COMPUTE).summary_us(),
                "io_latency_us": st.histogram(shm.H_IO).summary_us()}

    def get(self, key: str | None = None, axis: str | None = None) -> dict:
        axes = _axes_arg(axis)
        names = [f.name for f in dataclasses.fields(AxisConfig)]
        if key is None:
            keys = names
        else:
            k = SETTABLE.get(key, key)
            if k not in names:
                raise ControlError(f"unknown key {key!r}; expected one of {', '.join(names)}")
            keys = [k]
        out = {}
        for k in keys:
            out[k] = {}
            for a in axes:
                v = self._enabled[a] if k == "enabled" else getattr(self._axes[a], k)
                out[k][a] = list(v) if isinstance(v, tuple) else v
        return out

    def set(self, key: str, value, axes=None, peer: dict | None = None) -> dict:
        if not isinstance(key, str) or key not in SETTABLE:
            raise ControlError(f"cannot set {key!r}{_why_not_settable(key)}; settable keys: "
                               + ", ".join(sorted(set(SETTABLE))))
        field = SETTABLE[key]
        axes = _axes_arg(axes)
        f = next(x for x in dataclasses.fields(AxisConfig) if x.name == field)
        tp = get_type_hints(AxisConfig)[field]
        errs = _Errors()
        ok, v = _convert(tp, value, f.metadata, field, errs, None, False)
        if not ok:
            msg = f"{key}: " + errs.items[0].split(": ", 1)[1]
            if field == "mu":        # name the range the operator may use, not only the type rule
                rng = "; ".join(f"{a} [{self._axes[a].mu_min:g}, {self._axes[a].mu_max:g}]"
                                for a in axes)
                msg += f"; allowed range: {rng}"
            raise ControlError(msg)
        if field == "harmonics":
            nyq = self.cfg.fs / 2
            rpm = float(self._last[shm.R_RPM]) if self._have_last else 0.0
            top = max(v)
            if top > 8:
                raise ControlError(f"harmonics {list(v)}: at most 8× is supported")
            if rpm > 0 and top * rpm / 60 >= nyq:
                raise ControlError(f"harmonics {list(v)}: {top}× at {rpm:.0f} rpm is "
                                   f"{top * rpm / 60:.0f} Hz, not below fs/2 = {nyq:g} Hz")
        for a in axes:           # error auto needs the sync canceller (its weight is the 1× correction)
            ax = self._axes[a]
            if field == "error" and v == "auto" and ax.algorithm != "sync":
                raise ControlError(f"error 'auto' for {a}: needs algorithm sync (it has "
                                   f"{ax.algorithm!r}); expected displacement or force, or set "
                                   "algorithm sync first")
            if field == "algorithm" and v != "sync" and ax.error == "auto":
                raise ControlError(f"algorithm {v!r} for {a}: its error is 'auto', which needs "
                                   "algorithm sync; set error displacement or force first")
        with self._lock:
            if field == "error":        # the attenuation reference was in the other signal
                for a in axes:
                    if self._axes[a].error != v:
                        self._baseline_v[a] = math.nan
                        self._baseline_src[a] = None
            new_axes = dict(self._axes)
            for a in axes:
                ax = new_axes[a]
                if field == "mu" and not (ax.mu_min <= v <= ax.mu_max):
                    raise ControlError(f"mu {v!r} for {a} is outside the allowed range "
                                       f"[{ax.mu_min:g}, {ax.mu_max:g}]")
                new_axes[a] = dataclasses.replace(ax, **{field: v})
            old = {a: getattr(self._axes[a], field) for a in axes}
            prev = self._axes
            self._axes = new_axes
            try:
                self._publish()
            except ControlError:
                self._axes = prev
                raise
        conv = (lambda x: list(x) if isinstance(x, tuple) else x)
        result = {"key": field, "axes": {a: {"old": conv(old[a]), "new": conv(v)} for a in axes}}
        for a in axes:
            log.info("set", key=field, axis=a, old=conv(old[a]), new=conv(v),
                     **self._peer_fields(peer))
        return result

    def enable(self, axes=None, peer: dict | None = None) -> dict:
        axes = _axes_arg(axes)
        self._check_tach_for_enable(axes)
        return self._set_enabled(axes, True, peer)

    def _check_tach_for_enable(self, axes) -> None:
        """Refuse ``enable`` at once while the tach has no speed (none, lost, implausible): the
        balancer cancels the running speed's harmonics, and an axis switched on then would only
        fault ``tach_lost``.  ``acquiring`` (edges seen, not locked yet) is let through."""
        from lms_core.tach import TACH_IMPLAUSIBLE, TACH_LOST, TACH_NONE, TACH_STATE_NAMES
        if not self._have_last or all(self._enabled[a] for a in axes):
            return          # no record yet to judge by, or nothing would change
        tcode = int(self._last[shm.R_TACH_STATE])
        if tcode in (TACH_NONE, TACH_LOST, TACH_IMPLAUSIBLE):
            rpm = float(self._last[shm.R_RPM])
            why = {TACH_NONE: "no edge seen", TACH_LOST: "edges stopped",
                   TACH_IMPLAUSIBLE: "speed out of range"}[tcode]
            raise ControlError(f"enable: no locked tach (state {TACH_STATE_NAMES[tcode]}: {why}; "
                               f"{rpm:.0f} rpm): the balancer cancels the rotor speed's harmonics "
                               "and needs a locked tach at a running speed, an axis switched on "
                               "now would only fault tach_lost; spin the rotor up first (nothing "
                               "was enabled)")

    def disable(self, axes=None, peer: dict | None = None) -> dict:
        return self._set_enabled(_axes_arg(axes), False, peer)

    def _set_enabled(self, axes, on: bool, peer) -> dict:
        with self._lock:
            if self._identifying:
                raise ControlError(f"{'enable' if on else 'disable'}: a secondary-path "
                                   "identification is running (the balancer is faded out until "
                                   "it is done); try again after its reply")
            if on and self._path_mismatch:
                raise ControlError(f"enable: {self._path_mismatch}")
            if on:
                # the runout the attenuation is measured against: the records just before the
                # loop's present tick -- taken when the drain has them (on a loaded host it can
                # be behind the loop by more than the window: the records already in hand
                # were then too few, and the summary had no attenuation at all)
                # (attenuation_db's reference is not taken here: the record's 1× runout is
                # only meaningful once its demodulator settled; see _track_open_loop)
                tick = int(self.status_blk.get(shm.S_TICKS))
                for a in axes:
                    if not self._enabled[a]:
                        self._before.pop(a, None)
                        self._before_at[a] = tick
                self._take_before()
            changed = [a for a in axes if self._enabled[a] != on]
            prev = dict(self._enabled)
            for a in axes:
                self._enabled[a] = on
            try:
                self._publish()
            except ControlError:
                self._enabled = prev
                raise
        for a in changed:
            log.info("enable" if on else "disable", axis=a, **self._peer_fields(peer))
        return {"axes": {a: {"enabled": on, "changed": a in changed} for a in axes}}

    def reset(self, axes=None, peer: dict | None = None) -> dict:
        axes = _axes_arg(axes)
        with self._lock:
            for a in axes:
                self._reset_counts[AXES.index(a)] += 1
            self._publish()
        log.info("reset", axes=axes, **self._peer_fields(peer))
        return {"axes": {a: {"reset": True} for a in axes}}

    # ------------------------------------------------------------------ identification
    def _ident_setup(self, cfg: Config) -> dict:
        """Start-up: the identification block (sized for ``lms``'s probe schedule) and the
        secondary-path file the bank starts with (``lms.secondary_path_file`` if it exists and
        loads, else the shipped table).  Returns the names the loop needs."""
        from daemon import identify as I
        from lms_core.identify import Identifier
        from lms_core.path import SecondaryPath
        kw = I.identifier_kwargs(cfg)
        ticks = Identifier.ticks_for(kw["fs"], kw["freq_hz"])
        self._ident_blk = I.IdentBlock(ticks)
        out = {"ident": self._ident_blk.name, "ident_ticks": ticks}
        pf = cfg.secondary_path_file()
        if os.path.exists(pf):
            try:
                sp = SecondaryPath.load(pf)
                if sp.fs_hz is not None and abs(sp.fs_hz - cfg.fs) > 1e-9 * cfg.fs:
                    raise ValueError(f"identified at fs {sp.fs_hz:g} Hz, the loop runs at "
                                     f"{cfg.fs:g} Hz")
                self.path_file = pf
                out["path_file"] = pf
                log.info("secondary_path", path=pf, frequencies=int(sp.freq_hz.size))
            except Exception as exc:  # noqa: BLE001 - a bad state file must not stop the daemon
                log.error("secondary_path_unusable", path=pf, reason=str(exc),
                          using="the shipped lms_core/secondary_path.json")
        if self.path_file is None:
            shipped = SecondaryPath.default()
            if shipped.fs_hz is not None and abs(shipped.fs_hz - cfg.fs) > 1e-9 * cfg.fs:
                # the path's phase includes the ZOH delay at its own rate: the balancer would
                # adapt against the wrong phase and diverge; refuse to switch it on
                self._path_mismatch = (
                    f"the shipped secondary-path table was identified at fs {shipped.fs_hz:g} Hz "
                    f"and the loop runs at {cfg.fs:g} Hz; identify the path at this rate first "
                    f"(`ambctl identify`, or `python -m hil_sim.identify --fs {cfg.fs:g} --out "
                    f"FILE` and lms.secondary_path_file: FILE)")
                log.error("secondary_path_fs_mismatch", reason=self._path_mismatch)
        return out

    def identify(self, peer: dict | None = None) -> dict:
        """Run the secondary-path identification on the running rig and store it (blocks until
        done; see ``daemon/identify.py``).  One at a time; refused without a locked tach at a
        non-zero speed."""
        if self._ident_blk is None:
            raise ControlError("identify: this daemon has no identification block")
        if not self._ident_busy.acquire(blocking=False):
            raise ControlError("identify: an identification is already running; wait for its "
                               "reply")
        try:
            try:
                return self._identify(peer)
            except ControlError as exc:
                log.warning("identify_failed", reason=str(exc), **self._peer_fields(peer))
                raise
        finally:
            self._ident_busy.release()

    def _identify(self, peer) -> dict:
        from daemon import identify as I
        from lms_core.bank import MAX_PATH_FREQS
        from lms_core.tach import TACH_LOCKED, TACH_STATE_NAMES
        cfg = self._loop_cfg
        rec = self._last if self._have_last else None
        rpm = float(rec[shm.R_RPM]) if rec is not None else 0.0
        tcode = int(rec[shm.R_TACH_STATE]) if rec is not None else 0
        tname = TACH_STATE_NAMES[tcode] if 0 <= tcode < len(TACH_STATE_NAMES) else str(tcode)
        if not (rpm > 0.0):
            raise ControlError(f"identify: the speed is zero (tach {tname}); spin the rotor up "
                               "to a steady speed first (the probe is fitted around the running "
                               "speed's harmonics)")
        if tcode != TACH_LOCKED:
            raise ControlError(f"identify: the tach is not locked (state {tname}, {rpm:.0f} "
                               "rpm); wait for a steady speed")
        state = self._daemon_state()
        if state != "running":
            raise ControlError(f"identify: the daemon is {state}; the probe needs a running "
                               "loop with samples")
        blk = self._ident_blk
        hdr = blk.hdr
        t0 = time.monotonic()
        with self._lock:
            was = dict(self._enabled)
            self._identifying = True
            self._ident_phase = "fading"
            for a in AXES:
                self._enabled[a] = False
            try:
                self._publish()
            except ControlError:
                self._enabled = was
                self._identifying = False
                self._ident_phase = None
                raise
        seq = int(hdr[I.H_REQ]) + 1
        try:
            # the balancer fades out (bank fade), then the probe runs alone
            self._wait_loop_ticks(int(math.ceil(max(ax.fade_s for ax in self._axes.values())
                                                * cfg.fs)) + 4, "fading the balancer out")
            hdr[I.H_PROGRESS] = 0      # the last run's count until the loop starts this one
            hdr[I.H_REQ] = seq
            self._ident_phase = "probing"
            progress, t_prog = -1, time.monotonic()
            while int(hdr[I.H_DONE]) != seq:
                if int(hdr[I.H_ABORT]) == seq:
                    why = I.ABORT_REASONS.get(int(hdr[I.H_ABORT_WHY]), "unknown reason")
                    raise ControlError(f"identify: aborted after {int(hdr[I.H_PROGRESS])} of "
                                       f"{blk.ticks} ticks: {why}; nothing was stored")
                if self._stop_evt.is_set() or self.state != "running" or self._loop_failed:
                    hdr[I.H_CANCEL] = seq
                    raise ControlError("identify: the daemon is stopping; nothing was stored")
                p = int(hdr[I.H_PROGRESS])
                now = time.monotonic()
                if p != progress:
                    progress, t_prog = p, now
                elif now - t_prog > 5.0:
                    hdr[I.H_CANCEL] = seq
                    raise ControlError(f"identify: the loop made no progress for 5 s (at {p} of "
                                       f"{blk.ticks} ticks); nothing was stored")
                time.sleep(0.02)
            gaps = int(hdr[I.H_GAPS])
            self._ident_phase = "fitting"
            # the fit (numpy, here in the supervisor; the loop only recorded)
            ident = I.build_identifier(cfg)
            ident.finish_from(blk.data)
            prov = (f"ambd identify on the running rig ({cfg.driver.kind} driver, "
                    f"{rpm:.0f} rpm, fs {cfg.fs:g} Hz, {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}): "
                    f"stepped sine {ident.amplitude:g} V on each axis (rising as (f/100 Hz)^2 "
                    f"above 100 Hz, at most {ident.probe_v.max():g} V), {ident.freq_hz.size} "
                    f"log-spaced frequencies {ident.freq_hz[0]:.3g}-{ident.freq_hz[-1]:.4g} Hz, "
                    f"balancer faded out, {gaps} board samples missing during the probe")
            try:
                sp = ident.result(prov)
            except Exception as exc:  # noqa: BLE001
                raise ControlError(f"identify: the fit failed: {type(exc).__name__}: {exc}") \
                    from None
            if sp.freq_hz.size > MAX_PATH_FREQS:
                raise ControlError(f"identify: {sp.freq_hz.size} frequencies, the bank holds at "
                                   f"most {MAX_PATH_FREQS}")
            path = cfg.secondary_path_file()
            tmp = f"{path}.tmp{os.getpid()}"
            try:
                os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
                sp.save(tmp)
                os.replace(tmp, path)
            except OSError as exc:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
                raise ControlError(f"identify: cannot store the table at {path} "
                                   f"(lms.secondary_path_file): {exc.strerror or exc}") from None
            # hand it to the bank: the loop swaps it in at a tick boundary and acknowledges
            self._ident_phase = "loading"
            flat = sp.to_flat()
            blk.path[:flat.size] = flat
            hdr[I.H_PATH_LEN] = flat.size
            pseq = int(hdr[I.H_PATH_SEQ]) + 1
            hdr[I.H_PATH_SEQ] = pseq
            end = time.monotonic() + 2.0
            while int(hdr[I.H_PATH_ACK]) < pseq:
                if time.monotonic() > end:
                    raise ControlError(f"identify: stored {path}, but the loop did not load it "
                                       "within 2 s (it loads it at the next start)")
                time.sleep(0.001)
            self.path_file = path
            self._path_mismatch = None           # identified at the loop's own rate
        finally:
            with self._lock:
                self._enabled = was
                self._identifying = False
                self._ident_phase = None
                try:
                    self._publish()
                except ControlError as exc:
                    log.error("identify_restore_failed", reason=str(exc))
        f_run = rpm / 60.0
        axes = {}
        for i, a in enumerate(AXES):
            g = complex(sp.at(f_run)[i, i])
            axes[a] = {"gain_v_per_v": round(abs(g), 5),
                       "phase_deg": round(math.degrees(math.atan2(g.imag, g.real)), 2),
                       "interpolated_hz": [round(x, 3) for x in ident.interpolated.get(a, [])]}
        seconds = round(time.monotonic() - t0, 3)
        result = {"path": path, "loaded": True, "rpm": round(rpm, 2),
                  "running_hz": round(f_run, 3), "fs_hz": cfg.fs,
                  "freq_hz": [round(float(f), 4) for f in sp.freq_hz],
                  "points": int(sp.freq_hz.size), "probe_ticks": blk.ticks,
                  "probe_s": round(blk.ticks / cfg.fs, 3), "seconds": seconds,
                  "seq_gaps": gaps, "restored": [a for a in AXES if was[a]],
                  "at_running_speed": axes}
        log.info("identify", path=path, points=result["points"], rpm=result["rpm"],
                 seconds=seconds, seq_gaps=gaps,
                 gain_1x=axes["1x"]["gain_v_per_v"], phase_1x_deg=axes["1x"]["phase_deg"],
                 **self._peer_fields(peer))
        return result

    def _wait_loop_ticks(self, n: int, what: str, timeout: float = 5.0) -> None:
        """Wait until the loop has run ``n`` more ticks (wall-clock free: lockstep too)."""
        target = self.status_blk.get(shm.S_TICKS) + n
        end = time.monotonic() + timeout + n / self.cfg.fs
        while self.status_blk.get(shm.S_TICKS) < target:
            if time.monotonic() > end:
                raise ControlError(f"identify: the loop stopped ticking while {what}")
            time.sleep(0.002)

    def subscribe(self, rate_hz: float = 10.0) -> Subscription:
        try:
            rate = float(rate_hz)
        except (TypeError, ValueError):
            raise ControlError(f"rate_hz {rate_hz!r}: expected a number > 0") from None
        cap = self.cfg.telemetry.subscribe_max_hz
        if not (math.isfinite(rate) and rate > 0):
            raise ControlError(f"rate_hz {rate_hz!r}: expected a finite number > 0")
        rate = min(rate, cap)
        sub = Subscription(self, rate)
        with self._subs_lock:
            self._subs.append(sub)
        return sub

    def _unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def record(self, action: str, path: str | None = None, seconds: float | None = None,
               peer: dict | None = None, mkdir: bool = False, overwrite: bool = False) -> dict:
        """``start`` (refused while a recording is active, and for an existing file unless
        ``overwrite``), ``stop``, ``status``: each returns the current or last recording
        (``daemon.recorder.TelemetryRecorder.status``)."""
        with self._rec_lock:
            if action == "status":
                return self._rec_status()
            if action == "stop":
                r = self._recorder
                if r is None:
                    raise ControlError("record stop: no record is being written")
                if not r.done:
                    r.finish(R.ENDED_STOP)
                    log.info("record_stopped", path=str(r.path), rows=r.rows,
                             missing_ticks=r.missing_ticks, **self._peer_fields(peer))
                return self._rec_status()
            if action != "start":
                raise ControlError(f"record action {action!r}: expected start, stop or status")
            if self._recorder is not None and not self._recorder.done:
                raise ControlError(f"record start: already writing {self._recorder.path} "
                                   "(ambctl record --stop ends it)")
            decim = self.cfg.telemetry.decimation
            if decim != 1:
                raise ControlError(f"record start: telemetry.decimation is {decim}; a record "
                                   "needs every tick (1)")
            try:
                full = R.resolve_path(path, self.cfg.telemetry.record_dir, mkdir=bool(mkdir))
            except R.PathError as exc:
                raise ControlError(str(exc)) from None
            if seconds is not None:
                try:
                    seconds = float(seconds)
                except (TypeError, ValueError):
                    raise ControlError(f"seconds {seconds!r}: expected a number > 0") from None
                if not (math.isfinite(seconds) and seconds > 0):
                    raise ControlError(f"seconds {seconds!r}: expected a finite number > 0")
            try:
                self._recorder = R.TelemetryRecorder(
                    full, seconds, self.cfg.fs, {"driver": self.cfg.driver.kind},
                    overwrite=bool(overwrite))
            except RecordExists as exc:
                raise ControlError(f"record start: {exc.path} already exists; a record is never "
                                   "overwritten unless asked (ambctl record --overwrite, or "
                                   "\"overwrite\": true); nothing was written") from None
            except Exception as exc:  # noqa: BLE001 - RecordError, OSError
                raise ControlError(f"record start: {exc}") from None
            log.info("record_started", path=full, seconds=seconds, overwrite=bool(overwrite),
                     **self._peer_fields(peer))
            return self._rec_status()

    def _rec_status(self) -> dict:
        r = self._recorder
        if r is None:
            return {"active": False, "path": None, "seconds": None, "rows": 0, "gaps": 0,
                    "missing_ticks": 0, "missed_samples": 0, "span_ticks": None,
                    "complete": None, "ended": None}
        return r.status()

    def version(self) -> dict:
        import numba
        return {"ambd": VERSION, "python": platform.python_version(), "numpy": np.__version__,
                "numba": numba.__version__, "protocol": 1}

    # ------------------------------------------------------------------ monitor
    def _v_to_um(self, v) -> float:
        from lms_core.measure import sensor_volts_to_metres
        s = self.cfg.sensor
        return float(sensor_volts_to_metres(float(v), s.lin_v_per_m, s.cubic_v_per_m3)) * 1e6

    def _drain(self) -> int:
        if not hasattr(self, "_buf"):
            self._buf = np.empty((self.cfg.telemetry.ring_records, shm.REC_LEN))
        total = 0
        while True:
            n, lost = self.ring.read(self._buf)
            if lost:
                self._lost_telemetry += lost
            if n == 0:
                break
            total += n
            blk = self._buf[:n]
            self._last = blk[-1].copy()       # one reference swap: readers never see a torn record
            self._have_last = True
            self._log_faults(blk)
            self._count_reconverge(blk)
            h = np.empty((n, H_LEN))
            h[:, H_TICK] = blk[:, shm.R_TICK]
            h[:, H_T] = blk[:, shm.R_T]
            h[:, H_SENSOR:H_SENSOR + 4] = blk[:, shm.R_SENSOR:shm.R_SENSOR + 4]
            h[:, H_ANGLE] = blk[:, shm.R_ANGLE]
            h[:, H_CORR:H_CORR + 4] = blk[:, shm.R_CORR:shm.R_CORR + 4]
            h[:, H_TACH] = blk[:, shm.R_TACH_STATE]
            h[:, H_FLAGS] = blk[:, shm.R_FLAGS]
            self._hist.add(h)
            if self._before_at:
                self._take_before()
            self._track_open_loop(blk)
            with self._rec_lock:
                r = self._recorder
                if r is not None and not r.done:
                    try:
                        r.add(blk)
                    except Exception as exc:  # noqa: BLE001 - RecordError, OSError
                        log.error("record_failed", path=str(r.path), reason=str(exc))
                        r.finish(R.ENDED_ERROR, error=str(exc))
                    if r.done:
                        log.info("record_done", path=str(r.path), rows=r.rows, gaps=r.gaps,
                                 missing_ticks=r.missing_ticks, complete=r.complete,
                                 ended=r.ended)
            if n < len(self._buf):
                break
        return total

    def _track_open_loop(self, blk: np.ndarray) -> None:
        """The reference of ``status.axes.*.attenuation_db``: the axis's 1× runout with the
        balancer off, once the bank's runout demodulator has settled on it — the record's
        ``R_RUNOUT`` after 5 time constants of the demodulator (``lms_core.bank.TAU_DEMOD_S``,
        0.5 s) with the tach locked, the loop out of its safe state and all four corrections
        exactly 0 (disabled, or faded out by faults; one axis off alone is not enough: the other
        bearing's correction moves this sensor too).  The latest such value is the reference.

        An axis enabled before one was measured (enabled in the config, or switched on before
        the tach had locked for 0.5 s: the demodulator still read ~0) gets an estimate instead,
        once the tach has been locked 0.5 s: the uncorrected runout d = s − Ĝ·u from the last
        0.5 s of sensor and correction 1× phasors and the secondary-path model the bank runs
        with (displacement error only); a later measurement replaces it."""
        from lms_core.tach import TACH_LOCKED
        need = self._settle_ticks()
        ok = (blk[:, shm.R_TACH_STATE] == TACH_LOCKED) & \
            ((blk[:, shm.R_FLAGS].astype(np.int64) & shm.F_SAFE) == 0)
        _, self._lock_run = _runs(ok, self._lock_run)
        off = ok & np.all(blk[:, shm.R_CORR:shm.R_CORR + N_AXES] == 0.0, axis=1)
        run, self._open_run = _runs(off, self._open_run)
        settled = np.flatnonzero(run >= need)
        pending = []
        for i, a in enumerate(AXES):
            if settled.size:
                v = float(blk[settled[-1], shm.R_RUNOUT + i])
                if v > 0.0:
                    self._baseline_v[a] = v
                    self._baseline_src[a] = "measured"
            if self._enabled[a] and self._baseline_src[a] is None and \
                    self._axes[a].error == "displacement":
                pending.append(i)
        if pending and self._lock_run >= need:
            est = self._model_open_runout_v(need)
            if est is not None:
                for i in pending:
                    if est[i] > 0.0:
                        self._baseline_v[AXES[i]] = float(est[i])
                        self._baseline_src[AXES[i]] = "model"

    def _settle_ticks(self) -> int:
        return int(math.ceil(5.0 * self._B.TAU_DEMOD_S * self.cfg.fs))

    def _model_open_runout_v(self, n: int):
        """Zero-to-peak 1× sensor runout (V) per axis that the last ``n`` recorded ticks would
        have shown with no correction: d = s − Ĝ(f)·u on the 1× phasors (``sync_amplitude`` on
        the rotor angle), Ĝ the bank's secondary-path table (4×4, displacement) at the running
        speed.  None when it cannot be formed."""
        from lms_core.measure import sync_amplitude
        from lms_core.path import SecondaryPath
        w = self._hist.last(n)
        rpm = float(self._last[shm.R_RPM]) if self._have_last else 0.0
        if len(w) < n or not (rpm > 0.0):
            return None
        try:
            if self._path_model is None or self._path_model[0] != self.path_file:
                sp = SecondaryPath.load(self.path_file) if self.path_file else \
                    SecondaryPath.default()
                self._path_model = (self.path_file, sp)
            g = self._path_model[1].at(rpm / 60.0, 0)
            s = np.empty(N_AXES, dtype=np.complex128)
            u = np.empty(N_AXES, dtype=np.complex128)
            for i in range(N_AXES):
                amp, ph = sync_amplitude(w[:, H_SENSOR + i], w[:, H_ANGLE], 1)
                s[i] = amp * np.exp(1j * ph)
                if np.any(w[:, H_CORR + i] != 0.0):
                    amp, ph = sync_amplitude(w[:, H_CORR + i], w[:, H_ANGLE], 1)
                    u[i] = amp * np.exp(1j * ph)
                else:
                    u[i] = 0.0
        except Exception as exc:  # noqa: BLE001 - a figure in status must not stop the monitor
            if self._limiter.ready("baseline_model"):
                log.warning("attenuation_baseline_unavailable", reason=f"{type(exc).__name__}: {exc}")
            return None
        return np.abs(s - g @ u)

    def _count_reconverge(self, blk: np.ndarray) -> None:
        """Count and log (info) each entry of an axis into state ``reconverging`` (the bank
        detected a sudden imbalance change: a mass shed, a tool change) from the records."""
        code = self._B.STATE_RECONVERGING
        for i, a in enumerate(AXES):
            col = blk[:, shm.R_STATE + i]
            prev = np.concatenate(([self._state_prev[i]], col[:-1]))
            for j in np.flatnonzero((col == code) & (prev != code)):
                self.reconverge_events[a] += 1
                log.info("axis_reconverge", axis=a, t=round(float(blk[j, shm.R_T]), 4),
                         tick=int(blk[j, shm.R_TICK]), events=self.reconverge_events[a])
            self._state_prev[i] = col[-1]

    def _log_faults(self, blk: np.ndarray) -> None:
        """One log line per axis fault raised (error) or cleared (info), found in the records'
        fault codes; counted per axis for ``status()["safety"]``.  At most 4 lines per axis per
        drain (a flapping fault is still counted)."""
        if not hasattr(self, "_fault_prev"):
            self._fault_prev = np.zeros(N_AXES)
            self.faults_raised = {a: 0 for a in AXES}
            self.faults_cleared = {a: 0 for a in AXES}
        names = self._B.FAULT_NAMES
        for i, a in enumerate(AXES):
            col = blk[:, shm.R_FAULT + i]
            prev = np.concatenate(([self._fault_prev[i]], col[:-1]))
            logged = 0
            for j in np.flatnonzero(col != prev):
                old, new = int(prev[j]), int(col[j])
                self._fault_tick[a] = int(blk[j, shm.R_TICK])
                self._fault_code[a] = new
                if new:
                    self.faults_raised[a] += 1
                if old:
                    self.faults_cleared[a] += 1
                if logged < 4:
                    logged += 1
                    kw = {"axis": a, "t": round(float(blk[j, shm.R_T]), 4),
                          "tick": int(blk[j, shm.R_TICK])}
                    if new:
                        log.error("axis_fault", fault=names[new] if new < len(names) else new,
                                  previous=names[old] if 0 < old < len(names) else None, **kw)
                    else:
                        log.info("axis_fault_cleared",
                                 fault=names[old] if old < len(names) else old, **kw)
            self._fault_prev[i] = col[-1]

    def _telemetry_msg(self) -> dict:
        rec = self._last
        axes = {}
        for i, a in enumerate(AXES):
            code = int(rec[shm.R_STATE + i])
            mcode = int(rec[shm.R_MODE + i])
            axes[a] = {"state": self._B.STATE_NAMES[code] if 0 <= code < len(self._B.STATE_NAMES) else code,
                       "mode": self._B.MODE_NAMES[mcode] if 0 <= mcode < len(self._B.MODE_NAMES) else mcode,
                       "headroom": _finite_round(rec[shm.R_HEADROOM + i]),
                       "runout_um": round(self._v_to_um(rec[shm.R_RUNOUT + i]), 3),
                       "sensor_v": float(rec[shm.R_SENSOR + i]),
                       "correction_v": float(rec[shm.R_CORR + i]),
                       "weight_norm": float(rec[shm.R_WNORM + i]),
                       "mu": self._axes[a].mu, "enabled": self._enabled[a]}
        return {"tick": int(rec[shm.R_TICK]), "seq": int(rec[shm.R_BSEQ]), "t": float(rec[shm.R_T]),
                "rpm": float(rec[shm.R_RPM]), "axes": axes, "state": self._daemon_state()}

    def _monitor_main(self) -> None:
        # noticed *within* stall_ms: the check runs every 5 ms against stall_ms - 10 ms
        stall_ns = int(max(0.5 * self.cfg.loop.stall_ms, self.cfg.loop.stall_ms - 10.0) * 1e6)
        st = self.status_blk
        next_status = time.monotonic() + 5.0
        while not self._monitor_stop.is_set() and self.ring is not None:
            try:
                self._drain()
                self._auto_reset_poll()
                now_ns = time.monotonic_ns()
                alive_ns = st.get(shm.S_ALIVE_NS)
                proc_alive = self._proc.is_alive()
                # no deadlines (lockstep, the loop's S_DEADLINES_ON): ticks follow the plant,
                # not the wall clock, so a slow tick is no stall; a dead loop still is one
                timed = bool(st.get(shm.S_DEADLINES_ON))
                stalled = (not proc_alive) or (timed and now_ns - alive_ns > stall_ns)
                if stalled and not self._stalled and timed:
                    log.error("loop_stalled", ms_since_tick=round((now_ns - alive_ns) / 1e6, 1),
                              process_alive=proc_alive, exitcode=self._proc.exitcode,
                              loop_state=st.state)
                elif not stalled and self._stalled:
                    log.info("loop_resumed")
                self._stalled = stalled
                if not proc_alive and self.state == "running":
                    self._loop_failed = f"loop process exited (code {self._proc.exitcode})"
                    try:
                        if self._conn.poll(0):
                            m = self._conn.recv()
                            if m and m[0] == "error":
                                self._loop_failed = m[1]
                                log.error("loop_failed", reason=m[1], traceback=m[2])
                    except (EOFError, OSError):
                        pass
                    self._stop_evt.set()
                ticking = not stalled and not st.get(shm.S_SAFE)
                if self._feeder is not None:
                    try:
                        self._feeder.feed(not stalled)
                    except Exception:  # noqa: BLE001
                        pass
                self._publish_subs()
                self._log_events()
                if time.monotonic() > next_status:
                    next_status = time.monotonic() + 5.0
                    self._notify("status", self._status_line())
                del ticking
            except Exception as exc:  # noqa: BLE001 - the monitor must survive
                if self._limiter.ready("monitor_error"):
                    log.error("monitor_error", reason=f"{type(exc).__name__}: {exc}")
            self._monitor_stop.wait(0.005)

    def _publish_subs(self) -> None:
        if not self._subs or not self._have_last:
            return
        now = time.monotonic()
        msg = None
        with self._subs_lock:
            subs = list(self._subs)
        for sub in subs:
            if now >= sub.next_t:
                sub.next_t = max(sub.next_t + sub.period, now)
                if msg is None:
                    msg = self._telemetry_msg()
                sub.put(msg)

    def _log_events(self) -> None:
        """One summary line per second at most for each kind of loop event."""
        st = self.status_blk
        counters = {"deadline_misses": shm.S_DEADLINE_MISSES, "overruns": shm.S_OVERRUNS,
                    "seq_gaps": shm.S_SEQ_GAPS, "sample_loss": shm.S_SAMPLE_LOSS,
                    "link_holds": shm.S_LINK_HOLDS, "read_timeouts": shm.S_TIMEOUT_TICKS,
                    "commands_late": shm.S_CMDS_LATE, "periods_unbridged": shm.S_UNBRIDGED,
                    "backlogs": shm.S_BACKLOGS}
        if not st.get(shm.S_DEADLINES_ON):
            del counters["deadline_misses"]       # lockstep: there is no deadline to miss
        cur = {k: st.get(w) for k, w in counters.items()}
        cur["telemetry_lost"] = self._lost_telemetry
        cur["safe"] = st.get(shm.S_SAFE)
        if not self._prev_counts:
            self._prev_counts = dict(cur)
            return
        if not self._limiter.ready("loop_events"):
            return
        delta = {k: cur[k] - self._prev_counts.get(k, 0) for k in cur if k != "safe"}
        if any(delta.values()) or cur["safe"] != self._prev_counts.get("safe"):
            fields = {k: v for k, v in delta.items() if v}
            if cur["safe"] != self._prev_counts.get("safe"):
                fields["safe_state"] = bool(cur["safe"])
            # a late loop is bridged by the board (commands_late, backlogs, deadline misses:
            # information); what was lost or not bridged is a warning
            level = log.warning if (delta.get("sample_loss") or delta.get("seq_gaps")
                                    or delta.get("periods_unbridged") or delta.get("link_holds")
                                    or cur["safe"]) else log.info
            level("loop_events", window_s=1.0, totals={k: cur[k] for k in counters}, **fields)
        self._prev_counts = cur

    def _status_line(self) -> str:
        try:
            rpm = float(self._last[shm.R_RPM]) if self._have_last else 0.0
            parts = []
            for i, a in enumerate(AXES):
                code = int(self._last[shm.R_STATE + i]) if self._have_last else 0
                parts.append(f"{a} {self._B.STATE_NAMES[code]}")
            return f"{self._daemon_state()}: {rpm:.0f} rpm; " + ", ".join(parts)
        except Exception:  # noqa: BLE001
            return self.state

    def _notify(self, what: str, *args, **kw) -> None:
        if _notify is None:
            return
        fn = getattr(_notify, what, None)
        if fn is None:
            return
        try:
            fn(*args, **kw)
        except Exception as exc:  # noqa: BLE001 - notification never takes the daemon down
            log.error("sd_notify_failed", what=what, reason=str(exc))

    # ------------------------------------------------------------------ summary
    def runout_um(self, window: np.ndarray) -> list[float | None]:
        """Zero-to-peak 1× runout per axis over recorded rows (tick, t, sensor ×4, angle), as
        ``amb-hil simulate`` measures it: sensor volts → metres (exact inverse of eq. 7), then
        projection on the rotor angle."""
        from lms_core.measure import sensor_volts_to_metres, sync_amplitude
        s = self.cfg.sensor
        if window is None or len(window) < 8:
            return [None] * N_AXES
        out = []
        for i in range(N_AXES):
            x = sensor_volts_to_metres(window[:, 2 + i], s.lin_v_per_m, s.cubic_v_per_m3)
            try:
                amp, _ = sync_amplitude(x, window[:, 6], 1)
            except (ValueError, np.linalg.LinAlgError):
                out.append(None)
                continue
            out.append(float(amp) * 1e6)
        return out

    def _take_before(self) -> None:
        """The uncontrolled window of each axis just enabled, once the drain holds the records
        up to its enable tick."""
        n = int(RUNOUT_WINDOW_S * self.cfg.fs)
        with self._lock:        # an RLock: also called from _set_enabled, which holds it
            for a, tick in list(self._before_at.items()):
                w = self._hist.before(tick, n)
                if w is not None:
                    self._before[a] = w
                    del self._before_at[a]

    def summary(self) -> dict:
        """The ``--summary-json`` object: per-axis runout over the last 0.2 s before the stop
        (taken before the shutdown fade), against the 0.2 s before each axis was enabled."""
        if self.state in ("stopping", "stopped") and getattr(self, "_final", None):
            final = dict(self._final)
            final["loop"] = {k: v for k, v in self.loop_stats().items() if k in final["loop"]}
            final["driver"] = self._driver_status()
            return final
        n = int(RUNOUT_WINDOW_S * self.cfg.fs)
        after = self.runout_um(self._hist.last(n))
        axes = {}
        for i, a in enumerate(AXES):
            before = self.runout_um(self._before.get(a))[i] if a in self._before else None
            now = after[i]
            code = int(self._last[shm.R_STATE + i]) if self._have_last else 0
            fcode = int(self._last[shm.R_FAULT + i]) if self._have_last else 0
            att = (before / now) if (before is not None and now) else None
            axes[a] = {"runout_um_before": None if before is None else round(before, 6),
                       "runout_um": None if now is None else round(now, 6),
                       "attenuation": None if att is None else round(att, 3),
                       "state": self._B.STATE_NAMES[code],
                       "fault": self._B.FAULT_NAMES[fcode] if 0 <= fcode < len(self._B.FAULT_NAMES)
                       else fcode}
        loop = self.loop_stats()
        return {"axes": axes,
                "loop": {k: loop[k] for k in ("rate_hz", "ticks", "deadline_misses",
                                              "deadlines", "samples_sent", "samples_processed",
                                              "samples_lost", "commands_late",
                                              "periods_unbridged", "backlogs", "backlog_max",
                                              "board_rearms", "host_latency_us",
                                              "commands_skipped",
                                              "horizon_periods", "horizon_ms",
                                              "wake_latency_us", "compute_us", "overruns",
                                              "io_latency_us")},
                "driver": self._driver_status()}


def _loop_entry(cfg, names, conn):
    """Process target (importable under spawn): ignore terminal signals — the supervisor
    decides when the loop stops — then run the loop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        os.setpgid(0, 0)     # a terminal's or timeout's group signal goes to the supervisor only
    except OSError:
        pass
    _die_with_parent()
    code = loop_main(cfg, names, conn)
    os._exit(code)


def _die_with_parent() -> None:
    """prctl(PR_SET_PDEATHSIG, SIGKILL): the loop never outlives its supervisor (the board's
    watchdog then zeroes the correction)."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)    # PR_SET_PDEATHSIG = 1
        if os.getppid() == 1:                      # the parent already went
            os._exit(1)
    except Exception:  # noqa: BLE001
        pass
