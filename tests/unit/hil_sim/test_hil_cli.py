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

ROOT = Path(__file__).resolve().parents[3]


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


def test_simulate_record_refuses_an_existing_file_unless_overwrite(tmp_path, capsys):
    rec = tmp_path / "run.csv"
    assert _run(capsys, "simulate", "--seconds", "0.05", "--record", str(rec))[0] == 0
    before = rec.read_bytes()
    code, _, err = _run(capsys, "simulate", "--seconds", "0.1", "--record", str(rec))
    assert code == 2 and f"argument --record: {rec} already exists" in err and "--overwrite" in err
    assert rec.read_bytes() == before
    code, _, err = _run(capsys, "simulate", "--seconds", "0.1", "--record", str(rec), "--overwrite")
    assert code == 0, err
    assert json.loads(sidecar_path(rec).read_text())["rows"] == 200
    code, _, err = _run(capsys, "simulate", "--seconds", "0.1", "--overwrite")
    assert code == 2 and "--overwrite: only goes with --record" in err


def _ink(im, bbox):
    x0, y0, x1, y1 = bbox
    return float(np.mean(np.any(im[y0:y1, x0:x1, :3] < 0.8, axis=2)))


def _png(path, desc, empty=()):
    """Read a PNG back: its size as described, every panel's box drawn on (but those in
    ``empty``: frame and grid only); the image."""
    import matplotlib.image as mpimg
    im = mpimg.imread(str(path))
    h, w = im.shape[:2]
    assert [w, h] == desc["png_size"]
    for p in desc["panels"]:
        ink = _ink(im, p["bbox_px"])
        assert (ink > 0.015) != (p["name"] in empty), (p["name"], ink)
    return im


def _spy(monkeypatch, module, name):
    got = {}
    real = getattr(module, name)

    def spy(*a, **k):
        got["desc"] = real(*a, **k)
        return got["desc"]
    monkeypatch.setattr(module, name, spy)
    return got


def _share(box, rgb, tol=0.12):
    """Share of a box's pixels within ``tol`` of colour ``rgb``."""
    return float(np.mean(np.all(np.abs(box - np.asarray(rgb)) < tol, axis=2)))


def test_simulate_plot_envelope_for_the_eye(tmp_path, capsys, monkeypatch):
    """`amb-hil simulate --plot` with the LMS: per plane the 1× envelope of both bearings on a
    log scale with dB beside it (lines, not bands: both colours visible), the raw trace in a
    zoom of the last revolutions, the LMS-on instant marked, the legend off the data."""
    from hil_sim import simulate
    got = _spy(monkeypatch, simulate, "plot")
    png = tmp_path / "fig10.png"
    code, out, err = _run(capsys, "simulate", "--seconds", "1.5", "--lms", "sync",
                          "--lms-on-at", "0.5", "--plot", str(png), "--record", str(tmp_path / "r.csv"))
    assert code == 0, err
    d = got["desc"]
    im = _png(png, d)
    assert d["png_size"] == [1100, 750]
    p = {q["name"]: q for q in d["panels"]}
    for plane in ("x", "y"):
        env, zoom, db = p[f"{plane}_envelope"], p[f"{plane}_zoom"], p[f"{plane}_db"]
        assert env["yscale"] == "log" and env["ylabel"] == f"{plane.upper()} 1× amplitude (µm, 0-pk)"
        assert env["lines"] == 3 and env["xlim"][0] == 0.0 and "LMS on 0.5 s" in env["texts"]
        assert db["ylabel"].startswith(f"dB re 1{plane.upper()} before the LMS")
        assert db["bbox_px"] == env["bbox_px"]                  # beside it, on the same panel
        # 0 dB is the reference amplitude: the dB axis spans the log axis exactly
        lo, hi = env["ylim"]
        ref = d["before_um"][f"1{plane}"]
        assert db["ylim"] == pytest.approx([20 * np.log10(lo / ref), 20 * np.log10(hi / ref)])
        assert zoom["title"] == "raw, last 25 ms (5 rev)" and zoom["lines"] == 2
        assert zoom["xlim"][0] > 1.47 and zoom["bbox_px"][0] > env["bbox_px"][2]   # beside
        # both bearings' envelopes show (the 2x line does not cover the 1x one)
        x0, y0, x1, y1 = env["bbox_px"]
        box = im[y0:y1, x0:x1, :3]
        assert _share(box, (0.12, 0.47, 0.71)) > 0.002 and _share(box, (1.0, 0.5, 0.05)) > 0.002
    assert p["y_envelope"]["xlabel"] == "time (s)"
    assert d["legend"] == ["bearing 1 (1X, 1Y)", "bearing 2 (2X, 2Y)", "LMS on"]
    lx0, ly0, lx1, ly1 = d["legend_bbox_px"]
    for q in d["panels"]:                                        # the legend is on no panel
        x0, y0, x1, y1 = q["bbox_px"]
        assert lx1 <= x0 or lx0 >= x1 or ly1 <= y0 or ly0 >= y1, q["name"]
    assert d["before_um"]["1x"] == pytest.approx(75, rel=0.1) and d["after_um"]["1x"] < 5
    assert d["attenuation_db"]["1x"] < -20
    # the record says when the LMS went on (ambctl plot marks it)
    assert read_record(tmp_path / "r.csv").meta["lms_on_s"] == 0.5


