"""``amb-hil sweep`` (hil_sim.sweep*): identical rows in-process, on a LocalCluster and on a real
``dask scheduler`` + ``dask worker``; resume; the table formats; the maps and the summary."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench._procs import child_env, terminate
from hil_sim import sweep, sweep_case, sweep_maps, sweep_store
from hil_sim.cli import main
from hil_sim.sweep_case import TIMING_COLUMNS, Case

# 8 cases: 2 algorithms x 2 mu x 2 rpm, one phase error; short runs
GRID = ["sweep", "--grid", "mu=0.005,0.03", "rpm=6000,12000", "path-phase-deg=70", "--algorithms", "sync,fxlms",
        "--imbalance", "natural", "--seconds", "1", "--lms-on-at", "0.4"]
N_CASES = 8


def _strip(rows):
    return sorted(({k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows),
                  key=lambda r: r["case_id"])


@pytest.fixture(scope="module")
def inproc(tmp_path_factory):
    """The grid run in this process (the reference rows)."""
    d = tmp_path_factory.mktemp("sweep")
    out = d / "a.parquet" if sweep_store.have_pyarrow() else d / "a.csv"
    assert main([*GRID, "--no-dask", "--workers", "1", "--out", str(out)]) == 0
    return out


def test_inprocess_table(inproc, capsys):
    rows = sweep_store.read_file(inproc)
    assert len(rows) == N_CASES
    assert {r["algorithm"] for r in rows} == {"sync", "fxlms"}
    assert len({r["case_id"] for r in rows}) == N_CASES
    # one plant (seed) per operating point, shared by every controller compared there
    by_rpm = {}
    for r in rows:
        by_rpm.setdefault(r["rpm"], set()).add(r["plant_seed"])
    assert all(len(s) == 1 for s in by_rpm.values()) and len(by_rpm) == 2
    for r in rows:
        assert r["wall_s"] > 0
        assert r["state"] in ("locked", "converging", "saturated", "faulted")
        assert r["stable"] == (r["fault"] == "" and r["att_min_db"] > 0)
        assert r["att_min_db"] == min(r[f"att_db_{a}"] for a in ("1x", "1y", "2x", "2y"))
        assert math.isinf(r["t20_s"]) or 0 <= r["t20_s"] <= r["seconds"] - r["lms_on_at"]
        assert math.isinf(r["t40_s"]) or r["t40_s"] >= r["t20_s"]
        ratio = r["runout_before_um_1x"] / r["runout_after_um_1x"]
        assert r["att_db_1x"] == pytest.approx(20 * math.log10(ratio), rel=1e-9)
    # the same case runs alike whatever ran before it in the process
    c = Case.from_row(rows[3])
    sweep_case._PLANTS.clear()
    again = sweep_case.run_case(c)
    assert _strip([again]) == _strip([rows[3]])


def test_pandas_reads_it(inproc):
    pd = pytest.importorskip("pandas")
    df = pd.read_parquet(inproc) if inproc.suffix == ".parquet" else pd.read_csv(inproc)
    assert df.shape == (N_CASES, len(sweep_case.COLUMNS))
    assert list(df.columns) == [n for n, _ in sweep_case.COLUMNS]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_identical_rows_three_ways(inproc, tmp_path):
    """In-process, LocalCluster (2 workers, 3 batches) and a real `dask scheduler` +
    `dask worker` started here as separate processes on loopback (rows written as CSV)."""
    pytest.importorskip("distributed")
    ref = _strip(sweep_store.read_file(inproc))
    local = tmp_path / "local.parquet" if sweep_store.have_pyarrow() else tmp_path / "local.csv"
    assert main([*GRID, "--workers", "2", "--batch", "3", "--out", str(local)]) == 0
    assert _strip(sweep_store.read_file(local)) == ref

    dask_cli = Path(sys.executable).with_name("dask")
    assert dask_cli.exists(), dask_cli
    port = _free_port()
    env = child_env()
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    procs = []
    try:
        procs.append(subprocess.Popen(
            [str(dask_cli), "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
             "--dashboard-address", "127.0.0.1:0"],
            env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "scheduler.err", "w"), text=True))
        procs.append(subprocess.Popen(
            [str(dask_cli), "worker", f"tcp://127.0.0.1:{port}", "--host", "127.0.0.1", "--nworkers", "1",
             "--nthreads", "1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--death-timeout", "60"],
            env=env, stdout=subprocess.DEVNULL, stderr=open(logs / "worker.err", "w"), text=True,
            cwd=tmp_path))
        real = tmp_path / "real.csv"
        rc = main([*GRID, "--scheduler", f"tcp://127.0.0.1:{port}", "--batch", "2", "--out", str(real)])
        assert rc == 0, (logs / "worker.err").read_text()[-2000:]
        assert _strip(sweep_store.read_file(real)) == ref
    finally:
        for p in reversed(procs):
            terminate(p, timeout=15, kill_timeout=10)
    assert all(p.poll() is not None for p in procs)


def test_resume_runs_only_the_missing_cases(inproc, tmp_path, capsys):
    rows = sorted(sweep_store.read_file(inproc), key=sweep.sort_key)
    out = tmp_path / "r.csv"
    keep = rows[:5]
    sweep_store.write_file(out, keep)
    capsys.readouterr()
    assert main([*GRID, "--no-dask", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"sweep: {N_CASES} cases, 5 already in {out}, 3 run" in text
    got = {r["case_id"]: r for r in sweep_store.read_file(out)}
    assert _strip(got.values()) == _strip(rows)
    for r in keep:   # not run again: the very same wall time
        assert got[r["case_id"]]["wall_s"] == r["wall_s"]
    assert not sweep_store.parts_dir(out).exists()

    # a sweep stopped after two batches: no table yet, two part files (and a dead sweep's lock)
    out2 = tmp_path / "s.csv"
    pd = sweep_store.parts_dir(out2)
    pd.mkdir()
    sweep_store.write_file(pd / "part-1-000000.csv", rows[:2])
    sweep_store.write_file(pd / "part-1-000001.csv", rows[2:3])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (pd / "lock").write_text(f"{dead.pid}\n")
    assert main([*GRID, "--no-dask", "--out", str(out2)]) == 0
    assert f"sweep: {N_CASES} cases, 3 already in {out2}, 5 run" in capsys.readouterr().out
    assert _strip(sweep_store.read_file(out2)) == _strip(rows)
    assert not pd.exists()

    # everything there: nothing runs
    assert main([*GRID, "--no-dask", "--out", str(out2)]) == 0
    assert f"sweep: {N_CASES} cases, {N_CASES} already in {out2}, 0 run\n" in capsys.readouterr().out


def test_a_live_lock_is_refused(tmp_path, capsys):
    out = tmp_path / "l.csv"
    pd = sweep_store.parts_dir(out)
    pd.mkdir()
    (pd / "lock").write_text(f"{os.getppid()}\n")
    assert main([*GRID, "--no-dask", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"amb-hil sweep: error: argument --out: {out}: another sweep (pid {os.getppid()}) "
                   "is writing it; expected one sweep per output"]


def test_no_scheduler_there(tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(sweep, "CONNECT_S", 2.0)
    addr = f"tcp://127.0.0.1:{_free_port()}"
    assert main([*GRID, "--scheduler", addr, "--out", str(tmp_path / "n.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"amb-hil sweep: error: argument --scheduler: {addr}: no Dask "
                                               "scheduler answered within 2 s"), err
    assert not sweep_store.parts_dir(tmp_path / "n.csv").exists()


def test_csv_and_parquet_hold_the_same_rows(inproc, tmp_path):
    rows = sweep_store.read_file(inproc)
    rows[0] = dict(rows[0], t20_s=math.inf, fault_1x="error_growth", stable=False)
    for name in ("x.csv",) + (("x.parquet",) if sweep_store.have_pyarrow() else ()):
        sweep_store.write_file(tmp_path / name, rows)
        assert sweep_store.read_file(tmp_path / name) == rows


def test_without_pyarrow_the_default_is_csv(monkeypatch):
    monkeypatch.setattr(sweep_store, "have_pyarrow", lambda: False)
    assert sweep_store.default_path() == "sweep.csv"
    with pytest.raises(sweep_store.StoreError, match=r"'x.parquet': Parquet needs pyarrow .*expected a .csv name"):
        sweep_store.table_format("x.parquet")


def test_not_a_table(tmp_path):
    p = tmp_path / "other.csv"
    p.write_text("a,b\n1,2\n")
    with pytest.raises(sweep_store.StoreError, match="not an amb-hil sweep table"):
        sweep_store.read_done(p)


def test_path_phase_moves_sync_not_paper(tmp_path):
    """The rotated model is what sync uses; eq. 12 (paper) uses no model at all."""
    rows = {}
    for algo in ("sync", "paper"):
        for ph in (0.0, 90.0):
            rows[algo, ph] = sweep_case.run_case(Case(algo, "natural", 0, 0.01, 12000.0, ph, 1.0, 0.4))
    keys = [f"runout_after_um_{a}" for a in ("1x", "1y", "2x", "2y")]
    assert [rows["paper", 0.0][k] for k in keys] == [rows["paper", 90.0][k] for k in keys]
    assert [rows["sync", 0.0][k] for k in keys] != [rows["sync", 90.0][k] for k in keys]
    assert rows["sync", 0.0]["att_min_db"] > rows["sync", 90.0]["att_min_db"]


def test_rotated_path():
    from lms_core.path import SecondaryPath

    p = SecondaryPath.default()
    r = p.rotated(-40.0)
    assert np.allclose(r.gain, p.gain * np.exp(-1j * math.radians(40.0)), rtol=0, atol=1e-15)
    assert np.allclose(np.abs(r.gain), np.abs(p.gain))
    assert r.fir is None and r.fs_hz == p.fs_hz and "rotated by -40" in r.provenance
    assert p.rotated(0.0) is p
    g = r.at(200.0)[0, 0] / p.at(200.0)[0, 0]
    assert math.degrees(np.angle(g)) == pytest.approx(-40.0, abs=1e-9)


def test_plant_snapshot_restore_is_a_fresh_plant():
    from drivers import sample as S
    from hil_sim.plant import Plant

    def run(pl, n=300):
        u = S.new_command()
        s = S.new_sample()
        out = np.zeros((n, S.SAMPLE_LEN))
        for k in range(n):
            u[:] = 0.01 * math.sin(k / 7.0)
            pl.step(u, s)
            out[k] = s
        return out

    a = Plant(rpm=9000.0, imbalance="paper", seed=5)
    snap = a.snapshot()
    first = run(a)
    a.restore(snap)
    assert np.array_equal(run(a), first)
    assert np.array_equal(run(Plant(rpm=9000.0, imbalance="paper", seed=5)), first)


def test_maps_png_and_summary(inproc, tmp_path):
    pytest.importorskip("matplotlib")
    import matplotlib.image as mpimg

    rows = sweep_store.read_file(inproc)
    info = sweep_maps.plot(rows, tmp_path / "m.png")
    img = mpimg.imread(tmp_path / "m.png")
    w, h = info["size_px"]
    assert img.shape[:2] == (h, w) and w >= 1200 and h >= 400
    assert info["rows"] == [("sync", "natural"), ("fxlms", "natural")]
    assert len(info["panels"]) == 4 * 2
    assert info["panels"][0] == "sync, natural: attenuation (dB), phase err 70°"
    assert info["panels"][3] == "sync, natural: time to 20 dB (s), worst over rpm"
    # not one flat colour: the heat maps are there
    assert img[..., :3].std() > 0.05

    lines = sweep_maps.summary_lines(rows)
    assert lines[0].startswith("mu reaching 20 dB (worst axis, worst seed) and stable at every rpm of 6000, 12000")
    assert [ln.split(":")[0].split() for ln in lines[1:]] == [["sync", "natural"], ["fxlms", "natural"]]
    for algo in ("sync", "fxlms"):
        sel = [r for r in rows if r["algorithm"] == algo]
        ok = sorted({r["mu"] for r in sel} - {r["mu"] for r in sel if r["att_min_db"] < 20 or not r["stable"]})
        first = next(ln for ln in lines if ln.split()[0] == algo).split(";")[0]
        assert first.endswith(f"({len(ok)} of 2)") and (("none" in first) == (not ok))


def test_summary_ranges_on_made_up_rows():
    base = dict(algorithm="sync", imbalance="paper", seed=0, path_phase_deg=0.0, stable=True, t20_s=0.1)
    rows = []
    for mu, att in ((1e-3, 10.0), (3e-3, 25.0), (1e-2, 30.0), (3e-2, 22.0), (1e-1, -3.0)):
        for rpm in (1000.0, 12000.0):
            rows.append(dict(base, mu=mu, rpm=rpm, att_min_db=att if rpm == 12000.0 else att + 1,
                             stable=att > 0))
    lines = sweep_maps.summary_lines(rows)
    assert lines[1] == "   sync   paper: mu 0.003..0.03 (3 of 5)"
    # 1000 rpm out of reach for every mu: the range over the other speeds, stable at all
    for r in rows:
        if r["rpm"] == 1000.0:
            r["att_min_db"] = min(r["att_min_db"], 15.0)
    assert summary_tail(sweep_maps.summary_lines(rows)[1]) == (
        "no mu reaches it at 1000 rpm; at the other speeds, stable at all: mu 0.003..0.03 (3 of 5)")


def summary_tail(line):
    return line.split("; ", 2)[2]


def test_shipped_marker_is_the_daemon_default():
    from daemon.config import AxisConfig

    a = AxisConfig()
    assert (sweep_maps.SHIPPED["algorithm"], sweep_maps.SHIPPED["mu"]) == (a.algorithm, a.mu)


def test_progress_line():
    import io

    buf = io.StringIO()
    p = sweep.Progress(10, 4, stream=buf, every_s=0.0)
    time.sleep(0.05)
    p.update(3)
    line = buf.getvalue().strip()
    assert line.startswith("sweep: [") and " 7/10  70% | " in line and "cases/s | ETA " in line


def test_batch_size():
    assert sweep.batch_size(8, 2) == 1
    assert sweep.batch_size(36400, 2) == 64
    assert sweep.batch_size(1200, 16) == 13
    assert sweep.batch_size(0, 2) == 1


@pytest.mark.parametrize("argv, want", [
    (["--lms-on-at", "0.9", "--seconds", "1"], "argument --lms-on-at: 0.9 s leaves less than 0.2 s of a 1 s run to measure"),
    (["--lms-on-at", "0.1"], "argument --lms-on-at: 0.1 s; expected >= 0.2 s (the runout before is measured over 0.2 s)"),
    (["--no-dask", "--workers", "2"], "argument --workers: 2: --no-dask runs in this process; expected --workers 1"),
    (["--scheduler", "localhost:8786"], "argument --scheduler: 'localhost:8786'; expected an address like tcp://HOST:8786"),
    (["--out", "x.xlsx", "--no-dask"], "argument --out: 'x.xlsx': expected a file name ending in .parquet or .csv"),
    (["--algorithms", "sync,lms"], "argument --algorithms: got 'sync,lms'; expected a comma list of distinct names from sync, fxlms, paper"),
    (["--seeds", "0"], "argument --seeds: '0': expected an integer in 1..1000"),
])
def test_cli_errors(argv, want, capsys):
    try:
        rc = main(["sweep", *argv])
    except SystemExit as exc:   # argparse's own checks
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"amb-hil sweep: error: {want}"]
