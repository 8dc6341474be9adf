"""The daemon's process lifecycle: the hard-loop process, signals, systemd and the reload.

Owns:

* the **loop process** (a ``spawn`` child in its own process group that dies with its parent):
  started, awaited until it reports ready and ticks, asked to stop, killed; its pipe, the
  reason it failed, the host-latency probe it reported;
* the shared memory the loop reports through: the telemetry ring and the loop status block
  (``daemon/shm.py``; the parameter block is ``daemon/params.py``'s, the identification block
  ``daemon/identify.py``'s);
* the **daemon state** (starting → running → stopping → stopped) and the stop and reload
  requests (SIGTERM/SIGINT → stop, SIGHUP → reload);
* **systemd** (``daemon/notify.py``): the start-up and reload notifications and the watchdog
  feeder (fed by the monitor only while the loop ticks);
* the **reload**: the config file read again and validated; keys that size or pick the loop's
  resources (:data:`RESTART_ONLY`) need a restart and are refused.

May import: daemon.shm, daemon.loop (the process target), daemon.notify, daemon.config,
daemon.logsetup, daemon.errors.  Knows nothing of the control API, the monitor or the parts
that consume telemetry; the supervisor hands it what it needs.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time

import structlog

from daemon import logsetup, notify, shm
from daemon.config import AXES, Config, load_config
from daemon.errors import ConfigError, ControlError
from daemon.loop import loop_main

log = structlog.get_logger("ambd")

#: what a reload cannot change -- it sizes the loop's memory or picks its hardware: the name
#: the refusal gives, the keys (prefixes) ``set`` points to the config file for, and the value
RESTART_ONLY = (
    ("fs", ("fs",), lambda c: c.fs),
    ("driver", ("driver",), lambda c: c.driver),
    ("loop", ("loop",), lambda c: c.loop),
    ("control", ("control",), lambda c: c.control),
    ("lms", ("lms",), lambda c: c.lms),
    ("telemetry.ring_records", ("telemetry.ring_records",), lambda c: c.telemetry.ring_records),
    ("telemetry.decimation", ("telemetry.decimation",), lambda c: c.telemetry.decimation),
    ("axes.*.taps", ("axes.taps",), lambda c: c.axes["1x"].taps),
    ("safety (tach limits / sample timeout)",
     ("safety.rpm_min", "safety.rpm_max", "safety.tach_loss_periods", "safety.sample_timeout_s"),
     lambda c: (c.safety.rpm_min, c.safety.rpm_max, c.safety.tach_loss_periods,
                c.safety.sample_timeout_s)),
)


def restart_only_changes(old: Config, new: Config) -> list[str]:
    """The :data:`RESTART_ONLY` entries (their names) that differ between two configs."""
    return [name for name, _keys, get in RESTART_ONLY if get(old) != get(new)]


def restart_only_key(key: str) -> bool:
    """True for a key (``fs``, ``loop.priority``, ``axes.taps``...) only a restart changes."""
    return any(key == k or key.startswith(k + ".") for _name, keys, _get in RESTART_ONLY
               for k in keys)


class StopRequested(RuntimeError):
    """A stop signal arrived while the daemon was starting."""


class Lifecycle:
    """The loop process and the daemon's state (see the module)."""

    def __init__(self, cfg: Config, config_path: str | None, overrides, driver_factory):
        self.config_path = config_path
        self.overrides = list(overrides)       # applied again at every reload
        self.driver_factory = driver_factory   # "module:callable" instead of open_driver (tests)
        self._ring_records = cfg.telemetry.ring_records
        self.state = "starting"
        self.stop_evt = threading.Event()
        self.reload_evt = threading.Event()
        self.failed: str | None = None         # why the loop died (the daemon then exits 1)
        self.ready_t: float | None = None      # monotonic time the loop was ticking
        self.host_probe: dict | None = None    # the loop's start-up host latency probe
        self.status_blk: shm.LoopStatus | None = None
        self.ring: shm.TelemetryRing | None = None
        self._proc = None
        self._conn = None
        self._feeder: notify.WatchdogFeeder | None = None

    # ------------------------------------------------------------------ start
    def create_memory(self) -> dict:
        """The status block and the telemetry ring; returns the names the loop needs."""
        self.status_blk = shm.LoopStatus()
        self.ring = shm.TelemetryRing(self._ring_records)
        return {"status": self.status_blk.name, "ring": self.ring.name,
                "ring_records": self._ring_records, "driver_factory": self.driver_factory}

    def spawn(self, cfg: Config, names: dict) -> None:
        """Start the loop process, wait until it is ready and ticking.  Raises RuntimeError
        with the loop's reason when it cannot start, StopRequested on a stop signal."""
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=False)
        self._conn = parent
        self._proc = ctx.Process(target=_loop_entry, args=(cfg, names, child), name="ambd-loop",
                                 daemon=True)
        self._proc.start()
        child.close()
        log.info("loop_starting", pid=self._proc.pid, driver=cfg.driver.kind, fs=cfg.fs,
                 clocking=cfg.loop.clocking)
        info = self._await_ready(cfg.loop.ready_timeout_s)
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
        self._await_ticks()
        self.ready_t = time.monotonic()
        log.info("loop_ready", pid=info["pid"], policy=info["policy"], priority=info["priority"],
                 rt_flags=info["rt_flags"])

    def _await_ready(self, timeout_s: float) -> dict:
        """The loop's ``("ready", info)`` message (its info), or the reason it gave up."""
        deadline = time.monotonic() + timeout_s
        msg = None
        while time.monotonic() < deadline:
            if self.stop_evt.is_set():
                self.kill_loop()
                raise StopRequested("stopped by a signal during start-up")
            if self._conn.poll(0.1):
                try:
                    msg = self._conn.recv()
                except EOFError:
                    msg = ("error", f"loop process exited (code {self._proc.exitcode}) before "
                                    "it was ready", "")
                break
            if not self._proc.is_alive():
                msg = ("error", f"loop process exited (code {self._proc.exitcode}) before it was "
                                "ready", "")
                break
        if msg is None:
            self.kill_loop()
            raise RuntimeError(f"the loop did not become ready within {timeout_s:g} "
                               "s (loop.ready_timeout_s)")
        if msg[0] != "ready":
            self.kill_loop()
            log.error("loop_failed", reason=msg[1], traceback=msg[2] if len(msg) > 2 else None)
            raise RuntimeError(f"the loop could not start: {msg[1]}")
        return msg[1]

    def _await_ticks(self) -> None:
        """Ready means the driver is open: now the first samples must arrive (5 s)."""
        end = time.monotonic() + 5.0
        while self.status_blk.get(shm.S_TICKS) < 10:
            if time.monotonic() > end or not self._proc.is_alive():
                self.kill_loop()
                raise RuntimeError("the loop opened the driver but is not receiving samples "
                                   f"(state {self.status_blk.state}; no sample within 5 s)")
            time.sleep(0.005)

    def running(self) -> None:
        """The loop ticks: the watchdog is fed from now on, the state is ``running``."""
        self._feeder = notify.WatchdogFeeder()
        self.state = "running"

    # ------------------------------------------------------------------ while running
    @property
    def pid(self) -> int | None:
        """The loop process's pid (None before it started)."""
        return None if self._proc is None else self._proc.pid

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.exitcode

    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def feed_watchdog(self, healthy: bool) -> None:
        """systemd's watchdog: pinged at its period, only while ``healthy`` (the loop ticks)."""
        if self._feeder is not None:
            self._feeder.feed(healthy)

    def loop_exited(self) -> None:
        """The loop process died while running: note why (its last message, if any) and ask
        the main thread to stop (the daemon exits 1: Restart=on-failure acts)."""
        self.failed = f"loop process exited (code {self._proc.exitcode})"
        try:
            if self._conn.poll(0):
                m = self._conn.recv()
                if m and m[0] == "error":
                    self.failed = m[1]
                    log.error("loop_failed", reason=m[1], traceback=m[2])
        except (EOFError, OSError):
            pass
        self.stop_evt.set()

    def install_signals(self) -> None:
        """SIGTERM/SIGINT → stop (fade first), SIGHUP → reload (main thread only)."""
        if threading.current_thread() is not threading.main_thread():
            return
        signal.signal(signal.SIGTERM, lambda *_: self.stop_evt.set())
        signal.signal(signal.SIGINT, lambda *_: self.stop_evt.set())
        signal.signal(signal.SIGHUP, lambda *_: self.reload_evt.set())

    def reload(self, settings, busy: bool, status_line) -> bool:
        """SIGHUP: re-read and validate the config file; refuse a bad one (logged with the
        reason), keep the running one.  Keys that size or pick the loop's resources need a
        restart and are refused too, and so is any reload while ``busy`` (an identification
        runs).  Applied through ``settings``; ``status_line()`` is systemd's STATUS= after it.
        Returns True when applied."""
        notify.reloading(status="reloading configuration")
        try:
            new = load_config(self.config_path, self.overrides)
        except ConfigError as exc:
            log.error("reload_refused", reason=str(exc), kept="running configuration")
            notify.ready(status=status_line())
            return False
        changed = restart_only_changes(settings.cfg, new)
        if busy:
            changed = ["(an identification is running; reload when it is done)"]
        if changed:
            log.error("reload_refused", reason="these keys need a restart: " + ", ".join(changed),
                      kept="running configuration")
            notify.ready(status=status_line())
            return False
        try:
            with settings.lock:
                settings.apply(axes={a: new.axes[a] for a in AXES},
                               enabled={a: new.axes[a].enabled or settings.enabled[a]
                                        for a in AXES},
                               cfg=new)
        except ControlError as exc:
            log.error("reload_refused", reason=str(exc), kept="running configuration")
            return False
        try:
            logsetup.configure(new.logging.format, new.logging.level)
        except Exception as exc:  # noqa: BLE001 - the reload stands; say why logging did not follow
            log.warning("logging_reconfigure_failed", reason=f"{type(exc).__name__}: {exc}",
                        kept="previous logging set-up")
        log.info("reloaded", path=self.config_path)
        notify.ready(status=status_line())
        return True

    # ------------------------------------------------------------------ stop
    def stopping(self) -> None:
        self.state = "stopping"
        notify.stopping(status="stopping: fading corrections to zero")
        log.info("stopping")

    def stopped(self) -> None:
        self.state = "stopped"

    def stop_loop(self, t_end: float) -> None:
        """Ask the loop to stop (it fades, closes the driver) and wait until ``t_end``; then
        kill it."""
        if self._proc is None:
            return
        try:
            self.status_blk.ints[shm.S_STOP] = 1
        except Exception:
            pass
        self._proc.join(max(0.1, t_end - time.monotonic()))
        if self._proc.is_alive():
            log.error("loop_did_not_stop", action="terminate")
            self.kill_loop()

    def kill_loop(self) -> None:
        if self._proc is None:
            return
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)

    def free_memory(self) -> None:
        """Free the ring and the status block (after shutdown)."""
        for b in (self.ring, self.status_blk):
            if b is not None:
                b.close()
                b.unlink()
        self.ring = None
        self.status_blk = None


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