def test_simulate_plot_without_lms(tmp_path, capsys, monkeypatch):
    from hil_sim import simulate
    got = _spy(monkeypatch, simulate, "plot")
    code, _, err = _run(capsys, "simulate", "--seconds", "0.5", "--plot", str(tmp_path / "p.png"))
    assert code == 0, err
    d = got["desc"]
    _png(tmp_path / "p.png", d)
    p = {q["name"]: q for q in d["panels"]}
    assert p["x_envelope"]["lines"] == 2 and p["x_envelope"]["texts"] == []
    assert p["x_db"]["ylabel"].startswith("dB re 1X at the start")
    assert d["legend"] == ["bearing 1 (1X, 1Y)", "bearing 2 (2X, 2Y)"]


@pytest.mark.parametrize("output", ["1x", "2y"])
def test_frf_plot_labels_inside_and_phase_blanked_below_the_noise_floor(tmp_path, capsys,
                                                                         monkeypatch, output):
    """`amb-hil frf --plot`: each peak label beside its peak, inside the magnitude axes (not
    on the frame, not on another label); the phase not drawn where |H| is below 3x the noise
    floor (1x -> 2y: almost everywhere; 1x -> 1x: only at the top of the band)."""
    from hil_sim import frf
    got = _spy(monkeypatch, frf, "plot")
    png = tmp_path / "frf.png"
    code, out, err = _run(capsys, "frf", "--input", "1x", "--output", output, "--fmin", "5",
                          "--fmax", "1000", "--points", "60", "--json", "--plot", str(png))
    assert code == 0, err
    j = json.loads(out)
    d = got["desc"]
    _png(png, d, empty=("phase",) if output == "2y" else ())
    p = {q["name"]: q for q in d["panels"]}
    mx0, my0, mx1, my1 = p["magnitude"]["bbox_px"]
    boxes = [lab["bbox_px"] for lab in d["peak_labels"]]
    for (x0, y0, x1, y1), lab in zip(boxes, d["peak_labels"]):
        assert mx0 < x0 and x1 < mx1 and my0 < y0 and y1 < my1, lab
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            assert a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1], (a, b)
    mag, floor = np.array(j["mag_v_per_v"]), np.array(j["noise_floor_v_per_v"])
    below = mag < frf.SNR_MIN * floor
    assert d["phase_blanked"] == int(below.sum())
    if output == "2y":          # no path from 1x to 2y above the noise: the phase is not shown
        assert below.mean() > 0.8
        assert "phase blanked where |H| < 3x the noise floor" in p["phase"]["title"]
    else:                       # the direct path: resolved up to where it falls into the noise
        assert not below[:40].any() and len(d["peak_labels"]) == 2
        assert [lab["text"] for lab in d["peak_labels"]] == [f"{f:.1f} Hz" for f in j["peaks_hz"]]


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


@pytest.mark.parametrize("output,seed", [("1y", 0), ("2y", 0), ("1y", 1), ("2y", 2)])
def test_frf_lists_resonances_not_noise(capsys, output, seed):
    """1x does not reach the y sensors (uncoupled planes): their |H| is noise, and no local
    maximum of it is listed as a resonance (seen: 26 of them, each within 3.3x its floor); the
    1x -> 1x resonances stand ~1000x above theirs and are listed."""
    code, out, err = _run(capsys, "frf", "--input", "1x", "--output", output, "--seed", str(seed),
                          "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["peaks_hz"] == [] and d["peak_snr_min"] == 10
    assert len(d["noise_maxima_hz"]) > 5          # they are there, and named as noise
    code, out, _ = _run(capsys, "frf", "--input", "1x", "--output", "1x", "--seed", str(seed),
                        "--json")
    d = json.loads(out)
    f, m, nf = (np.array(d[k]) for k in ("freq_hz", "mag_v_per_v", "noise_floor_v_per_v"))
    assert len(d["peaks_hz"]) == 2 and 37 <= d["peaks_hz"][0] <= 53 <= 62 <= d["peaks_hz"][1] <= 78
    for p in d["peaks_hz"]:
        i = int(np.argmin(np.abs(f - p)))
        assert m[i] >= 10 * nf[i]
    code, out, _ = _run(capsys, "frf", "--input", "1x", "--output", output, "--seed", str(seed))
    assert "peaks_hz: none (resonances: |H| at least 10x its noise floor;" in out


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
