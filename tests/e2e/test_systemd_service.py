"""ambd under a service manager: readiness, watchdog pings, reload and stop over sd_notify; the
installed service as user ambd with only the unit's privileges; the installed operator tools;
the exit status a bad config gives.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
from pathlib import Path

import pytest

from bench._procs import terminate

from tests._systemd_files import (
    ANALYZE, INSTALLED_AMBD, ROOT, SECCOMP_LOAD, SVC, SYSTEMD, _effective_allow_list,
    _libseccomp_usable, _seconds, one)


SO_TIMESTAMPNS = 35     # <asm-generic/socket.h>; SCM_TIMESTAMPNS has the same value


def _recv_stamped(sock) -> tuple[float, str]:
    import struct

    data, anc, _, _ = sock.recvmsg(4096, 64)
    for level, kind, payload in anc:
        if level == 1 and kind == SO_TIMESTAMPNS:       # SOL_SOCKET
            sec, nsec = struct.unpack("qq", payload[:16])
            return sec + nsec * 1e-9, data.decode()
    raise AssertionError("datagram without a kernel timestamp")


class _Manager:
    """Plays systemd's side of Type=notify: a datagram socket in $NOTIFY_SOCKET, the watchdog
    variables, and a record of (time, message) for every notification."""

    def __init__(self, tmp_path, watchdog_usec: int):
        import uuid

        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        name = f"ambalance-mgr-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.sock.bind("\0" + name)
        # the kernel stamps each datagram on arrival (CLOCK_REALTIME): intervals between
        # notifications do not depend on when this test gets round to reading them
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.env = {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": str(watchdog_usec)}
        self.messages: list[tuple[float, str]] = []
        self.tmp = tmp_path

    def start(self, *extra: str):
        import sys
        import time

        cfg = self.tmp / "ambd.yaml"
        if not cfg.exists():
            shutil.copy(SYSTEMD / "ambd-sim.yaml", cfg)
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        env.update(self.env, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
        self.log = open(self.tmp / "ambd.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daemon.cli", "--config", str(cfg),
             "--socket", str(self.tmp / "control.sock"), "--priority", "0", "--log-format",
             "json", *extra],
            stdout=self.log, stderr=subprocess.STDOUT, env=env, cwd=self.tmp)
        self.t0 = time.monotonic()
        return cfg

    def wait_for(self, prefix: str, timeout: float) -> float:
        """Collect notifications until one contains the line ``prefix``; its arrival time."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, min(0.5, deadline - time.monotonic())))
            try:
                stamp, data = _recv_stamped(self.sock)
            except TimeoutError:
                if self.proc.poll() is not None:
                    break
                continue
            self.messages.append((stamp, data))
            if any(ln.startswith(prefix) for ln in data.splitlines()):
                return stamp
        raise AssertionError(f"no {prefix!r} within {timeout} s (exit {self.proc.poll()}); "
                             f"got {[m for _, m in self.messages][-8:]}; log:\n{self.log_text()[-3000:]}")

    def collect(self, seconds: float) -> None:
        import time

        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.sock.settimeout(max(0.01, end - time.monotonic()))
            try:
                self.messages.append(_recv_stamped(self.sock))
            except TimeoutError:
                pass

    def pings(self, after: float = 0.0) -> list[float]:
        return [t for t, m in self.messages if "WATCHDOG=1" in m.splitlines() and t >= after]

    def log_events(self) -> list[dict]:
        import json

        out = []
        for ln in self.log_text().splitlines():
            try:
                out.append(json.loads(ln))
            except ValueError:
                pass
        return out

    def log_text(self) -> str:
        self.log.flush()
        return (self.tmp / "ambd.log").read_text()

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.log.close()
        self.sock.close()


@pytest.fixture
def manager(tmp_path):
    m = _Manager(tmp_path, watchdog_usec=600_000)      # pings due every 0.3 s
    yield m
    m.close()


READY_TIMEOUT_S = 240.0    # a cold numba cache on a busy 2-core machine


