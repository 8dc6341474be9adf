"""``ambctl plot``: PNGs from a daemon record, a simulation record in metres, a gapped record,
bad files (exit 4), and the message when no window of whole revolutions is gap-free.
"""

from __future__ import annotations

import json

import numpy as np

from daemon import ambctl
from drivers.sample import AXES


def _write_record(path, runout_um=(75.0, 75.0, 20.0, 20.0), fs=2000.0, seconds=1.0, rpm=12000.0,
                  missing=(1000,)):
    """A small record in the documented format: sensor volts from eq. 7 of a known 1x orbit;
    the ticks in ``missing`` are absent and the next row carries gap=1."""
    from lms_core.measure import SENSOR_CUBIC_V_PER_M3 as B, SENSOR_LIN_V_PER_M as A
    n = int(fs * seconds)
    w = 2 * np.pi * rpm / 60
    names = ["gap", "seq", "t"] + [f"sensor_{a}" for a in AXES] + \
        [f"correction_{a}" for a in AXES] + ["tach", "rpm"]
    with open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        gap = 0
        for i in range(n):
            if i in missing:
                gap = 1
                continue
            t = i / fs
            vals = [gap, i, t]
            gap = 0
            for k, amp in enumerate(runout_um):
                x = amp * 1e-6 * np.cos(w * t - (np.pi / 2 if k % 2 else 0.0))
                vals.append(A * x + B * x ** 3)
            vals += [0.0] * 4 + [5.0 if (w * t) % (2 * np.pi) < 0.3 else 0.0, rpm]
            fh.write(",".join(repr(float(v)) for v in vals) + "\n")
    units = {"gap": "1", "seq": "1", "t": "s", "tach": "V", "rpm": "rpm"}
    with open(path + ".json", "w") as fh:
        json.dump({"format": "ambalance-record", "version": 1,
                   "columns": [{"name": c, "unit": units.get(c, "V"), "description": ""}
                               for c in names],
                   "metadata": {"fs_hz": fs}}, fh)


