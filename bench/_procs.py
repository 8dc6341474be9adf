"""Helpers for the runs that start ``ambd`` and ``amb-hil serve`` as real processes.

Shared by the soak and torture benches and the end-to-end tests (``from bench._procs import
...``: both run from the checkout; it lives in ``bench`` because a bench must not import
``tests``, tests/unit/test_layering.py).  Nothing here imports pytest or our packages at import time (the
benches need neither pytest nor the daemon in their own process until they run); not
real-time code.

``busy_cores()``: the self-made noise of the real-time runs, one busy process per core at
normal priority.  ``ServeProc`` / ``AmbdProc``: one ``amb-hil serve`` / ``ambd`` with its log
in a file; ``mcast_group()``: a random udp_multicast group for a CAN run.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

#: one busy process: a tight loop at normal priority (SCHED_OTHER, nice 0, whatever its parent
#: ran at) that ends by itself after argv[1] s, or as soon as its parent (pid argv[2], given:
#: the parent may die before this one has started) is gone: a SIGKILLed test run leaks nothing
_BUSY = """
import os, sys, time
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
os.setpriority(os.PRIO_PROCESS, 0, 0)
end, parent = time.monotonic() + float(sys.argv[1]), int(sys.argv[2])
while os.getppid() == parent and time.monotonic() < end:
    for _ in range(20000):
        pass
"""


@contextlib.contextmanager
def busy_cores(n: int | None = None, seconds: float = 900.0):
    """Run ``n`` (default: one per CPU this process may use) busy processes at normal priority
    while the ``with`` body runs; yields their pids.  They stop at the end of the body (SIGKILL,
    reaped), after ``seconds`` at the latest, or when this process dies."""
    if n is None:
        n = len(os.sched_getaffinity(0))
    procs = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen([PY, "-c", _BUSY, str(seconds), str(os.getpid())],
                                          stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          close_fds=True))
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            p.wait(10)


def warm_numba_cache(timeout: float = 900.0) -> subprocess.CompletedProcess:
    """Run ``ambd --sim --lockstep`` for 1 s, so that the numba cache (``child_env``) holds the
    plant, bank and loop kernels before a real-time run: a cold compile beside busy processes
    takes minutes.  The finished process (check ``returncode``)."""
    return subprocess.run([PY, "-m", "daemon.cli", "--sim", "--lockstep", "--seconds", "1",
                           "--no-control", "--summary-json"], capture_output=True, text=True,
                          timeout=timeout, env=child_env(), cwd=ROOT)


def mcast_group() -> tuple[str, int]:
    """A random administratively scoped multicast group and port: parallel runs cannot collide."""
    r = random.SystemRandom()
    return f"239.74.{r.randint(1, 254)}.{r.randint(1, 254)}", r.randint(20000, 60000)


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


def alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (exists and is neither a zombie nor dead)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def ambd_serial(cfg, link: str, sock: str, log, *args: str) -> subprocess.Popen:
    """``ambd --config cfg --driver serial --url link --socket sock *args`` with the summary
    JSON on stdout (a pipe) and the JSON log on ``log`` (an open file); see ``AmbdProc`` for
    one that writes its own config."""
    return subprocess.Popen([PY, "-m", "daemon.cli", "--config", str(cfg), "--driver", "serial",
                             "--url", link, "--socket", sock, *args, "--summary-json",
                             "--log-format", "json"],
                            stdout=subprocess.PIPE, stderr=log, text=True, env=child_env(),
                            cwd=ROOT)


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
    connected ``daemon.ambctl_client.Client`` (5 s per call while waiting; 30 s per call once
    it answered: a supervisor beside busy cores and other SCHED_FIFO loops has been seen silent
    for more than 5 s).  Raises ``error(exited(returncode))``
    if ambd exits first, ``error("ambd did not become ready")`` once ``timeout`` s have passed;
    ``error`` defaults to a pytest failure."""
    from daemon.ambctl_client import Client
    end = time.monotonic() + timeout
    ctl = Client(sock, timeout=5.0)
    while True:
        if proc.poll() is not None:
            raise error(exited(proc.returncode))
        try:
            ctl.call("version")
            ctl.timeout = 30.0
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
        from daemon.ambctl_client import Client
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


