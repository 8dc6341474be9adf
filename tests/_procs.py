"""Helpers for the runs that start ``ambd`` and ``amb-hil serve`` as real processes.

Shared by the end-to-end tests (``from _procs import ...``: pytest puts ``tests/`` on the path)
and the soak (``from tests._procs import ...``: ``python -m bench.soak`` runs from the checkout).
Nothing here imports pytest or our packages at import time (the soak needs neither pytest nor
the daemon in its own process until it runs); not real-time code.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def terminate(proc, timeout: float, kill_timeout: float | None = None) -> str:
    """SIGTERM ``proc`` (if still running), wait ``timeout`` s for it, else SIGKILL and wait
    ``kill_timeout`` s (None: as long as it takes); returns what it wrote on stdout."""
    import signal
    import subprocess
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=kill_timeout)
    return out


def child_env() -> dict:
    """The environment for a child process: the checkout's numba cache unless one is set, no
    ``NOTIFY_SOCKET`` (the child is not a systemd service) and no ``AMBD_*`` overrides."""
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba-cache"))
    env.pop("NOTIFY_SOCKET", None)
    for k in list(env):
        if k.startswith("AMBD_"):
            env.pop(k)
    return env


def _failed(msg: str) -> BaseException:
    import pytest
    return pytest.fail.Exception(msg)


def wait_ready_line(proc, err_path, timeout: float, *, mark: int = 0, poll_s: float = 0.02,
                    tail: int = 2000, error=_failed) -> float:
    """Wait until ``amb-hil serve`` (``proc``) writes its ``ready:`` line to ``err_path`` (its
    stderr, read from byte ``mark`` on); the monotonic time it was seen.  Raises
    ``error("bench exited N: <last tail chars of err_path>")`` (no ``: ...`` when ``tail`` is
    0) if the bench exits first, ``error("bench did not become ready")`` after ``timeout`` s;
    ``error`` defaults to a pytest failure."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with open(err_path) as f:
            f.seek(mark)
            if "ready:" in f.read():
                return time.monotonic()
        if proc.poll() is not None:
            msg = f"bench exited {proc.returncode}"
            if tail:
                msg += f": {Path(err_path).read_text()[-tail:]}"
            raise error(msg)
        time.sleep(poll_s)
    raise error("bench did not become ready")


def wait_control(proc, sock: str, timeout: float, *, poll_s: float, exited, error=_failed):
    """Wait until ``ambd`` (``proc``) answers ``version`` on its control socket ``sock``; the
    connected ``daemon.ambctl.Client`` (5 s call timeout).  Raises ``error(exited(returncode))``
    if ambd exits first, ``error("ambd did not become ready")`` once ``timeout`` s have passed;
    ``error`` defaults to a pytest failure."""
    from daemon.ambctl import Client
    end = time.monotonic() + timeout
    ctl = Client(sock, timeout=5.0)
    while True:
        if proc.poll() is not None:
            raise error(exited(proc.returncode))
        try:
            ctl.call("version")
            return ctl
        except Exception:  # noqa: BLE001 - not listening yet
            ctl.close()
            if time.monotonic() > end:
                raise error("ambd did not become ready")
            time.sleep(poll_s)


class Poller(threading.Thread):
    """Polls ``ambd``'s ``status`` every ``period_s`` (plus the reply time); keeps (monotonic
    time, status) observations in ``obs``; ``errors`` counts failed calls (the daemon is
    stopping, or a slow reply).  Stop with ``stop_evt.set()`` and ``join()``."""

    def __init__(self, sock: str, period_s: float = 0.01):
        super().__init__(daemon=True)
        from daemon.ambctl import Client
        self.client = Client(sock, timeout=5.0)
        self.period_s = period_s
        self.obs: list[tuple[float, dict]] = []
        self.stop_evt = threading.Event()
        self.errors = 0

    def run(self):
        while not self.stop_evt.is_set():
            try:
                self.obs.append((time.monotonic(), self.client.call("status")))
            except Exception:  # noqa: BLE001 - the daemon is stopping, or a slow reply
                self.errors += 1
                self.client.close()
                time.sleep(0.05)
            time.sleep(self.period_s)
        self.client.close()

    def latest(self) -> dict:
        return self.obs[-1][1] if self.obs else {}

    def wait_for(self, pred, timeout: float, what: str, proc=None) -> tuple[float, dict]:
        """The first observation (from now on) satisfying ``pred``; a pytest failure naming
        ``what`` and the last status after ``timeout`` s (sooner once ``proc`` has exited)."""
        i = len(self.obs)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            while i < len(self.obs):
                t, st = self.obs[i]
                i += 1
                if pred(st):
                    return t, st
            if proc is not None and proc.poll() is not None:
                break
            time.sleep(0.005)
        raise _failed(f"timed out after {timeout} s waiting for {what}; last status: "
                      f"{json.dumps(self.latest())[:1500]}")
