"""``ambctl plot``: the PNG of a record (docs/operating.md, "record and plot").

Reads any record through :mod:`recfile` (the daemon's telemetry, ``amb-hil simulate``, a CSV
with ``t`` and ``sensor_<axis>`` or ``disp_<axis>`` columns) and draws, with the time from the
start of the record:

* X and Y displacement against time for both bearings (paper Fig. 11), lines broken where
  samples are missing, gaps shaded grey, faults shaded red, the LMS switch-on marked;
* each bearing's orbit before and after (several revolutions overlaid, with the 1× ellipse
  fitted to them, so an orbit has far more than the ~10 samples one revolution gives);
* the displacement spectrum before the LMS went on and at the end: two windows of whole
  revolutions of gap-free samples, 1×/2×/3× marked.

The runout is the 1× zero-to-peak amplitude over whole revolutions of gap-free samples too;
where no such window exists the summary says why instead of measuring something shorter.
:func:`plot_record` returns the summary, including a description of every panel (title,
labels, lines, its pixel box in the PNG) for scripts and tests.  Not real-time code.
"""

from __future__ import annotations

import math
import os
import textwrap
from dataclasses import dataclass

import numpy as np

from drivers.sample import AXES
from recfile import Record, RecordError, read_record

SEQ_MOD = 1 << 32
MIN_REVS = 3              # shortest runout window, whole revolutions
MIN_SPECTRUM_REVS = 10    # shortest spectrum window (resolution: a tenth of the running speed)
SPECTRUM_S = 1.0          # longest spectrum window
ORBIT_REVS = 20           # revolutions overlaid in an orbit
ORBIT_HARMONICS = 5       # harmonics of the synchronous orbit line
MAX_SHADES = 2000         # gap / fault spans drawn (closer ones are merged)
_LENGTH_TO_UM = {"m": 1e6, "mm": 1e3, "um": 1.0, "µm": 1.0, "micron": 1.0}


def _find(names, axis: str, prefixes: tuple[str, ...]) -> str | None:
    for pre in prefixes:
        for n in names:
            low = n.lower()
            if low.startswith(pre) and low.endswith(axis) or low.startswith(pre + axis):
                return n
    return None


def record_displacement_um(rec: Record) -> tuple:
    """``(t, {axis: displacement µm}, source)`` from a record.

    The measured sensor voltages (``sensor_<axis>``, V) through the exact inverse of eq. 7 —
    what the rig sees, in daemon and simulation records alike — with the calibration from the
    record's metadata (``sensor.lin_v_per_m`` / ``cubic_v_per_m3``) or eq. 7's defaults; else
    displacement columns (``disp_<axis>``) in the unit the sidecar gives (m if it gives none and
    the values are below a centimetre)."""
    from lms_core.measure import SENSOR_CUBIC_V_PER_M3, SENSOR_LIN_V_PER_M, sensor_volts_to_metres
    cols, meta, units = rec.columns, rec.meta, rec.units
    names = list(cols)
    n = rec.rows
    cal = meta.get("sensor") if isinstance(meta.get("sensor"), dict) else {}
    lin = float(cal.get("lin_v_per_m", SENSOR_LIN_V_PER_M))
    cubic = float(cal.get("cubic_v_per_m3", SENSOR_CUBIC_V_PER_M3))
    disp, source = {}, None
    for a in AXES:
        c = _find(names, a, ("sensor_", "sensor", "v_"))
        if c is not None:
            disp[a] = sensor_volts_to_metres(cols[c], lin, cubic) * 1e6
            source = "sensor voltage (inverse of eq. 7)"
    if not disp:
        for a in AXES:
            c = _find(names, a, ("disp_", "displacement_", "x_"))
            if c is None:
                continue
            unit = units.get(c, "").strip().lower()
            if not unit:
                unit = "um" if c.lower().endswith(("_um", "um")) else (
                    "m" if n and np.nanmax(np.abs(cols[c])) < 1e-2 else "um")
            scale = _LENGTH_TO_UM.get(unit)
            if scale is None:
                raise RecordError(f"{rec.path}: column {c} has unit {unit!r}; expected m, mm or um")
            disp[a] = cols[c] * scale
            source = f"displacement column ({unit})"
    if not disp:
        raise RecordError(f"{rec.path}: the record has no sensor_<axis> (V) or disp_<axis> "
                          "columns; it has: " + ", ".join(names[:24]))
    tname = next((c for c in names if c.lower() in ("t", "t_s", "time", "time_s")), None)
    if tname is not None:
        t = cols[tname]
    else:
        fs = meta.get("fs_hz") or meta.get("fs")
        if not fs:
            raise RecordError(f"{rec.path}: no time column t and the sidecar gives no fs_hz")
        t = np.arange(n) / float(fs)
    return t, disp, source


