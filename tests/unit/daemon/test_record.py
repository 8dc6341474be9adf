"""Recording integrity (issue 11): a record is exactly what its sidecar says.

The daemon's recorder (``daemon/recorder.py``) fed ring blocks directly — lost ticks inside the
span and at its end, board samples the loop never saw, a board restart — and read back through
``recfile``; the record-path rule; and through the commands a user types against
``ambd --sim --lockstep``: ``ambctl record`` twice in a row, a recording whose supervisor is
stalled (SIGSTOP) so the telemetry ring overruns, and the path rule end to end.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bench._procs import ROOT, child_env, terminate
from daemon import recorder as R
from daemon import shm
from recfile import RecordError, RecordWriter, read_record, sidecar_path

FS = 2000.0
RPM = 12000.0


def ring_rows(ticks, seq=None, fs=FS, rpm=RPM, amp_um=(75.0, 75.0, 20.0, 20.0), on_tick=None,
              fault=None):
    """Telemetry-ring records (``shm.R_*``) for the given loop ticks: a 1× orbit of ``amp_um``
    (reduced 75-fold once the LMS is on at ``on_tick``), state 1 from ``on_tick``, fault code
    ``fault = (axis index, code, first tick, last tick)``."""
    from lms_core.measure import SENSOR_CUBIC_V_PER_M3 as B3, SENSOR_LIN_V_PER_M as A1
    ticks = np.asarray(ticks, dtype=np.int64)
    seq = ticks + 1000 if seq is None else np.asarray(seq, dtype=np.int64)
    blk = np.zeros((len(ticks), shm.REC_LEN))
    blk[:, shm.R_TICK] = ticks
    blk[:, shm.R_BSEQ] = seq % (1 << 32)
    t = seq / fs
    blk[:, shm.R_T] = t
    w = 2 * np.pi * rpm / 60.0
    on = np.zeros(len(ticks), dtype=bool) if on_tick is None else ticks >= on_tick
    for k, amp in enumerate(amp_um):
        a = np.where(on, amp / 75.0, amp) * 1e-6
        x = a * np.cos(w * t - (np.pi / 2 if k % 2 else 0.0))
        blk[:, shm.R_SENSOR + k] = A1 * x + B3 * x ** 3
        blk[:, shm.R_STATE + k] = on.astype(float)
    blk[:, shm.R_RPM] = rpm
    blk[:, shm.R_ANGLE] = (w * t) % (2 * np.pi)
    if fault is not None:
        k, code, f0, f1 = fault
        blk[(ticks >= f0) & (ticks <= f1), shm.R_FAULT + k] = code
    return blk


def expected_lost(tick, end=None):
    """The runs of missing ticks a CSV's tick column shows (plus the tail up to ``end``)."""
    runs = [{"first_tick": int(a) + 1, "last_tick": int(b) - 1, "ticks": int(b - a - 1)}
            for a, b in zip(tick[:-1], tick[1:]) if b - a > 1]
    if end is not None and tick[-1] < end - 1:
        runs.append({"first_tick": int(tick[-1]) + 1, "last_tick": int(end) - 1,
                     "ticks": int(end - 1 - tick[-1])})
    return runs


