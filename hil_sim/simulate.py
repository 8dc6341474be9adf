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


def write_record(res: SimResult, path, metadata: dict[str, Any] | None = None) -> int:
    """Write ``res`` as a record (CSV + JSON sidecar, docs/record-format.md); returns rows."""
    from recfile import RecordWriter

    n = res.t.shape[0]
    block = np.column_stack([np.arange(n), res.t, res.sensor_v, res.control_v, res.correction_v,
                             res.disp_m, res.angle, res.rpm, res.tach_v])
    meta = {"source": "amb-hil simulate", "fs_hz": res.fs}
    meta.update(res.meta)
    meta.update(metadata or {})
    with RecordWriter(path, RECORD_COLUMNS, meta) as w:
        w.write_rows(block)
        rows = w.rows
    return rows


def plot(res: SimResult, path, title: str = "") -> None:
    """Paper Fig. 10 style: X (upper) and Y (lower) displacement at both sensors vs time (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for ax, (i1, i2, lab) in zip(axs, ((0, 2, "X"), (1, 3, "Y"))):
        ax.plot(res.t, res.disp_m[:, i1] * 1e6, lw=0.6, label=f"1{lab.lower()} (bearing 1)")
        ax.plot(res.t, res.disp_m[:, i2] * 1e6, lw=0.6, alpha=0.7, label=f"2{lab.lower()} (bearing 2)")
        ax.set_ylabel(f"{lab} displacement (µm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("time (s)")
    fig.suptitle(title or "Simulated displacement (paper Fig. 10 style)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