# ------------------------------------------------------------------------------------------
# what is missing, and where the gap-free stretches are

@dataclass
class Breaks:
    """Where a record's samples are not contiguous.  ``irregular[i]``: samples are missing
    between row ``i-1`` and row ``i`` (or row ``i`` is unusable); ``irregular[0]`` is False."""
    irregular: np.ndarray
    gap_rows: int             # rows with gap = 1 (plus the end marker)
    missing_ticks: int | None  # loop ticks with no row (tick column), None without one
    missed_samples: int | None  # board samples the loop never received (seq beyond tick)
    missing_samples: int       # every sample missing (ticks + board samples, else from t)
    tail_s: float              # time lost after the last row (the end marker), s


def find_breaks(rec: Record, t: np.ndarray, disp: dict, dt: float) -> Breaks:
    cols = rec.columns
    n = len(t)
    gap = np.nan_to_num(cols["gap"]) != 0 if "gap" in cols else np.zeros(n, dtype=bool)
    bad = ~np.isfinite(t)
    for d in disp.values():
        bad |= ~np.isfinite(d)
    irr = gap | bad
    irr[1:] |= bad[:-1]
    step = np.diff(t)
    jump_t = np.zeros(n, dtype=bool)
    jump_t[1:] = ~(np.abs(step - dt) < 0.5 * dt)
    irr |= jump_t
    missing_ticks = missed = None
    dtk = None
    if "tick" in cols:
        dtk = np.diff(cols["tick"])
        irr[1:] |= dtk != 1
        missing_ticks = int(np.sum(np.where(np.isfinite(dtk) & (dtk > 1), dtk - 1, 0)))
    if "seq" in cols:
        s = cols["seq"]
        ds = np.mod(np.diff(s), SEQ_MOD)
        irr[1:] |= ds != 1
        fwd = np.isfinite(ds) & (ds >= 1) & (ds < SEQ_MOD // 2)
        ref = dtk if dtk is not None else np.ones_like(ds)
        missed = int(np.sum(np.where(fwd & (ds > ref), ds - ref, 0)))
    irr[0] = False
    tail_s = 0.0
    if rec.end_marker_tick is not None and missing_ticks is not None and n:
        tail = int(rec.end_marker_tick - cols["tick"][-1] - 1)
        missing_ticks += max(tail, 0)
        tail_s = max(tail, 0) * dt
    if missing_ticks is not None or missed is not None:
        total = (missing_ticks or 0) + (missed or 0)
    else:
        total = int(np.sum(np.where(jump_t[1:] & np.isfinite(step), np.round(step / dt) - 1, 0)))
    return Breaks(irr, int(gap.sum()) + (rec.end_marker_tick is not None), missing_ticks, missed,
                  total, tail_s)


def segments(irregular: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]``: the runs of rows with contiguous samples (stop exclusive)."""
    starts = np.concatenate(([0], np.flatnonzero(irregular)))
    stops = np.concatenate((starts[1:], [len(irregular)]))
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b > a]


def whole_rev_window(segs, spr: float, want_revs: int, before: int | None = None,
                     prefer: str = "latest", min_revs: int = MIN_REVS) -> tuple[int, int, int] | None:
    """A window ``(i0, i1, revolutions)`` of whole revolutions inside one gap-free segment: the
    latest segment (cut at row ``before``) that holds at least ``min_revs``, and of it the last
    ``want_revs`` revolutions or as many as it holds; ``prefer="first"``: the earliest
    segment, from its start.  None if no segment holds ``min_revs``."""
    cands = []
    for a, b in segs:
        if before is not None:
            b = min(b, before)
        revs = int(math.floor((b - a) / spr + 1e-9)) if b > a else 0
        if revs >= min_revs:
            cands.append((a, b, min(revs, want_revs)))
    if not cands:
        return None
    if prefer == "latest":
        a, b, revs = cands[-1]
        return b - int(round(revs * spr)), b, revs
    a, b, revs = cands[0]
    return a, a + int(round(revs * spr)), revs


def _longest_revs(segs, spr: float, before: int | None = None) -> float:
    best = 0
    for a, b in segs:
        b = b if before is None else min(b, before)
        best = max(best, b - a)
    return best / spr


def _angle(rec: Record, t: np.ndarray, i0: int, i1: int, rpm_col: str | None, rpm: float | None):
    """Rotor angle over rows ``i0:i1``: the record's angle column where it advances as the
    speed says (a tach-locked phase), else integrated from the speed; None without either."""
    cols = rec.columns
    angle = None
    tt = t[i0:i1]
    if rpm:
        if rpm_col is not None and np.all(np.isfinite(cols[rpm_col][i0:i1])):
            fr = cols[rpm_col][i0:i1] / 60.0
            angle = 2 * np.pi * np.concatenate(([0.0], np.cumsum(0.5 * (fr[1:] + fr[:-1])
                                                                  * np.diff(tt))))
        else:
            angle = 2 * np.pi * rpm / 60.0 * (tt - tt[0])
    if "angle" in cols and np.all(np.isfinite(cols["angle"][i0:i1])):
        rec_angle = np.unwrap(cols["angle"][i0:i1])
        if angle is None:
            angle = rec_angle
        elif np.mean(np.abs(np.diff(rec_angle) - np.diff(angle)) < 0.2) > 0.95:
            angle = rec_angle
    return angle


def _spans(mask: np.ndarray, t: np.ndarray, merge: float) -> list[tuple[float, float]]:
    """Time spans ``(t0, t1)`` where ``mask`` is true, merged when closer than ``merge``."""
    idx = np.flatnonzero(mask)
    if not idx.size:
        return []
    out = []
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    for r in runs:
        a, b = t[r[0]], t[r[-1]]
        if out and a - out[-1][1] <= merge:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


def lms_on_times(rec: Record, t_rel: np.ndarray, t_first: float) -> list[tuple[str, float]]:
    """``[(axes, t), ...]`` (``t`` from the record's first row): where the balancer was
    switched on — an axis's state leaves idle; for simulation records (no state columns) the
    metadata's ``lms_on_s`` on the record's own clock."""
    cols = rec.columns
    found: dict[float, list[str]] = {}
    for a in AXES:
        c = f"state_{a}"
        if c not in cols or not len(cols[c]):
            continue
        st = np.nan_to_num(cols[c])
        on = np.flatnonzero((st[1:] != 0) & (st[:-1] == 0)) + 1
        for i in on:
            found.setdefault(round(float(t_rel[i]), 6), []).append(a)
    if not found:
        v = rec.meta.get("lms_on_s")
        if isinstance(v, (int, float)) and math.isfinite(v):
            axes = rec.meta.get("lms_axes") or list(AXES)
            found[round(float(v) - t_first, 6)] = list(axes)
    return [(",".join(ax), tt) for tt, ax in sorted(found.items())]


def fault_spans(rec: Record, t_rel: np.ndarray, merge: float) -> list[dict]:
    out = []
    for a in AXES:
        c = f"fault_{a}"
        if c in rec.columns:
            f = np.nan_to_num(rec.columns[c])
            for t0, t1 in _spans(f != 0, t_rel, merge):
                i = int(np.searchsorted(t_rel, t0))
                out.append({"axis": a, "code": int(f[min(i, len(f) - 1)]), "t0_s": round(t0, 6),
                            "t1_s": round(t1, 6)})
    return out


# ------------------------------------------------------------------------------------------

def orbit_harmonics(spr: float) -> int:
    """Harmonics the synchronous orbit may hold: up to ORBIT_HARMONICS, below the Nyquist
    frequency (``spr`` samples per revolution)."""
    return max(1, min(ORBIT_HARMONICS, int((spr - 1) // 2)))


def _sync_orbit(x: np.ndarray, y: np.ndarray, angle: np.ndarray, harmonics: int,
                points: int = 240):
    """The orbit's synchronous part: harmonics 1..``harmonics`` of the rotor angle fitted to
    the samples (lms_core.measure.sync_amplitude), over one revolution."""
    from lms_core.measure import sync_amplitude
    th = np.linspace(0.0, 2 * np.pi, points + 1)
    out = []
    for v in (x, y):
        c = np.full(th.shape, float(v.mean()))
        for h in range(1, harmonics + 1):
            amp, ph = sync_amplitude(v, angle, h)
            c += amp * np.cos(h * th + ph)
        out.append(c)
    return out


def _spectrum(d: np.ndarray, dt: float):
    w = np.hanning(d.size)
    spec = np.abs(np.fft.rfft((d - d.mean()) * w)) * 2.0 / w.sum()
    return np.fft.rfftfreq(d.size, dt), spec


def _panel(fig, ax, name: str) -> dict:
    bb = ax.get_window_extent()
    h = fig.bbox.height
    leg = ax.get_legend()
    return {"name": name, "title": ax.get_title(), "xlabel": ax.get_xlabel(),
            "ylabel": ax.get_ylabel(), "lines": sum(1 for ln in ax.get_lines() if len(ln.get_xdata())),
            "legend": [tx.get_text() for tx in leg.get_texts()] if leg is not None else [],
            "xlim": [float(v) for v in ax.get_xlim()], "ylim": [float(v) for v in ax.get_ylim()],
            "yscale": ax.get_yscale(),
            "bbox_px": [int(bb.x0), int(h - bb.y1), int(math.ceil(bb.x1)), int(math.ceil(h - bb.y0))]}


@dataclass
class _Prepared:
    """A record made ready to draw: its time base, gaps, speed and LMS switch-on."""

    rec: Record
    t: np.ndarray             # record time, s (the ``t`` column or from fs_hz)
    t_rel: np.ndarray         # time from the record's first finite time, s
    disp: dict                # {axis: displacement µm}
    dt: float
    fs: float
    br: Breaks
    segs: list                # gap-free stretches [a, b) of rows
    rpm_col: str | None
    rpm: float | None
    spr: float | None         # samples per revolution (None without a speed)
    span: float               # seconds covered, the time lost at the end included
    merge: float              # gap / fault spans closer than this are merged when shaded
    on: list                  # [(axes, t_rel)] where the LMS went on
    i_on: int | None          # row of the first switch-on
    faults: list


def _pyplot():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RecordError("plotting needs matplotlib: pip install 'ambalance[plot]'") from None
    return plt


def _prepare(path: str, rec: Record, t: np.ndarray, disp: dict) -> _Prepared:
    cols, meta = rec.columns, rec.meta
    fin = np.isfinite(t)
    if fin.sum() < 8:
        raise RecordError(f"{path}: fewer than eight rows with a time")
    steps = np.diff(t[fin])
    dt = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 0.0
    if not dt > 0:
        raise RecordError(f"{path}: the time column does not increase")
    fs = 1.0 / dt
    t_rel = t - t[fin][0]
    br = find_breaks(rec, t, disp, dt)
    rpm_col = next((c for c in cols if c.lower() in ("rpm", "speed_rpm")), None)
    rpm = float(np.nanmedian(cols[rpm_col])) if rpm_col is not None else meta.get("rpm")
    rpm = rpm if isinstance(rpm, (int, float)) and math.isfinite(rpm) and rpm > 0 else None
    span = float(np.nanmax(t_rel)) + dt + br.tail_s
    merge = span / MAX_SHADES
    on = lms_on_times(rec, t_rel, float(t[fin][0]))
    return _Prepared(rec=rec, t=t, t_rel=t_rel, disp=disp, dt=dt, fs=fs, br=br,
                     segs=segments(br.irregular), rpm_col=rpm_col, rpm=rpm,
                     spr=fs * 60.0 / rpm if rpm else None, span=span, merge=merge, on=on,
                     i_on=int(np.searchsorted(t_rel, on[0][1])) if on else None,
                     faults=fault_spans(rec, t_rel, merge))


def _window(p: _Prepared, want_revs: int, window_s: float, before=None, prefer="latest",
            seconds=None, min_revs=MIN_REVS):
    """``((i0, i1, revs), None)``: whole revolutions of gap-free samples (a plain gap-free
    stretch without a speed), or ``(None, why not)``."""
    if p.spr is None:          # no speed: no revolutions; a plain gap-free stretch
        k = int(round((seconds or window_s) * p.fs))
        best = [(a, min(b, before or b)) for a, b in p.segs if min(b, before or b) - a >= 8]
        if not best:
            return None, "no gap-free stretch of 8 samples"
        a, b = best[-1] if prefer == "latest" else best[0]
        k = min(k, b - a)
        return ((b - k, b, None) if prefer == "latest" else (a, a + k, None)), None
    w = whole_rev_window(p.segs, p.spr, want_revs, before, prefer, min_revs)
    if w is None:
        return None, (f"no gap-free stretch of {min_revs} whole revolutions"
                      + ("" if before is None else " before the LMS went on")
                      + f" (longest: {_longest_revs(p.segs, p.spr, before):.1f})")
    return w, None


def _windows(p: _Prepared, window_s: float) -> dict:
    """The runout, orbit and spectrum windows (each ``(window or None, why not)``) and the
    labels of the before/after pair."""
    rev_hz = p.rpm / 60.0 if p.rpm else None
    want_runout = max(MIN_REVS, int(round(window_s * rev_hz))) if rev_hz else 0
    want_spec = max(MIN_SPECTRUM_REVS, int(round(SPECTRUM_S * rev_hz))) if rev_hz else 0
    w = {"runout": _window(p, want_runout, window_s, seconds=window_s),
         "spec_after": _window(p, want_spec, window_s, seconds=SPECTRUM_S,
                               min_revs=MIN_SPECTRUM_REVS),
         "orbit_after": _window(p, ORBIT_REVS, window_s)}
    if p.i_on is not None:
        w["orbit_before"] = _window(p, ORBIT_REVS, window_s, before=p.i_on)
        w["spec_before"] = _window(p, want_spec, window_s, before=p.i_on, seconds=SPECTRUM_S,
                                   min_revs=MIN_SPECTRUM_REVS)
        w["labels"] = ("before the LMS went on", "at the end")
    else:
        w["orbit_before"] = _window(p, ORBIT_REVS, window_s, prefer="first")
        w["spec_before"] = _window(p, want_spec, window_s, prefer="first", seconds=SPECTRUM_S,
                                   min_revs=MIN_SPECTRUM_REVS)
        w["labels"] = ("at the start", "at the end")
    return w


def _runout(p: _Prepared, run_w) -> tuple[dict, str]:
    """``({axis: runout µm}, method)`` over the runout window (empty without one)."""
    from lms_core.measure import sync_amplitude
    runout: dict = {}
    method = "synchronous 1x, zero-to-peak"
    if run_w is not None:
        i0, i1, _ = run_w
        angle = _angle(p.rec, p.t, i0, i1, p.rpm_col, p.rpm)
        if angle is None:
            method = "half peak-to-peak"
        for a, d in p.disp.items():
            seg = d[i0:i1]
            runout[a] = float(sync_amplitude(seg, angle, 1)[0]) if angle is not None \
                else float((seg.max() - seg.min()) / 2.0)
    return runout, method


def _draw_time(fig, gs, p: _Prepared, path: str):
    """The X and Y displacement against time (paper Fig. 11); returns the two axes."""
    br, t_rel, disp, dt = p.br, p.t_rel, p.disp, p.dt
    ax_x = fig.add_subplot(gs[0, :])
    ax_y = fig.add_subplot(gs[1, :], sharex=ax_x)
    gap_spans = _spans(br.irregular, t_rel, p.merge)
    for ax, plane in ((ax_x, "x"), (ax_y, "y")):
        # the larger trace first, so the smaller one is not hidden under it
        order = sorted((b + plane for b in ("1", "2") if b + plane in disp),
                       key=lambda a: -float(np.nanmax(np.abs(disp[a] - np.nanmean(disp[a])))))
        idx = np.flatnonzero(br.irregular)
        for a in order:
            ax.plot(np.insert(t_rel, idx, np.nan), np.insert(disp[a], idx, np.nan), lw=0.5,
                    label=f"{a.upper()} (bearing {a[0]})")
        for k, (g0, g1) in enumerate(gap_spans):
            # a gap before row i spans from the previous row to row i
            i = int(np.searchsorted(t_rel, g0))
            ax.axvspan(t_rel[max(i - 1, 0)], g1, color="0.55", alpha=0.35, lw=0,
                       label="missing samples" if k == 0 else None)
        if br.tail_s > 0:
            end = float(np.nanmax(t_rel))
            ax.axvspan(end, end + br.tail_s, color="0.55", alpha=0.35, lw=0,
                       label=None if gap_spans else "missing samples")
        for k, f in enumerate(p.faults):
            ax.axvspan(f["t0_s"], f["t1_s"] + dt, color="red", alpha=0.18, lw=0,
                       label="fault" if k == 0 else None)
        for k, (axes_on, t_on) in enumerate(p.on):
            ax.axvline(t_on, color="k", ls="--", lw=1.0,
                       label=f"LMS on ({axes_on})" if k < 3 else None)
        ax.set_ylabel(f"{plane.upper()} displacement (µm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0)
    ax_x.set_xlim(0, p.span)
    ax_x.set_title(f"{os.path.basename(path)}: displacement against time (cf. paper Fig. 11)"
                   + (f"; {br.gap_rows} gap(s), {br.missing_samples} samples missing"
                      if br.gap_rows or br.missing_samples else ""))
    ax_y.set_xlabel("time from the start of the record (s)")
    return ax_x, ax_y


def _draw_orbits(fig, gs, p: _Prepared, w: dict) -> list:
    """Each bearing's orbit before and after; returns ``[(axes, panel name)]``."""
    t_rel, disp, dt, spr = p.t_rel, p.disp, p.dt, p.spr
    before_label, after_label = w["labels"]
    orbit_axes = []
    for col, (b, (win, why, label, color)) in enumerate(
            (b, o) for b in ("1", "2") for o in ((*w["orbit_before"], before_label, "C0"),
                                                (*w["orbit_after"], after_label, "C1"))):
        ax = fig.add_subplot(gs[2, col])
        orbit_axes.append((ax, f"orbit_{b}_{'before' if color == 'C0' else 'after'}"))
        x, y = disp.get(b + "x"), disp.get(b + "y")
        ax.set_title(f"bearing {b} orbit, {label}", fontsize=9)
        if x is None or y is None or win is None:
            ax.text(0.5, 0.5, "no orbit:\n" + textwrap.fill(why or f"no {b}x/{b}y columns", 30),
                    ha="center", va="center", transform=ax.transAxes, fontsize=8)
        else:
            i0, i1, revs = win
            nrev = revs if spr is not None else None
            ax.plot(x[i0:i1], y[i0:i1], ".", ms=2.5, color=color, alpha=0.7,
                    label=f"samples, {nrev} rev" if nrev else "samples")
            ang = _angle(p.rec, p.t, i0, i1, p.rpm_col, p.rpm)
            if ang is not None and spr is not None:
                # the synchronous orbit: 1×..4× of the rotor angle fitted to every sample of
                # the window, drawn over a whole revolution at 240 points
                hh = orbit_harmonics(spr)
                ax.plot(*_sync_orbit(x[i0:i1], y[i0:i1], ang, hh), "-", color="k", lw=1.0,
                        label=f"synchronous orbit (1×–{hh}×)" if hh > 1 else "synchronous orbit (1×)")
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), fontsize=7, ncol=1)
            ax.text(0.02, 0.98, f"{t_rel[i0]:.3f}–{t_rel[i1 - 1] + dt:.3f} s",
                    transform=ax.transAxes, fontsize=7, va="top")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("X (µm)")
        ax.set_ylabel("Y (µm)")
        ax.grid(True, alpha=0.3)
    return orbit_axes