def check_record(path, status=None):
    """Read a daemon record back and check that its sidecar (and ``status``, the daemon's reply)
    says exactly what the CSV holds; returns (record, sidecar metadata)."""
    rec = read_record(path, require_sidecar=True)
    side, meta = rec.sidecar, rec.meta
    tick, seq, gap = rec["tick"], rec["seq"], rec["gap"]
    span = meta["span"]
    assert side["closed"] is True
    assert len(tick) and tick[0] == span["first_tick"]
    end = span["end_tick"]
    assert span["ticks"] == end - span["first_tick"]
    if rec.end_marker_tick is not None:        # the span's last ticks were lost
        assert rec.end_marker_tick == end and tick[-1] < end - 1 and meta["end_marker"]
        assert side["rows"] == len(tick) + 1
    else:
        assert side["rows"] == len(tick) and not meta["end_marker"]
        if meta["ended"] == "span end":
            assert tick[-1] == end - 1         # the recording ends at its span's end
    assert np.all(np.diff(tick) >= 1) and tick[-1] < end
    lost = expected_lost(tick, end if meta["ended"] == "span end" else None)
    assert meta["lost"] == lost and meta["lost_runs"] == len(lost)
    missing = sum(r["ticks"] for r in lost)
    assert meta["missing_ticks"] == missing == span["ticks"] - len(tick)
    d, ds = np.diff(tick), np.diff(seq) % (1 << 32)
    assert np.array_equal(gap[1:] != 0, (d != 1) | (ds != 1)) and gap[0] == 0
    assert meta["gaps"] == int(gap.sum()) + (rec.end_marker_tick is not None)
    fwd = (ds >= 1) & (ds < 1 << 31)
    assert meta["missed_samples"] == int(np.sum(np.where(fwd & (ds > d), ds - d, 0)))
    complete = meta["ended"] == "span end" and missing == 0
    assert side["complete"] is complete
    if status is not None:
        assert status["rows"] == len(tick) and status["missing_ticks"] == missing
        assert status["complete"] is complete and status["gaps"] == meta["gaps"]
        assert status["span_ticks"] == meta["asked_ticks"] and status["active"] is False
    return rec, meta


# ------------------------------------------------------------------------------------------
# the recorder, fed directly

def _feed(rec, blk, sizes):
    i = 0
    for n in sizes:
        rec.add(blk[i:i + n])
        i += n
    rec.add(blk[i:])


def test_clean_recording_ends_at_its_span_and_is_complete(tmp_path):
    r = R.TelemetryRecorder(str(tmp_path / "a.csv"), 1.0, FS)
    _feed(r, ring_rows(np.arange(500, 3000)), [700, 900])    # 2500 ticks arrive; 2000 asked
    assert r.done and r.ended == "span end" and r.complete is True
    rec, meta = check_record(tmp_path / "a.csv", r.status())
    assert len(rec["tick"]) == 2000 and rec["tick"][-1] == 2499 and meta["missing_ticks"] == 0
    # it closes at the span's last tick, without waiting for a later one
    r2 = R.TelemetryRecorder(str(tmp_path / "b.csv"), 0.5, FS)
    r2.add(ring_rows(np.arange(10, 1010)))
    assert r2.done and r2.complete is True


def test_ring_loss_past_the_end_closes_at_the_span_end_and_counts_the_tail(tmp_path):
    """The issue's case: the ring loses the span's last ticks and the next record drained is
    past the end.  The recording closes there; the lost tail is a gap with its tick range."""
    path = tmp_path / "tail.csv"
    r = R.TelemetryRecorder(str(path), 1.0, FS)              # ticks 100 .. 2099
    ticks = np.concatenate((np.arange(100, 900), np.arange(1000, 1300), np.arange(2500, 2600)))
    _feed(r, ring_rows(ticks), [400, 400, 300])
    assert r.done and r.ended == "span end" and r.complete is False
    rec, meta = check_record(path, r.status())
    assert meta["lost"] == [{"first_tick": 900, "last_tick": 999, "ticks": 100},
                            {"first_tick": 1300, "last_tick": 2099, "ticks": 800}]
    assert meta["missing_ticks"] == 900 == 2000 - len(rec["tick"])
    assert rec.end_marker_tick == 2100
    # what pandas / MATLAB see: the last CSV line is the end marker (tick, gap, NaN)
    last = path.read_text().splitlines()[-1].split(",")
    assert last[:2] == ["1", "2100"] and set(last[2:]) == {"NaN"}


def test_missed_board_samples_and_a_board_restart_are_gaps_not_missing_ticks(tmp_path):
    ticks = np.arange(0, 400)
    seq = ticks + 50
    seq[100:] += 3                 # the loop never saw three board samples
    seq[250:] = np.arange(150) + 7  # the board restarted (sequence back near zero)
    r = R.TelemetryRecorder(str(tmp_path / "m.csv"), 0.2, FS)
    r.add(ring_rows(ticks, seq))
    rec, meta = check_record(tmp_path / "m.csv", r.status())
    assert meta["missing_ticks"] == 0 and r.complete is True     # every tick is there
    assert meta["missed_samples"] == 3 and meta["seq_restarts"] == 1 and meta["gaps"] == 2
    assert list(np.flatnonzero(rec["gap"])) == [100, 250]


