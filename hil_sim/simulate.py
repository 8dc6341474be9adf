"""The closed-loop harness behind ``amb-hil simulate``.

``run(plant, seconds, controller=None)`` steps the plant for ``seconds`` and returns the
recorded arrays.  ``controller`` is anything with ``tick(sample, out)`` (an
``lms_core.bank.Bank`` in particular): it sees the sample of tick n and writes the four
correction voltages that the plant then holds over the next tick (docs/architecture.md).
Without a controller the corrections are zero (the analog PIDs alone) and the plant runs in
its batch kernel.

Not real-time code (allocates the result arrays once, then steps without allocation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from drivers import sample as S
from .plant import AUX_ANGLE, AUX_DISP, AUX_LEN, AUX_RPM, Plant

RUNOUT_WINDOW_S = 0.2


@dataclass
class SimResult:
    """Arrays of one simulation, one row per tick (the sample at t_{n+1})."""

    t: np.ndarray              # (n,) s
    sensor_v: np.ndarray       # (n, 4) sensor voltages 1x, 1y, 2x, 2y
    control_v: np.ndarray      # (n, 4) control voltage into each amplifier (PID + correction)
    correction_v: np.ndarray   # (n, 4) correction the controller wrote from this sample
    disp_m: np.ndarray         # (n, 4) true displacement at the sensors
    angle: np.ndarray          # (n,) rotor angle, rad
    rpm: np.ndarray            # (n,) rotor speed
    tach_v: np.ndarray         # (n,) tach level
    samples: np.ndarray        # (n, SAMPLE_LEN) the raw sample buffers
    aux: np.ndarray            # (n, AUX_LEN) the plant's truth rows (force, current, contact ...)
    fs: float
    wall_seconds: float
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def sim_seconds(self) -> float:
        return self.t.shape[0] / self.fs

    @property
    def realtime_factor(self) -> float:
        return self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else math.inf


def run(plant: Plant, seconds: float, controller=None, *, warmup: bool = True,
        on_tick: Callable[[int, Plant], None] | None = None) -> SimResult:
    """Simulate ``seconds`` of closed loop; return the recorded :class:`SimResult`.

    ``controller.tick(sample, out)`` is called once per tick if given.  ``on_tick(k, plant)``
    (optional) runs before tick k, e.g. to inject a mass shed with ``plant.set_imbalance``;
    giving it also selects the per-tick loop.  ``warmup`` compiles the kernels first so the
    wall time measures the simulation only.
    """
    seconds = float(seconds)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds: got {seconds!r}; expected a duration > 0")
    n = int(round(seconds * plant.fs))
    if n < 1:
        raise ValueError(f"seconds: {seconds!r} is shorter than one tick at {plant.fs} Hz")
    samples = np.zeros((n, S.SAMPLE_LEN))
    aux = np.zeros((n, AUX_LEN))
    corr = np.zeros((n, S.N_AXES))
    if warmup:
        plant.warmup()
    t0 = time.perf_counter()
    if controller is None and on_tick is None:
        plant.run(np.zeros((n, S.N_AXES)), samples, aux)
    else:
        u = S.new_command()
        out = S.new_command()
        step = plant.step
        aux_row = plant.aux_row
        tick = controller.tick if controller is not None else None
        for k in range(n):
            if on_tick is not None:
                on_tick(k, plant)
            sk = samples[k]
            step(u, sk)
            aux_row(aux[k])
            if tick is not None:
                tick(sk, out)
                u[:] = out
                corr[k] = out
    wall = time.perf_counter() - t0
    return SimResult(
        t=samples[:, S.T].copy(),
        sensor_v=samples[:, S.SENSOR:S.SENSOR + 4].copy(),
        control_v=samples[:, S.CONTROL:S.CONTROL + 4].copy(),
        correction_v=corr,
        disp_m=aux[:, AUX_DISP:AUX_DISP + 4].copy(),
        angle=aux[:, AUX_ANGLE].copy(),
        rpm=aux[:, AUX_RPM].copy(),
        tach_v=samples[:, S.TACH].copy(),
        samples=samples,
        aux=aux,
        fs=plant.fs,
        wall_seconds=wall,
    )


def runout(res: SimResult, window_s: float = RUNOUT_WINDOW_S, t_end: float | None = None) -> dict[str, dict[str, float]]:
    """Per axis: ``runout_um`` (zero-to-peak 1x displacement, by projection on the rotor angle,
    from the sensor voltages through the exact inverse of eq. 7) and ``peak_um`` (largest
    absolute displacement) over the ``window_s`` seconds ending at ``t_end`` (default: the end).
    """
    from lms_core.measure import sensor_volts_to_metres, sync_amplitude

    n = res.t.shape[0]
    stop = n if t_end is None else int(np.searchsorted(res.t, t_end, side="right"))
    w = max(2, int(round(window_s * res.fs)))
    start = max(0, stop - w)
    out = {}
    for a, name in enumerate(S.AXES):
        x = sensor_volts_to_metres(res.sensor_v[start:stop, a])
        if np.ptp(res.angle[start:stop]) > 0 and np.all(res.rpm[start:stop] > 0):
            amp, _ = sync_amplitude(x, res.angle[start:stop], 1)
        else:
            amp = 0.0  # not rotating: no synchronous component
        out[name] = {"runout_um": amp * 1e6, "peak_um": float(np.max(np.abs(x))) * 1e6}
    return out


def summary(res: SimResult, rpm: float) -> dict[str, Any]:
    """The ``amb-hil simulate --json`` object."""
    return {
        "rpm": float(rpm),
        "sim_seconds": res.sim_seconds,
        "wall_seconds": res.wall_seconds,
        "realtime_factor": res.realtime_factor,
        "axes": runout(res),
    }


RECORD_COLUMNS = (
    [("tick", "1", "tick index (row n holds the sample at t_{n+1})"),
     ("t", "s", "sample time")]
    + [(f"sensor_{a}", "V", f"eddy-current sensor voltage {a} (eq. 7, with noise)") for a in S.AXES]
    + [(f"control_{a}", "V", f"control voltage into the {a} amplifier (PID output + correction)") for a in S.AXES]
    + [(f"correction_{a}", "V", f"correction voltage written for {a} from this sample") for a in S.AXES]
    + [(f"disp_{a}", "m", f"true displacement at sensor {a} (simulation truth)") for a in S.AXES]
    + [("angle", "rad", "rotor angle at the sample, 0 at the jitter-free tach edge"),
       ("rpm", "rpm", "rotor speed"),
       ("tach", "V", "tach level (0 or 5 V)")]
)


def write_record(res: SimResult, path, metadata: dict[str, Any] | None = None,
                 overwrite: bool = False) -> int:
    """Write ``res`` as a record (CSV + JSON sidecar, docs/record-format.md); returns rows.
    An existing file is ``recfile.RecordExists`` unless ``overwrite``."""
    from recfile import RecordWriter

    n = res.t.shape[0]
    block = np.column_stack([np.arange(n), res.t, res.sensor_v, res.control_v, res.correction_v,
                             res.disp_m, res.angle, res.rpm, res.tach_v])
    meta = {"source": "amb-hil simulate", "fs_hz": res.fs}
    meta.update(res.meta)
    meta.update(metadata or {})
    with RecordWriter(path, RECORD_COLUMNS, meta, overwrite=overwrite) as w:
        w.write_rows(block)
        rows = w.rows
    return rows


ENVELOPE_REVS = 5      # revolutions per point of the 1x envelope (25 ms at 12,000 rpm)
ZOOM_REVS = 5          # revolutions of raw trace in the zoom


def sync_envelope(res: SimResult, revs: int = ENVELOPE_REVS):
    """The 1× synchronous amplitude (µm, zero-to-peak) per block of ``revs`` whole revolutions
    of the rotor angle: ``(t_mid, amp_um[blocks, 4])``, from the sensor voltages through the
    exact inverse of eq. 7 (what the rig sees).  Empty when the rotor turns less than that."""
    from lms_core.measure import sensor_volts_to_metres, sync_amplitude

    turns = np.floor(np.unwrap(res.angle) / (2 * np.pi))
    block = (turns - turns[0]) // revs
    edges = np.flatnonzero(np.diff(block)) + 1
    starts = np.concatenate(([0], edges))[:-1]     # whole blocks only: drop the last, partial one
    stops = edges
    x_um = sensor_volts_to_metres(res.sensor_v) * 1e6
    t_mid = np.empty(len(starts))
    amp = np.empty((len(starts), 4))
    for j, (a, b) in enumerate(zip(starts, stops)):
        t_mid[j] = 0.5 * (res.t[a] + res.t[b - 1])
        for k in range(4):
            amp[j, k] = sync_amplitude(x_um[a:b, k], res.angle[a:b], 1)[0] if b - a > 3 else np.nan
    return t_mid, amp


def plot(res: SimResult, path, title: str = "", lms_on_s: float | None = None) -> dict:
    """Paper Fig. 10 style, for the eye: per plane (X upper, Y lower) the 1× synchronous
    amplitude envelope of both bearings on a log scale (dB on the right, re bearing 1 before
    the LMS), the raw trace of the last revolutions in a zoom beside it, the LMS switch-on
    marked, the legend below the panels (PNG).  Returns :func:`hil_sim.plotdesc.figure`'s
    description of the panels plus the before/after numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lms_core.measure import sensor_volts_to_metres
    from .plotdesc import figure

    t_env, env = sync_envelope(res)
    if t_env.size == 0:
        raise ValueError(f"plot: the rotor turns less than {ENVELOPE_REVS} revolutions in "
                         f"{res.sim_seconds:g} s; no 1x envelope to draw")
    # before: the 0.2 s before the LMS went on (without one: the first 0.2 s); after: the end
    before = runout(res, RUNOUT_WINDOW_S,
                    t_end=lms_on_s if lms_on_s is not None else res.t[0] + RUNOUT_WINDOW_S)
    after = runout(res, RUNOUT_WINDOW_S)
    x_um = sensor_volts_to_metres(res.sensor_v) * 1e6
    rpm = float(np.median(res.rpm[-max(2, int(res.fs * 0.05)):]))
    spr = res.fs * 60.0 / rpm if rpm > 0 else 10.0
    nz = min(len(res.t), max(4, int(round(ZOOM_REVS * spr))))

    fig = plt.figure(figsize=(11, 7.5), dpi=100)
    gs = fig.add_gridspec(2, 2, width_ratios=(3.2, 1), hspace=0.42, wspace=0.42,
                          left=0.08, right=0.93, top=0.87, bottom=0.16)
    panels, out = {}, {"before_um": {}, "after_um": {}, "attenuation_db": {}}
    lines, dbs = [], []
    for row, (plane, (i1, i2)) in enumerate((("x", (0, 2)), ("y", (1, 3)))):
        ax = fig.add_subplot(gs[row, 0])
        zoom = fig.add_subplot(gs[row, 1])
        ref = max(before[S.AXES[i1]]["runout_um"], 1e-9)
        parts = []
        for k, color in ((i1, "C0"), (i2, "C1")):
            a = S.AXES[k]
            b, f = before[a]["runout_um"], after[a]["runout_um"]
            db = 20 * math.log10(max(f, 1e-12) / max(b, 1e-12))
            out["before_um"][a], out["after_um"][a], out["attenuation_db"][a] = b, f, db
            ln, = ax.semilogy(t_env, env[:, k], "-", color=color, lw=1.6,
                              label=f"bearing {a[0]} ({a[0]}X, {a[0]}Y)")
            if row == 0:
                lines.append(ln)
            parts.append(f"{a.upper()} {b:.3g} → {f:.3g} µm ({db:+.1f} dB)")
            zoom.plot(res.t[-nz:], x_um[-nz:, k], ".-", color=color, lw=0.8, ms=3)
        if lms_on_s is not None:
            vl = ax.axvline(lms_on_s, color="k", ls="--", lw=1.0, label="LMS on")
            ax.annotate(f"LMS on {lms_on_s:g} s", (lms_on_s, 0.0), xycoords=("data", "axes fraction"),
                        xytext=(4, 4), textcoords="offset points", fontsize=8)
            if row == 0:
                lines.append(vl)
        ax.set_xlim(0.0, res.t[-1])
        ax.set_ylabel(f"{plane.upper()} 1× amplitude (µm, 0-pk)")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_title(", ".join(parts), fontsize=9)
        dbs.append((ax, ref, plane))
        zoom.set_title(f"raw, last {nz / res.fs * 1e3:.0f} ms ({ZOOM_REVS} rev)", fontsize=9)
        zoom.set_ylabel(f"{plane.upper()} (µm)")
        zoom.grid(True, alpha=0.3)
        zoom.tick_params(axis="x", labelsize=7)
        panels[f"{plane}_envelope"] = ax
        panels[f"{plane}_zoom"] = zoom
    for ax, ref, plane in dbs:
        # dB beside the log scale: a linear twin axis over the same span, 0 dB = ``ref``
        lo, hi = ax.get_ylim()
        tw = ax.twinx()
        tw.set_ylim(20 * math.log10(lo / ref), 20 * math.log10(hi / ref))
        tw.set_ylabel(f"dB re 1{plane.upper()} "
                      + ("before the LMS" if lms_on_s is not None else "at the start")
                      + f" ({ref:.3g} µm)", fontsize=8)
        panels[f"{plane}_db"] = tw
    panels["x_envelope"].tick_params(labelbottom=True)
    panels["y_envelope"].set_xlabel("time (s)")
    panels["y_zoom"].set_xlabel("time (s)")
    leg = fig.legend(handles=lines, loc="lower center", ncol=len(lines), fontsize=9,
                     frameon=False, bbox_to_anchor=(0.5, 0.01))
    when = "the 0.2 s before the LMS went on" if lms_on_s is not None else "the first 0.2 s"
    fig.suptitle((title or "Simulated displacement") + f"\n1× synchronous amplitude per "
                 f"{ENVELOPE_REVS} revolutions (cf. paper Fig. 10); the numbers: 1× over {when} "
                 "→ over the last 0.2 s", fontsize=10)
    desc = figure(fig, panels)
    bb = leg.get_window_extent()
    desc["legend_bbox_px"] = [bb.x0, fig.bbox.height - bb.y1, bb.x1, fig.bbox.height - bb.y0]
    fig.savefig(path, dpi=fig.dpi)
    plt.close(fig)
    desc.update(out)
    desc["legend"] = [ln.get_label() for ln in lines]
    return desc