def _draw_spectra(fig, gs, p: _Prepared, w: dict) -> tuple[list, list]:
    """The displacement spectrum before and at the end; returns ``(spectra summary, axes)``."""
    t_rel, dt, rpm = p.t_rel, p.dt, p.rpm
    rev_hz = rpm / 60.0 if rpm else None
    before_label, after_label = w["labels"]

    def wlabel(win, label):
        i0, i1, revs = win
        r = f"{revs} rev, " if revs else ""
        return f"{label}: {r}{t_rel[i0]:.3f}–{t_rel[i1 - 1] + dt:.3f} s"

    spectra = []
    spec_axes = []
    for col, (win, why, label) in enumerate(((*w["spec_before"], before_label),
                                            (*w["spec_after"], after_label))):
        ax = fig.add_subplot(gs[3, 2 * col:2 * col + 2], sharey=spec_axes[0] if spec_axes else None)
        spec_axes.append(ax)
        info = {"label": label}
        if win is None:
            ax.text(0.5, 0.5, f"no spectrum {label}:\n" + textwrap.fill(why, 60), ha="center", va="center",
                    transform=ax.transAxes, fontsize=9)
            ax.set_title(f"spectrum {label}: none")
            info["reason"] = why
        else:
            i0, i1, revs = win
            peaks = {}
            for a, d in p.disp.items():
                f, spec = _spectrum(d[i0:i1], dt)
                ax.semilogy(f[1:], np.maximum(spec[1:], 1e-6), lw=0.7, label=a.upper())
                if rev_hz:
                    peaks[a] = round(float(spec[int(np.argmin(np.abs(f - rev_hz)))]), 4)
            ax.set_title("spectrum " + wlabel(win, label), fontsize=10)
            info.update({"t0_s": round(float(t_rel[i0]), 6), "t1_s": round(float(t_rel[i1 - 1] + dt), 6),
                         "revolutions": revs, "samples": i1 - i0, "peak_1x_um": peaks})
        if rpm:
            for h in (1, 2, 3):
                ax.axvline(h * rpm / 60.0, color="grey", ls=":", lw=0.8)
        ax.set_xlabel("frequency (Hz)" + (f"; dotted: 1×, 2×, 3× of {rpm:.0f} rpm" if rpm else ""))
        ax.set_ylabel("amplitude, zero-to-peak (µm)")
        ax.grid(True, which="both", alpha=0.3)
        if win is not None:
            ax.legend(loc="upper right", fontsize=8)
        spectra.append(info)
    return spectra, spec_axes


