"""Issue 12 item 1, the automatic force mode: the run-up targets from one run.

Paper imbalance, run-up 6,000 → 40,000 rpm at 1,000 rpm/s, the sync canceller with
``error = auto`` on all four axes (on at 0.5 s, 1 s held at 40,000 rpm after the ramp), measured
against the same run with the PIDs only (``--lms off``, same seed): per bearing the mode
changes, the displacement attenuation below the switch-over, the synchronous control-voltage
attenuation and the 1× orbit above it, the kick at each change; the saturation / orbit-limit
ticks and the touchdown contacts (``lms_core/force_runup.py`` defines each figure).
``--quick``: 6,000 → 20,000 rpm (both bearings still switch).

``python -m bench.run --only bench_envelope [--update]`` or ``python -m bench.bench_envelope``.
"""

from __future__ import annotations

import time

from lms_core.force_runup import format_table, runup_targets


def run(quick: bool = False) -> str:
    rpm1 = 20000.0 if quick else 40000.0
    t0 = time.perf_counter()
    f = runup_targets(rpm0=6000.0, rpm1=rpm1, ramp=1000.0)
    wall = time.perf_counter() - t0
    lines = ["## Automatic force mode: run-up targets (issue 12 item 1)", ""]
    lines += format_table(f)
    lines += ["", f"Both runs together took {wall:.0f} s of wall time "
              "(`python -m bench.run --only bench_envelope`).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    print(run(quick="--quick" in sys.argv))
