"""bench/_figures.py: issue 10's targets computed from a run's summary and status polls, on
synthetic runs (each target passed and missed)."""

from __future__ import annotations

import pytest
from bench._figures import (AXES, SETTLE_S, TARGET_ATTENUATION, failures, figures, runout_after_settling,
                      status_counts)


def _summary(att=2000.0, ticks=16000, gaps=0, unbridged=0):
    axes = {}
    for a in AXES:
        before = 75.0 if a.startswith("1") else 51.0
        axes[a] = {"runout_um_before": before, "runout_um": before / att, "attenuation": att,
                   "state": "locked", "fault": None}
    return {"axes": axes, "loop": {"ticks": ticks, "samples_sent": ticks + gaps,
                                   "samples_processed": ticks, "samples_lost": gaps,
                                   "commands_late": 7, "periods_unbridged": unbridged},
            "driver": {"seq_gaps": gaps}}


def _status(enabled, runout, state="running", ticks=0, gaps=0, unbridged=0):
    return {"state": state, "loop": {"ticks": ticks, "samples_processed": ticks,
                                     "samples_lost": gaps, "periods_unbridged": unbridged},
            "axes": {a: {"enabled": enabled, "runout_um": runout(a)} for a in AXES}}


def _obs(kick_at=None, kick_um=30.0, floor=0.02, t_end=8.0):
    """Polls every 10 ms: off until 0.5 s, then converged to ``floor`` (µm, with a 10x scatter
    as the noise floor has), a kick of ``kick_um`` at ``kick_at``; stopping after ``t_end``."""
    out = []
    for k in range(int(t_end * 100) + 20):
        t = k / 100
        scatter = floor * (0.1 + 0.9 * ((k * 7919) % 100) / 100)
        r = kick_um if kick_at is not None and kick_at <= t < kick_at + 0.3 else scatter
        out.append((100.0 + t, _status(t >= 0.5, lambda a: r if t >= 0.5 else 75.0,
                                       state="stopping" if t > t_end else "running")))
    return out


def test_a_converged_run_meets_every_target():
    fig = figures(_summary(), _obs())
    assert failures(fig) == []
    assert fig["attenuation_min"] == 2000.0
    ro = fig["runout"]["1x"]
    # the noise floor (<= 0.02 um) is below what 500x allows: the settled value is that
    assert ro["settled_um"] == pytest.approx(75.0 / TARGET_ATTENUATION)
    assert ro["worst_um"] <= 0.02 and ro["polls"] > 500


def test_a_kick_after_settling_fails_the_runout_target_only():
    fig = figures(_summary(), _obs(kick_at=5.0))
    bad = failures(fig)
    assert len(bad) == 4 and all("runout after settling up to 30.000 µm" in m for m in bad)
    assert failures(fig, ("attenuation", "samples")) == []
    # before the settling time it does not count (the run is converging then)
    assert failures(figures(_summary(), _obs(kick_at=0.6))) == []


def test_the_stop_fade_does_not_count():
    obs = _obs()
    obs += [(obs[-1][0] + 0.01 * i, _status(True, lambda a: 75.0, state="stopping")) for i in range(50)]
    assert failures(figures(_summary(), obs), ("runout",)) == []


def test_not_converged_and_samples_lost_fail_naming_the_figures():
    bad = failures(figures(_summary(att=120.0), _obs()))
    assert len(bad) == 1 and "min 120.0× on 1x" in bad[0] and ">= 500×" in bad[0]
    bad = failures(figures(_summary(ticks=16000, gaps=2), _obs()))
    assert len(bad) == 1 and "16000 of 16002 sent (2 lost)" in bad[0]
    assert failures(figures(_summary(ticks=16000, gaps=1), _obs())) == []     # 99.994 %
    never = [(t, _status(False, lambda a: 75.0)) for t, _ in _obs()]
    assert runout_after_settling(never, _summary()) == {}
    assert any("never all enabled" in m for m in failures(figures(_summary(), never)))
    with pytest.raises(ValueError, match="expected some of"):
        failures(figures(_summary(), _obs()), ("speed",))


def test_status_counts():
    assert status_counts(_status(True, lambda a: 0.0, ticks=500, gaps=3, unbridged=2)) == {
        "processed": 500, "lost": 3, "periods_unbridged": 2}
    assert figures(_summary(), _obs())["samples"] == {
        "sent": 16000, "processed": 16000, "lost": 0, "commands_late": 7, "periods_unbridged": 0}
