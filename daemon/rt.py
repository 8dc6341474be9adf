"""Real-time hygiene for the hard-loop process: SCHED_FIFO, CPU affinity, mlockall, no GC.

Each step that the system does not permit (no ``CAP_SYS_NICE``/``RLIMIT_RTPRIO``, no
``CAP_IPC_LOCK``/``RLIMIT_MEMLOCK``, a CPU that does not exist) produces exactly one clear
warning message and the loop keeps running without it.  The functions return the warnings
instead of logging them: the hard loop never logs, its start-up report carries them to the
supervisor, which logs each once.

None of this is RT-safe in itself (system calls, allocation): call it once, after the set-up
and before the first tick.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

MCL_CURRENT = 1
MCL_FUTURE = 2

RT_FIFO = 1
RT_AFFINITY = 2
RT_MLOCK = 4
RT_GC = 8


def set_fifo(priority: int) -> str | None:
    """SCHED_FIFO at ``priority`` (1..99) for the calling process; 0 = leave as is.
    Returns a warning text when not permitted, else None."""
    if priority <= 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return (f"loop priority: SCHED_FIFO {priority} not permitted (needs CAP_SYS_NICE or "
                "LimitRTPRIO=); running with the default scheduler — expect latency spikes")
    except (OSError, AttributeError) as exc:
        return f"loop priority: SCHED_FIFO {priority} failed ({exc}); running with the default scheduler"
    return None


def set_affinity(cpus) -> str | None:
    """Pin the calling process to ``cpus`` (None = leave as is).  Warning text or None."""
    if not cpus:
        return None
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError, AttributeError) as exc:
        return f"loop affinity: cannot pin to CPUs {sorted(cpus)} ({exc}); running on any CPU"
    return None


def lock_memory() -> str | None:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)`` through libc.  Warning text or None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError as exc:
        return f"loop mlockall: libc not found ({exc}); memory not locked — page faults possible"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return (f"loop mlockall: {os.strerror(err)} (needs CAP_IPC_LOCK or LimitMEMLOCK=infinity);"
                " memory not locked — page faults possible")
    return None


def unlock_memory() -> None:
    """``munlockall()``: undo :func:`lock_memory` (the host probe locks only for its run);
    silent when libc cannot be loaded."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.munlockall()
    except OSError:
        pass


def freeze_gc() -> None:
    """Collect once, move every object to the permanent generation, and disable the cyclic
    collector: no collection pause can land inside a tick."""
    gc.collect()
    gc.freeze()
    gc.disable()


def apply(priority: int, affinity, mlockall: bool) -> tuple[int, list[str]]:
    """Apply everything; returns ``(flags, warnings)`` where ``flags`` has ``RT_*`` bits for
    what took effect."""
    warnings: list[str] = []
    flags = 0
    w = set_affinity(affinity)
    if w:
        warnings.append(w)
    elif affinity:
        flags |= RT_AFFINITY
    if mlockall:
        w = lock_memory()
        if w:
            warnings.append(w)
        else:
            flags |= RT_MLOCK
    w = set_fifo(priority)
    if w:
        warnings.append(w)
    elif priority > 0:
        flags |= RT_FIFO
    freeze_gc()
    flags |= RT_GC
    return flags, warnings


def current_policy() -> tuple[str, int]:
    """(policy name, priority) of the calling process, for reports."""
    try:
        pol = os.sched_getscheduler(0)
        prio = os.sched_getparam(0).sched_priority
    except OSError:
        return "unknown", 0
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    return names.get(pol, str(pol)), prio
