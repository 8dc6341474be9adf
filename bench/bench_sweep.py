"""``amb-hil sweep`` benchmark: throughput (cases/s) on a Dask LocalCluster of 1 and of 2 workers,
side by side in one run, and the Dask overhead per case.

The same grid (sync, fxlms and paper × 2 μ × 2 speeds × 2 path-phase errors × 2 imbalances:
48 cases of 1.5 s simulated; ``--quick``: 16) runs on each cluster into a fresh table.  Both
clusters are started and every worker warmed up (``sweep_case.warm``) before the clock starts,
so the figures are the steady state of a long sweep: throughput = cases / time to run all
batches (task dispatch, the cases, the results' return and the table writes).  Overhead per
case = (that time with 1 worker − the sum of the cases' own wall times measured inside the
worker) / number of cases, reported as a fraction of the mean case time.  Default batching
(``sweep.batch_size``).  The load average is printed beside the figures: on a shared machine
the 2-worker figure is only as good as the second core is free.

``python -m bench.run --only bench_sweep`` (``--quick`` for a smoke run), or
``python -m bench.bench_sweep [--quick]``.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

from hil_sim import sweep, sweep_grid, sweep_store


def _cases(quick: bool):
    if quick:
        grid = sweep_grid.parse_grid(["mu=0.003,0.01", "rpm=6000,12000", "path-phase-deg=0,40"])
        algos, imbs = ("sync", "fxlms"), ("natural",)
    else:
        grid = sweep_grid.parse_grid(["mu=0.003,0.01", "rpm=6000,12000", "path-phase-deg=0,40"])
        algos, imbs = ("sync", "fxlms", "paper"), ("natural", "paper")
    return sweep.build_cases(grid, algos, imbs, 1, sweep.Options(seconds=1.5, lms_on_at=0.5))


def _on_cluster(cases, workers: int, tmp: Path):
    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        start_s = time.perf_counter() - t0
        out = tmp / f"bench-{workers}w.{'parquet' if sweep_store.have_pyarrow() else 'csv'}"
        st = sweep.run_sweep(cases, out, workers=workers, client=client, progress=False)
    st.warm_s += start_s
    return st, sweep_store.read_file(out)


def run(quick: bool = False) -> str:
    cases = _cases(quick)
    n = len(cases)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as d:
        tmp = Path(d)
        s1, rows1 = _on_cluster(cases, 1, tmp)
        s2, rows2 = _on_cluster(cases, 2, tmp)
    load1 = os.getloadavg()
    strip = lambda rows: sorted(tuple((k, v) for k, v in r.items() if k != "wall_s") for r in rows)  # noqa: E731
    same = strip(rows1) == strip(rows2)
    thr1 = n / s1.elapsed_s
    thr2 = n / s2.elapsed_s
    mean_case = s1.case_wall_s / n
    over = (s1.elapsed_s - s1.case_wall_s) / n
    lines = [
        "## Design-map sweep on Dask (`bench/bench_sweep.py`)",
        "",
        f"{n} cases (`amb-hil sweep` cases of 1.5 s simulated: "
        + ("sync, fxlms × natural" if quick else "sync, fxlms, paper × natural, paper")
        + " × μ 0.003, 0.01 × 6,000, 12,000 rpm × path phase 0, 40°) on a `dask.distributed` "
        "LocalCluster, one thread per worker process, default batching; clusters started and workers "
        "warmed up before the clock. Rows identical on both clusters (wall time aside): "
        f"**{'yes' if same else 'NO'}**.",
        "",
        "| workers | batches × size | run time (s) | cases/s | mean case time in worker (s) | start + warm-up (s) |",
        "|---:|---|---:|---:|---:|---:|",
        f"| 1 | {s1.batches} × {s1.batch_size} | {s1.elapsed_s:.2f} | {thr1:.2f} | {s1.case_wall_s / n:.3f} | {s1.warm_s:.1f} |",
        f"| 2 | {s2.batches} × {s2.batch_size} | {s2.elapsed_s:.2f} | {thr2:.2f} | {s2.case_wall_s / n:.3f} | {s2.warm_s:.1f} |",
        "",
        f"- speed-up from 2 workers: **{thr2 / thr1:.2f}×** (target ≥ 1.8× on two free cores)",
        f"- Dask overhead per case (1 worker): {over * 1e3:.2f} ms against a mean case of "
        f"{mean_case * 1e3:.1f} ms = **{100 * over / mean_case:.2f} %** (target < 5 %)",
        f"- load average (1, 5, 15 min) before: {load0[0]:.2f}, {load0[1]:.2f}, {load0[2]:.2f}; "
        f"after: {load1[0]:.2f}, {load1[1]:.2f}, {load1[2]:.2f} on {os.cpu_count()} CPUs",
        "",
        "Reproduce: `python -m bench.bench_sweep" + (" --quick" if quick else "") + "`",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m bench.bench_sweep", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    print(run(quick=ap.parse_args().quick))
