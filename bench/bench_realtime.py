"""Real-time benchmark: the balancer in real time on this host, against lockstep and against the
OS's own limit, at 2, 10 and 20 kHz.

For each sample rate: the secondary path is identified at that rate (``python -m
hil_sim.identify --fs``; the shipped table is for 2 kHz, and a path identified at another rate
adapts against the wrong phase), the axes run as shipped (the convergence schedule,
``converge_s`` 0.2 s: its step per sample follows the rate, the same adaptation per second),
and the same settings run

* ``ambd --sim`` in real time and ``ambd --sim --lockstep`` (the embedded rig; lockstep has no
  clock: the ratio of the two is what host timing costs),
* ``ambd --driver serial`` against ``amb-hil serve --transport serial`` on a pty (and at 2 kHz
  ``--driver can`` against ``--transport can`` on python-can's udp_multicast),
* ``cyclictest -m -p80 --policy=fifo -i <period>`` for the same duration (Debian's rt-tests):
  the scheduler's wake-up latency, the floor for any process on this kernel.

Reported: the attenuation at the end (the smallest of the four axes, and all four), the samples
the board sent / the loop processed / lost, the periods the board bridged (``commands_late``)
and could not (``periods_unbridged``), the loop's wake-latency percentiles and cyclictest's.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
PRIORITY = 80
BENCH_PRIORITY = 70
CACHE = ROOT / ".bench-cache"


def _ensure_cyclictest() -> str | None:
    exe = shutil.which("cyclictest")
    if exe:
        return exe
    if os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(["apt-get", "install", "-y", "-qq", "rt-tests"], capture_output=True, timeout=600)
    return shutil.which("cyclictest")


def _cyclictest(exe: str, period_us: int, seconds: float) -> dict:
    """cyclictest's latency histogram (µs bins) -> percentiles."""
    out = subprocess.run(
        [exe, "-m", "-q", f"-p{PRIORITY}", "--policy=fifo", f"-i{period_us}", f"-D{int(seconds)}",
         "-h", "5000"],
        capture_output=True, text=True, timeout=seconds + 60,
    ).stdout
    counts = np.zeros(5001)
    overflow = 0
    maxlat = None
    for line in out.splitlines():
        if line.startswith("# Max Latencies:"):
            maxlat = float(line.split(":")[1].split()[0])
        elif line.startswith("# Histogram Overflows:"):
            overflow = int(line.split(":")[1].split()[0])
        elif line and not line.startswith("#"):
            parts = line.split()
            if len(parts) >= 2 and parts[0].isdigit():
                counts[int(parts[0])] += float(parts[1])
    n = counts.sum() + overflow
    if n == 0:
        return {}
    c = np.cumsum(counts)
    out_d = {}
    for k, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        i = int(np.searchsorted(c, q * n))
        out_d[k] = float(i) if i <= 5000 else float(maxlat or 5000)
    out_d["max"] = float(maxlat) if maxlat is not None else float(np.nonzero(counts)[0][-1])
    return out_d


def _path_for(fs: float) -> Path:
    """The secondary path identified at ``fs`` (cached in .bench-cache/)."""
    if fs == 2000.0:
        return ROOT / "lms_core" / "secondary_path.json"
    CACHE.mkdir(exist_ok=True)
    p = CACHE / f"secondary_path_{int(fs)}.json"
    if not p.exists():
        subprocess.run([sys.executable, "-m", "hil_sim.identify", "--fs", str(fs), "--out", str(p)],
                       cwd=ROOT, check=True, capture_output=True, timeout=900)
    return p


def _config(tmp: Path, fs: float) -> Path:
    """The rate and its identified path; the axes as shipped (the convergence schedule,
    ``converge_s`` 0.2 s, whose step follows the rate: before it was the default, this wrote a
    raw μ of 0.01·2000/fs)."""
    cfg = tmp / f"ambd-{int(fs)}.yaml"
    cfg.write_text(f"fs: {fs}\nlms:\n  secondary_path_file: {_path_for(fs)}\n")
    return cfg


