"""Test helpers shared by the systemd tests (tests/e2e/test_systemd_*.py): the unit, sysusers,
tmpfiles and example files, the unit parsed, systemd-analyze and its skip marker."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from functools import lru_cache
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "ambd.service"

INSTALLED_AMBD = "/opt/ambalance/venv/bin/ambd"

ANALYZE = shutil.which("systemd-analyze")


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


def _seconds(value: str) -> float:
    m = re.fullmatch(r"([0-9.]+)\s*(ms|s|min)?", value)
    assert m, value
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, None: 1.0, "min": 60.0}[m.group(2)]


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


def _effective_allow_list(extra_deny: str = "") -> set[str]:
    allowed: set[str] | None = None
    for value in SVC["SystemCallFilter"]:
        if value.startswith("~"):
            allowed -= _expand(value[1:])
        else:
            allowed = _expand(value) if allowed is None else allowed | _expand(value)
    return allowed - _expand(extra_deny) if extra_deny else allowed


def _libseccomp_usable() -> bool:
    import ctypes

    try:
        ctypes.CDLL("libseccomp.so.2")
    except OSError:
        return False
    return os.geteuid() == 0     # as root the capabilities are there: only the filter decides
