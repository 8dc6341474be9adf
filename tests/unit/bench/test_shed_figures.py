"""``bench/_shed_rt.py`` ``shed_figures`` on synthetic daemon records (no daemon, no bench): the
time back to 20 dB on the windows the record's noise allows (0.05 s on a clean record, the
offline figure's; 0.2 s on a noisy one), "never" only when the record ends above the limit, and
"not measured" (nan, no window) when the record stops before a full window after the shed --
two bench rows printed "never" for records that held nothing after the shed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench._shed_rt import AXES, FLOOR_FRAC, STEP_S, WINDOWS_S, choose_window, shed_figures
from lms_core import bank as B
from lms_core.measure import SENSOR_CUBIC_V_PER_M3, SENSOR_LIN_V_PER_M

FS = 2000.0
T_SHED = 45.0
T_ENABLE = 41.0


def _run(t_end: float, residual_um, factor: float = 0.3, noise_um: float = 0.0) -> dict:
    """A record from 40 s to ``t_end``: 10 µm of uncontrolled 1× runout on every axis until
    the enable, then ``residual_um(t)`` (µm, same phase), plus white noise ``noise_um`` rms;
    states idle, then locked."""
    t = np.arange(int(round(40.0 * FS)), int(round(t_end * FS)) + 1) / FS
    angle = np.mod(2 * np.pi * 200.0 * t, 2 * np.pi)           # 12,000 rpm
    amp = np.where(t < T_ENABLE, 10.0, residual_um(t)) * 1e-6
    x = amp * np.cos(angle) + noise_um * 1e-6 * np.random.default_rng(1).standard_normal(t.size)
    v = SENSOR_LIN_V_PER_M * x + SENSOR_CUBIC_V_PER_M3 * x ** 3   # eq. 7
    state = np.where(t < T_ENABLE, B.STATE_IDLE, B.STATE_LOCKED).astype(float)
    cols = {"t": t, "angle": angle, "flags": np.zeros_like(t)}
    for a in AXES:
        cols[f"sensor_{a}"] = v
        cols[f"state_{a}"] = state
        cols[f"fault_{a}"] = np.zeros_like(t)
    return {"t_shed": T_SHED, "t_enable": T_ENABLE, "factor": factor, "up_s": 5.0,
            "cols": cols, "side": {"metadata": {}}, "events": [], "summary": {"loop": {}},
            "final": {"axes": {a: {"fault": None, "reconverge_events": 1} for a in AXES},
                      "loop": {}}}


def _shed_then_back(t):
    # converged at 0.05 µm, 2 µm for 0.15 s after the shed, then 0.05 µm again
    return np.where((t >= T_SHED) & (t < T_SHED + 0.15), 2.0, 0.05)


def test_time_to_20_db_is_the_first_window_end_from_which_all_stay_below():
    f = shed_figures(_run(T_SHED + 1.2, _shed_then_back))
    assert f["before_um"] == pytest.approx([10.0] * 4, rel=1e-3)
    assert f["lim_um"] == pytest.approx([0.3] * 4, rel=1e-3)       # 10 µm x 0.3, -20 dB
    # no noise: the floor (0.05 µm, the residual) is a sixth of the limit, so the shortest
    # window, the offline figure's 0.05 s: below 0.3 µm only once none of it holds the 2 µm,
    # the window from 45.15 s, ending 0.20 s after the shed (window ends, every 10 ms)
    assert f["window_s"] == 0.05
    assert f["t20"] == pytest.approx(0.20, abs=1e-6)
    # on 0.2 s windows: below once at most ~0.026 s of its 0.2 s hold the 2 µm, the window
    # from 45.13 s, ending 0.33 s after the shed; 0.1 s windows: from 45.14 s, 0.24 s
    assert f["t20_by_window"][0.2] == pytest.approx(0.33, abs=1e-6)
    assert f["t20_by_window"][0.1] == pytest.approx(0.24, abs=1e-6)
    assert f["windows_after"] == round((1.2 - 0.05) / STEP_S) + 1
    assert f["record_after_s"] == pytest.approx(1.2)
    assert f["worst_after_um"] == pytest.approx([2.0] * 4, rel=1e-3)
    assert f["floor_um"] == pytest.approx([0.05] * 4, abs=1e-3)


def test_a_noisy_record_is_measured_on_the_longest_window():
    # 0.5 µm rms of white noise (the plant's sensor: 0.4 µm): the 1x floor of a window of N
    # samples is ~2σ/√N rms, above a third of the 0.3 µm limit on every window here
    f = shed_figures(_run(T_SHED + 1.2, _shed_then_back, noise_um=0.5))
    assert f["window_s"] == max(WINDOWS_S) == 0.2
    assert max(f["floor_um"]) > FLOOR_FRAC * 0.3
    assert set(f["t20_by_window"]) == set(WINDOWS_S)
    assert f["t20"] == f["t20_by_window"][0.2]
    assert 0.25 <= f["t20"] <= 0.45


def test_window_choice_the_shortest_whose_floor_is_a_third_of_the_limit():
    lim = [0.3, 0.3, 0.6, 0.6]
    third = [x * FLOOR_FRAC for x in lim]
    assert choose_window({0.05: third, 0.1: third, 0.2: third}, lim) == 0.05
    # one axis over on the shortest: the next
    over = [third[0] * 1.01] + third[1:]
    assert choose_window({0.05: over, 0.1: third, 0.2: third}, lim) == 0.1
    # none fits: the longest, and a window with no floor measured is not chosen
    assert choose_window({0.05: over, 0.1: over, 0.2: over}, lim) == 0.2
    assert choose_window({0.05: None, 0.1: third, 0.2: over}, lim) == 0.1


def test_a_residual_above_the_limit_at_the_records_end_is_never():
    f = shed_figures(_run(T_SHED + 1.2, lambda t: np.where(t >= T_SHED, 1.0, 0.05)))
    assert f["t20"] == math.inf
    assert f["final_um"] == pytest.approx([1.0] * 4, rel=1e-3)


@pytest.mark.parametrize("after_s", [-0.5, 0.01, 0.05 - 0.01])
def test_a_record_without_a_full_window_after_the_shed_is_not_measured(after_s):
    f = shed_figures(_run(T_SHED + after_s, _shed_then_back))
    assert math.isnan(f["t20"])                 # not "never": nothing was measured
    assert f["windows_after"] == 0 and f["worst_after_um"] is None
    assert f["record_after_s"] == pytest.approx(after_s)
