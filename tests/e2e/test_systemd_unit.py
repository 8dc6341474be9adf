"""The systemd unit checked by systemd's own tools.

* ``systemd-analyze verify`` on the unit must print nothing at all: it exits 0 on many invalid
  values ("Failed to parse ..., ignoring"), so the test fails on any line it prints — and a
  deliberately broken copy shows that such a line is caught.
* ``systemd-analyze security --offline=yes`` exposure is printed and bounded; the settings the
  real-time loop and numba's JIT need are asserted to stay off.
* The effective system-call allow list (``systemd-analyze syscall-filter`` expanded) keeps the
  calls the loop needs (SCHED_FIFO, affinity, mlockall, JIT mappings).
* The unit's contract, its comments, the example configs and the watchdog period.
Skipped only when systemd-analyze is not installed.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from tests._systemd_files import (
    ANALYZE, INSTALLED_AMBD, ROOT, SVC, SYSTEMD, UNIT_TEXT, _expand, _lines, _run, _seconds, one)


#: Measured with this unit on systemd 252 (Debian 12): "Overall exposure level ... 2.4 OK"
#: (2.3 without re-allowing @chown for the control socket's group).
#: A small margin above that; a change that weakens the sandbox noticeably fails here.
MAX_EXPOSURE = 2.6

needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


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
