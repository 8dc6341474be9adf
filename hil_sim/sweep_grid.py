"""Grid specs of ``amb-hil sweep --grid``: named axes, each a range or a list of values.

One spec per axis::

    NAME=START..STOP:N          N evenly spaced values, START and STOP included
    NAME=START..STOP:N:log      N log-spaced values (START, STOP > 0)
    NAME=V1[,V2,...]            these values (distinct)

``NAME`` is one of :data:`AXES` (``mu``, ``rpm``, ``path-phase-deg``); an axis not given keeps
its single default value (:data:`DEFAULTS`).  Values are rounded to 12 significant digits, so
``1e-4..1e-1:13:log`` gives ``0.0001, 0.000177827941004, ...`` and a rerun names the same cases.
A bad spec raises :class:`GridError`, one line naming the axis, what is wrong and the expected
form.  Pure Python (numpy for the spacing); not real-time code.
"""

from __future__ import annotations

import math

import numpy as np

from hil_sim.closed_loop import DEFAULT_MU

#: axis name on the command line -> (column name in the results table, unit, check, what it must be)
AXES = {
    "mu": ("mu", "", lambda v: v >= 0.0, "a number >= 0"),
    "rpm": ("rpm", "rpm", lambda v: 300.0 <= v <= 60000.0,
            "a speed in 300..60000 rpm (the bank's plausible tach range)"),
    "path-phase-deg": ("path_phase_deg", "deg", lambda v: -180.0 <= v <= 180.0,
                       "a phase error in -180..180 deg"),
}
#: the value of an axis that the grid does not name: the shipped step size, the paper's speed,
#: the identified path as it is
DEFAULTS = {"mu": DEFAULT_MU, "rpm": 12000.0, "path-phase-deg": 0.0}
MAX_POINTS = 10000
FORM = "NAME=START..STOP:N[:log] or NAME=V1,V2,..."



class GridError(ValueError):
    """A grid spec that cannot be used; ``str()`` is one line naming the axis and the form."""


def _fail(name: str, text: str, why: str) -> GridError:
    return GridError(f"axis {name}: {text!r}: {why}; expected {name}=START..STOP:N[:log] or {name}=V1,V2,...")


def _number(name: str, text: str, tok: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise _fail(name, text, f"{tok.strip()!r} is not a number") from None
    if not math.isfinite(v):
        raise _fail(name, text, f"{tok.strip()!r} is not a finite number")
    ok, what = AXES[name][2], AXES[name][3]
    if not ok(v):
        raise _fail(name, text, f"{v:g} is not {what}")
    return v


def _clean(v: float) -> float:
    return float(f"{v:.12g}")


def parse_axis(text: str) -> tuple[str, list[float]]:
    """``"mu=1e-4..1e-1:13:log"`` -> ``("mu", [1e-4, ...])``; raises :class:`GridError`."""
    if "=" not in text:
        raise GridError(f"{text!r}: expected {FORM} with NAME one of {', '.join(AXES)}")
    name, _, body = text.partition("=")
    name = name.strip()
    if name not in AXES:
        raise GridError(f"axis {name!r} is not one of {', '.join(AXES)}; expected {FORM}")
    body = body.strip()
    if not body:
        raise _fail(name, text, "no values")
    if ".." in body:
        parts = body.split(":")
        ends = parts[0].partition("..")
        if len(parts) not in (2, 3) or not ends[0].strip() or not ends[2].strip() or "," in body:
            raise _fail(name, text, "a range needs START..STOP:N")
        a = _number(name, text, ends[0])
        b = _number(name, text, ends[2])
        try:
            n = int(parts[1])
        except ValueError:
            raise _fail(name, text, f"the count {parts[1].strip()!r} is not an integer") from None
        if not 2 <= n <= MAX_POINTS:
            raise _fail(name, text, f"the count {n} is not in 2..{MAX_POINTS}")
        if not a < b:
            raise _fail(name, text, f"START {a:g} is not below STOP {b:g}")
        scale = parts[2].strip() if len(parts) == 3 else "lin"
        if scale == "lin":
            vals = np.linspace(a, b, n)
        elif scale == "log":
            if a <= 0:
                raise _fail(name, text, f"a log range needs START > 0, got {a:g}")
            vals = np.logspace(math.log10(a), math.log10(b), n)
        else:
            raise _fail(name, text, f"the scale {scale!r} is not log or lin")
        out = [_clean(v) for v in vals]
        out[0], out[-1] = a, b
        if len(set(out)) != len(out):
            raise _fail(name, text, f"{n} points between {a:g} and {b:g} are not distinct at 12 digits")
        return name, out
    toks = body.split(",")
    if any(not t.strip() for t in toks):
        raise _fail(name, text, "an empty value in the list")
    vals = [_clean(_number(name, text, t)) for t in toks]
    if len(set(vals)) != len(vals):
        raise _fail(name, text, "a value is listed twice")
    return name, vals


def parse_grid(specs) -> dict[str, list[float]]:
    """Every axis of :data:`AXES` -> its values (the given specs, defaults for the rest)."""
    grid: dict[str, list[float]] = {}
    for text in specs:
        name, vals = parse_axis(text)
        if name in grid:
            raise GridError(f"axis {name}: given twice; expected each of {', '.join(AXES)} at most once")
        grid[name] = vals
    for name, v in DEFAULTS.items():
        grid.setdefault(name, [v])
    return {name: grid[name] for name in AXES}