def _ambd(cfg: Path, seconds: float, *args: str, poll: bool = False) -> dict:
    """One ``ambd --summary-json`` run; its summary.  ``poll``: with a control socket whose
    ``status`` is polled every 20 ms (``bench._procs.Poller``), and the runout after settling
    judged on those polls (``bench._figures.runout_after_settling``) put in the summary as
    ``_runout`` (per axis ``settled_um``, ``worst_um``, ``rise``) and ``_rise_max``."""
    cmd = [str(BIN / "ambd"), "--config", str(cfg), "--seconds", str(seconds), "--enable-at", "1",
           "--priority", str(PRIORITY), "--summary-json", "--log-format", "json", *args]
    if not poll:
        res = subprocess.run(cmd + ["--no-control"], capture_output=True, text=True,
                             timeout=seconds + 300, cwd=ROOT)
        out, err, rc = res.stdout, res.stderr, res.returncode
    else:
        from bench._figures import runout_after_settling
        from bench._procs import Poller, wait_control
        sock = str(cfg.parent / f"ambd-{time.monotonic_ns() % 10**9}.sock")
        proc = subprocess.Popen(cmd + ["--socket", sock], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=ROOT)
        errs: list[str] = []
        th = threading.Thread(target=lambda: errs.extend(proc.stderr), daemon=True)
        th.start()
        poller = None
        try:
            wait_control(proc, sock, 660.0, poll_s=0.05, error=RuntimeError,
                         exited=lambda rc_: f"ambd exited {rc_}").close()
            poller = Poller(sock, period_s=0.02)
            poller.start()
            out = proc.communicate(timeout=seconds + 300)[0]
        finally:
            if poller is not None:
                poller.stop_evt.set()
                poller.join(5)
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        th.join(5)
        err, rc = "".join(errs), proc.returncode
    if rc != 0:
        tail = err.strip().splitlines()[-1][-300:] if err.strip() else ""
        raise RuntimeError(f"ambd exited {rc}: {tail}")
    s = json.loads(out.strip().splitlines()[-1])
    if poll:
        ro = runout_after_settling(poller.obs, s)
        rises = [v["rise"] for v in ro.values() if v["rise"] is not None]
        s["_runout"] = ro
        s["_rise_max"] = max(rises) if rises else None
    return s