def plot_record(path: str, out: str, window_s: float = 0.2, dpi: int = 90) -> dict:
    """Write the PNG of a record to ``out``; return the summary (docs/operating.md)."""
    rec = read_record(path)
    t, disp, source = record_displacement_um(rec)
    plt = _pyplot()
    p = _prepare(path, rec, t, disp)
    w = _windows(p, window_s)
    run_w, run_why = w["runout"]
    runout, method = _runout(p, run_w)

    fig = plt.figure(figsize=(12, 14), dpi=dpi)
    gs = fig.add_gridspec(4, 4, height_ratios=(1, 1, 1.1, 1), hspace=0.55, wspace=0.45,
                          left=0.07, right=0.83, top=0.96, bottom=0.05)
    ax_x, ax_y = _draw_time(fig, gs, p, path)
    orbit_axes = _draw_orbits(fig, gs, p, w)
    spectra, spec_axes = _draw_spectra(fig, gs, p, w)
    fig.canvas.draw()
    panels = [_panel(fig, ax_x, "x_time"), _panel(fig, ax_y, "y_time"),
              *(_panel(fig, ax, name) for ax, name in orbit_axes),
              _panel(fig, spec_axes[0], "spectrum_before"), _panel(fig, spec_axes[1], "spectrum_after")]
    size = [int(round(fig.bbox.width)), int(round(fig.bbox.height))]
    try:
        fig.savefig(out, dpi=fig.dpi)
    except OSError as exc:
        raise RecordError(f"cannot write {out}: {exc.strerror}") from None
    finally:
        plt.close(fig)
    t_rel, dt, fs = p.t_rel, p.dt, p.fs
    if run_w is not None:
        i0, i1, revs = run_w
        run_info = {"t0_s": round(float(t_rel[i0]), 6), "t1_s": round(float(t_rel[i1 - 1] + dt), 6),
                    "revolutions": revs, "samples": i1 - i0}
    else:
        run_info = {"reason": run_why}
    br = p.br
    return {"png": out, "png_size": size, "rows": len(t), "gaps": br.gap_rows,
            "missing_ticks": br.missing_ticks, "missed_samples": br.missed_samples,
            "missing_samples": br.missing_samples,
            "seconds": round(p.span, 6), "fs_hz": round(fs, 6), "rpm": p.rpm, "source": source,
            "window_s": None if run_w is None else round((run_w[1] - run_w[0]) / fs, 6),
            "runout_window": run_info, "runout_method": method, "runout_um": runout,
            "lms_on_s": [{"axes": a, "t_s": tt} for a, tt in p.on], "faults": p.faults,
            "spectra": spectra, "panels": panels}
