"""Secondary-path identification on the simulated plant: the plant's side of ``lms_core.identify``.

``identify_plant(plant)`` runs the stepped-sine :class:`lms_core.identify.Identifier` on a
``hil_sim.plant.Plant`` (``hil_sim.simulate.run`` with the identifier as the controller) and
returns its :class:`~lms_core.path.SecondaryPath`.  ``python -m hil_sim.identify`` writes the
shipped default ``lms_core/secondary_path.json`` (and ``--refine`` adds a finer grid around
the aliased bending mode, merged by ``lms_core.identify.merge``).

Owns the plant runs and the command line; the fitting is ``lms_core.identify``'s.  Imports
``hil_sim`` and ``lms_core``.  Not real-time code.
"""

from __future__ import annotations

import math

import numpy as np

from hil_sim import simulate
from lms_core.identify import DEFAULT_AMPLITUDE_V, Identifier, default_grid, merge
from lms_core.path import DEFAULT_FILE, SecondaryPath


def identify_plant(plant, amplitude: float = DEFAULT_AMPLITUDE_V, freq_hz=None, axes=(0, 1, 2, 3),
                   provenance: str = "", settle_s: float = 0.08) -> SecondaryPath:
    """Run the probe on a ``hil_sim.plant.Plant`` (as it is: speed, imbalance, noise)."""
    ident = Identifier(plant.fs, freq_hz=freq_hz, amplitude=amplitude, axes=axes, settle_s=settle_s)
    simulate.run(plant, ident.seconds, ident)
    return ident.result(provenance)


#: where the shipped table is refined (``--refine``): the first bending mode (1150 Hz) aliased
#: to fs − 1150 = 850 Hz at 2 kHz is a sharp peak (ζ 0.005: ±6 Hz half-power) that the log grid
#: (782.9, 875.9 Hz) stepped over; interpolated there the table was off by up to 170° (2× at
#: 25,000-26,000 rpm and 3× at 16,500-17,500 rpm diverged), see docs/lms.md "Harmonics"
REFINE_HZ = (760.0, 940.0, 2.5)
REFINE_SETTLE_S = 0.25   # ≥ 7 time constants of that mode (1/(ζ ω) = 28 ms)


def main(argv=None) -> int:
    """``python -m hil_sim.identify [--out FILE] [--rpm RPM] [--imbalance K]``: identify on
    the HIL plant and write the JSON table (default: the shipped lms_core/secondary_path.json)."""
    import argparse

    from hil_sim.plant import Plant

    ap = argparse.ArgumentParser(prog="python -m hil_sim.identify", description=main.__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(DEFAULT_FILE))
    ap.add_argument("--rpm", type=float, default=0.0)
    ap.add_argument("--imbalance", default="none", choices=("paper", "natural", "none"))
    ap.add_argument("--fs", type=float, default=2000.0)
    ap.add_argument("--amplitude", type=float, default=DEFAULT_AMPLITUDE_V)
    ap.add_argument("--points", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", metavar="LO:HI:STEP", default=None,
                    help="identify only LO..HI Hz every STEP Hz (settling %g s per point) and merge "
                         "them into --base (the shipped table by default); e.g. %g:%g:%g, the aliased "
                         "bending mode" % ((REFINE_SETTLE_S,) + REFINE_HZ))
    ap.add_argument("--base", default=str(DEFAULT_FILE), help="table --refine adds to")
    args = ap.parse_args(argv)
    if args.points < 2:
        ap.error("argument --points: expected at least 2")
    plant = Plant(fs=args.fs, rpm=args.rpm, imbalance=args.imbalance, seed=args.seed)
    where = (f"hil_sim.identify on the hil_sim plant (hil_sim/params.yaml), {args.rpm:g} rpm, imbalance "
             f"{args.imbalance}, sensor noise on, seed {args.seed}: stepped sine {args.amplitude:g} V on each "
             f"axis (rising as (f/100 Hz)^2 above 100 Hz, at most 1 V)")
    if args.refine is not None:
        try:
            lo, hi, step = (float(v) for v in args.refine.split(":"))
            if not (0 < lo < hi < args.fs / 2 and step > 0):
                raise ValueError
        except ValueError:
            ap.error(f"argument --refine: expected LO:HI:STEP with 0 < LO < HI < fs/2 and STEP > 0, got {args.refine!r}")
        base = SecondaryPath.load(args.base)
        grid = np.arange(lo, hi + 0.5 * step, step)
        extra = identify_plant(plant, args.amplitude, grid, settle_s=REFINE_SETTLE_S)
        prov = (f"{base.provenance}; refined: {grid.size} frequencies {lo:g}-{hi:g} Hz every {step:g} Hz "
                f"({where}, settling {REFINE_SETTLE_S:g} s per point; python -m hil_sim.identify --refine "
                f"{args.refine}), merged by lms_core.identify.merge; FIR unchanged (fitted to the grid before)")
        sp = merge(base, extra, prov)
    else:
        grid = default_grid(args.fs, args.points)
        prov = (f"{where}, {args.points} log-spaced frequencies {grid[0]:.3g}-{grid[-1]:.4g} Hz at fs {args.fs:g} Hz")
        sp = identify_plant(plant, args.amplitude, grid, provenance=prov)
    sp.save(args.out)
    g = sp.at(200.0)
    print(f"wrote {args.out}: {grid.size} frequencies; 1x->1x at 200 Hz: |G| {abs(g[0, 0]):.3f} V/V, "
          f"phase {math.degrees(np.angle(g[0, 0])):.1f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
