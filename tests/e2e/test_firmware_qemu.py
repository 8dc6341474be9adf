"""QEMU smoke test: the board firmware on an emulated Cortex-M4F talks to ``ambd --driver serial``.

``make -C firmware qemu`` builds the test port (firmware/qemu/main.c: the same core and
firmware loop as the STM32G474 image, on QEMU's lm3s6965evb with a Cortex-M4F and a synthetic sample source);
``qemu-system-arm -serial pty`` puts its UART0 on a pty, which ambd opens as its serial link;
UART1 is the board's own health log (a text line every 0.25 s of board time).  Asserted from
the board's log: ambd armed it and the board applied its commands (thousands, none bad); after
SIGKILL of ambd the board kept the correction going for its 50 ms timeout (those periods are
reported late: unbridged), then tripped, faded out (one fade) and sits at 0 V.  The tools come
from the OS packages (``make firmware-tools``, which ``make test`` runs: apt-get as root).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import pytest
import test_e2e_transports as E
from bench._procs import AmbdProc

from hil_sim import cboard as C

#: the armed/trip run is a real-time one (``realtime``: never beside another); the cost count is
#: QEMU's instruction count (``-icount``, run to a sample count: firmware/Makefile qemu-cost),
#: the same on a busy machine, so it runs in the parallel part of ``make test``
pytestmark = [pytest.mark.timeout(600)]
QEMU = "qemu-system-arm"
# The sample rate of the smoke test.  QEMU's PL011 model receives at most its 16-byte FIFO per
# turn of QEMU's event loop: about 24 kB/s on this shared machine, not the 132 kB/s of commands
# at 2 kHz; 250 Hz (16.5 kB/s each way) fits.  The core is the same at any fs.
FS = 250
# QEMU at SCHED_FIFO (root only), below ambd's loop (85) and the benches (84): beside the busy
# processes of other real-time runs a normal-priority QEMU delivered 142 commands in 90 s
QEMU_PRIO = os.environ.get("AMB_QEMU_PRIO", "70" if os.geteuid() == 0 else "0")
LOG_RE = re.compile(r"^amb t_ms=(\d+)(.*)$")


def _build() -> str:
    r = subprocess.run(["make", "-s", "-C", C.FIRMWARE_DIR, "qemu", f"QEMU_FS={FS}"],
                       capture_output=True, text=True)
    assert r.returncode == 0, f"make -C firmware qemu failed (arm-none-eabi-gcc from " \
                              f"'make firmware-tools'): {r.stderr}{r.stdout}"
    return os.path.join(C.FIRMWARE_DIR, "build", f"ambalance-qemu-{FS}hz.elf")


def _lines(path) -> list[dict]:
    out = []
    if not os.path.exists(path):
        return out
    text = open(path, errors="replace").read()
    for line in text.split("\n")[:-1]:              # complete lines only (QEMU is writing)
        m = LOG_RE.match(line.strip())
        if m:
            d = {"t_ms": int(m.group(1))}
            for kv in m.group(2).split():
                k, _, v = kv.partition("=")
                d[k] = int(v)
            out.append(d)
    return out


def _wait_line(path, pred, timeout: float, what: str) -> dict:
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        ls = _lines(path)
        if ls:
            last = ls[-1]
            for d in ls:
                if pred(d):
                    return d
        time.sleep(0.05)
    raise AssertionError(f"board log: no line with {what} within {timeout} s; last: {last}")


def _holders(pts: str, exclude: set) -> list[str]:
    """Other processes with ``pts`` open (this machine is shared: a daemon of another run whose
    link symlink still points at a reused /dev/pts/N opens it again), as "pid cmdline"."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) in exclude:
            continue
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") == pts for fd in fds):
                cmd = open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ")
                out.append(f"{pid} {cmd.decode(errors='replace')[:120]}")
        except OSError:
            continue
    return out


def _descendants(pid: int) -> set:
    kids, todo = {pid}, [pid]
    while todo:
        p = todo.pop()
        try:
            for t in os.listdir(f"/proc/{p}/task"):
                for c in open(f"/proc/{p}/task/{t}/children").read().split():
                    if int(c) not in kids:
                        kids.add(int(c))
                        todo.append(int(c))
        except OSError:
            pass
    return kids


ATTEMPTS = 3


@pytest.mark.slow
@pytest.mark.realtime
def test_qemu_board_armed_by_ambd_then_trips_and_fades_when_ambd_dies(tmp_path):
    """Repeated (at most ATTEMPTS) only when another process had the board's pty open: then the
    board's counters are not ambd's alone."""
    elf = _build()
    spoiled = []
    for n in range(ATTEMPTS):
        foreign = _attempt(elf, tmp_path / f"run{n}")
        if not foreign:
            return
        spoiled.append(foreign)
        print(f"attempt {n}: the board's pty was also open in {foreign}; again")
    pytest.fail(f"in all {ATTEMPTS} attempts another process opened the board's pty: {spoiled}")