def test_uint32_wrap_of_the_board_sequence_is_no_gap(tmp_path):
    ticks = np.arange(0, 200)
    seq = (ticks + (1 << 32) - 100)
    r = R.TelemetryRecorder(str(tmp_path / "w.csv"), 0.1, FS)
    r.add(ring_rows(ticks, seq))
    rec, meta = check_record(tmp_path / "w.csv")
    assert meta["gaps"] == 0 and int(rec["gap"].sum()) == 0 and r.complete


def test_stopped_recordings(tmp_path):
    # stopped before its span's end: incomplete, the span is what was recorded
    r = R.TelemetryRecorder(str(tmp_path / "s.csv"), 10.0, FS)
    r.add(ring_rows(np.arange(0, 3000)))
    r.finish(R.ENDED_STOP)
    rec, meta = check_record(tmp_path / "s.csv", r.status())
    assert r.complete is False and meta["span"] == {"first_tick": 0, "end_tick": 3000, "ticks": 3000}
    assert meta["asked_ticks"] == 20000
    # without seconds, stop is the normal end: complete unless ticks are missing
    r = R.TelemetryRecorder(str(tmp_path / "u.csv"), None, FS)
    r.add(ring_rows(np.arange(0, 1000)))
    r.add(ring_rows(np.arange(1200, 1500)))
    r.finish(R.ENDED_STOP)
    rec, meta = check_record(tmp_path / "u.csv", r.status())
    assert r.complete is False and meta["missing_ticks"] == 200
    # a recording that never got a row is not complete
    r = R.TelemetryRecorder(str(tmp_path / "e.csv"), 1.0, FS)
    r.finish(R.ENDED_SHUTDOWN)
    assert r.complete is False and read_record(tmp_path / "e.csv").sidecar["complete"] is False


def test_reader_refuses_what_does_not_match_its_sidecar(tmp_path):
    p = tmp_path / "r.csv"
    with RecordWriter(p, [("a", "1", ""), ("b", "V", "")]) as w:
        w.write_rows(np.array([[1.0, 2.0], [3.0, np.nan]]))
    rec = read_record(p)
    assert rec.rows == 2 and np.isnan(rec["b"][1]) and rec.units["b"] == "V"
    text = p.read_text()
    p.write_text(text.replace("3,NaN", "3,volts"))
    with pytest.raises(RecordError, match="line 3, column b: 'volts' is not a number"):
        read_record(p)
    p.write_text(text + "0,1,2,3\n")
    with pytest.raises(RecordError, match="line 4 has 4 cells"):
        read_record(p)
    p.write_text(text.replace("gap,a,b", "gap,a,c"))
    with pytest.raises(RecordError, match="does not match the sidecar"):
        read_record(p)
    # a record cut short while being written: the half line is dropped, and it says so
    w = RecordWriter(tmp_path / "c.csv", [("a", "1", "")])
    w.write_rows(np.array([[1.0], [2.0]]))
    with open(tmp_path / "c.csv", "a") as fh:
        fh.write("0")                          # the start of a row, never finished
    rec = read_record(tmp_path / "c.csv")
    assert rec.rows == 2 and rec.sidecar["closed"] is False and rec.sidecar["complete"] is False
    os.unlink(sidecar_path(tmp_path / "c.csv"))
    with pytest.raises(RecordError, match="line 4 has 1 cells"):
        read_record(tmp_path / "c.csv")     # without the sidecar nothing says it was cut short
    with pytest.raises(RecordError, match="cannot read the sidecar"):
        read_record(tmp_path / "c.csv", require_sidecar=True)


# ------------------------------------------------------------------------------------------
# the record-path rule

