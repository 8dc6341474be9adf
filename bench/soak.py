"""The soak (issue 6): ``make soak`` / ``python -m bench.soak [--minutes 30]``.

The real daemon (``ambd --driver serial``, supervisor + SCHED_FIFO hard loop where permitted)
against the HIL bench (``amb-hil serve --transport serial``, a pty, **real time** at 2 kHz), the
LMS on all four axes, for ``--minutes`` (30) with one fault injected every ``--interval`` (60) s,
cycling through the injectable kinds (``hil_sim/inject.py``).  A ``die`` kills the bench; the
soak restarts it on the same link with the rest of the schedule (the daemon re-opens the port).
Latched faults (``error_growth``, ``displacement_limit``, ...) are reset the way an operator
would, through the control socket, ``--reset-after`` s after they appear.

Measured and written to ``--out`` (bench/SOAK.md): deadline misses and overruns (the loop's
counters), faults raised and cleared (the supervisor's per-axis counters and its
``axis_fault``/``axis_fault_cleared`` log lines), safe-state entries (samples lost, link holds),
operator resets, and the resident memory (VmRSS) of the supervisor and the loop process at the
start (after the warm-up) and at the end.  Not part of ``make test`` (it takes the whole
duration); not RT code.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench._procs import child_env as _env
from bench._procs import ambd_serial, terminate, wait_control, wait_ready_line

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
AXES = ("1x", "1y", "2x", "2y")
LATCHED = {"nonfinite_input", "nonfinite_state", "error_growth", "weight_limit",
           "saturation_timeout", "displacement_limit", "sensor_stuck"}
#: the cycle of faults, one per interval (durations kept short: each is a single event)
CYCLE = ["tach_dropout@{t}+0.3", "corrupt@{t}+0.5:rate=0.05", "sensor_spike@{t}+0.01:axis=1x,volts=3",
         "delay@{t}+0.1:ms=40", "drop@{t}+0.5:rate=0.2", "tach_jitter@{t}+2:us=20",
         "stall@{t}+0.1", "sensor_nan@{t}+0.05:axis=2y", "sensor_stuck@{t}+0.3:axis=2x", "duplicate@{t}+0.5:rate=0.2",
         "mass_shed@{t}:factor=0.7", "speed_step@{t}:rpm=9000", "speed_step@{t}:rpm=12000",
         "die@{t}"]


def rss_kb(pid: int) -> int | None:
    """VmRSS of a process, kB (None when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def loop_pid(sup_pid: int) -> int | None:
    """The hard-loop child of the supervisor (the multiprocessing ``spawn`` child that is not
    the resource tracker)."""
    try:
        kids = Path(f"/proc/{sup_pid}/task/{sup_pid}/children").read_text().split()
    except OSError:
        return None
    for k in kids:
        try:
            cmd = Path(f"/proc/{k}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if "spawn_main" in cmd and "resource_tracker" not in cmd:
            return int(k)
    return None


class Bench:
    def __init__(self, link: str, specs: list[str], err_path: Path, fs: float, seed: int):
        self.err_path = err_path
        self.err = open(err_path, "a")
        cmd = [PY, "-m", "hil_sim.serve", "--transport", "serial", "--link", link, "--fs", str(fs),
               "--seed", str(seed), "--json", "--rt-priority", "70" if os.geteuid() == 0 else "0"]
        for s in specs:
            cmd += ["--inject", s]
        self.mark = err_path.stat().st_size if err_path.exists() else 0
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.err, text=True,
                                     env=_env(), cwd=ROOT)
        self.t0 = None

    def wait_ready(self, timeout: float = 120.0) -> float:
        self.t0 = wait_ready_line(self.proc, self.err_path, timeout, mark=self.mark, poll_s=0.05,
                                  tail=0, error=RuntimeError)
        return self.t0

    def stop(self) -> dict | None:
        out = terminate(self.proc, 10)
        self.err.close()
        try:
            return json.loads(out.strip().splitlines()[-1]) if out.strip() else None
        except (json.JSONDecodeError, IndexError):
            return None


def schedule(minutes: float, interval: float) -> list[tuple[float, str]]:
    """(time after the soak started, spec with {t}) for every fault of the run."""
    out = []
    k = 0
    t = interval
    while t < minutes * 60.0 - 5.0:
        out.append((t, CYCLE[k % len(CYCLE)]))
        k += 1
        t += interval
    return out


def _operator_resets(ctl, st, latched_since, now, el, reset_after, res, say) -> None:
    """The operator: an axis latched (``LATCHED``) for ``reset_after`` s gets ``reset``."""
    for a in AXES:
        if st["axes"][a]["fault"] in LATCHED:
            latched_since.setdefault(a, now)
        else:
            latched_since.pop(a, None)
    due = [a for a, t0 in latched_since.items() if now - t0 >= reset_after]
    if not due:
        return
    try:
        ctl.call("reset", axes=due)
        res["resets"] += 1
        say(f"t={el:7.1f} s operator reset {due} ({[st['axes'][a]['fault'] for a in due]})")
    except Exception as exc:  # noqa: BLE001
        say(f"reset failed: {exc}")
    for a in due:
        latched_since.pop(a, None)


def _log_counts(path: Path) -> dict:
    """The daemon's JSON log: faults raised and cleared, other error events, by name."""
    log = []
    for ln in path.read_text().splitlines():
        if ln.startswith("{"):
            try:
                log.append(json.loads(ln))
            except json.JSONDecodeError:
                pass
    ev = collections.Counter
    return {"log_faults_raised": dict(ev(ln["fault"] for ln in log if ln.get("event") == "axis_fault")),
            "log_faults_cleared": dict(ev(ln["fault"] for ln in log
                                          if ln.get("event") == "axis_fault_cleared")),
            "log_errors": ev(ln["event"] for ln in log
                             if ln.get("level") == "error" and ln.get("event") != "axis_fault")}


def run(minutes: float = 30.0, interval: float = 60.0, out: str | None = None, fs: float = 2000.0,
        reset_after: float = 5.0, seed: int = 0, quiet: bool = False) -> dict:
    def say(*a):
        if not quiet:
            print("soak:", *a, flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="ambd-soak-"))
    link, sock = str(tmp / "board"), str(tmp / "ambd.sock")
    cfg = tmp / "ambd.yaml"
    cfg.write_text(f"fs: {fs}\ntelemetry: {{record_dir: {tmp}}}\n")
    plan = schedule(minutes, interval)
    say(f"{minutes:g} min, a fault every {interval:g} s ({len(plan)} faults), work dir {tmp}")
    # the bench first (the daemon opens the link); the schedule is in the bench's plant time,
    # which starts at its ready line: soak time 0 is the daemon's ready
    bench_log = tmp / "bench.err"
    benches = []
    daemon_log = open(tmp / "ambd.log", "w")
    res: dict = {"minutes": minutes, "interval_s": interval, "fs": fs, "faults": [], "resets": 0,
                 "bench_restarts": 0}
    d = None
    try:
        b = Bench(link, [], bench_log, fs, seed)   # placeholder bench until the daemon is up
        benches.append(b)
        b.wait_ready()
        d = ambd_serial(cfg, link, sock, daemon_log, "--enable-at", "1.0")
        ctl = wait_control(d, sock, 300, poll_s=0.2, exited=lambda rc: f"ambd exited {rc} at start",
                           error=RuntimeError)
        # the real bench, with the schedule relative to the soak's start; the placeholder
        # is stopped and the daemon re-opens the link (a restart like any other)
        def start_bench(elapsed: float):
            # plant time 0 is the new bench's ready line (a few seconds after ``elapsed`` for
            # a restart: the rest of the schedule shifts by the bench's start-up time)
            specs = [s.format(t=round(t - elapsed, 3)) for t, s in plan if t > elapsed]
            nb = Bench(link, specs, bench_log, fs, seed)
            benches.append(nb)
            nb.wait_ready()
            return nb

        benches[-1].stop()
        b = start_bench(0.0)
        t_start = b.t0
        # memory at the start: after a 20 s warm-up (the first allocations, the caches)
        sup_pid = d.pid
        lpid = None
        polls = 0
        rss0 = None
        t_end = t_start + minutes * 60.0
        latched_since: dict[str, float] = {}
        last = {}
        state_counts: collections.Counter = collections.Counter()
        next_fault = 0
        while time.monotonic() < t_end:
            now = time.monotonic()
            el = now - t_start
            while next_fault < len(plan) and plan[next_fault][0] <= el:
                res["faults"].append({"t_s": round(plan[next_fault][0], 1),
                                      "spec": plan[next_fault][1].format(t="T")})
                say(f"t={el:7.1f} s fault {plan[next_fault][1].format(t='T')}")
                next_fault += 1
            if b.proc.poll() is not None:            # died (die@): restart on the same link
                say(f"t={el:7.1f} s the bench died (exit {b.proc.returncode}); restarting it")
                b.stop()
                res["bench_restarts"] += 1
                b = start_bench(el)
            try:
                st = ctl.call("status")
            except Exception as exc:  # noqa: BLE001
                say(f"t={el:7.1f} s status failed: {exc}")
                ctl.close()
                time.sleep(0.5)
                continue
            polls += 1
            last = st
            state_counts[st["state"]] += 1
            if lpid is None:
                lpid = loop_pid(sup_pid)
            if rss0 is None and el >= 20.0:
                rss0 = {"supervisor_kb": rss_kb(sup_pid), "loop_kb": rss_kb(lpid) if lpid else None,
                        "t_s": round(el, 1)}
                say(f"memory at {el:.0f} s: {rss0}")
            _operator_resets(ctl, st, latched_since, now, el, reset_after, res, say)
            if d.poll() is not None:
                raise RuntimeError(f"ambd exited {d.returncode} during the soak")
            time.sleep(0.5)
        rss1 = {"supervisor_kb": rss_kb(sup_pid), "loop_kb": rss_kb(lpid) if lpid else None,
                "t_s": round(time.monotonic() - t_start, 1)}
        say(f"memory at the end: {rss1}")
        res["status_end"] = last
        res["state_polls"] = dict(state_counts)
        res["rss_start"] = rss0
        res["rss_end"] = rss1
        ctl.close()
        d.send_signal(signal.SIGTERM)
        sout, _ = d.communicate(timeout=60)
        res["daemon_rc"] = d.returncode
        res["summary"] = json.loads(sout) if sout.strip() else None
        res["bench_summary"] = b.stop()
    finally:
        for bb in benches:
            if bb.proc.poll() is None:
                bb.proc.kill()
                bb.proc.wait(10)
        if d is not None and d.poll() is None:
            d.kill()
            d.communicate()
        daemon_log.close()
    res.update(_log_counts(tmp / "ambd.log"))
    res["work_dir"] = str(tmp)
    md = report(res)
    if out:
        Path(out).write_text(md)
        say(f"wrote {out}")
    if not quiet:
        print(md)
    return res