def _with_bench(cfg: Path, fs: float, seconds: float, transport: str, poll: bool = False) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="ambbench-"))
    link = tmp / "board"
    chan = f"239.74.{os.getpid() % 200 + 20}.{int(fs) % 250 + 1}"
    if transport == "serial":
        where = ["--transport", "serial", "--link", str(link)]
        drv = ["--driver", "serial", "--url", str(link)]
    else:
        where = ["--transport", "can", "--can-interface", "udp_multicast", "--can-channel", chan]
        drv = ["--driver", "can", "--can-interface", "udp_multicast", "--can-channel", chan]
    bench = subprocess.Popen(
        [str(BIN / "amb-hil"), "serve", *where, "--fs", str(fs), "--rt-priority", str(BENCH_PRIORITY),
         "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT, text=True)
    ready = threading.Event()
    err: list[str] = []

    def _watch():
        for line in bench.stderr:
            err.append(line)
            if "ready" in line:
                ready.set()
    th = threading.Thread(target=_watch, daemon=True)
    th.start()
    try:
        if not ready.wait(180):
            raise RuntimeError(f"amb-hil serve did not come up: {''.join(err)[-300:]}")
        s = _ambd(cfg, seconds, *drv, poll=poll)
    finally:
        bench.send_signal(signal.SIGTERM)
        try:
            out = bench.stdout.read() if bench.wait(20) is not None else ""
        except subprocess.TimeoutExpired:
            bench.kill()
            bench.wait()
            out = ""
        shutil.rmtree(tmp, ignore_errors=True)
    try:
        s["bench"] = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        s["bench"] = {}
    return s


def _att(s: dict) -> tuple[float | None, str]:
    vals = [a.get("attenuation") for a in s["axes"].values()]
    if any(v is None for v in vals):
        return None, " / ".join("—" if v is None else f"{v:.0f}" for v in vals)
    return min(vals), " / ".join(f"{v:.0f}" for v in vals)


def _rise(s: dict) -> str:
    """The runout-rise cell: the worst 1× runout after settling over its settled value (the
    largest over the axes; issue 10's target <= RISE_MAX), with the axis and the two figures;
    — where the run was not polled."""
    from bench._figures import RISE_MAX
    ro = s.get("_runout")
    if ro is None:
        return "—"
    r = {a: v for a, v in ro.items() if v["rise"] is not None}
    if not r:
        return "no polls after settling"
    a = max(r, key=lambda k: r[k]["rise"])
    v = r[a]
    ok = "meets" if v["rise"] <= RISE_MAX else "misses"
    return (f"×{v['rise']:.2f} ({a}: {v['worst_um']:.3f} / {v['settled_um']:.3f} µm; "
            f"≤ {RISE_MAX:g}: {ok})")


def _trips(s: dict) -> str:
    """The board's watchdog trips in the run (``amb-hil serve``'s summary, or the embedded
    rig's ``driver.watchdog_trips``): each is a silence of the PC past the board's watchdog (by
    design: the correction fades out); a bench's count includes the one at the end of the run,
    when ambd has stopped and the bench runs on."""
    wd = (s.get("bench") or {}).get("watchdog")
    n = wd.get("trips") if wd else s.get("driver", {}).get("watchdog_trips")
    return "—" if n is None else str(n)


def _row(fs, secs, what, s, cy) -> str:
    lp = s["loop"]
    w = lp["wake_latency_us"]
    mn, all4 = _att(s)
    faults = sorted({a["fault"] for a in s["axes"].values() if a.get("fault")})
    dl = "—" if lp.get("deadline_misses") is None else str(lp["deadline_misses"])
    cys = f"{cy['p50']:.0f} / {cy['p99']:.0f} / {cy['p999']:.0f} / {cy['max']:.0f}" if cy else "—"
    return (f"| {fs:.0f} | {what} | {secs:.0f} | {'—' if mn is None else f'{mn:.0f}×'} | {all4} | "
            f"{_rise(s)} | {_trips(s)} | "
            f"{', '.join(faults) or 'none'} | {lp['samples_sent']} | {lp['samples_processed']} | "
            f"{lp['samples_lost']} | {lp['commands_late']} | {lp['periods_unbridged']} | {dl} | "
            f"{w['p50']:.0f} / {w['p99']:.0f} / {w['p999']:.0f} / {w['max']:.0f} | {cys} |")


def run(quick: bool = False, only_links: bool = False) -> str:
    """The table (``only_links``: the 2 kHz serial and CAN rows alone, the ones that carry the
    runout rise)."""
    exe = _ensure_cyclictest()
    long_s = 10.0 if quick else 60.0
    short_s = 5.0 if quick else 15.0
    links = [("serial (pty)", long_s, "serial"), ("CAN (udp_multicast)", long_s, "can")]
    plan = [(2000.0, [("sim real time", short_s, ("--sim",)), ("sim lockstep", short_s, ("--sim", "--lockstep")),
                      *links]),
            (10000.0, [("sim real time", short_s, ("--sim",)), ("sim lockstep", short_s, ("--sim", "--lockstep")),
                       ("serial (pty)", short_s, "serial")]),
            (20000.0, [("sim real time", short_s, ("--sim",)), ("serial (pty)", short_s, "serial")])]
    if only_links:
        plan = [(2000.0, links)]
    lines = [
        "## Real time: the balancer on this host vs. lockstep and vs. cyclictest",
        "",
        f"Loop at SCHED_FIFO {PRIORITY}, `amb-hil serve` at {BENCH_PRIORITY}; LMS (sync) on all four "
        "axes at 1 s; the secondary path identified at each rate; μ scheduled as shipped (`converge_s` 0.2 s). "
        "Attenuation = 1× runout before / at the end (min of the four axes, then 1x / 1y / 2x / 2y). "
        "Samples: sent by the board (in the span the daemon saw), processed by the loop, lost (never "
        "arrived); late = periods the board bridged with a prediction; unbridged = periods with "
        "neither a fresh command nor a prediction. Wake latency (µs): the loop's, against "
        f"`cyclictest -m -p{PRIORITY} --policy=fifo -i <period>` run for the same time right after "
        "(lockstep has no deadline: —). Runout rise (the serial and CAN runs at 2 kHz, "
        "issue 10's \"after settling, runout never above twice its settled value\"): the "
        "worst 1× runout from 2 s after the enable to the stop over its settled value "
        "(`status` polled every 20 ms; bench/_figures.py: the settled value is the median "
        "of the first 0.5 s, never below runout before / 500), the largest over the axes. "
        "Board trips: the board's watchdog trips in the run, each a silence of the PC past the "
        "board's 50 ms watchdog (the host frozen that long: the correction fades out by design, "
        "docs/safety.md, and the runout rises until it is back); a bench run counts one more, "
        "at its end, after ambd stopped. "
        "Reproduce: `python -m bench.run --only bench_realtime` (the serial and CAN rows "
        "alone: `python -m bench.bench_realtime --only-links`).",
        "",
        "| fs | run | s | attenuation (min) | 1x / 1y / 2x / 2y | runout rise | board trips | faults | sent "
        "| processed | lost | late | unbridged | deadline misses | wake p50 / p99 / p99.9 / max "
        "| cyclictest p50 / p99 / p99.9 / max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    if exe is None:
        lines.insert(4, "cyclictest (rt-tests) is not available here: no OS reference column.\n")
    summary = []
    tmp = Path(tempfile.mkdtemp(prefix="ambbench-cfg-"))
    try:
        for fs, runs in plan:
            try:
                cfg = _config(tmp, fs)
            except Exception as exc:  # noqa: BLE001
                lines.append(f"| {fs:.0f} | identification FAILED: {str(exc)[:200]} |||||||||||||||")
                continue
            period = int(round(1e6 / fs))
            got = {}
            for what, secs, how in runs:
                try:
                    if isinstance(how, tuple):
                        s = _ambd(cfg, secs, *how)
                    else:       # the long runs at 2 kHz: the runout rise too
                        s = _with_bench(cfg, fs, secs, how, poll=fs == 2000.0)
                except Exception as exc:  # noqa: BLE001 - report, keep going
                    lines.append(f"| {fs:.0f} | {what} | {secs:.0f} | FAILED: "
                                 f"{str(exc).splitlines()[0][:200]} |||||||||||||")
                    continue
                cy = _cyclictest(exe, period, secs) if (exe and "lockstep" not in what) else None
                lines.append(_row(fs, secs, what, s, cy))
                got[what] = _att(s)[0]
            rt, ls = got.get("sim real time"), got.get("sim lockstep")
            if rt and ls:
                summary.append(f"- {fs:.0f} Hz: `ambd --sim` real time / lockstep = "
                               f"{rt:.0f}× / {ls:.0f}× = {20 * np.log10(rt / ls):+.1f} dB")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return "\n".join(lines + [""] + summary) + "\n"


if __name__ == "__main__":
    print(run(quick="--quick" in sys.argv, only_links="--only-links" in sys.argv))
