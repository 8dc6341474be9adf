"""Grid specs of ``amb-hil sweep --grid`` (hil_sim.sweep_grid): forms, values, one-line errors."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
from hypothesis import given, settings, strategies as st

from hil_sim.sweep_grid import AXES, DEFAULTS, GridError, parse_axis, parse_grid

RANGES = {"mu": (0.0, 10.0), "rpm": (300.0, 60000.0), "path-phase-deg": (-180.0, 180.0)}


def test_issue_example():
    g = parse_grid(["mu=1e-4..1e-1:13:log", "rpm=1000..40000:14", "path-phase-deg=-80..80:5"])
    assert list(g) == list(AXES)
    assert len(g["mu"]) == 13 and g["mu"][0] == 1e-4 and g["mu"][-1] == 0.1 and g["mu"][8] == 0.01
    assert g["rpm"] == [1000.0 + 3000.0 * k for k in range(14)]
    assert g["path-phase-deg"] == [-80.0, -40.0, 0.0, 40.0, 80.0]
    # 13 x 14 x 5 grid points; x 4 algorithms x 2 imbalances x 5 seeds would be 36,400 runs
    assert len(g["mu"]) * len(g["rpm"]) * len(g["path-phase-deg"]) * 4 * 2 * 5 == 36400


def test_defaults_and_lists():
    g = parse_grid(["rpm=6000,12000"])
    assert g == {"mu": [DEFAULTS["mu"]], "rpm": [6000.0, 12000.0], "path-phase-deg": [0.0]}
    assert parse_axis("mu=0.01")[1] == [0.01]


@st.composite
def _range_spec(draw):
    name = draw(st.sampled_from(sorted(AXES)))
    lo, hi = RANGES[name]
    log = draw(st.booleans()) and lo >= 0
    if log:
        lo = max(lo, 1e-6)
    a = draw(st.floats(lo, hi, allow_nan=False))
    b = draw(st.floats(lo, hi, allow_nan=False))
    if not a < b or (b - a) < 1e-6 * max(1.0, abs(b)) or (log and b / a < 1.001):
        a, b = lo, hi
    n = draw(st.integers(2, 40))
    return name, a, b, n, log


@settings(max_examples=300, deadline=None)
@given(_range_spec())
def test_ranges_hold_their_ends_count_and_order(spec):
    name, a, b, n, log = spec
    text = f"{name}={a!r}..{b!r}:{n}" + (":log" if log else "")
    got_name, vals = parse_axis(text)
    assert got_name == name
    assert len(vals) == n
    assert vals[0] == a and vals[-1] == b
    assert all(x < y for x, y in zip(vals, vals[1:]))
    if log and n > 2:
        r = [math.log(y / x) for x, y in zip(vals, vals[1:])]
        assert max(r) == pytest.approx(min(r), rel=1e-6)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(AXES)), st.text(max_size=20))
def test_any_text_parses_or_names_the_axis_in_one_line(name, body):
    try:
        got, vals = parse_axis(f"{name}={body}")
    except GridError as exc:
        msg = str(exc)
        assert "\n" not in msg
        assert f"axis {name}" in msg
        assert "START..STOP:N" in msg
    else:
        assert got == name and vals and all(math.isfinite(v) for v in vals)


@pytest.mark.parametrize("spec, why", [
    ("mu=1e-4..1e-1:x:log", "the count 'x' is not an integer"),
    ("mu=0..0.1:5:log", "a log range needs START > 0"),
    ("mu=1e-4..1e-1:13:cubic", "the scale 'cubic' is not log or lin"),
    ("mu=-1,0.1", "-1 is not a number >= 0"),
    ("rpm=1000..40000", "a range needs START..STOP:N"),
    ("rpm=100", "100 is not a speed in 300..60000 rpm"),
    ("rpm=4000..1000:4", "START 4000 is not below STOP 1000"),
    ("rpm=1000..2000:1", "the count 1 is not in 2..10000"),
    ("path-phase-deg=-200..80:5", "-200 is not a phase error in -180..180 deg"),
    ("path-phase-deg=0,0", "a value is listed twice"),
    ("path-phase-deg=", "no values"),
])
def test_bad_specs(spec, why):
    name = spec.partition("=")[0]
    with pytest.raises(GridError) as ei:
        parse_axis(spec)
    msg = str(ei.value)
    assert msg.startswith(f"axis {name}: ") and why in msg
    assert msg.endswith(f"expected {name}=START..STOP:N[:log] or {name}=V1,V2,...")


def test_unknown_axis_and_twice():
    with pytest.raises(GridError, match=r"axis 'speed' is not one of mu, rpm, path-phase-deg"):
        parse_axis("speed=1000")
    with pytest.raises(GridError, match=r"expected NAME=START..STOP:N\[:log\]"):
        parse_axis("mu")
    with pytest.raises(GridError, match="axis rpm: given twice"):
        parse_grid(["rpm=1000", "rpm=2000"])


@pytest.mark.parametrize("argv, want", [
    (["--grid", "mu=1e-4..1e-1:x:log"], "argument --grid: axis mu: 'mu=1e-4..1e-1:x:log': the count 'x' is not an integer; expected mu=START..STOP:N[:log] or mu=V1,V2,..."),
    (["--grid", "rpm=1", "mu=0.1"], "argument --grid: axis rpm: 'rpm=1': 1 is not a speed in 300..60000 rpm"),
    (["--grid", "rpm=1000", "rpm=2000"], "argument --grid: axis rpm: given twice"),
    (["--grid", "phase=3"], "argument --grid: axis 'phase' is not one of mu, rpm, path-phase-deg"),
])
def test_cli_one_line(argv, want):
    p = subprocess.run([sys.executable, "-m", "hil_sim.cli", "sweep", *argv, "--no-dask", "--out", "/nonexistent/x.csv"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("amb-hil sweep: error: " + want), lines[0]
