"""Issue 12 part 3 with a late PC, offline: the paper 90° shed at 12,000 rpm through the board
and the daemon's bank as a PC that stalls and answers in bursts (hil_sim/late_pc.py,
bench/_late_pc.py), seeded, so the real-time failure is reproduced without a wall clock.

Why: through the daemon in real time the paper 90° shed once took 0.40 s (one run of eight),
never offline in lockstep.  With the PC late (3 % of the periods start a stall of 1-12
periods) both planes rode the backup bearing through the first block far more often, and
each axis's contact-direction LMS drove bearing 2's weights (optimum ~0) to the 1.5 V clamp
and held the rotor pressed: lift-off after 156-208 ms, 20 dB at 0.29-0.32 s in the cases
below.  Now the pressed weights stay on the family W = r·W₀ (r followed from the levitated
plane, or adapted on the bearing when both are pressed) and a plane that touches down again
after its step waits for a new lift-off: 52-104 ms, 0.11-0.17 s."""

from __future__ import annotations

import random

import pytest

from bench._late_pc import shed_case_late
from hil_sim import late_pc


@pytest.mark.needs_jit
@pytest.mark.parametrize("t_shed,seed", [(2.5, 4), (2.5, 6), (2.5, 12), (4.1, 3)])
def test_paper_quarter_turn_with_a_late_pc_lifts_off_and_reconverges(t_shed, seed):
    r = shed_case_late("paper", 1.0, 90.0, t_shed=t_shed, seed=seed)
    assert r["bridged"] > 500, r                 # the PC was late: the board bridged it
    assert r["trips"] == 0, r
    assert r["faults"] == [None] * 4, r
    assert r["events"] == [1] * 4, r
    assert 0.0 < r["lift_s"] <= 0.12, r
    assert r["t20"] <= 0.25, r


def test_late_pc_rejects_a_bad_stall_pattern():
    with pytest.raises(ValueError, match=r"p_stall=1\.5; expected 0 <= p_stall < 1"):
        late_pc.run(None, None, 8, None, 10, rng=random.Random(0), p_stall=1.5)
    with pytest.raises(ValueError, match=r"max_stall=0; expected >= 1"):
        late_pc.run(None, None, 8, None, 10, rng=random.Random(0), max_stall=0)
