"""The ``ambd`` supervisor: builds the daemon's parts and wires them together.

It owns nothing but the parts and the order things happen in; each part states its own
contract:

* ``daemon/params.py`` ``Settings`` — the running config, the live axis settings, the change
  lock and the parameter block the loop reads;
* ``daemon/lifecycle.py`` ``Lifecycle`` — the loop process, the ring and status block, the
  daemon state, signals, systemd and the SIGHUP reload;
* ``daemon/monitor.py`` ``Monitor`` — the telemetry drain, faults, the loop's health,
  subscriptions; ``AutoReset`` — bounded automatic recovery;
* ``daemon/baseline.py`` ``Baseline`` — the references attenuation is measured against;
* ``daemon/recorder.py`` ``Recording`` — the recording being written;
* ``daemon/identify.py`` ``Identification`` — the secondary-path identification;
* ``daemon/api.py`` ``ControlAPI`` — what the control socket (``daemon/control.py``) calls.

Threads (all in the supervisor process, never in the hard loop): the main thread (start-up,
signals, reloads, ``--enable-at`` / ``--seconds``: :meth:`Supervisor.run`), the monitor (every
5 ms) and the control server's threads calling the ControlAPI.  Nothing here is RT-safe.

May import: every module above, daemon.config, daemon.control, daemon.errors, daemon.notify.
"""

from __future__ import annotations

import gc
import os
import time

import structlog

from daemon import notify
from daemon import recorder as R
from daemon.api import ControlAPI
from daemon.baseline import Baseline
from daemon.config import Config, default_socket_path
from daemon.control import ControlServer
from daemon.errors import ControlError
from daemon.identify import Identification
from daemon.lifecycle import Lifecycle, StopRequested
from daemon.monitor import AutoReset, Monitor
from daemon.params import Settings

__all__ = ["Supervisor", "StopRequested"]     # what Supervisor.start may raise, for its caller

log = structlog.get_logger("ambd")


