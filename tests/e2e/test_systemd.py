"""The systemd unit, sysusers and tmpfiles files, checked by systemd's own tools.

* ``systemd-analyze verify`` on the unit must print nothing at all: it exits 0 on many invalid
  values ("Failed to parse ..., ignoring"), so the test fails on any line it prints — and a
  deliberately broken copy shows that such a line is caught.
* ``systemd-analyze security --offline=yes`` exposure is printed and bounded; the settings the
  real-time loop and numba's JIT need are asserted to stay off.
* The effective system-call allow list (``systemd-analyze syscall-filter`` expanded) keeps the
  calls the loop needs (SCHED_FIFO, affinity, mlockall, JIT mappings).
Skipped only when systemd-analyze is not installed.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import stat
import subprocess
from functools import lru_cache
from pathlib import Path

import pytest

from bench._procs import terminate

ROOT = Path(__file__).resolve().parents[2]
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "ambd.service"
SYSUSERS = SYSTEMD / "ambd.sysusers.conf"
TMPFILES = SYSTEMD / "ambd.tmpfiles.conf"
INSTALLED_AMBD = "/opt/ambalance/venv/bin/ambd"

#: Measured with this unit on systemd 252 (Debian 12): "Overall exposure level ... 2.4 OK"
#: (2.3 without re-allowing @chown for the control socket's group).
#: A small margin above that; a change that weakens the sandbox noticeably fails here.
MAX_EXPOSURE = 2.6

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def _run(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "SYSTEMD_PAGER": "", "SYSTEMD_COLORS": "0",
                               "LC_ALL": "C.UTF-8"})


def _lines(proc: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in (proc.stdout + "\n" + proc.stderr).splitlines() if ln.strip()]


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """section -> key -> list of values (in order; repeated keys accumulate)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            out.setdefault(section, {})
            continue
        assert section is not None, f"setting outside a section: {raw!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {raw!r}"
        out[section].setdefault(key.strip(), []).append(value.strip())
    return out


UNIT_TEXT = UNIT.read_text()
SVC = parse_unit(UNIT_TEXT)["Service"]


def one(key: str) -> str:
    values = SVC.get(key, [])
    assert len(values) == 1, f"{key}= expected exactly once in [Service], found {values}"
    return values[0]


@pytest.fixture
def testable_unit(tmp_path) -> Path:
    """The unit with ExecStart pointing at an executable that exists here (verify checks it)."""
    exe = tmp_path / "ambd"
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    assert UNIT_TEXT.count(INSTALLED_AMBD) == 1
    unit = tmp_path / "ambd.service"
    unit.write_text(UNIT_TEXT.replace(INSTALLED_AMBD, str(exe)))
    return unit


# ------------------------------------------------------------------------------------------
# systemd-analyze verify
# ------------------------------------------------------------------------------------------

@needs_analyze
def test_verify_prints_nothing(testable_unit):
    proc = _run(ANALYZE, "verify", "--man=no", str(testable_unit))
    lines = _lines(proc)
    print(f"systemd-analyze verify: exit {proc.returncode}, {len(lines)} line(s)")
    for ln in lines:
        print("  " + ln)
    assert proc.returncode == 0
    assert lines == [], "systemd-analyze verify printed warnings:\n" + "\n".join(lines)


@needs_analyze
@pytest.mark.parametrize("good, bad", [
    ("WatchdogSec=3s", "WatchdogSec=three"),
    ("LockPersonality=yes", "LockPersonality=maybe"),
    ("RestrictAddressFamilies=AF_UNIX AF_CAN", "RestrictAddressFamilies=AF_UNIX AF_BANANA AF_CAN"),
])
def test_verify_check_catches_an_invalid_value(testable_unit, good, bad):
    # The reason the test above fails on any printed line: verify exits 0 on these.
    text = testable_unit.read_text()
    assert good in text
    testable_unit.write_text(text.replace(good, bad))
    proc = _run(ANALYZE, "verify", "--man=no", str(testable_unit))
    lines = _lines(proc)
    assert lines, f"verify printed nothing for {bad!r}; the warning check would be blind"
    assert any("ambd.service" in ln for ln in lines)


