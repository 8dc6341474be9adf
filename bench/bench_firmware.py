"""The board's C firmware core (firmware/core) against the Python board model, per sample.

One workload, three ways, in this run: ``drivers.protocol.BoardWatchdog`` (the Python model the
bench runs with ``--board py``), the C core through ctypes (``hil_sim.cboard.CWatchdog``, what
``--board c`` runs), and the C core natively (``amb_host_bench_core`` in
firmware/host/host_api.c, the same calls in a C loop).  Per period: the watchdog check, the
output for the period, and a command answering it (every 10th late; a 200-period stall every
5,000, then a re-arm) -- the board's work per sample.  Reported: µs per sample and the ratio of
the Python model's cost to each C form's.  ``python -m bench.bench_firmware [--quick]``.
"""

from __future__ import annotations

import argparse
import ctypes as ct
import time

import numpy as np

from drivers import protocol as P
from hil_sim import cboard as C

FS = 2000.0


def _workload(wd, n: int) -> float:
    """Seconds for n periods of the workload on a BoardWatchdog-like object."""
    rec = np.zeros(P.COMMAND_REC_LEN)
    rec[P.CMD_VERSION] = 3
    rec[P.CMD_LEAD] = 1
    rec[P.CMD_ROT] = np.float32(0.809017)
    rec[P.CMD_AHEAD:P.CMD_AHEAD + 16] = (100 * np.arange(16) - 700) * P.AHEAD_LSB_V
    period = 1.0 / FS
    t0 = time.perf_counter()
    for k in range(n):
        now = k * period
        wd.check(now)
        wd.output_for(k)
        phase = k % 5000
        if phase >= 4800 or k % 10 == 9:
            continue
        rec[P.CMD_SEQ] = k
        rec[P.CMD_FLAGS] = P.CMD_ARM if phase == 0 else 0
        rec[P.CMD_CORR] = float(np.float32((k & 63) * 0.01))
        wd.command_rec(rec, now + period / 2)
    return time.perf_counter() - t0


def measure(n: int) -> dict:
    lib = C.load()
    lib.amb_host_bench_core.restype = ct.c_int64
    lib.amb_host_bench_core.argtypes = [ct.c_uint32, ct.c_float]
    py = min(_workload(P.BoardWatchdog(0.05, 0.02, FS), n) for _ in range(2))
    cw = min(_workload(C.CWatchdog(0.05, 0.02, FS), n) for _ in range(2))
    nat = min(lib.amb_host_bench_core(n * 20, FS) for _ in range(3)) * 1e-9 / 20
    return {"n": n, "py_us": py / n * 1e6, "ctypes_us": cw / n * 1e6, "native_us": nat / n * 1e6}


def run(quick: bool = False) -> str:
    r = measure(20_000 if quick else 100_000)
    return "\n".join([
        "## Firmware core vs the Python board model (per sample)",
        "",
        f"{r['n']:,} periods at 2 kHz (the C loop: {20 * r['n']:,}); per period the watchdog "
        "check, the output for the period and (9 in 10, none in a 200-period stall every 5,000) a "
        "command answering it.  Best of 2 (Python, ctypes) or 3 (native) runs, this machine.",
        "",
        "| board logic | µs per sample | Python model / this |",
        "|---|---:|---:|",
        f"| Python `BoardWatchdog` (`--board py`) | {r['py_us']:.2f} | 1.0 |",
        f"| C core via ctypes (`--board c`) | {r['ctypes_us']:.2f} | {r['py_us'] / r['ctypes_us']:.1f} |",
        f"| C core native (host `-O2`) | {r['native_us']:.3f} | {r['py_us'] / r['native_us']:.0f} |",
        "",
        "On the board the same core runs on a 170 MHz Cortex-M4F: see docs/firmware.md "
        "(\"Interrupts and the timing budget per sample\") for its instructions per sample "
        "under QEMU and the budget.",
        "",
        "Reproduce: `python -m bench.run --only bench_firmware --update` (or `python -m "
        "bench.bench_firmware`).",
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    print(run(ap.parse_args(argv).quick))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