class Supervisor:
    """Start with :meth:`start`, run with :meth:`run`, stop with :meth:`shutdown`, free with
    :meth:`close`.  :attr:`api` is the ControlAPI (``docs/architecture.md``).  ``config_path``
    and ``overrides`` are kept for SIGHUP reloads (the same command-line overrides apply
    again)."""

    def __init__(self, cfg: Config, config_path: str | None = None, overrides=(),
                 socket_path: str | None = None, serve_control: bool = True,
                 driver_factory: str | None = None):
        self.socket_path = socket_path or cfg.control.socket or default_socket_path()
        self.serve_control = serve_control
        self.settings = Settings(cfg)
        self.life = Lifecycle(cfg, config_path, overrides, driver_factory)
        self.monitor = Monitor(self.settings, self.life)
        self.ident = Identification(self.settings, self.life, self.monitor)
        self.baseline = Baseline(self.settings, self.monitor.hist, self.ident)
        self.recording = R.Recording(self.settings)
        self.autoreset = AutoReset(self.settings, self.monitor, self.life, self.ident)
        self.monitor.connect(sinks=(self.baseline.on_records, self.recording.feed),
                             after_drain=self.autoreset.poll)
        self.api = ControlAPI(self.settings, self.life, self.monitor, self.autoreset,
                              self.baseline, self.recording, self.ident)
        self._server: ControlServer | None = None
        self._final: dict | None = None     # the summary taken before the shutdown fade
        self.exit_code = 0

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        """Create the shared memory, start the loop process, wait until it ticks, start the
        control server, then tell systemd READY=1.  Raises RuntimeError with the loop's reason
        when it cannot start, :class:`StopRequested` when a stop signal came first."""
        cfg = self.settings.cfg
        notify.status(f"starting: {cfg.driver.kind} driver, compiling kernels")
        names = self.life.create_memory()
        names.update(self.settings.open())
        names.update(self.ident.setup())
        self.life.spawn(cfg, names)
        if self.serve_control:
            c = cfg.control
            self._server = ControlServer(self.api, self.socket_path, c.mode, c.group)
            self._server.start()
            log.info("control socket listening", path=self.socket_path)
        self.life.running()
        self.monitor.start()
        notify.ready(status=self.monitor.status_line())
        log.info("ready", socket=self.socket_path if self._server else None)

    def install_signals(self) -> None:
        """SIGTERM/SIGINT → stop (fade first), SIGHUP → reload.  Call before :meth:`start` so a
        signal during start-up is handled too."""
        self.life.install_signals()

    def request_stop(self) -> None:
        self.life.stop_evt.set()

    # ------------------------------------------------------------------ run
    def run(self, seconds: float | None = None, enable_at: float | None = None,
            enable_axes=None) -> int:
        """Main-thread loop: signals, reloads and timed actions until stopped.  Returns the
        exit code (0 after a normal stop)."""
        life = self.life
        life.install_signals()
        t0 = life.ready_t or time.monotonic()
        enabled_done = enable_at is None
        while not life.stop_evt.is_set():
            now = time.monotonic() - t0
            if not enabled_done and now >= enable_at:
                enabled_done = True
                try:
                    self.api.enable(enable_axes, {"uid": os.getuid(), "pid": os.getpid(),
                                                  "gid": os.getgid(), "via": "--enable-at"})
                except ControlError as exc:
                    log.error("enable_at_failed", reason=str(exc))
            if seconds is not None and now >= seconds:
                log.info("run_time_elapsed", seconds=seconds)
                break
            if life.reload_evt.is_set():
                life.reload_evt.clear()
                self.reload()
            if life.failed:
                self.exit_code = 1
                break
            wait = 0.05
            if not enabled_done:
                wait = min(wait, max(0.0, enable_at - now))
            if seconds is not None:
                wait = min(wait, max(0.0, seconds - now))
            life.stop_evt.wait(wait)
        if life.failed:
            log.error("loop_failed_exit", reason=life.failed, exit_code=1)
            self.exit_code = 1          # a dead loop is a failure: Restart=on-failure acts
        self.shutdown()
        return self.exit_code

    def reload(self) -> bool:
        """SIGHUP: the config file again (``Lifecycle.reload``).  Returns True when applied."""
        return self.life.reload(self.settings, self.ident.running, self.monitor.status_line)

    # ------------------------------------------------------------------ stop
    def shutdown(self) -> None:
        """Fade the corrections to zero, stop the loop, close the driver (in the loop), stop
        the control server, free the shared memory.  Bounded by safety.shutdown_timeout_s."""
        life, settings = self.life, self.settings
        if life.state in ("stopped",):
            return
        t_end = time.monotonic() + settings.cfg.safety.shutdown_timeout_s
        if life.pid is not None and life.ring is not None:
            try:
                self.monitor.drain()
                self._final = self.api.summary()     # the figures as they were, before the fade
            except Exception as exc:  # noqa: BLE001
                log.warning("summary_failed", reason=str(exc))
        life.stopping()
        if life.alive() and any(settings.enabled.values()) and not life.failed:
            try:
                settings.apply(enabled={a: False for a in settings.enabled}, rollback=False,
                               timeout=max(0.05, min(1.0, t_end - time.monotonic())))
                fade = max(ax.fade_s for ax in settings.axes.values())
                time.sleep(min(fade + 5.0 / settings.cfg.fs, max(0.0, t_end - time.monotonic())))
            except ControlError as exc:
                log.warning("fade_out_incomplete", reason=str(exc))
        if self._server is not None:
            try:
                self._server.stop()
            except Exception as exc:  # noqa: BLE001
                log.warning("control_stop_failed", reason=str(exc))
        self.monitor.stop(1.0)
        self.monitor.drain()              # the last records (summary, recorder)
        self.recording.finish(R.ENDED_SHUTDOWN)
        life.stop_loop(t_end)
        self.monitor.end_subscriptions()
        life.stopped()
        log.info("stopped", exit_code=self.exit_code)

    def close(self) -> None:
        """Free the shared memory (after shutdown)."""
        self.monitor.stop(2.0)
        gc.collect()
        self.settings.close()
        self.life.free_memory()
        self.ident.close()

    def summary(self) -> dict:
        """The ``--summary-json`` object (``ControlAPI.summary``); once stopping, the figures
        taken before the shutdown fade, with the loop's and the driver's counters now."""
        if self.life.state in ("stopping", "stopped") and self._final:
            final = dict(self._final)
            final["loop"] = {k: v for k, v in self.api.loop_stats().items() if k in final["loop"]}
            final["driver"] = self.api.driver_status()
            return final
        return self.api.summary()