class ServeProc:
    """One ``amb-hil serve --json`` process in real time, stderr in ``tmp/<name>.err``: over a
    pty at ``link`` (``transport="serial"``) or python-can udp_multicast on ``group``
    (``"can"``), at SCHED_FIFO ``priority`` ("0": the default scheduler)."""

    def __init__(self, tmp: Path, name: str, transport: str, link=None, group=None,
                 priority: str = "0", args=(), error=_failed):
        self.err_path = Path(tmp) / f"{name}.err"
        self.err = open(self.err_path, "w")
        self.error = error
        cmd = [PY, "-m", "hil_sim.serve", "--transport", transport, "--json",
               "--rt-priority", str(priority), *args]
        if transport == "serial":
            cmd += ["--link", str(link)]
        else:
            cmd += ["--can-interface", "udp_multicast", "--can-channel", group[0],
                    "--can-opt", f"port={group[1]}"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env=child_env(), cwd=ROOT)
        self.summary = None

    def wait_ready(self, timeout=120.0) -> float:
        return wait_ready_line(self.proc, self.err_path, timeout, error=self.error)

    def stop(self) -> dict | None:
        """SIGTERM (clean stop, JSON summary on stdout); SIGKILL if it does not stop."""
        if self.err.closed:
            return self.summary
        out = terminate(self.proc, 20, 10)
        self.err.close()
        if out and out.strip():
            try:
                self.summary = json.loads(out.strip().splitlines()[-1])
            except json.JSONDecodeError:
                pass
        return self.summary


class AmbdProc:
    """``ambd`` with a control socket, the JSON log in ``tmp/<name>.log`` and the summary on
    stdout: on the embedded rig (``driver="sim"``), over the pty ``link`` (``"serial"``) or
    udp_multicast ``group`` (``"can"``); ``--seconds``, ``--enable-at`` for ``axes`` (a
    comma list; None: all), the loop at ``priority`` (None: ``loop.priority``, 80); ``config``
    more YAML for its file (not ``loop:``: that holds ``ready_timeout_s`` and ``loop_opts``,
    more ``key: value`` of the loop mapping); ``args`` more command-line arguments (e.g.
    ``["--lockstep"]``)."""

    def __init__(self, tmp: Path, name: str, driver: str, link=None, group=None,
                 seconds: float = 8.0, enable_at: float | None = 0.5, axes: str | None = None,
                 priority: str | None = None, config: str = "", ready_timeout_s: float = 600.0,
                 error=_failed, loop_opts: str = "", args=()):
        tmp = Path(tmp)
        self.error = error
        self.sock = str(tmp / f"{name}.sock")
        self.log_path = tmp / f"{name}.log"
        self.log = open(self.log_path, "w")
        cfg = tmp / f"{name}.yaml"
        # a cold numba cache beside busy processes compiles for minutes (the default: 120 s)
        loop = f"ready_timeout_s: {ready_timeout_s}" + (f", {loop_opts}" if loop_opts else "")
        text = f"telemetry: {{record_dir: '{tmp}'}}\nloop: {{{loop}}}\n"
        if driver == "sim":
            text += "driver: {kind: sim}\n"
        elif driver == "serial":
            text += f"driver: {{kind: serial, serial: {{url: '{link}'}}}}\n"
        else:       # the CLI has no port flag: the can driver passes these to can.Bus() unchanged
            text += (f"driver:\n  kind: can\n  can: {{interface: udp_multicast, "
                     f"channel: '{group[0]}', port: {group[1]}, fd: true}}\n")
        cfg.write_text(text + config)
        cmd = [PY, "-m", "daemon.cli", "--config", str(cfg), "--socket", self.sock,
               "--seconds", str(seconds), "--summary-json", "--log-format", "json"]
        if priority is not None:
            cmd += ["--priority", str(priority)]
        if enable_at is not None:
            cmd += ["--enable-at", str(enable_at)]
            if axes:
                cmd += ["--axes", axes]
        cmd += list(args)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=child_env(), cwd=ROOT)
        self.poller = None

    def wait_ready(self, timeout: float = 660.0, poll_period_s: float = 0.01):
        """Until the control socket answers (a cold numba cache compiles for minutes); then
        start polling ``status`` every ``poll_period_s`` (``self.poller``)."""
        wait_control(self.proc, self.sock, timeout, poll_s=0.05, error=self.error,
                     exited=lambda rc: f"ambd exited {rc}: {self.log_path.read_text()[-3000:]}").close()
        self.poller = Poller(self.sock, period_s=poll_period_s)
        self.poller.start()

    def loop_pid(self) -> int | None:
        """The hard loop's pid: ``status.loop.pid`` where the daemon reports it, else its
        ``loop_starting`` log line."""
        st = self.poller.latest() if self.poller is not None else {}
        pid = st.get("loop", {}).get("pid")
        if pid:
            return int(pid)
        return next((e["pid"] for e in self.events() if e.get("event") == "loop_starting"), None)

    def finish(self, timeout=60.0) -> dict:
        """Wait for --seconds to run out; the summary JSON (stdout is exactly one object)."""
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        finally:
            self.close()
        if self.proc.returncode != 0:
            raise self.error(f"ambd exited {self.proc.returncode}: {self.log_path.read_text()[-3000:]}")
        return json.loads(out)

    def close(self):
        if self.poller is not None:
            self.poller.stop_evt.set()
            self.poller.join(5)
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()
        self.log.close()

    def events(self) -> list[dict]:
        out = []
        for ln in self.log_path.read_text().splitlines():
            if ln.startswith("{"):
                try:
                    out.append(json.loads(ln))
                except json.JSONDecodeError:
                    pass      # a line still being written
        return out
