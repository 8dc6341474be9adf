"""The bank's prediction horizon (``Bank.set_horizon``, ``Bank.lead``): rows at a lead L.

Why (docs/lms.md, "Horizon"): four rows bridge 2 ms at 2 kHz, an ordinary host stalls 5–20 ms.
With a horizon H > 4 the bank alternates the lead of its four rows, 1 on even ticks and H − 3 on
odd ticks; a board keeping the newest prediction per sample index then has one for every period
up to about H after the last command.  These tests check that a row computed at lead L is the
output the bank really writes L + j ticks later (weights frozen, constant speed), that the lead
alternates, that bad horizons are refused, that the default horizon gives exactly what the bank
gave before the lead existed, and (HIL plant) that a 18 ms stall is bridged.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

import _bank_stream as T
from drivers import sample as S
from drivers.sample import CONTROL, SENSOR, TACH, TACH_EDGE_AGE, TACH_EDGES, new_command, new_sample
from lms_core import bank as B

FS = 2000.0


def _toy_loop(bank, s, rpm, adapt_ticks, events, total):
    """Closed loop on the toy path of tests/_bank_stream (time-stamped tach edges at a constant
    ``rpm``: the tach's speed and angle are exact, so a prediction can be checked to ~1e-12).
    ``s`` (enable column 1) is applied at tick 0; μ is set to 0 at ``adapt_ticks`` (the weights
    are then exactly fixed: ``w ← 1·w − 0·…``); ``events`` maps a tick to a new enable column.
    Returns out float64[total, 4], ahead float64[total, 4, 4], lead float64[total]; the
    per-tick fault codes are left in ``bank.fault_track`` float64[total, 4]."""
    f = rpm / 60.0
    ph = np.array([0.0, 1.0, 2.0, 3.0])
    smp = new_sample()
    out = new_command()
    prev = np.zeros((2, 4))
    s = s.copy()
    bank.apply(s)
    outs = np.zeros((total, 4))
    aheads = np.zeros((total, 4, 4))
    leads = np.zeros(total)
    bank.fault_track = np.zeros((total, 4))
    for k in range(total):
        if k == adapt_ticks:
            s[:, B.SET_MU] = 0.0
            bank.apply(s)
        if k in events:
            s[:, B.SET_ENABLE] = events[k]
            bank.apply(s)
        theta = 2 * math.pi * f * k / FS + 0.3
        v = 0.35 * np.cos(theta + ph) + 0.06 * np.cos(2 * theta + 2 * ph) + T.H[0] * prev[0] + T.H[1] * prev[1]
        smp[SENSOR:SENSOR + 4] = v
        smp[CONTROL:CONTROL + 4] = T.KC * v + prev[0]
        frac = (theta / (2 * math.pi)) % 1.0
        smp[TACH] = 5.0 if frac < 0.5 else 0.0
        smp[TACH_EDGES] = math.floor(theta / (2 * math.pi)) % 65536
        smp[TACH_EDGE_AGE] = frac / f
        bank.tick(smp, out)
        prev[1] = prev[0]
        prev[0] = out
        outs[k] = out
        aheads[k] = bank.ahead
        leads[k] = bank.lead[0]
        bank.fault_track[k] = bank.status[:, B.ST_FAULT]
    return outs, aheads, leads


def _worst(outs, aheads, leads, lead, first, events, faults=None):
    """Largest |row j computed at tick k with this lead − out(k + lead + j)| over the ticks
    k >= first whose span (k, k+lead+3] has no enable change; and how many rows were compared.
    ``faults`` (per-tick fault codes, float64[total, 4]): an axis whose guard latches inside a
    span is left out of that span (the latch depends on samples after k: no row can know it;
    the fade after it is predicted and compared)."""
    worst = 0.0
    n = 0
    ev = sorted(events)
    for k in range(first, outs.shape[0] - lead - 3):
        if leads[k] != lead or any(k < e <= k + lead + 3 for e in ev):
            continue
        ok = np.ones(4, dtype=bool) if faults is None else faults[k] == faults[k + lead + 3]
        if not ok.any():
            continue
        for j in range(4):
            worst = max(worst, float(np.abs(aheads[k, j] - outs[k + lead + j])[ok].max()))
            n += 1
    return worst, n


def _settings(algo, ref, harm, mu, path_model=B.PATH_GAIN):
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ENABLE] = 1.0
    s[:, B.SET_ALGORITHM] = algo
    s[:, B.SET_REFERENCE] = ref
    s[:, B.SET_HARMONICS] = harm
    s[:, B.SET_MU] = mu
    s[:, B.SET_PATH_MODEL] = path_model
    return s


CASES = [
    ("sync-1x", B.ALGO_SYNC, B.REF_SINE, 1.0, 0.01, B.PATH_GAIN),
    ("sync-1x2x3x", B.ALGO_SYNC, B.REF_SINE, 7.0, 0.01, B.PATH_GAIN),
    ("fxlms-sine", B.ALGO_FXLMS, B.REF_SINE, 1.0, 0.01, B.PATH_GAIN),
    ("paper-sine-1x2x", B.ALGO_PAPER, B.REF_SINE, 3.0, 0.005, B.PATH_GAIN),
    ("paper-pulse", B.ALGO_PAPER, B.REF_PULSE, 1.0, 0.005, B.PATH_GAIN),
    ("paper-pulse-zero-mean", B.ALGO_PAPER, B.REF_PULSE_ZERO_MEAN, 1.0, 0.005, B.PATH_GAIN),
    ("fxlms-pulse-fir-path", B.ALGO_FXLMS, B.REF_PULSE, 1.0, 0.005, B.PATH_FIR),
    # one bank, four different references: each axis gets its own predicted reference
    ("per-axis-mixed", B.ALGO_PAPER, [B.REF_SINE, B.REF_SINE, B.REF_PULSE, B.REF_SINE], [1.0, 3.0, 1.0, 7.0],
     0.005, B.PATH_GAIN),
]


@pytest.mark.parametrize("lead", [2, 17, 37, 252])
@pytest.mark.parametrize("name,algo,ref,harm,mu,pm", CASES, ids=[c[0] for c in CASES])
def test_rows_at_a_lead_equal_the_outputs_the_bank_writes_that_many_ticks_later(name, algo, ref, harm, mu, pm,
                                                                                 lead):
    """Horizon lead + 3: the odd ticks' rows (lead L) and the even ticks' (lead 1) against the
    bank's own later outputs, through a steady stretch, a fade-out (disable) and a fade-in
    (re-enable, the weights kept): exact to rounding (1e-9 V) — taps 20, so L = 2 and 17 mix
    history and predicted reference, L = 37 and 252 are all predicted reference."""
    bank = B.Bank(fs=FS, path=T.toy_path())
    bank.set_horizon(lead + 3)
    freeze = 1200
    seg = lead + 4 + 60
    off_at, on_at = freeze + seg, freeze + 2 * seg
    events = {off_at: 0.0, on_at: 1.0}
    outs, aheads, leads = _toy_loop(bank, _settings(algo, ref, harm, mu, pm), 11873.0, freeze, events,
                                    freeze + 3 * seg)
    assert np.abs(outs[freeze:off_at]).max() > 0.1, "no real correction to predict"
    assert np.all(bank.status[:, B.ST_FAULT] == B.FAULT_NONE)
    for L in (1, lead):
        worst, n = _worst(outs, aheads, leads, L, freeze, events)
        assert n >= 4 * 3 * 25, (L, n)            # rows from all three stretches
        assert worst < 1e-9, f"{name}: rows at lead {L} off by {worst:.2e} V"
    # the comparison includes the fade ramps (not only the steady part)
    fade = bank.status[0, B.ST_FADE]
    assert fade == 1.0
    ramp = np.abs(outs[off_at:off_at + 100]).max()
    assert 0.0 < np.abs(outs[off_at + 60]).max() < ramp


@settings(max_examples=25, deadline=None)
# found by CI (2026-12-18): the one-tap FIR diverges and latches displacement_limit on 1x
@example(taps=1, lead=2, rpm=5000.0, algo=B.ALGO_FXLMS, ref=B.REF_SINE, harm=2)
@given(taps=st.integers(1, 48), lead=st.integers(2, B.MAX_LEAD), rpm=st.floats(4000.0, 30000.0),
       algo=st.sampled_from([B.ALGO_PAPER, B.ALGO_FXLMS]),
       ref=st.sampled_from([B.REF_PULSE, B.REF_PULSE_ZERO_MEAN, B.REF_SINE]), harm=st.integers(1, 7))
def test_fir_rows_are_exact_for_any_taps_and_lead(taps, lead, rpm, algo, ref, harm):
    """The FIR sums split at the tap that reaches sample n (history before, predicted reference
    after) for every taps/lead relation (lead < taps, = taps, > taps, taps = 1)."""
    bank = B.Bank(fs=FS, taps=taps, path=T.toy_path())
    bank.set_horizon(lead + 3)
    freeze = 300
    total = freeze + lead + 4 + 30
    outs, aheads, leads = _toy_loop(bank, _settings(algo, ref, float(harm), 0.01), rpm, freeze, {}, total)
    assert np.abs(outs[freeze:]).max() > 1e-3
    for L in (1, lead):
        # a one-tap FIR can diverge here and latch a guard (taps 1, 5,000 rpm, 2nd harmonic:
        # displacement_limit on 1x in the compared stretch); those spans are left out
        worst, n = _worst(outs, aheads, leads, L, freeze, {}, bank.fault_track)
        assert n > 0
        assert worst < 1e-9, (L, worst)


def test_the_lead_alternates_with_the_tick_count():
    bank = B.Bank(fs=FS)
    assert bank.horizon == B.AHEAD == 4 and bank.lead[0] == 1.0
    smp = new_sample()
    out = new_command()
    seen = []
    for _ in range(6):
        bank.tick(smp, out)
        seen.append(bank.lead[0])
    assert seen == [1.0] * 6                        # the default: always lead 1
    bank.set_horizon(40)
    assert bank.horizon == 40 and bank.lead[0] == 1.0
    seen = []
    for _ in range(8):
        parity = int(bank._g[B.G_TICKS]) & 1         # the tick count before this tick
        bank.tick(smp, out)
        seen.append((parity, bank.lead[0]))
    assert seen == [(0, 1.0), (1, 37.0)] * 4
    bank.set_horizon(B.MAX_HORIZON)
    leads = set()
    for _ in range(4):
        bank.tick(smp, out)
        leads.add(bank.lead[0])
    assert leads == {1.0, float(B.MAX_LEAD)} and B.MAX_LEAD == 252
    bank.set_horizon(4)
    for _ in range(3):
        bank.tick(smp, out)
        assert bank.lead[0] == 1.0


@pytest.mark.parametrize("bad", [3, 0, -1, 256, 1000, 40.0, 4.5, "40", None, True])
def test_set_horizon_refuses_what_is_not_an_integer_in_4_to_255(bad):
    bank = B.Bank(fs=FS)
    with pytest.raises(ValueError, match=r"4\.\.255") as ei:
        bank.set_horizon(bad)
    assert repr(bad) in str(ei.value)
    assert bank.horizon == 4


def test_set_horizon_accepts_numpy_integers_and_resets_the_rows():
    bank = B.Bank(fs=FS, n_axes=2)
    bank.set_horizon(np.int64(40))
    assert bank.horizon == 40 and isinstance(bank.horizon, int)
    assert np.all(bank.ahead[:, :2] == 0.0) and np.all(np.isnan(bank.ahead[:, 2:]))
    bank.set_lookahead(False)
    bank.set_horizon(5)
    assert np.all(np.isnan(bank.ahead)) and bank.lead[0] == 1.0


def test_the_default_horizon_gives_what_the_bank_gave_before_the_lead_existed():
    """tests/data/bank_lead1_golden.npz: outputs and rows of the code before ``set_horizon``
    (tests/_bank_stream.py).  Bit for bit on the machine that wrote it; 1e-12 V here so that
    another CPU's vector width in the FIR sums (and NUMBA_DISABLE_JIT, 3e-16 V) pass."""
    gold = np.load(T.GOLDEN)
    np.testing.assert_array_equal(gold["ticks"], T.record_ticks())
    for name, s, ts, rpm in T.runs():
        bank = B.Bank(fs=FS, path=T.toy_path())
        assert bank.horizon == 4
        o, a = T.run_stream(bank, s, ts, rpm)
        assert np.abs(o).max() > 0.3
        np.testing.assert_allclose(o, gold[name + "/out"], rtol=0, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(a, gold[name + "/ahead"], rtol=0, atol=1e-12, err_msg=name)


def test_a_longer_horizon_changes_only_the_odd_ticks_rows():
    """Outputs, status and the even ticks' (lead 1) rows are the same, bit for bit, whatever
    the horizon; only the odd ticks' rows move to the far lead."""
    name, s, ts, rpm = T.runs()[0]
    rec = {}
    for h in (4, 40):
        bank = B.Bank(fs=FS, path=T.toy_path())
        bank.set_horizon(h)
        rows = []
        T.run_stream(bank, s, ts, rpm, every=lambda k, b: rows.append(
            (b.out.copy(), b.ahead.copy(), b.status.copy(), b.lead[0])))
        rec[h] = rows
    far = 0
    for k, (a, b) in enumerate(zip(rec[4], rec[40])):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[2], b[2])
        if k % 2 == 0:
            np.testing.assert_array_equal(a[1], b[1])
            assert b[3] == 1.0
        else:
            assert b[3] == 37.0
            far += not np.array_equal(a[1], b[1])
    assert far > 1000


def test_warmup_keeps_the_horizon_and_runs_both_leads_before_the_loop():
    bank = B.Bank(fs=FS)
    bank.set_horizon(40)
    bank.warmup()
    assert bank.horizon == 40 and bank.lookahead and bank.lead[0] == 1.0
    sigs = {f: len(getattr(f, "signatures", ())) for f in (B._bank_tick, B._bank_step)}
    smp = new_sample()
    out = new_command()
    for k in range(200):
        smp[TACH] = 5.0 if k % 10 < 5 else 0.0
        bank.tick(smp, out)
        bank.step()
    # nothing compiled in the loop (NUMBA_DISABLE_JIT: no signatures, nothing to compile)
    assert {f: len(getattr(f, "signatures", ())) for f in sigs} == sigs
    quiet = B.Bank(fs=FS)
    quiet.set_lookahead(False)
    quiet.warmup()
    assert not quiet.lookahead and quiet.horizon == 4 and np.all(np.isnan(quiet.ahead))


def test_an_18_ms_stall_is_bridged_by_the_newest_prediction_per_sample():
    """HIL plant (paper imbalance, sync on all axes, 12,000 rpm), horizon 40: the board keeps,
    per sample index, the newest row it was sent (near rows at lead 1, far rows at lead 37) and
    applies it over the 36 periods whose commands never come.  The sensor stays within 5 mV of
    the undisturbed run (the far rows are off by the tach's phase wander over 37 periods, ~1e-3
    V; a hold over the stall is off by more than 1 V, tests/unit/lms_core/test_bank_ahead.py)."""
    from hil_sim.plant import Plant

    def one(miss, ticks=4300):
        plant = Plant(rpm=12000.0, imbalance="paper", seed=1)
        bank = B.Bank(fs=FS)
        bank.set_horizon(40)
        s = bank.settings.copy()
        s[:, B.SET_ENABLE] = 1.0
        bank.apply(s)
        smp = S.new_sample()
        u = S.new_command()
        out = S.new_command()
        queue = {}
        vs = np.zeros((ticks, 4))
        applied = 0
        for k in range(ticks):
            plant.step(u, smp)
            vs[k] = smp[S.SENSOR:S.SENSOR + 4]
            bank.tick(smp, out)
            if k in miss:
                v = queue.get(k)
                if v is not None:
                    u[:] = v
                    applied += 1
            else:
                u[:] = out
                lead = int(bank.lead[0])
                for j in range(4):
                    queue[k + lead + j] = bank.ahead[j].copy()
        return vs, applied

    base, _ = one(set())
    miss = set(range(4000, 4036))
    hit, applied = one(miss)
    assert applied == len(miss)                     # a prediction for every late period
    k0 = 3995
    dev = float(np.abs(hit[k0:k0 + 300] - base[k0:k0 + 300]).max())
    assert dev < 5e-3, dev


def test_the_first_far_row_may_slew_lead_periods_from_this_output_and_each_next_row_one():
    """With a slew limit that binds (20 V/s: 10 mV per period) the first row at lead L moves at
    most L·slew·dt from this tick's output (the L periods before it) and uses that allowance;
    each next row moves at most one slew step."""
    bank = B.Bank(fs=FS, path=T.toy_path())
    bank.set_horizon(40)
    s = _settings(B.ALGO_SYNC, B.REF_SINE, 1.0, 0.01)
    s[:, B.SET_SLEW_V_PER_S] = 20.0
    outs, aheads, leads = _toy_loop(bank, s, 11873.0, 1000, {}, 1400)
    step = 20.0 / FS
    far = leads == 37.0
    assert far.sum() == 700
    jump0 = np.abs(aheads[:, 0] - outs)
    assert np.all(jump0[far] <= 37 * step + 1e-12)
    assert np.all(jump0[~far] <= step + 1e-12)
    assert jump0[far][300:].max() > 36 * step            # the allowance is used
    assert np.all(np.abs(np.diff(aheads, axis=1)) <= step + 1e-12)
