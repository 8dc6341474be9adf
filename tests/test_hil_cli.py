"""amb-hil frf / simulate: the documented --json objects, records, plots and argument errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil_sim.cli import main
from recfile import Column, RecordError, RecordWriter, read_record, sidecar_path

ROOT = Path(__file__).resolve().parents[1]


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_json_object(capsys):
    code, out, err = _run(capsys, "simulate", "--rpm", "12000", "--seconds", "0.5", "--json", "--seed", "3")
    assert code == 0, err
    d = json.loads(out)
    assert set(d) == {"rpm", "sim_seconds", "wall_seconds", "realtime_factor", "axes"}
    assert d["rpm"] == 12000.0 and d["sim_seconds"] == pytest.approx(0.5)
    assert d["wall_seconds"] > 0 and d["realtime_factor"] == pytest.approx(d["sim_seconds"] / d["wall_seconds"])
    assert set(d["axes"]) == {"1x", "1y", "2x", "2y"}
    for ax in d["axes"].values():
        assert set(ax) == {"runout_um", "peak_um"}
    assert d["axes"]["1x"]["runout_um"] == pytest.approx(75, rel=0.1)
    assert d["axes"]["1y"]["runout_um"] == pytest.approx(75, rel=0.1)


def test_simulate_natural_and_no_imbalance(capsys):
    code, out, _ = _run(capsys, "simulate", "--seconds", "0.4", "--json", "--imbalance", "natural", "--no-noise")
    assert code == 0
    assert json.loads(out)["axes"]["1x"]["runout_um"] == pytest.approx(5, rel=0.15)
    code, out, _ = _run(capsys, "simulate", "--seconds", "0.4", "--json", "--imbalance", "none", "--no-noise")
    assert json.loads(out)["axes"]["1x"]["runout_um"] < 0.01


def test_simulate_record_and_plot(tmp_path, capsys):
    rec = tmp_path / "run.csv"
    png = tmp_path / "fig10.png"
    code, out, err = _run(capsys, "simulate", "--seconds", "0.25", "--record", str(rec), "--plot", str(png))
    assert code == 0, err
    assert "runout_um" in out and "1x" in out
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a plain CSV reader (what MATLAB/pandas see): one header row, one row per tick
    with open(rec, newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[0] == "gap" and "sensor_1x" in header and "disp_2y" in header and "angle" in header
    assert len(rows) == 1 + 500
    side = json.loads(sidecar_path(rec).read_text())
    assert side["complete"] is True and side["rows"] == 500
    assert [c["name"] for c in side["columns"]] == header
    units = {c["name"]: c["unit"] for c in side["columns"]}
    assert units["sensor_1x"] == "V" and units["disp_1x"] == "m" and units["t"] == "s"
    assert side["metadata"]["fs_hz"] == 2000.0 and side["metadata"]["imbalance"] == "paper"
    data = read_record(rec).columns
    assert np.all(data["gap"] == 0)
    np.testing.assert_allclose(np.diff(data["t"]), 1 / 2000.0, rtol=1e-6)
    np.testing.assert_allclose(data["sensor_1x"], 5000 * data["disp_1x"] + 24e9 * data["disp_1x"] ** 3, atol=0.02)


def test_record_writer_streams_and_marks_gaps(tmp_path):
    p = tmp_path / "tele.csv"
    with RecordWriter(p, [Column("seq", "1", "sequence"), ("v", "V", "a voltage")], {"who": "test"}) as w:
        side = json.loads(sidecar_path(p).read_text())
        assert side["complete"] is False                     # readable even if cut short
        w.write_row([1, 0.5])
        w.write_row([3, float("nan")], gap=True)
        w.write_rows(np.array([[4.0, 1e-9], [5.0, -2.25]]))
    r = read_record(p)
    data, side = r.columns, r.sidecar
    assert side["rows"] == 4 and side["complete"] is True and side["metadata"]["who"] == "test"
    assert list(data["gap"]) == [0, 1, 0, 0]
    assert np.isnan(data["v"][1]) and data["v"][2] == 1e-9 and data["v"][3] == -2.25
    with pytest.raises(RecordError, match="row has 3 values"):
        RecordWriter(tmp_path / "x.csv", [("a", "1", "")]).write_row([1, 2, 3])
    with pytest.raises(RecordError, match="duplicate"):
        RecordWriter(tmp_path / "y.csv", [("a", "1", ""), ("a", "1", "")])


def test_frf_json_object_and_peaks(capsys, tmp_path):
    png = tmp_path / "frf.png"
    code, out, err = _run(capsys, "frf", "--input", "1x", "--output", "1x", "--fmin", "20", "--fmax", "150",
                          "--points", "30", "--json", "--no-noise", "--plot", str(png))
    assert code == 0, err
    d = json.loads(out)
    assert {"input", "output", "freq_hz", "mag_v_per_v", "phase_deg", "peaks_hz"} <= set(d)
    assert d["input"] == "1x" and d["output"] == "1x"
    assert len(d["freq_hz"]) == len(d["mag_v_per_v"]) == len(d["phase_deg"]) == 30
    assert d["freq_hz"][0] == pytest.approx(20) and d["freq_hz"][-1] == pytest.approx(150)
    assert d["peaks_hz"] == sorted(d["peaks_hz"]) and len(d["peaks_hz"]) == 2
    assert 37 <= d["peaks_hz"][0] <= 53 and 62 <= d["peaks_hz"][1] <= 78
    assert png.stat().st_size > 10_000


def test_frf_text_output_cross_axis(capsys):
    code, out, _ = _run(capsys, "frf", "--input", "1x", "--output", "2x", "--fmin", "30", "--fmax", "90", "--points", "5")
    assert code == 0
    assert "correction 1x -> sensor 2x" in out and "peaks_hz" in out


@pytest.mark.parametrize("argv,names", [
    (["frf", "--input", "3x", "--output", "1x"], "--input"),
    (["frf", "--input", "1x", "--output", "1z"], "--output"),
    (["frf", "--input", "1x", "--output", "1x", "--fmax", "1500"], "--fmax"),
    (["frf", "--input", "1x", "--output", "1x", "--fs", "1000", "--fmax", "600"], "--fmax"),
    (["frf", "--input", "1x", "--output", "1x", "--fmin", "200", "--fmax", "100"], "--fmin"),
    (["frf", "--input", "1x", "--output", "1x", "--points", "1"], "--points"),
    (["frf", "--input", "1x", "--output", "1x", "--fmin", "-3"], "--fmin"),
    (["frf", "--output", "1x"], "--input"),
    (["simulate", "--rpm", "-100"], "--rpm"),
    (["simulate", "--rpm", "fast"], "--rpm"),
    (["simulate", "--seconds", "0"], "--seconds"),
    (["simulate", "--seconds", "-1"], "--seconds"),
    (["simulate", "--seconds", "nan"], "--seconds"),
    (["simulate", "--imbalance", "huge"], "--imbalance"),
    (["simulate", "--seed", "-1"], "--seed"),
    (["simulate", "--fs", "0"], "--fs"),
    (["simulate", "--rpm-end", "6000"], "--rpm-end"),
    (["simulate", "--rpm", "6000", "--rpm-ramp", "100", "--rpm-end", "3000"], "--rpm-end"),
    (["simulate", "--params", "/nonexistent/params.yaml"], "--params"),
    (["simulate", "--bogus"], "--bogus"),
    (["teleport"], "teleport"),
])
def test_bad_arguments_exit_2_with_one_line_naming_the_argument(capsys, argv, names):
    with pytest.raises(SystemExit) as ei:
        code = main(argv)
        raise SystemExit(code)
    assert ei.value.code == 2
    _, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert names in lines[0] and "error" in lines[0]


def test_bad_params_file_names_the_key(tmp_path, capsys):
    bad = tmp_path / "p.yaml"
    text = (ROOT / "hil_sim" / "params.yaml").read_text().replace("value: 0.45", "value: -0.45", 1)
    bad.write_text(text)
    code = main(["simulate", "--params", str(bad), "--seconds", "0.1"])
    assert code == 2
    err = capsys.readouterr().err
    assert "rotor.mass_kg" in err and "-0.45" in err and len(err.strip().splitlines()) == 1


def test_console_entry_point_and_serve_registered():
    r = subprocess.run([sys.executable, "-m", "hil_sim.cli", "--help"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0
    for cmd in ("frf", "simulate", "serve"):
        assert cmd in r.stdout
    r = subprocess.run([sys.executable, "-m", "hil_sim.cli", "simulate", "--seconds", "0"], capture_output=True,
                       text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--seconds" in r.stderr