@pytest.mark.slow
@pytest.mark.realtime      # a wall-clock bound: never beside another worker
def test_ambd_ready_watchdog_reload_and_stop_under_a_service_manager(manager):
    """READY=1 only after the loop is ticking; WATCHDOG=1 at the half period; SIGHUP with a
    bad file → RELOADING=1, refused, READY=1 again and still running; SIGTERM → STOPPING=1 and
    exit 0 well inside TimeoutStopSec."""
    import time

    cfg = manager.start()
    t_ready = manager.wait_for("READY=1", READY_TIMEOUT_S)
    events = [e.get("event") for e in manager.log_events()]
    assert "loop_ready" in events, events               # logged before READY=1 was sent
    ready_msg = [m for t, m in manager.messages if t == t_ready][0]
    assert "STATUS=" in ready_msg
    print("startup notifications:", [m.replace("\n", " | ") for _, m in manager.messages])

    manager.collect(2.0)
    pings = manager.pings(after=t_ready)
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    print(f"{len(pings)} watchdog pings in 2 s after READY; gaps {[round(g, 3) for g in gaps]}")
    assert len(pings) >= 4, "expected a ping every 0.3 s"
    assert min(gaps) >= 0.25, "pings faster than the half period (a burst)"
    assert max(gaps) < 0.6, "a gap as long as the whole watchdog timeout"

    good = cfg.read_text()
    cfg.write_text(good.replace("fs: 2000.0", "fs: -5"))
    n_before = len(manager.messages)
    manager.proc.send_signal(signal.SIGHUP)
    manager.wait_for("RELOADING=1", 10)
    manager.wait_for("READY=1", 10)
    time.sleep(0.2)
    assert manager.proc.poll() is None, "a bad config on SIGHUP must not stop the daemon"
    refused = [e for e in manager.log_events() if e.get("event") == "reload_refused"]
    assert refused and "fs" in refused[-1]["reason"]
    assert len(manager.messages) > n_before
    cfg.write_text(good)

    t_term = time.time()
    manager.proc.send_signal(signal.SIGTERM)
    manager.wait_for("STOPPING=1", 10)
    rc = manager.proc.wait(_seconds(one("TimeoutStopSec")))
    took = time.time() - t_term
    print(f"SIGTERM → exit {rc} in {took:.2f} s (TimeoutStopSec={one('TimeoutStopSec')})")
    assert rc == 0


@pytest.mark.slow
@pytest.mark.realtime      # a wall-clock bound: never beside another worker
def test_watchdog_pings_stop_when_the_loop_dies(manager):
    """Kill the hard-loop process: the supervisor must stop feeding the watchdog at once (so
    systemd would act even if the supervisor hung afterwards) and exit non-zero, which is what
    Restart=on-failure restarts."""
    import time

    manager.start()
    manager.wait_for("READY=1", READY_TIMEOUT_S)
    manager.collect(0.8)
    assert manager.pings(), "no watchdog pings while the loop was ticking"
    loop_pid = [e for e in manager.log_events() if e.get("event") == "loop_ready"][-1]["pid"]
    assert loop_pid != manager.proc.pid
    t_kill = time.time()
    os.kill(loop_pid, signal.SIGKILL)
    manager.collect(1.5)
    late = [round(t - t_kill, 3) for t in manager.pings(after=t_kill + 0.1)]
    assert not late, f"watchdog still fed {late} s after the loop died"
    rc = manager.proc.wait(15)
    print(f"loop killed → supervisor exit {rc}; "
          f"{len(manager.pings(after=t_kill))} pings after the kill (within 0.1 s)")
    assert rc != 0, "a dead loop must end in a failure exit so Restart=on-failure acts"


INSTALLED_PY = "/opt/ambalance/venv/bin/python"

AS_SERVICE = SECCOMP_LOAD + r'''
load_filter(json.load(open(sys.argv[1])))
os.execv(sys.argv[2], sys.argv[2:])
'''


def _installed_ready() -> str | None:
    import pwd

    if os.geteuid() != 0:
        return "needs root"
    if not (os.access(INSTALLED_AMBD, os.X_OK) and os.path.exists("/etc/ambd/ambd.yaml")):
        return "the service is not installed here (sudo make install-service)"
    if shutil.which("setpriv") is None or ANALYZE is None or not _libseccomp_usable():
        return "needs setpriv, systemd-analyze and libseccomp"
    try:
        pwd.getpwnam("ambd")
    except KeyError:
        return "no user ambd"
    return None