def test_record_paths_stay_inside_the_record_dir(tmp_path):
    base = tmp_path / "rec"
    base.mkdir()
    (tmp_path / "outside").mkdir()
    os.symlink(tmp_path / "outside", base / "link")
    assert R.resolve_path("run.csv", str(base)) == str(base / "run.csv")
    assert R.resolve_path(str(base / "run.csv"), str(base)) == str(base / "run.csv")
    for bad, needle in (("../x.csv", "no '..'"), ("a/../../x.csv", "no '..'"),
                        (str(tmp_path / "x.csv"), "outside telemetry.record_dir"),
                        (str(base / ".." / "x.csv"), "outside telemetry.record_dir"),
                        ("link/x.csv", "outside telemetry.record_dir"),
                        ("runs/", "names a directory"), ("", "expected a file name")):
        with pytest.raises(R.PathError, match=needle):
            R.resolve_path(bad, str(base))
    # no directory is created unless asked, and then only inside the record directory
    with pytest.raises(R.PathError, match="does not exist .*--mkdir"):
        R.resolve_path("runs/day1/a.csv", str(base))
    assert not (base / "runs").exists()
    assert R.resolve_path("runs/day1/a.csv", str(base), mkdir=True) == str(base / "runs/day1/a.csv")
    assert (base / "runs" / "day1").is_dir()
    with pytest.raises(R.PathError, match="outside"):
        R.resolve_path(str(tmp_path / "new" / "a.csv"), str(base), mkdir=True)
    assert not (tmp_path / "new").exists()
    (base / "adir").mkdir()
    with pytest.raises(R.PathError, match="is a directory"):
        R.resolve_path("adir", str(base))


# ------------------------------------------------------------------------------------------
# through the commands a user types, against ambd --sim --lockstep

@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    """``ambd --sim --lockstep`` with its records in a temporary directory and a small
    telemetry ring (256 records: 13 ms of a 19 kHz lockstep loop, several of the supervisor's
    5 ms drains), so a supervisor stalled for 1.5 s overruns it even if a loaded machine slows
    the loop to 200 Hz."""
    d = tmp_path_factory.mktemp("rec")
    rec_dir = d / "records"
    rec_dir.mkdir()
    cfg = d / "ambd.yaml"
    cfg.write_text(f"telemetry: {{ring_records: 256, record_dir: '{rec_dir}'}}\n"
                   # a cold numba cache on a loaded machine: allow the compile its time
                   "loop: {priority: 0, mlockall: false, ready_timeout_s: 600}\n")
    sock = str(d / "c.sock")
    env = child_env()
    err = open(d / "ambd.err", "w")
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", "--config", str(cfg), "--sim",
                             "--lockstep", "--socket", sock, "--log-format", "json"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
    from daemon.ambctl_client import CannotConnect, Client, Refused
    deadline = time.monotonic() + 700
    try:
        while True:
            assert proc.poll() is None, (d / "ambd.err").read_text()[-3000:]
            assert time.monotonic() < deadline, "ambd did not start"
            try:
                with Client(sock, timeout=10).connect() as c:
                    if c.call("status")["loop"]["ticks"] > 2000:
                        break
            except (CannotConnect, Refused):
                pass
            time.sleep(0.3)
        yield {"proc": proc, "sock": sock, "dir": rec_dir, "env": env, "tmp": d}
    finally:
        terminate(proc, 30)
        err.close()