def test_plot_writes_png(tmp_path, capsys):
    rec = str(tmp_path / "run.csv")
    _write_record(rec)
    rc = ambctl.main(["plot", rec, "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    info = json.loads(out)
    png = tmp_path / "run.png"
    assert info["png"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 20000
    # the record has a seq column, no tick column: one board sample missing
    assert info["rows"] == 1999 and info["gaps"] == 1 and info["missing_samples"] == 1
    assert info["missing_ticks"] is None and info["missed_samples"] == 1
    assert info["runout_window"]["revolutions"] == 40          # 0.2 s at 200 Hz, whole revs
    assert info["runout_method"].startswith("synchronous") and info["rpm"] == 12000.0
    # the inverse of eq. 7 recovers the orbit we wrote
    for a, amp in zip(AXES, (75.0, 75.0, 20.0, 20.0)):
        assert abs(info["runout_um"][a] - amp) < 0.01 * amp, (a, info["runout_um"][a])
    rc = ambctl.main(["plot", rec, "-o", str(tmp_path / "other.png")])
    out, _ = capsys.readouterr()
    assert rc == 0 and "1x 75.00 um" in out and (tmp_path / "other.png").exists()


def test_plot_reads_a_simulation_record_in_metres(tmp_path, capsys):
    import recfile as record
    fs, rpm, n = 2000.0, 9000.0, 1500
    t = np.arange(n) / fs
    ang = (2 * np.pi * rpm / 60 * t) % (2 * np.pi)
    amps = (40e-6, 40e-6, 10e-6, 10e-6)
    disp = np.column_stack([a * np.cos(ang + (np.pi / 2 if k % 2 else 0)) for k, a in enumerate(amps)])
    cols = [("t", "s", "time")] + [(f"disp_{a}", "m", "true displacement") for a in AXES] + \
        [("angle", "rad", "rotor angle"), ("rpm", "rpm", "speed")]
    path = str(tmp_path / "sim.csv")
    with record.RecordWriter(path, cols, {"fs_hz": fs}) as w:
        w.write_rows(np.column_stack([t, disp, ang, np.full(n, rpm)]))
    rc = ambctl.main(["plot", path, "--json"])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0 and info["source"] == "displacement column (m)"
    for a, amp in zip(AXES, amps):
        assert abs(info["runout_um"][a] - amp * 1e6) < 0.01 * amp * 1e6


def test_plot_bad_files_exit_4(tmp_path, capsys):
    assert ambctl.main(["plot", str(tmp_path / "missing.csv")]) == 4
    assert "cannot read" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert ambctl.main(["plot", str(bad)]) == 4
    assert "no sensor_<axis>" in capsys.readouterr().err
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    assert ambctl.main(["plot", str(empty)]) == 4
    assert "empty" in capsys.readouterr().err


def _png_checks(info):
    """Read the PNG back: its size, and every panel's pixel box drawn on (not blank)."""
    import matplotlib.image as mpimg
    im = mpimg.imread(info["png"])
    h, w = im.shape[:2]
    assert [w, h] == info["png_size"] and w >= 1000 and h >= 1100
    for p in info["panels"]:
        x0, y0, x1, y1 = p["bbox_px"]
        assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h, p
        box = im[y0:y1, x0:x1, :3]
        ink = np.mean(np.any(box < 0.8, axis=2))           # share of non-white pixels
        assert ink > 0.01 and box.std() > 0.03, (p["name"], ink, box.std())
    return {p["name"]: p for p in info["panels"]}


def _daemon_record(path, lost=(), missed_every=0, missed_from=0, missed_to=0, seconds=10.0,
                   tail=0):
    """A daemon record written by the daemon's own recorder from synthetic ring blocks:
    75 µm runout, the LMS on at tick 4000 (2 s; runout falls to 1 µm), fault code 5 on 2x
    over ticks 12000-12400, ring losses over the tick ranges ``lost``, a board sample missed
    every ``missed_every`` ticks in [missed_from, missed_to), the last ``tail`` ticks lost."""
    from daemon.recorder import TelemetryRecorder
    from test_record import ring_rows
    n = int(seconds * 2000)
    ticks = np.arange(n)
    step = np.ones(n, dtype=np.int64)
    if missed_every:
        sel = (ticks >= missed_from) & (ticks < missed_to) & (ticks % missed_every == 0)
        step[sel] = 2
    seq = 100 + np.cumsum(step)
    keep = ticks < n - tail
    for a, b in lost:
        keep &= (ticks < a) | (ticks >= b)
    blk = ring_rows(ticks, seq, on_tick=4000, fault=(2, 5, 12000, 12400))[keep]
    r = TelemetryRecorder(str(path), seconds, 2000.0)
    r.add(blk)
    r.add(ring_rows([n + 5]))           # the next record drained is past the span's end
    assert r.done
    return int((step - 1)[keep].sum()), int(n - keep.sum())


def test_plot_of_a_gapped_daemon_record(tmp_path, capsys):
    rec = tmp_path / "gapped.csv"
    missed, missing = _daemon_record(rec, lost=[(6000, 6100)], missed_every=37,
                                     missed_from=14000, missed_to=18000, tail=200)
    rc = ambctl.main(["plot", str(rec), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    info = json.loads(out)
    print({k: v for k, v in info.items() if k != "panels"})
    panels = _png_checks(info)
    assert set(panels) == {"x_time", "y_time", "orbit_1_before", "orbit_1_after",
                           "orbit_2_before", "orbit_2_after", "spectrum_before", "spectrum_after"}
    # what is missing, counted as the record says: ticks (ring, end) and board samples
    assert info["missing_ticks"] == missing == 300 and info["missed_samples"] == missed > 100
    assert info["gaps"] == 1 + missed + 1             # the ring loss, each missed sample, the end
    # time from the start of the record; LMS on, faults and gaps marked
    xt = panels["x_time"]
    assert panels["y_time"]["xlabel"] == "time from the start of the record (s)"
    assert xt["xlim"][0] == 0.0 and panels["y_time"]["xlim"] == xt["xlim"]
    assert 10.0 <= xt["xlim"][1] <= 10.3
    assert {"LMS on (1x,1y,2x,2y)", "missing samples", "fault"} <= set(xt["legend"])
    assert info["lms_on_s"] == [{"axes": "1x,1y,2x,2y", "t_s": 2.0}]
    assert [(f["axis"], f["code"]) for f in info["faults"]] == [("2x", 5)]
    assert abs(info["faults"][0]["t0_s"] - 6.0) < 0.01
    # runout over whole revolutions of gap-free samples, the latest such window
    w = info["runout_window"]
    assert w["revolutions"] == 40 and w["samples"] == 400 and w["t1_s"] > 9.8
    for a in AXES:
        assert abs(info["runout_um"][a] - (1.0 if a[0] == "1" else 20.0 / 75.0)) < 0.02, a
    # two spectra, before the LMS went on and at the end, whole revolutions of gap-free data
    before, after = info["spectra"]
    assert before["t1_s"] <= 2.0 and before["revolutions"] == 200
    assert after["t1_s"] > 9.8 and after["revolutions"] >= 10
    assert abs(before["peak_1x_um"]["1x"] - 75.0) < 1.0 and after["peak_1x_um"]["1x"] < 1.5
    assert panels["spectrum_before"]["yscale"] == "log" and panels["spectrum_before"]["lines"] >= 4
    # orbits: the samples of several revolutions and the synchronous orbit through them
    for name in ("orbit_1_before", "orbit_1_after", "orbit_2_before", "orbit_2_after"):
        assert panels[name]["lines"] == 2 and "synchronous orbit (1×–4×)" in panels[name]["legend"]
        assert any(t.startswith("samples, 20 rev") for t in panels[name]["legend"])


def test_plot_says_why_when_no_window_of_whole_revolutions_is_gap_free(tmp_path, capsys):
    """The issue's case: so many gaps that no stretch holds three revolutions.  No runout
    over a fraction of a revolution: the summary says why."""
    rec = tmp_path / "holes.csv"
    _daemon_record(rec, missed_every=25, missed_from=0, missed_to=20000, seconds=2.0)
    rc = ambctl.main(["plot", str(rec)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "no runout: no gap-free stretch of 3 whole revolutions (longest: 2.5)" in out
    assert "no spectrum at the end: no gap-free stretch of 10 whole revolutions" in out
    rc = ambctl.main(["plot", str(rec), "--json"])
    info = json.loads(capsys.readouterr().out)
    assert info["runout_um"] == {} and "3 whole revolutions" in info["runout_window"]["reason"]
    assert all("reason" in sp for sp in info["spectra"])