def report(res: dict) -> str:
    st = res.get("status_end") or {}
    saf = st.get("safety", {})
    loop = (res.get("summary") or {}).get("loop", {})
    r0, r1 = res.get("rss_start") or {}, res.get("rss_end") or {}

    def grow(k):
        a, b = r0.get(k), r1.get(k)
        return f"{b - a:+d} kB ({100.0 * (b - a) / a:+.1f} %)" if a and b else "n/a"

    fr = saf.get("faults_raised", {})
    fc = saf.get("faults_cleared", {})
    lines = [
        "# Soak (`make soak`, bench/soak.py)",
        "",
        f"`python -m bench.soak --minutes {res['minutes']:g} --interval {res['interval_s']:g}`: the real "
        f"`ambd` (serial driver) against `amb-hil serve --transport serial` (pty, real time, "
        f"{res['fs']:g} Hz), LMS on all axes, one fault every {res['interval_s']:g} s "
        f"({len(res['faults'])} faults), latched faults reset by the harness after their "
        "reset delay, a dead bench restarted on the same link. Figures as printed by this run.",
        "",
        "| figure | value |",
        "| --- | --- |",
        f"| daemon exit status | {res.get('daemon_rc')} |",
        f"| loop ticks | {loop.get('ticks')} |",
        f"| deadline misses | {loop.get('deadline_misses')} |",
        f"| overruns (samples skipped) | {loop.get('overruns')} |",
        f"| wake latency µs (p50/p99/p999/max) | {loop.get('wake_latency_us')} |",
        f"| samples-lost events / link holds | {saf.get('sample_loss_events')} / {saf.get('link_holds')} |",
        f"| axis faults raised (status, per axis) | {fr} |",
        f"| axis faults cleared (status, per axis) | {fc} |",
        f"| faults raised by kind (log) | {res.get('log_faults_raised')} |",
        f"| faults cleared by kind (log) | {res.get('log_faults_cleared')} |",
        f"| still faulted at the end | {[a for a, v in st.get('axes', {}).items() if v.get('fault')]} |",
        f"| operator resets / bench restarts | {res['resets']} / {res['bench_restarts']} |",
        f"| other error log events | {dict(res.get('log_errors', {}))} |",
        f"| daemon state in status polls | {res.get('state_polls')} |",
        f"| supervisor RSS start → end | {r0.get('supervisor_kb')} kB (at {r0.get('t_s')} s) → "
        f"{r1.get('supervisor_kb')} kB: {grow('supervisor_kb')} |",
        f"| loop RSS start → end | {r0.get('loop_kb')} kB → {r1.get('loop_kb')} kB: {grow('loop_kb')} |",
        "",
        "Faults injected (soak time, spec):",
        "",
    ]
    lines += [f"- {f['t_s']:g} s: `{f['spec']}`" for f in res["faults"]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="duration, minutes (default 30)")
    ap.add_argument("--interval", type=float, default=60.0, help="seconds between faults (default 60)")
    ap.add_argument("--fs", type=float, default=2000.0, help="sample rate, Hz (default 2000)")
    ap.add_argument("--reset-after", type=float, default=5.0,
                    help="operator reset of a latched fault after this many seconds (default 5)")
    ap.add_argument("--seed", type=int, default=0, help="bench noise/injection seed")
    ap.add_argument("--out", default=str(ROOT / "bench" / "SOAK.md"), help="report file (Markdown)")
    ap.add_argument("--json", action="store_true", help="print the result object as JSON")
    a = ap.parse_args(argv)
    for name, v, lo in (("--minutes", a.minutes, 0.0), ("--interval", a.interval, 0.0),
                        ("--fs", a.fs, 0.0)):
        if not (v > lo and v < float("inf")):
            ap.error(f"argument {name}: {v!r}: expected a finite number > 0")
    if not (0.0 <= a.reset_after < float("inf")):
        ap.error(f"argument --reset-after: {a.reset_after!r}: expected a finite number >= 0")
    res = run(a.minutes, a.interval, a.out, a.fs, a.reset_after, a.seed, quiet=a.json)
    if a.json:
        print(json.dumps({k: v for k, v in res.items()}, default=str))
    return 0 if res.get("daemon_rc") == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