@needs_analyze
def test_documented_verify_step_works_from_the_checkout(tmp_path):
    """`make verify-service` (docs/service.md) verifies the unit before anything is installed
    (plain `systemd-analyze verify systemd/ambd.service` fails there: ExecStart is not
    executable yet), prints one clean line, and fails, showing the line, on a broken copy."""
    make = shutil.which("make")
    assert make, "make is needed for the documented step"
    proc = subprocess.run([make, "-s", "-C", str(ROOT), "verify-service"], capture_output=True,
                          text=True, timeout=120)
    print(proc.stdout + proc.stderr)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "verify-service: systemd/ambd.service: systemd-analyze verify clean"
    assert proc.stderr == ""
    broken = tmp_path / "ambd.service"
    broken.write_text(UNIT_TEXT.replace("WatchdogSec=3s", "WatchdogSec=three"))
    proc = subprocess.run([make, "-s", "-C", str(ROOT), "verify-service",
                           f"SERVICE_UNIT={broken}"], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "three" in proc.stderr and "1 line(s)" in proc.stderr, proc.stderr


# ------------------------------------------------------------------------------------------
# systemd-analyze security
# ------------------------------------------------------------------------------------------

@needs_analyze
def test_security_exposure_reported_and_bounded(testable_unit):
    proc = _run(ANALYZE, "security", "--offline=yes", "--no-pager", str(testable_unit))
    out = proc.stdout + proc.stderr
    m = re.search(r"Overall exposure level for ambd\.service:\s*([0-9.]+)\s+(\S+)", out)
    assert m, f"no overall exposure line in:\n{out[-2000:]}"
    exposure, verdict = float(m.group(1)), m.group(2)
    print(f"systemd-analyze security --offline=yes: exposure {exposure} {verdict} "
          f"(bound {MAX_EXPOSURE})")
    for ln in out.splitlines():
        if ln.startswith("✗"):
            print("  " + " ".join(ln.split()))
    assert exposure <= MAX_EXPOSURE


@needs_analyze
def test_security_json_shows_rt_settings_deliberately_off(testable_unit):
    import json

    proc = _run(ANALYZE, "security", "--offline=yes", "--json=short", "--no-pager",
                str(testable_unit))
    items = {d["name"]: d for d in json.loads(proc.stdout)}
    # "set": true means the restriction is in place.  These three must NOT be.
    assert items["MemoryDenyWriteExecute="]["set"] is False      # numba's JIT
    assert items["RestrictRealtime="]["set"] is False            # SCHED_FIFO
    assert items["SystemCallFilter=~@resources"]["set"] is False  # sched_setscheduler, ...
    # @privileged is excluded except @chown (control.group), so the tool reports it "included":
    assert "chown" in items["SystemCallFilter=~@privileged"]["description"]
    # ... while the cheap ones are on.
    for name in ("NoNewPrivileges=", "ProtectSystem=", "ProtectHome=", "PrivateTmp=",
                 "ProtectKernelTunables=", "ProtectKernelModules=", "ProtectControlGroups=",
                 "ProtectClock=", "LockPersonality=", "RestrictSUIDSGID=",
                 "SystemCallFilter=~@mount", "SystemCallFilter=~@module",
                 "CapabilityBoundingSet=~CAP_SYS_ADMIN", "RestrictNamespaces=~user"):
        assert items[name]["set"] is True, f"{name} expected on: {items[name]}"


def test_rt_critical_settings_are_not_restricted():
    assert one("MemoryDenyWriteExecute") == "no"
    assert one("RestrictRealtime") == "no"
    assert SVC.get("PrivateUsers", ["no"]) == ["no"]
    assert SVC.get("PrivateNetwork", ["no"]) == ["no"]      # SocketCAN, udp_multicast
    assert "PrivateDevices" not in SVC                        # the serial device
    for value in SVC.get("SystemCallFilter", []):
        if value.startswith("~"):
            denied = set(value[1:].split())
            assert not denied & {"@resources", "@memlock", "@process", "@basic-io"}, value
    fams = set(one("RestrictAddressFamilies").split())
    assert {"AF_UNIX", "AF_CAN", "AF_INET", "AF_INET6", "AF_NETLINK"} <= fams


@lru_cache(maxsize=None)
def _group(name: str) -> frozenset[str]:
    proc = _run(ANALYZE, "syscall-filter", "--no-pager", name)
    assert proc.returncode == 0, proc.stderr
    members: set[str] = set()
    for ln in proc.stdout.splitlines()[1:]:
        item = ln.strip()
        if not item or item.startswith("#"):
            continue
        members |= _group(item) if item.startswith("@") else {item}
    return frozenset(members)


def _expand(items: str) -> set[str]:
    out: set[str] = set()
    for item in items.split():
        out |= _group(item) if item.startswith("@") else {item}
    return out


@needs_analyze
def test_effective_syscall_filter_keeps_what_the_loop_needs():
    allowed: set[str] | None = None
    for value in SVC["SystemCallFilter"]:
        if value.startswith("~"):
            assert allowed is not None, "deny list before an allow list"
            allowed -= _expand(value[1:])
        else:
            allowed = _expand(value) if allowed is None else allowed | _expand(value)
    assert allowed
    print(f"effective SystemCallFilter: {len(allowed)} system calls allowed")
    needed = {
        "sched_setscheduler", "sched_setattr", "sched_setaffinity", "sched_getaffinity",
        "setrlimit", "prlimit64",                    # loop priority, affinity, limits
        "mlockall", "munlockall", "mlock",           # loop memory locking
        "mmap", "mprotect", "munmap", "madvise",     # numba/LLVM JIT code pages
        "clone", "clone3", "execve", "wait4",        # the loop process (multiprocessing)
        "socket", "bind", "listen", "accept4", "sendmsg", "recvmsg", "getsockopt",
        "clock_nanosleep", "clock_gettime", "futex", "epoll_wait", "ioctl",
        "memfd_create", "ftruncate", "openat",       # shared memory blocks
        "fchown", "fchmod",                          # the control socket's group and mode
    }
    missing = sorted(needed - allowed)
    assert not missing, f"the unit's SystemCallFilter= blocks {missing}"
    for forbidden in ("setuid", "chroot", "init_module", "settimeofday", "reboot", "mount"):
        assert forbidden not in allowed


# ------------------------------------------------------------------------------------------
# the unit's contract with the daemon and its config
# ------------------------------------------------------------------------------------------

def test_unit_contract():
    assert one("Type") == "notify"
    assert one("NotifyAccess") == "main"
    assert one("ExecStart") == f"{INSTALLED_AMBD} --config /etc/ambd/ambd.yaml"
    assert one("ExecReload") == "/bin/kill -HUP $MAINPID"
    assert one("Restart") == "on-failure"
    assert one("RestartPreventExitStatus") == "2"        # ambd's "bad config" exit status
    assert one("KillMode") == "mixed"
    assert one("User") == "ambd" and one("Group") == "ambd"
    assert "dialout" in one("SupplementaryGroups").split()
    assert one("RuntimeDirectory") == "ambd"
    assert one("LimitMEMLOCK") == "infinity"
    assert 1 <= int(one("LimitRTPRIO")) <= 99
    ambient = set(one("AmbientCapabilities").split())
    assert ambient == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert set(one("CapabilityBoundingSet").split()) == ambient
    env = dict(kv.split("=", 1) for value in SVC["Environment"] for kv in value.split())
    assert env["NUMBA_CACHE_DIR"] == "/var/cache/" + one("CacheDirectory")
    for key in ("WatchdogSec", "TimeoutStopSec", "TimeoutStartSec", "StateDirectory",
                "LogsDirectory", "DeviceAllow"):
        assert SVC.get(key), f"{key}= missing"


def _seconds(value: str) -> float:
    m = re.fullmatch(r"([0-9.]+)\s*(ms|s|min)?", value)
    assert m, value
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, None: 1.0, "min": 60.0}[m.group(2)]


