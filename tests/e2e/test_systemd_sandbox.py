"""The unit's sandbox applied for real: sysusers and tmpfiles in a scratch root, MemoryDenyWriteExecute
against numba, and the unit's system-call filter (libseccomp) around the daemon and the loop.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess

import pytest

from tests._systemd_files import (
    ANALYZE, ROOT, SECCOMP_LOAD, SYSTEMD, _effective_allow_list, _libseccomp_usable, _lines, _run,
    one)


SYSUSERS = SYSTEMD / "ambd.sysusers.conf"
TMPFILES = SYSTEMD / "ambd.tmpfiles.conf"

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