def _loop_pid(sup: int) -> int:
    """The hard-loop process: the supervisor's multiprocessing (spawn) child."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                cmdline = fh.read()
        except OSError:
            continue
        if ppid == sup and b"spawn_main" in cmdline:
            return int(d)
    raise AssertionError(f"no loop process under the supervisor {sup}")


def ambctl_run(ls, *argv, cwd=None, timeout=120):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "daemon.ambctl", "--socket", ls["sock"], *argv],
                       capture_output=True, text=True, env=ls["env"], cwd=cwd or ROOT,
                       timeout=timeout)
    return r, time.monotonic() - t0


@pytest.mark.needs_jit          # lockstep at the JIT's pace: the stall must overrun the ring
@pytest.mark.timeout(900)      # the first one starts ambd (a cold numba cache compiles)
def test_ambctl_record_twice_in_a_row(lockstep):
    """The second ``ambctl record`` right after the first is not refused; each recording
    ends at its span and its sidecar says exactly what it holds (exit 0 only if complete)."""
    for name in ("r1.csv", "r2.csv"):
        r, took = ambctl_run(lockstep, "record", name, "--seconds", "1", "--json")
        assert "already writing" not in r.stderr, r.stderr
        st = json.loads(r.stdout)
        print(name, f"{took:.1f} s:", st)
        assert st["path"] == str(lockstep["dir"] / name) and st["ended"] == "span end"
        assert r.returncode == (0 if st["complete"] else 1), r.stderr
        _, meta = check_record(st["path"], st)
        assert meta["asked_ticks"] == 2000 == meta["span"]["ticks"]
    st = json.loads(ambctl_run(lockstep, "--json", "record", "--stop")[0].stdout)
    assert st["active"] is False and st["path"].endswith("r2.csv")      # stop is idempotent


@pytest.mark.needs_jit          # lockstep at the JIT's pace: the stall must overrun the ring
@pytest.mark.timeout(900)      # the first one starts ambd (a cold numba cache compiles)
def test_stalled_supervisor_loses_telemetry_and_the_sidecar_counts_it(lockstep):
    """The supervisor stalls (SIGSTOP) while the loop runs on (lockstep: as fast as it can)
    and overruns the ring inside the recording's span.  The recording still ends at its span's
    end — promptly, not at ambctl's timeout — marked incomplete, the lost ticks counted
    exactly, and ``ambctl record`` exits 1 saying so.  The loop is held (SIGSTOP) until the
    recording has started, so its span cannot be over before the supervisor stalls, however
    fast the loop runs on this machine at the moment."""
    sup = lockstep["proc"].pid
    loop = _loop_pid(sup)
    path = lockstep["dir"] / "stalled.csv"
    t0 = time.monotonic()
    os.kill(loop, signal.SIGSTOP)
    try:
        cmd = subprocess.Popen([sys.executable, "-m", "daemon.ambctl", "--socket",
                                lockstep["sock"], "record", "stalled.csv", "--seconds", "5"],
                               cwd=ROOT, env=lockstep["env"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        while not sidecar_path(path).exists():
            assert time.monotonic() - t0 < 60 and cmd.poll() is None, cmd.communicate()
            time.sleep(0.01)
        from daemon.ambctl_client import Client
        with Client(lockstep["sock"], timeout=10).connect() as c:
            os.kill(loop, signal.SIGCONT)
            # the first rows drained fix the span's start; stall the supervisor right then
            while c.call("record", action="status")["rows"] == 0:
                assert time.monotonic() - t0 < 60
        os.kill(sup, signal.SIGSTOP)
        time.sleep(1.5)                  # 256 records: overrun at any loop rate above 171 Hz
    finally:
        os.kill(loop, signal.SIGCONT)
        os.kill(sup, signal.SIGCONT)
    out, err = cmd.communicate(timeout=120)
    took = time.monotonic() - t0
    print(out, err, f"{took:.1f} s")
    rec, meta = check_record(path)
    print("lost runs:", meta["lost"][:5], "missing", meta["missing_ticks"])
    assert meta["missing_ticks"] > 0 and rec.sidecar["complete"] is False
    assert meta["ended"] == "span end"
    assert cmd.returncode == 1 and "incomplete" in err
    assert f"{meta['missing_ticks']} of 10000 ticks have no row" in err
    assert took < 60                     # ended at its span, not at ambctl's deadline (32 s)


@pytest.mark.needs_jit          # lockstep at the JIT's pace: the stall must overrun the ring
@pytest.mark.timeout(900)      # the first one starts ambd (a cold numba cache compiles)
def test_record_paths_through_ambctl(lockstep, tmp_path):
    base = lockstep["dir"]
    # relative to the daemon's record directory, whatever ambctl's working directory is
    r, _ = ambctl_run(lockstep, "record", "cwd.csv", "--seconds", "0.05", cwd=str(tmp_path))
    assert (base / "cwd.csv").exists() and not (tmp_path / "cwd.csv").exists(), r.stderr
    # '..' is refused and creates nothing
    r, _ = ambctl_run(lockstep, "record", "../etc/x.csv", "--seconds", "0.05", cwd=str(tmp_path))
    assert r.returncode == 1 and "no '..'" in r.stderr
    assert not (base.parent / "etc").exists() and not (tmp_path.parent / "etc").exists()
    # absolute outside the record directory: refused
    r, _ = ambctl_run(lockstep, "record", str(tmp_path / "x.csv"), "--seconds", "0.05")
    assert r.returncode == 1 and "outside telemetry.record_dir" in r.stderr
    assert not (tmp_path / "x.csv").exists()
    # a missing directory: refused unless --mkdir, which creates it inside the record dir
    r, _ = ambctl_run(lockstep, "record", "runs/day1/a.csv", "--seconds", "0.05")
    assert r.returncode == 1 and "does not exist" in r.stderr and not (base / "runs").exists()
    r, _ = ambctl_run(lockstep, "record", "runs/day1/a.csv", "--seconds", "0.05", "--mkdir",
                      "--json")
    assert json.loads(r.stdout)["path"] == str(base / "runs" / "day1" / "a.csv")
    assert (base / "runs" / "day1" / "a.csv").exists()


def test_the_writer_never_replaces_a_record_unless_asked(tmp_path):
    """An existing CSV, or a sidecar alone, is ``RecordExists`` (nothing touched) unless
    ``overwrite``; then both are replaced."""
    from recfile import RecordExists
    p = tmp_path / "r.csv"
    with RecordWriter(p, [("a", "1", "")]) as w:
        w.write_row([1.0])
    before = (p.read_text(), sidecar_path(p).read_text())
    with pytest.raises(RecordExists, match="already exists") as ei:
        RecordWriter(p, [("a", "1", "")])
    assert ei.value.path == p and (p.read_text(), sidecar_path(p).read_text()) == before
    q = tmp_path / "s.csv"
    sidecar_path(q).write_text("{}")               # a sidecar left without its CSV
    with pytest.raises(RecordExists):
        RecordWriter(q, [("a", "1", "")])
    assert not q.exists()
    with RecordWriter(p, [("b", "1", "")], overwrite=True) as w:
        w.write_row([2.0])
    assert read_record(p).columns["b"].tolist() == [2.0]


@pytest.mark.needs_jit          # lockstep at the JIT's pace
@pytest.mark.timeout(900)      # the first one starts ambd (a cold numba cache compiles)
def test_ambctl_record_refuses_an_existing_file_unless_overwrite(lockstep):
    base = lockstep["dir"]
    r, _ = ambctl_run(lockstep, "record", "ow.csv", "--seconds", "0.05", "--json")
    first = json.loads(r.stdout)
    assert first["path"] == str(base / "ow.csv"), r.stderr
    before = ((base / "ow.csv").read_bytes(), sidecar_path(base / "ow.csv").read_bytes())
    r, _ = ambctl_run(lockstep, "record", "ow.csv", "--seconds", "0.05")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert f"{base / 'ow.csv'} already exists" in r.stderr and "--overwrite" in r.stderr
    assert ((base / "ow.csv").read_bytes(), sidecar_path(base / "ow.csv").read_bytes()) == before
    r, _ = ambctl_run(lockstep, "record", "ow.csv", "--seconds", "0.1", "--overwrite", "--json")
    st = json.loads(r.stdout)
    assert st["path"] == str(base / "ow.csv") and st["span_ticks"] == 200, r.stderr
    check_record(st["path"], st)
    assert read_record(st["path"]).meta["asked_ticks"] == 200      # the new one, not the old


def test_record_format_doc_lists_the_daemons_columns_in_order():
    """docs/record-format.md's telemetry table is the recorder's columns, in the file's order
    (``a_1x`` … ``a_2y`` rows stand for the four axes)."""
    from pathlib import Path
    doc = (Path(__file__).resolve().parents[3] / "docs" / "record-format.md").read_text()
    table = doc.split("## Telemetry records", 1)[1].split("\n\n")[2]
    names = []
    for line in table.splitlines()[2:]:
        cell = line.split("|")[1].strip()
        first = cell.split("`")[1]
        if "…" in cell:
            stem = first.rsplit("_", 1)[0]
            names += [f"{stem}_{a}" for a in R.AXES]
        else:
            names.append(first)
    written = ["gap"] + [c.name for c in R.COLUMNS]
    assert names == written