def test_every_setting_block_is_commented():
    """Each group of settings in [Service] is introduced by a comment saying why."""
    in_service = False
    prev = ""
    for raw in UNIT_TEXT.splitlines():
        line = raw.strip()
        if line.startswith("["):
            in_service = line == "[Service]"
            prev = line
            continue
        if in_service and line and not line.startswith("#"):
            assert prev.startswith("#") or ("=" in prev and not prev.startswith("#")), raw
            assert prev != "", f"setting without a comment above it: {raw!r}"
        prev = line


EXAMPLES = sorted(SYSTEMD.glob("ambd-*.yaml"))


@pytest.mark.parametrize("example", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_configs_fit_the_sandbox(example):
    """What install-service copies to /etc/ambd/ambd.yaml must work inside this unit."""
    from daemon import config
    cfg = config.load_config(example, environ={})
    runtime = "/run/" + one("RuntimeDirectory")
    socket_path = cfg.control.socket or config.default_socket_path(
        {"RUNTIME_DIRECTORY": runtime})
    assert os.path.dirname(socket_path) == runtime, socket_path
    writable = [runtime, "/tmp", "/var/tmp"] + [
        f"/var/{sub}/{one(key)}" for key, sub in
        (("StateDirectory", "lib"), ("LogsDirectory", "log"), ("CacheDirectory", "cache"))]
    rd = os.path.normpath(cfg.telemetry.record_dir)
    assert any(rd == w or rd.startswith(w + "/") for w in writable), (
        f"{example.name}: telemetry.record_dir {rd} is read-only under ProtectSystem=strict; "
        f"expected under one of {writable}")
    assert cfg.control.group in (None, one("Group"))
    assert cfg.loop.ready_timeout_s < _seconds(one("TimeoutStartSec"))
    # the daemon's own bounded shutdown must finish before systemd's SIGKILL
    assert cfg.safety.shutdown_timeout_s < _seconds(one("TimeoutStopSec"))
    assert cfg.loop.priority <= int(one("LimitRTPRIO"))


def test_watchdog_period_leaves_margin_for_the_supervisor():
    from daemon import notify

    wd = _seconds(one("WatchdogSec"))
    period = notify.watchdog_interval({"WATCHDOG_USEC": str(int(wd * 1e6))})
    assert period == wd / 2
    assert period >= 0.5, "a ping more often than 2/s would be mostly noise in the supervisor"


# ------------------------------------------------------------------------------------------
# sysusers and tmpfiles, applied to a scratch root by systemd's own tools
# ------------------------------------------------------------------------------------------

needs_sysusers = pytest.mark.skipif(
    shutil.which("systemd-sysusers") is None or shutil.which("systemd-tmpfiles") is None,
    reason="systemd-sysusers / systemd-tmpfiles are not installed")


@needs_sysusers
def test_sysusers_and_tmpfiles_apply_cleanly(tmp_path):
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    proc = _run("systemd-sysusers", f"--root={root}", str(SYSUSERS))
    assert proc.returncode == 0, proc.stderr
    assert not [ln for ln in _lines(proc) if not ln.startswith("Creating ")], _lines(proc)
    passwd = {ln.split(":")[0]: ln.split(":") for ln in (root / "etc/passwd").read_text()
              .splitlines()}
    group = {ln.split(":")[0]: ln.split(":") for ln in (root / "etc/group").read_text()
             .splitlines()}
    user = passwd["ambd"]
    assert int(user[2]) < 1000, "a system user"
    assert user[3] == group["ambd"][2]
    assert user[5] == "/var/lib/" + one("StateDirectory")
    assert user[6] == "/usr/sbin/nologin"

    proc = _run("systemd-tmpfiles", f"--root={root}", "--create", str(TMPFILES))
    assert proc.returncode == 0 and not _lines(proc), _lines(proc)
    st = (root / "etc/ambd").stat()
    assert stat.S_IMODE(st.st_mode) == 0o750
    assert st.st_uid == 0 and st.st_gid == int(group["ambd"][2])


MDWE_PROBE = r"""
import ctypes, os, sys
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:      # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN (Linux >= 6.3)
    print("NO-MDWE", os.strerror(ctypes.get_errno())); sys.exit(0)
try:
    import numpy as np, numba             # numba checks JIT execution at import
    k = numba.njit(lambda a: a.sum())
    k(np.ones(3))
    print("JIT-OK")
except Exception as exc:
    print("JIT-FAILED", type(exc).__name__, exc)
"""


def test_memory_deny_write_execute_really_breaks_numba():
    """Why MemoryDenyWriteExecute= is off: the kernel's own W^X policy (PR_SET_MDWE, what
    systemd's setting amounts to) makes numba's JIT fail to allocate executable memory."""
    import sys

    env = {k: v for k, v in os.environ.items() if k != "NUMBA_DISABLE_JIT"}
    proc = subprocess.run([sys.executable, "-c", MDWE_PROBE], capture_output=True, text=True,
                          timeout=120, env=env)
    out = (proc.stdout + proc.stderr).strip()
    if out.startswith("NO-MDWE"):
        pytest.skip(f"kernel has no PR_SET_MDWE: {out}")
    print(out.splitlines()[-1])
    assert "JIT-FAILED" in out and "executable memory" in out, out


# ------------------------------------------------------------------------------------------
# the system-call filter applied for real (libseccomp, as systemd does) to what the daemon does
# ------------------------------------------------------------------------------------------

#: the head of both scripts below: ``load_filter(allowed)`` applies the unit's system-call
#: filter (every call not in ``allowed`` fails with EPERM) to this process, as systemd does
SECCOMP_LOAD = r'''
import ctypes, errno, json, os, sys


def load_filter(allowed):
    lib = ctypes.CDLL("libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    ctx = lib.seccomp_init(0x00050000 | errno.EPERM)      # SCMP_ACT_ERRNO(EPERM), as the unit
    n = 0
    for name in allowed:
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr >= 0 and lib.seccomp_rule_add(ctx, 0x7FFF0000, nr, 0) == 0:  # SCMP_ACT_ALLOW
            n += 1
    assert lib.seccomp_load(ctx) == 0, "seccomp_load failed"
    return n
'''

SECCOMP_PROBE = SECCOMP_LOAD + r'''

def step(name, fn):
    try:
        fn()
        print("OK", name, flush=True)
    except Exception as exc:
        print("FAIL", name, type(exc).__name__, exc, flush=True)


def jit():
    import numpy as np, numba
    assert numba.njit(lambda a: a.sum())(np.ones(4)) == 4.0


def fifo():
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def mlock():
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(3) != 0:                              # MCL_CURRENT | MCL_FUTURE
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    libc.munlockall()


def shm():
    from multiprocessing import shared_memory
    a = shared_memory.SharedMemory(create=True, size=4096)
    b = shared_memory.SharedMemory(name=a.name)
    b.buf[0] = 7
    assert a.buf[0] == 7
    b.close(); a.close(); a.unlink()


def child(method):
    import multiprocessing as mp
    p = mp.get_context(method).Process(target=os.getpid)
    p.start(); p.join(60)
    assert p.exitcode == 0, p.exitcode


def control_socket():
    import socket, tempfile
    d = tempfile.mkdtemp(dir="/tmp")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    path = os.path.join(d, "control.sock")
    s.bind(path); s.listen(4)
    os.chmod(path, 0o660); os.chown(path, -1, os.getgid())
    s.close(); os.unlink(path); os.rmdir(d)


def notify():
    import socket, tempfile
    from daemon import notify as N
    d = tempfile.mkdtemp(dir="/tmp")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(os.path.join(d, "n"))
    assert N.ready(status="x", environ={"NOTIFY_SOCKET": os.path.join(d, "n")})
    assert rx.recv(100) == b"READY=1\nSTATUS=x\n"
    rx.close(); os.unlink(os.path.join(d, "n")); os.rmdir(d)


def udp6():
    import socket
    s = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM); s.bind(("::1", 0)); s.close()


def thread_sleep():
    import threading, time
    t = threading.Thread(target=time.sleep, args=(0.005,)); t.start(); t.join()


if __name__ == "__main__":
    print("RULES", load_filter(json.load(open(sys.argv[1]))), flush=True)
    for name, fn in [("numba_jit", jit), ("sched_fifo", fifo),
                     ("sched_setaffinity", lambda: os.sched_setaffinity(0, os.sched_getaffinity(0))),
                     ("mlockall", mlock), ("shared_memory", shm),
                     ("fork_child", lambda: child("fork")), ("spawn_child", lambda: child("spawn")),
                     ("control_socket", control_socket), ("sd_notify", notify), ("udp6", udp6),
                     ("thread_sleep", thread_sleep)]:
        step(name, fn)
'''


def _effective_allow_list(extra_deny: str = "") -> set[str]:
    allowed: set[str] | None = None
    for value in SVC["SystemCallFilter"]:
        if value.startswith("~"):
            allowed -= _expand(value[1:])
        else:
            allowed = _expand(value) if allowed is None else allowed | _expand(value)
    return allowed - _expand(extra_deny) if extra_deny else allowed


def _seccomp_probe(tmp_path, allowed: set[str]) -> dict[str, str]:
    import json
    import sys

    (tmp_path / "allowed.json").write_text(json.dumps(sorted(allowed)))
    (tmp_path / "probe.py").write_text(SECCOMP_PROBE)
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_DISABLE_JIT"}
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.run([sys.executable, str(tmp_path / "probe.py"),
                           str(tmp_path / "allowed.json")], capture_output=True, text=True,
                          timeout=240, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    results = {}
    for ln in proc.stdout.splitlines():
        word, _, rest = ln.partition(" ")
        if word in ("OK", "FAIL"):
            name, _, why = rest.partition(" ")
            results[name] = "OK" if word == "OK" else f"FAIL {why}"
    print(f"seccomp probe ({len(allowed)} names allowed):", results)
    return results


def _libseccomp_usable() -> bool:
    import ctypes

    try:
        ctypes.CDLL("libseccomp.so.2")
    except OSError:
        return False
    return os.geteuid() == 0     # as root the capabilities are there: only the filter decides


needs_seccomp = pytest.mark.skipif(
    ANALYZE is None or not _libseccomp_usable(),
    reason="needs systemd-analyze, libseccomp.so.2 and root (SCHED_FIFO without the filter)")


@needs_seccomp
def test_unit_syscall_filter_lets_the_daemon_work(tmp_path):
    """The unit's effective allow list, loaded with libseccomp exactly as systemd loads it
    (default action EPERM): numba's JIT, SCHED_FIFO, affinity, mlockall, shared memory,
    fork/spawn children, the control socket (chmod/chown), sd_notify and UDP all work."""
    results = _seccomp_probe(tmp_path, _effective_allow_list())
    failed = {k: v for k, v in results.items() if v != "OK"}
    assert len(results) == 11 and not failed, failed


@needs_seccomp
def test_excluding_resources_or_memlock_would_break_the_loop(tmp_path):
    """The reason the unit keeps @resources and @memlock: with them denied, the loop cannot
    take SCHED_FIFO, set its affinity or lock its memory (while everything else still works)."""
    results = _seccomp_probe(tmp_path, _effective_allow_list("@resources @memlock"))
    assert results["sched_fifo"].startswith("FAIL PermissionError")
    assert results["sched_setaffinity"].startswith("FAIL PermissionError")
    assert results["mlockall"].startswith("FAIL PermissionError")
    assert results["numba_jit"] == "OK" and results["shared_memory"] == "OK"


# ------------------------------------------------------------------------------------------
# the real daemon under an emulated service manager: the notify/watchdog/stop contract
# ------------------------------------------------------------------------------------------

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


# ------------------------------------------------------------------------------------------
# the installed service (after `sudo make install-service`), run as the unit would run it
# ------------------------------------------------------------------------------------------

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


# ------------------------------------------------------------------------------------------
# the operator's tools as install-service installs them (install-tools), into a scratch tree
# ------------------------------------------------------------------------------------------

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
