"""One case of ``amb-hil sweep``: a closed-loop ``amb-hil simulate --lms`` run -> one table row.

:class:`Case` holds a case's inputs; :func:`run_case` simulates it and returns its row (a dict
with the columns of :data:`COLUMNS`); :func:`run_batch` runs a list of cases (what a Dask task
does) and :func:`warm` loads the compiled kernels (once per process).

Reproducible rows.  The plant's noise and tach-jitter seed (``plant_seed``) is a hash of the
plant's own inputs (imbalance, seed index, rpm, fs, seconds): every algorithm, μ and path-phase
error at one operating point and seed index meets the same plant, noise sample for sample, so
the map compares controllers and not noise draws.  The case id is a hash of all inputs.  Nothing
depends on which process ran a case or what it ran before: each process keeps one plant per
operating point and puts it back to its freshly built state (``Plant.snapshot``/``restore``)
before each case, and the kernels are warmed up once per process on throwaway objects, never on
the case's own bank or plant.

Row figures.  ``runout_before_um_<axis>``, ``runout_after_um_<axis>`` and ``att_db_<axis>``
are those of ``amb-hil simulate --json`` (sensor volts through eq. 7, 1x by projection on the
rotor angle, the 0.2 s before the LMS is switched on and the last 0.2 s), the attenuation in dB
(``20·log10(before/after)``); ``att_min_db`` the worst over the LMS axes.  ``t20_s``/``t40_s``:
seconds after switch-on from which the true 1x displacement of every LMS axis stays 20/40 dB
below its value before switch-on to the end of the run (``hil_sim.closed_loop.times_to``; inf if
never).  ``state_<axis>``/``fault_<axis>``: the bank's state and fault at the end (fault ""
for none); ``state`` the worst over the LMS axes (faulted > saturated > converging > locked),
``fault`` the first LMS axis's fault.  ``stable``: no LMS axis faulted and ``att_min_db`` > 0.
``wall_s``: the case's own wall time in its worker (the one column that differs between runs).

Not real-time code.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass

import numpy as np

from drivers.sample import AXES

ALGORITHMS = ("sync", "fxlms", "paper")
IMBALANCES = ("paper", "natural")

#: input columns (the case), then the results; (name, type) with type str, int, float or bool
INPUT_COLUMNS = (
    ("case_id", str), ("algorithm", str), ("imbalance", str), ("seed", int), ("mu", float),
    ("rpm", float), ("path_phase_deg", float), ("seconds", float), ("lms_on_at", float),
    ("axes", str), ("harmonics", str), ("error", str), ("fs", float), ("plant_seed", int),
)
RESULT_COLUMNS = (
    tuple((f"runout_before_um_{a}", float) for a in AXES)
    + tuple((f"runout_after_um_{a}", float) for a in AXES)
    + tuple((f"att_db_{a}", float) for a in AXES)
    + (("att_min_db", float), ("t20_s", float), ("t40_s", float))
    + tuple((f"state_{a}", str) for a in AXES)
    + tuple((f"fault_{a}", str) for a in AXES)
    + (("state", str), ("fault", str), ("stable", bool), ("wall_s", float))
)
COLUMNS = INPUT_COLUMNS + RESULT_COLUMNS
#: the columns that differ between two runs of the same case (timing)
TIMING_COLUMNS = ("wall_s",)
_STATE_RANK = {"locked": 0, "idle": 0, "converging": 1, "saturated": 2, "faulted": 3}


@dataclass(frozen=True)
class Case:
    """The inputs of one case (``axes``: comma list of axis names, ``harmonics``: comma list)."""

    algorithm: str
    imbalance: str
    seed: int
    mu: float
    rpm: float
    path_phase_deg: float
    seconds: float
    lms_on_at: float
    axes: str = "1x,1y,2x,2y"
    harmonics: str = "1"
    error: str = "displacement"
    fs: float = 2000.0

    def inputs(self) -> dict:
        return asdict(self)

    @property
    def case_id(self) -> str:
        return _digest(self.inputs())[:16]

    @property
    def plant_key(self) -> tuple:
        return (self.imbalance, self.seed, self.rpm, self.fs, self.seconds)

    @property
    def plant_seed(self) -> int:
        """Noise/jitter seed from the plant's inputs (see the module docstring)."""
        key = dict(zip(("imbalance", "seed", "rpm", "fs", "seconds"), self.plant_key))
        return int(_digest(key)[:8], 16)

    @classmethod
    def from_row(cls, row: dict) -> "Case":
        return cls(**{k: row[k] for k in cls.__dataclass_fields__})


def _digest(d: dict) -> str:
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(text.encode()).hexdigest()


# --- per-process state: loaded once, reused by every case in this process ------------------------
_PARAMS = None
_PATH = None
_PATHS: dict[float, object] = {}
_PLANTS: "OrderedDict[tuple, tuple]" = OrderedDict()
_PLANT_CACHE = 8
_WARM = {"done": False, "seconds": 0.0, "pid": 0}