@pytest.mark.slow
@pytest.mark.skipif(_installed_ready() is not None, reason=str(_installed_ready()))
def test_installed_service_runs_as_ambd_with_only_the_units_privileges():
    """What systemd would run, minus the mount namespace: ExecStart as User=ambd with only the
    ambient CAP_SYS_NICE CAP_IPC_LOCK, NoNewPrivileges, the unit's system-call filter (EPERM),
    the unit's Environment= and directories.  It must reach READY=1, its loop must hold
    SCHED_FIFO and locked memory, the control socket must answer root and refuse nobody, and
    SIGTERM must end in STOPPING=1 and exit 0."""
    import json
    import pwd
    import sys
    import time
    import uuid

    import pathlib
    import tempfile

    pw = pwd.getpwnam("ambd")
    # pytest's tmp_path is under a 0700 directory; user ambd needs to reach these files
    tmp_path = pathlib.Path(tempfile.mkdtemp(prefix="ambsvc", dir="/tmp"))
    try:
        _run_installed_service(tmp_path, pw)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)


def _run_installed_service(tmp_path, pw):
    import json
    import sys
    import time
    import uuid

    dirs = {}
    for key, sub in (("RUNTIME_DIRECTORY", "run"), ("STATE_DIRECTORY", "lib"),
                     ("LOGS_DIRECTORY", "log")):
        d = tmp_path / sub
        d.mkdir()
        os.chown(d, pw.pw_uid, pw.pw_gid)
        os.chmod(d, 0o750)
        dirs[key] = str(d)
    os.chmod(tmp_path, 0o755)
    cache = "/var/cache/ambd"                     # warm across runs, as CacheDirectory= is
    os.makedirs(cache, exist_ok=True)
    os.chown(cache, pw.pw_uid, pw.pw_gid)
    (tmp_path / "allowed.json").write_text(json.dumps(sorted(_effective_allow_list())))
    (tmp_path / "as_service.py").write_text(AS_SERVICE)

    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"ambalance-svc-{uuid.uuid4().hex[:8]}"
    rx.bind("\0" + name)
    rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    env = dict(kv.split("=", 1) for value in SVC["Environment"] for kv in value.split())
    assert env["NUMBA_CACHE_DIR"] == cache
    env.update(dirs, PATH="/usr/bin:/bin", NOTIFY_SOCKET="@" + name, WATCHDOG_USEC="3000000",
               CACHE_DIRECTORY=cache, HOME="/var/lib/ambd", LANG="C.UTF-8")
    caps = "+sys_nice,+ipc_lock"
    assert set(one("AmbientCapabilities").split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    exec_start = one("ExecStart").split()
    cmd = ["setpriv", f"--reuid={one('User')}", f"--regid={one('Group')}",
           f"--groups={one('SupplementaryGroups')}", f"--inh-caps=-all,{caps}",
           f"--ambient-caps=-all,{caps}", f"--bounding-set=-all,{caps}", "--no-new-privs",
           INSTALLED_PY, str(tmp_path / "as_service.py"), str(tmp_path / "allowed.json"),
           *exec_start]
    log_path = tmp_path / "ambd.log"
    msgs: list[tuple[float, str]] = []
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd="/")
        try:
            deadline = time.time() + READY_TIMEOUT_S
            while not any("READY=1" in m for _, m in msgs):
                rx.settimeout(0.5)
                try:
                    msgs.append(_recv_stamped(rx))
                except TimeoutError:
                    if proc.poll() is not None or time.time() > deadline:
                        pytest.fail(f"no READY=1 (exit {proc.poll()}):\n"
                                    f"{log_path.read_text()[-3000:]}")
            t_ready = time.time()
            time.sleep(3.5)                       # two watchdog periods of 1.5 s
            events = [json.loads(ln) for ln in log_path.read_text().splitlines()
                      if ln.startswith("{")]
            loop = [e for e in events if e.get("event") == "loop_ready"][-1]
            lp = loop["pid"]
            stat_fields = open(f"/proc/{lp}/stat").read().rsplit(")", 1)[1].split()
            status = {ln.split(":")[0]: ln.split(":", 1)[1].strip()
                      for ln in open(f"/proc/{lp}/status")}
            sock = os.path.join(dirs["RUNTIME_DIRECTORY"], "control.sock")
            ambctl = os.path.join(os.path.dirname(INSTALLED_AMBD), "ambctl")
            as_root = subprocess.run([ambctl, "--socket", sock, "status", "--json"],
                                     capture_output=True, text=True, timeout=30)
            as_nobody = subprocess.run(["setpriv", "--reuid=nobody", "--regid=nogroup",
                                        "--clear-groups", ambctl, "--socket", sock, "status"],
                                       capture_output=True, text=True, timeout=30)
            t_term = time.time()
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(_seconds(one("TimeoutStopSec")))
            took = time.time() - t_term
            rx.settimeout(0.3)
            try:
                while True:
                    msgs.append(_recv_stamped(rx))
            except TimeoutError:
                pass
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            rx.close()
    pings = [t for t, m in msgs if m.strip() == "WATCHDOG=1" and t >= t_ready - 0.5]
    print(f"loop pid {lp}: policy {stat_fields[38]} rt_priority {stat_fields[37]}, "
          f"VmLck {status['VmLck']}, CapEff {status['CapEff']}, Seccomp {status['Seccomp']}, "
          f"NoNewPrivs {status['NoNewPrivs']}; {len(pings)} watchdog pings; "
          f"SIGTERM -> exit {rc} in {took:.2f} s; nobody: {as_nobody.stderr.strip()[:80]}")
    assert int(stat_fields[38]) == os.SCHED_FIFO and int(stat_fields[37]) == loop["priority"]
    assert int(status["VmLck"].split()[0]) > 0, "mlockall did not lock anything"
    assert status["Uid"].split()[0] == str(pw.pw_uid)
    assert status["Seccomp"] == "2" and status["NoNewPrivs"] == "1"
    assert int(status["CapEff"], 16) == (1 << 23) | (1 << 14)   # CAP_SYS_NICE | CAP_IPC_LOCK
    assert as_root.returncode == 0 and json.loads(as_root.stdout)["state"] == "running"
    assert as_nobody.returncode != 0 and "permission denied" in as_nobody.stderr
    assert pings, "no watchdog pings"
    assert any(m.startswith("STOPPING=1") for _, m in msgs)
    assert rc == 0