def _attempt(elf: str, tmp_path) -> list[str]:
    tmp_path.mkdir()
    log = tmp_path / "board.log"
    rt = ["chrt", "-f", QEMU_PRIO] if QEMU_PRIO != "0" else []
    qemu = subprocess.Popen(rt + [QEMU, "-M", "lm3s6965evb", "-cpu", "cortex-m4", "-nographic", "-monitor", "none",
                             "-kernel", elf, "-serial", "pty", "-serial", f"file:{log}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    d = None
    try:
        first = qemu.stdout.readline()
        m = re.search(r"(/dev/pts/\d+)", first)
        assert m, f"qemu did not report its pty: {first!r}"
        pts = m.group(1)
        _wait_line(log, lambda x: x["samples"] > 0, 30, "samples made")
        # no axis switched on: the shipped secondary path is for 2 kHz, so at this rate the
        # daemon sends (zero) corrections, arms and feeds the board: what this test is about
        d = AmbdProc(tmp_path, "ambd", "serial", link=pts, seconds=60.0, enable_at=None,
                     priority=E.LOOP_PRIO, config=f"fs: {FS:g}\n")
        d.wait_ready()
        ours = {os.getpid(), qemu.pid} | _descendants(d.proc.pid)
        live = _wait_line(log, lambda x: x["armed"] and x["applied"] > 2 * FS, 90,
                          f"armed and > {2 * FS} commands applied")
        d.poller.stop_evt.set()
        d.poller.join(5)
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)
        done = _wait_line(log, lambda x: x["trips"] > live["trips"] and not x["fading"]
                          and x["t_ms"] > live["t_ms"] + 500, 30, "a trip and the fade over")
        time.sleep(0.6)
        end = _lines(log)[-1]
        foreign = _holders(pts, ours)
        if foreign or end["cmds"] != done["cmds"]:
            return foreign or ["(unknown: commands kept arriving after ambd was killed)"]
        print(f"\nboard while ambd ran: {live}\nafter the kill: {done}\nlast: {end}")
        # the emulated PL011 has a 16-byte RX FIFO: when the host deschedules the emulator for
        # a moment it overruns, and the CRC rejects the cut frames (counted, never applied); a
        # handful in a run is the emulation, not the protocol
        assert live["bad"] <= max(8, live["cmds"] // 50), live
        # while ambd runs the board is armed; an emulator descheduled past the 50 ms watchdog may
        # trip it now and then, and ambd re-arms it (each trip a fade): counted, not a failure
        assert live["arms"] >= 1 + live["trips"] and live["armed"]
        assert live["cmds"] >= live["applied"] > 2 * FS
        assert live["fresh"] > 0 and live["late"] == live["bridged"] + live["unbridged"]
        assert done["trips"] == live["trips"] + 1 and done["fades"] == live["fades"] + 1
        assert done["tripped"] and not done["armed"]
        # the board went on for its 50 ms timeout after the last command: those periods late
        assert done["late"] - live["late"] >= round(0.050 * FS) - 1
        assert end["out_uv"] == 0 and end["trips"] == done["trips"]
        return []
    finally:
        if d is not None:
            d.close()
        qemu.terminate()
        try:
            qemu.wait(10)
        except subprocess.TimeoutExpired:
            qemu.kill()


COST_RE = re.compile(r"qemu-cost (\d+) Hz: sample interrupt (\d+) instructions mean, (\d+) max "
                     r"\((\d+) samples\); command (\d+) mean, (\d+) max \((\d+) commands\)")


def test_qemu_instructions_per_sample_within_the_budget():
    """``make -C firmware qemu-cost``: the self-test image (a PC inside the firmware answering
    9 samples in 10, with a stall and re-arm every 5,000) under ``qemu -icount shift=0``, which
    counts instructions, not cycles.  The worst sample interrupt plus the worst command must
    take at most half of the 8,500 cycles a sample has at 20 kHz on a 170 MHz core (room for a
    CPI of 2 and for the ADC conversions, which QEMU does not model)."""
    r = subprocess.run(["make", "-s", "-C", C.FIRMWARE_DIR, "qemu-cost"], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, f"make -C firmware qemu-cost: {r.stderr}{r.stdout}"
    print(r.stdout)
    rows = COST_RE.findall(r.stdout)
    assert len(rows) == 2, r.stdout
    for fs, isr_mean, isr_max, n_s, cmd_mean, cmd_max, n_c in (map(int, x) for x in rows):
        assert n_s > 1000 and n_c > 0.8 * n_s
        assert int(isr_max) + int(cmd_max) <= 8500 // 2, (fs, isr_max, cmd_max)