def _params():
    global _PARAMS
    if _PARAMS is None:
        from .params import load_params
        _PARAMS = load_params()
    return _PARAMS


def _path(phase_deg: float):
    global _PATH
    if _PATH is None:
        from lms_core.path import SecondaryPath
        _PATH = SecondaryPath.default()
    if phase_deg not in _PATHS:
        _PATHS[phase_deg] = _PATH.rotated(phase_deg)
    return _PATHS[phase_deg]


def _plant(case: Case):
    """A plant in the state a fresh ``Plant(...)`` for ``case`` has (built once per key)."""
    from .plant import Plant

    key = case.plant_key
    hit = _PLANTS.get(key)
    if hit is None:
        plant = Plant(_params(), fs=case.fs, rpm=case.rpm, imbalance=case.imbalance,
                      seed=case.plant_seed, noise=True)
        hit = (plant, plant.snapshot())
        _PLANTS[key] = hit
        while len(_PLANTS) > _PLANT_CACHE:
            _PLANTS.popitem(last=False)
    else:
        _PLANTS.move_to_end(key)
    plant, snap = hit
    plant.restore(snap)
    return plant


def warm() -> dict:
    """Load (or compile, the first time on this machine: numba cache) the plant's and the
    bank's kernels in this process, once; ``{"pid", "seconds"}`` of that warm-up."""
    if not _WARM["done"]:
        from lms_core.bank import Bank
        from .plant import Plant

        t0 = time.perf_counter()
        Plant(_params(), rpm=12000.0, imbalance="natural").warmup()
        Bank(fs=2000.0, taps=20, path=_path(0.0)).warmup()
        _WARM.update(done=True, seconds=time.perf_counter() - t0, pid=os.getpid())
    return {"pid": _WARM["pid"], "seconds": _WARM["seconds"]}


def _db(ratio: float) -> float:
    if ratio <= 0:
        return -math.inf
    return 20.0 * math.log10(ratio) if math.isfinite(ratio) else math.inf


def run_case(case: Case) -> dict:
    """Simulate ``case``; its row (every column of :data:`COLUMNS`)."""
    from hil_sim import closed_loop as C
    from lms_core.measure import sync_amplitude
    from . import simulate

    t0 = time.perf_counter()
    warm()
    axes = tuple(AXES.index(a) for a in case.axes.split(","))
    cfg = C.LmsConfig(algorithm=case.algorithm, axes=axes, mu=case.mu,
                      reference=C.DEFAULT_REFERENCE[case.algorithm],
                      harmonics=tuple(int(h) for h in case.harmonics.split(",")),
                      error=case.error, on_at=case.lms_on_at, fs=case.fs)
    bank = C.make_bank(cfg, path=_path(case.path_phase_deg))
    plant = _plant(case)
    res, bank, _ = C.run(plant, case.seconds, cfg, bank=bank, warmup=False)
    add = C.summary_additions(res, cfg, bank)
    after = simulate.runout(res)
    # true 1x displacement over the 0.2 s before switch-on: the reference of t20/t40
    i1 = int(round(cfg.on_at * res.fs))
    i0 = max(0, i1 - int(round(0.2 * res.fs)))
    before_true = np.array([sync_amplitude(res.disp_m[i0:i1, a], res.angle[i0:i1], 1)[0] * 1e6
                            for a in range(4)])
    t20, t40 = C.times_to(res, cfg.on_at, before_true, (20.0, 40.0), axes)

    row = case.inputs()
    row["case_id"] = case.case_id
    row["plant_seed"] = case.plant_seed
    att = {}
    for a, name in enumerate(AXES):
        d = add["axes"][name]
        row[f"runout_before_um_{name}"] = float(d["runout_um_before"])
        row[f"runout_after_um_{name}"] = float(after[name]["runout_um"])
        att[name] = _db(d["attenuation"])
        row[f"att_db_{name}"] = att[name]
        row[f"state_{name}"] = d["lms_state"]
        row[f"fault_{name}"] = d["lms_fault"] or ""
    lms_names = [AXES[a] for a in axes]
    row["att_min_db"] = min(att[n] for n in lms_names)
    row["t20_s"] = round(t20, 6) if math.isfinite(t20) else t20   # window ends are k/fs - on_at
    row["t40_s"] = round(t40, 6) if math.isfinite(t40) else t40
    row["state"] = max((row[f"state_{n}"] for n in lms_names), key=lambda s: _STATE_RANK.get(s, 3))
    row["fault"] = next((row[f"fault_{n}"] for n in lms_names if row[f"fault_{n}"]), "")
    row["stable"] = bool(row["fault"] == "" and row["att_min_db"] > 0.0)
    row["wall_s"] = time.perf_counter() - t0
    return {name: row[name] for name, _ in COLUMNS}


def run_batch(cases: list[dict]) -> list[dict]:
    """Run each case (given as ``Case.inputs()`` dicts); their rows in the same order."""
    return [run_case(Case(**c)) for c in cases]