def _tools_ready() -> str | None:
    if os.geteuid() != 0:
        return "needs root (to run the installed tools as an unprivileged user with setpriv)"
    if shutil.which("setpriv") is None or shutil.which("make") is None:
        return "needs setpriv and make"
    return None


@pytest.mark.slow
@pytest.mark.skipif(_tools_ready() is not None, reason=str(_tools_ready()))
def test_install_gives_an_operator_status_plot_man_and_completion_on_the_path():
    """`make install-tools` (the part of install-service that installs the package) into a
    scratch prefix: a user who is not root, with only the socket's group, finds ambctl on the
    PATH (BINDIR), `ambctl status` answers against a running daemon, `ambctl plot` writes a PNG
    (the plot extra is installed), and the man pages and completions are in place."""
    import grp
    import json
    import sys
    import tempfile
    import time

    tmp = Path(tempfile.mkdtemp(prefix="ambtools", dir="/tmp"))
    os.chmod(tmp, 0o755)
    py = "/usr/bin/python3" if os.path.exists("/usr/bin/python3") else shutil.which("python3")
    dirs = {"SERVICE_PREFIX": tmp / "opt", "BINDIR": tmp / "bin", "MANDIR": tmp / "man",
            "BASHCOMPDIR": tmp / "bash", "ZSHCOMPDIR": tmp / "zsh"}
    proc = daemon = None
    try:
        t0 = time.monotonic()
        inst = subprocess.run(["make", "-s", "-C", str(ROOT), "install-tools", f"SERVICE_PY={py}"]
                              + [f"{k}={v}" for k, v in dirs.items()],
                              capture_output=True, text=True, timeout=1800)
        print(f"install-tools: exit {inst.returncode} in {time.monotonic() - t0:.0f} s")
        assert inst.returncode == 0, inst.stderr[-3000:]
        for prog in ("ambd", "ambctl", "amb-hil"):
            assert os.access(dirs["BINDIR"] / prog, os.X_OK)
            assert (dirs["MANDIR"] / "man1" / f"{prog}.1").read_text().startswith(".TH")
            assert "complete -o bashdefault -F _shtab_" in (dirs["BASHCOMPDIR"] / prog).read_text()
            assert (dirs["ZSHCOMPDIR"] / f"_{prog}").exists()

        # a daemon (the checkout's, warm numba cache) whose socket admits group `users`
        group = grp.getgrgid(100).gr_name if 100 in [g.gr_gid for g in grp.getgrall()] else None
        assert group, "expected group 100 (users) on this machine"
        run = tmp / "run"
        run.mkdir(mode=0o755)
        os.chmod(run, 0o755)
        cfg = tmp / "ambd.yaml"
        cfg.write_text(f"control:\n  socket: {run / 'control.sock'}\n  group: {group}\n"
                       "loop:\n  priority: 0\n  ready_timeout_s: 300\n")
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba-cache"))
        err = open(tmp / "ambd.err", "w")
        daemon = subprocess.Popen([sys.executable, "-m", "daemon.cli", "--config", str(cfg),
                                   "--sim", "--lockstep", "--log-format", "json"],
                                  stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT, env=env)
        end = time.monotonic() + 330
        while "loop ready" not in (tmp / "ambd.err").read_text():
            assert daemon.poll() is None and time.monotonic() < end, \
                (tmp / "ambd.err").read_text()[-2000:]
            time.sleep(0.1)
        (tmp / "rec").mkdir(mode=0o777)
        os.chmod(tmp / "rec", 0o777)
        user = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--groups=100", "env", "-i",
                f"PATH={dirs['BINDIR']}:/usr/bin:/bin", f"AMBD_SOCKET={run / 'control.sock'}",
                f"HOME={tmp / 'rec'}", "LANG=C.UTF-8"]
        st = subprocess.run(user + ["ambctl", "status", "--json"], capture_output=True,
                            text=True, timeout=60, cwd="/")
        assert st.returncode == 0, st.stderr
        assert json.loads(st.stdout)["state"] == "running"
        rec = subprocess.run(user + ["ambctl", "record", str(tmp / "rec" / "run.csv"),
                                     "--seconds", "0.5"], capture_output=True, text=True,
                             timeout=120, cwd="/")
        assert rec.returncode == 0, rec.stderr
        for f in (tmp / "rec").iterdir():
            os.chmod(f, 0o644)
        plot = subprocess.run(user + ["ambctl", "plot", str(tmp / "rec" / "run.csv"), "-o",
                                      str(tmp / "rec" / "run.png")], capture_output=True,
                              text=True, timeout=300, cwd="/")
        print(st.stderr, rec.stdout, plot.stdout, plot.stderr[-500:])
        assert plot.returncode == 0, plot.stderr
        assert (tmp / "rec" / "run.png").read_bytes()[:4] == b"\x89PNG"
        if shutil.which("man"):
            man = subprocess.run(user + ["man", "-l", str(dirs["MANDIR"] / "man1" / "ambctl.1")],
                                 capture_output=True, text=True, timeout=60, cwd="/")
            assert man.returncode == 0 and "ambctl status" in man.stdout, man.stderr
    finally:
        if daemon is not None:
            terminate(daemon, 20, 5)
        shutil.rmtree(tmp, ignore_errors=True)


def test_bad_config_exit_status_is_the_one_restart_skips(tmp_path):
    """RestartPreventExitStatus= must be what ambd really returns for a bad config."""
    import sys

    bad = tmp_path / "bad.yaml"
    bad.write_text("fs: -1\n")
    proc = subprocess.run([sys.executable, "-m", "daemon.cli", "--config", str(bad),
                           "--no-control", "--seconds", "1"], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert proc.returncode == int(one("RestartPreventExitStatus")), proc.stderr
    assert "fs" in proc.stderr
