"""``amb-hil sweep``: run a grid of closed-loop cases on Dask and keep one results table.

:func:`build_cases` expands a grid (``hil_sim.sweep_grid``) × algorithms × imbalances × seeds
into :class:`~hil_sim.sweep_case.Case` objects; :func:`run_sweep` skips those already in the
output (``hil_sim.sweep_store``), runs the rest in batches and writes each finished batch at
once.  Engines:

* ``dask.distributed`` ``LocalCluster`` (default): ``workers`` worker processes, one thread
  each (the cases are single-threaded numba/numpy; the GIL would serialise threads);
* an existing cluster: ``scheduler="tcp://HOST:8786"`` (``dask scheduler`` + ``dask worker``
  on each machine, with this package installed, docs/lms.md "Design maps");
* in this process (``dask=False``, one worker), for debugging; no Dask import at all.

Each worker process loads the compiled kernels once (``sweep_case.warm``, run on every worker
before the first batch; the numba cache on disk, compiled on the first use on a machine), never
per case.  Cases go out in batches (:func:`batch_size`: a few per worker and at most
``MAX_BATCH``), so one task carries many cases and the Dask overhead per case stays small.  Cases
are ordered by operating point so a batch mostly reuses one plant.  Not real-time code.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass

from . import sweep_case, sweep_store
from .sweep_case import Case

MAX_BATCH = 64
BATCHES_PER_WORKER = 6
#: seconds to wait for an existing scheduler to answer and for its first worker
CONNECT_S = 60.0


class ClusterError(RuntimeError):
    """An existing Dask cluster that cannot be used (one line naming its address)."""


@dataclass(frozen=True)
class Options:
    """The simulate options shared by every case of a sweep."""

    seconds: float = 2.0
    lms_on_at: float = 0.5
    axes: str = "1x,1y,2x,2y"
    harmonics: str = "1"
    error: str = "displacement"
    fs: float = 2000.0


def build_cases(grid: dict[str, list[float]], algorithms, imbalances, seeds: int,
                opts: Options = Options()) -> list[Case]:
    """Every combination, ordered by operating point (imbalance, seed, rpm), then algorithm,
    path phase, μ."""
    cases = []
    for imb in imbalances:
        for seed in range(seeds):
            for rpm in grid["rpm"]:
                for algo in algorithms:
                    for ph in grid["path-phase-deg"]:
                        for mu in grid["mu"]:
                            cases.append(Case(algorithm=algo, imbalance=imb, seed=seed, mu=float(mu),
                                              rpm=float(rpm), path_phase_deg=float(ph),
                                              seconds=opts.seconds, lms_on_at=opts.lms_on_at,
                                              axes=opts.axes, harmonics=opts.harmonics,
                                              error=opts.error, fs=opts.fs))
    return cases


def sort_key(row: dict) -> tuple:
    """Table order: algorithm, imbalance, seed, rpm, path phase, μ, then the rest of the inputs."""
    return (row["algorithm"], row["imbalance"], row["seed"], row["rpm"], row["path_phase_deg"],
            row["mu"], row["seconds"], row["lms_on_at"], row["axes"], row["harmonics"],
            row["error"], row["fs"], row["case_id"])


def batch_size(n_cases: int, workers: int) -> int:
    """About ``BATCHES_PER_WORKER`` batches per worker (load balance at the end), at most
    ``MAX_BATCH`` cases each (progress, and little lost when stopped)."""
    if n_cases <= 0:
        return 1
    return max(1, min(MAX_BATCH, math.ceil(n_cases / (max(1, workers) * BATCHES_PER_WORKER))))


class Progress:
    """``sweep: 120/400 30% | 3.2 cases/s | ETA 1m27s`` on ``stream``: redrawn in place on a
    terminal, otherwise a line at most every ``every_s`` seconds and at the end."""

    def __init__(self, total: int, done: int, stream=None, every_s: float = 5.0):
        self.total = total
        self.done = done
        self.start_done = done
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self.t0 = time.monotonic()
        self._last = -math.inf

    def start(self) -> None:
        """Start the clock of the rate (after the cluster start and warm-up)."""
        self.t0 = time.monotonic()

    def line(self) -> str:
        el = time.monotonic() - self.t0
        ran = self.done - self.start_done
        rate = ran / el if el > 0 and ran > 0 else 0.0
        left = self.total - self.done
        eta = _fmt_s(left / rate) if rate > 0 else ("0s" if left == 0 else "?")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        width = 24
        fill = int(round(width * pct / 100.0))
        return (f"sweep: [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {pct:3.0f}% | "
                f"{rate:.2f} cases/s | ETA {eta}")

    def update(self, n: int) -> None:
        self.done += n
        now = time.monotonic()
        last = self.done >= self.total
        if self.tty:
            self.stream.write("\r" + self.line() + ("\n" if last else ""))
            self.stream.flush()
        elif last or now - self._last >= self.every_s:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._last = now


def _fmt_s(s: float) -> str:
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


@dataclass
class Stats:
    total: int          # cases in the grid
    skipped: int        # already in the output
    ran: int            # run now
    batches: int
    batch_size: int
    workers: int        # worker processes that ran them (0: none needed)
    engine: str
    elapsed_s: float    # running the batches (cluster start and warm-up excluded)
    warm_s: float       # cluster start + kernel warm-up on every worker
    case_wall_s: float  # sum of the cases' own wall time


def run_sweep(cases: list[Case], out, *, workers: int | None = None, scheduler: str | None = None,
              dask: bool = True, batch: int | None = None, progress=None, client=None) -> Stats:
    """Run the cases not yet in ``out``; merge everything into ``out``.  ``progress``: a
    stream for the progress bar (None: stderr; False: none).  ``client``: an existing
    ``distributed.Client`` to use (the benchmark's); else one is made from ``scheduler`` or a
    ``LocalCluster`` of ``workers`` processes and closed at the end."""
    sweep_store.table_format(out)
    with sweep_store.Lock(out):
        return _run_locked(cases, out, workers, scheduler, dask, batch, progress, client)


def _run_locked(cases, out, workers, scheduler, dask, batch, progress, client) -> Stats:
    done = sweep_store.read_done(out)
    todo = [c for c in cases if c.case_id not in done]
    skipped = len(cases) - len(todo)
    nw = workers or os.cpu_count() or 1
    bs = batch or batch_size(len(todo), nw)
    batches = [todo[i:i + bs] for i in range(0, len(todo), bs)]
    bar = None if progress is False else Progress(len(cases), skipped, stream=progress)
    writer = sweep_store.PartWriter(out)
    engine = "in-process" if not dask else (scheduler or ("client" if client is not None else "LocalCluster"))
    warm_s = elapsed = wall = 0.0
    used = 0
    if batches:
        if not dask:
            t0 = time.perf_counter()
            sweep_case.warm()
            warm_s = time.perf_counter() - t0
            used = 1
            if bar:
                bar.start()
            t0 = time.perf_counter()
            for b in batches:
                rows = sweep_case.run_batch([c.inputs() for c in b])
                writer.write(rows)
                wall += sum(r["wall_s"] for r in rows)
                if bar:
                    bar.update(len(rows))
            elapsed = time.perf_counter() - t0
        else:
            elapsed, warm_s, wall, used = _run_dask(batches, writer, bar, nw, scheduler, client)
    sweep_store.consolidate(out, sort_key)
    if bar and not batches:
        bar.update(0)
    return Stats(total=len(cases), skipped=skipped, ran=len(todo), batches=len(batches), batch_size=bs,
                 workers=used, engine=engine, elapsed_s=elapsed, warm_s=warm_s, case_wall_s=wall)


def _run_dask(batches, writer, bar, workers: int, scheduler, client):
    from distributed import Client, LocalCluster, as_completed

    t0 = time.perf_counter()
    own = client is None
    cluster = None
    if own:
        if scheduler:
            try:
                client = Client(scheduler, timeout=f"{CONNECT_S:g}s")
            except (OSError, TimeoutError) as exc:
                raise ClusterError(f"{scheduler}: no Dask scheduler answered within {CONNECT_S:g} s "
                                   f"({type(exc).__name__}); expected one started with `dask scheduler`") from None
        else:
            import logging
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
    try:
        if scheduler or not own:
            try:
                client.wait_for_workers(1, timeout=CONNECT_S)
            except TimeoutError:
                raise ClusterError(f"{scheduler or 'the cluster'}: no worker joined within {CONNECT_S:g} s; "
                                   "expected at least one `dask worker` connected to it") from None
        info = client.run(sweep_case.warm)        # every worker: load the kernels once
        used = len(info)
        warm_s = time.perf_counter() - t0
        if bar:
            bar.start()
        t1 = time.perf_counter()
        futs = [client.submit(sweep_case.run_batch, [c.inputs() for c in b], pure=False,
                              key=f"amb-sweep-{b[0].case_id}-{len(b)}-{i}")
                for i, b in enumerate(batches)]
        wall = 0.0
        for fut in as_completed(futs):
            rows = fut.result()
            writer.write(rows)
            wall += sum(r["wall_s"] for r in rows)
            if bar:
                bar.update(len(rows))
            fut.release()
        elapsed = time.perf_counter() - t1
        return elapsed, warm_s, wall, used
    finally:
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
