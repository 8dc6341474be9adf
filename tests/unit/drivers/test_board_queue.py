"""The board's v3 prediction queue keyed by sample index: alternating leads bridge a stall of H
periods, the newest value wins, stale slots and commands, the per-period flags."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S

from tests._wire_cases import ROT_200HZ, armed_wd, fed_wd, sinus


# --- v3: the prediction queue keyed by sample index, the lead, the per-period flags ------------
ARM, TRIP = S.FLAG_WATCHDOG_ARMED, S.FLAG_WATCHDOG_TRIPPED
BRIDGED, UNBRIDGED = S.FLAG_BRIDGED, S.FLAG_UNBRIDGED


def alternating_run(H, last, periods, rot=math.nan, wire=False, fs=2000.0, fade_s=0.02,
                    timeout_us=0):
    """The daemon's scheme: every sample n <= ``last`` is answered at n/fs + 0.1 ms with corr =
    the true 1x correction sinus(n) and four predicted rows, lead 1 on even n (rows n+1..n+4)
    and lead H-3 on odd n (rows n+H-3..n+H); then the PC is silent.  Returns the outputs and
    flags of periods 1..periods and the board (``wire``: through the codec, 0.5 mV rows)."""
    wd = P.BoardWatchdog(fade_s=fade_s, fs=fs)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, timeout_us, now=0.0, seq=0)
    buf, rec = bytearray(P.COMMAND_FRAME_LEN), np.zeros(P.COMMAND_REC_LEN)
    out, flags = [], []
    for n in range(1, periods + 1):
        wd.check(n / fs)
        if n <= last:
            lead = 1 if n % 2 == 0 else H - 3
            rows = np.array([sinus(n + lead + j) for j in range(S.AHEAD)])
            if wire:
                P.encode_command_into(buf, n, *sinus(n), ahead=rows, rot=rot, lead=lead)
                assert P.decode_command_frame(buf, rec) == P.OK
                wd.command_rec(rec, n / fs + 1e-4)
            else:
                wd.command(*sinus(n), 0, 0, now=n / fs + 1e-4, seq=n, ahead=rows, rot=rot,
                           lead=lead)
        out.append(list(wd.output_for(n)))
        flags.append(wd.flags())
    return np.array(out), flags, wd


@pytest.mark.parametrize("H,fs", [(8, 2000.0), (40, 2000.0), (255, 20000.0)])
def test_alternating_leads_bridge_a_stall_of_H_periods_exactly(H, fs):
    """Rows from alternating leads 1 and H-3 of a pure sinusoid: a stall of H periods after a
    far command (H-1 after a near one) gets exactly the sinusoid, every period flagged BRIDGED;
    the period after that is the first UNBRIDGED one.  rot is unknown here, so anything but the
    queue would hold a stale value.  (H = 255, the largest, at 20 kHz: 12.75 ms, inside the
    50 ms watchdog.)"""
    for last in (H + 301, H + 300):                # the last command a far one, then a near one
        reach = H if last % 2 else H - 1
        out, flags, wd = alternating_run(H, last, last + reach + 3, fs=fs)
        want = np.array([sinus(n) for n in range(1, last + reach + 1)])
        np.testing.assert_array_equal(out[:last + reach], want)    # fresh, then the queue
        assert flags[last:last + reach] == [ARM | BRIDGED] * reach
        assert flags[:last] == [ARM] * last
        assert flags[last + reach:] == [ARM | UNBRIDGED] * 3
        np.testing.assert_array_equal(out[last + reach:], np.tile(want[-1], (3, 1)))  # held
        assert (wd.periods_fresh, wd.periods_bridged, wd.periods_unbridged) == (last, reach, 3)
        assert wd.late_periods == reach + 3 and wd.lookahead_used == reach
        assert wd.lookahead_exhausted == 3 and wd.trips == 0


def test_alternating_leads_through_the_wire_bridge_to_half_a_millivolt():
    H, last = 40, 341
    out, flags, _ = alternating_run(H, last, last + H, rot=ROT_200HZ, wire=True)
    want = np.array([sinus(n) for n in range(1, last + H + 1)])
    err = np.abs(out[last:] - want[last:]).max()
    print(f"\n{H}-period stall bridged through the wire (0.5 mV rows): max error {err * 1e3:.3f} mV")
    assert err <= 0.00025 + 1e-9 and flags[last:] == [ARM | BRIDGED] * H


@pytest.mark.parametrize("wire", [False, True])
def test_longer_stall_continues_with_rot_then_fades_at_the_trip(wire):
    """H = 40 queued periods (20 ms at 2 kHz), then the 1x continuation with rot, then the trip
    at the 50 ms default timeout, the 20 ms fade along the continuation, then zero; the flags
    say which, period by period, and the counters agree."""
    H, last, fs = 40, 101, 2000.0
    out, flags, wd = alternating_run(H, last, last + 200, rot=ROT_200HZ, wire=wire)
    assert wd.timeout_s == P.WATCHDOG_DEFAULT_S == 0.05 and wd.fade_n == 40
    trip = last + 101                         # first check more than 50 ms after the command
    assert wd.trips == 1 and wd.trip_time == pytest.approx(trip / fs)
    k = np.arange(1, last + 201) - (trip - 1)
    gain = np.clip((40 - k) / 40, 0.0, 1.0)
    want = np.array([sinus(n) for n in range(1, last + 201)]) * gain[:, None]
    err = np.abs(out - want).max()
    # through the wire the seeds of the continuation are off by <= 0.25 mV each; the recurrence
    # with |rot| < 1 keeps that bounded by about (0.25 + 0.25) mV / sin(2 pi 200/2000) = 0.85 mV
    tol = 1e-9 if not wire else 1e-3
    print(f"\n{'wire' if wire else 'floats'}: 40 bridged + 60 continued + 40 faded periods, "
          f"max error {err:.2e} V")
    assert err < tol
    assert np.all(out[trip - 1 + 39:] == 0.0)
    i = last
    assert flags[i:i + H] == [ARM | BRIDGED] * H
    assert flags[i + H:trip - 1] == [ARM | UNBRIDGED] * (trip - 1 - i - H)
    assert flags[trip - 1:trip - 1 + 40] == [TRIP | UNBRIDGED] * 40
    assert flags[trip - 1 + 40:] == [TRIP] * (len(flags) - (trip - 1 + 40))
    assert (wd.periods_fresh, wd.periods_bridged, wd.periods_unbridged) == (last, H, 60)
    assert wd.extrapolated == 60 and wd.late_periods == 100 and wd.trip_fades == 1


def test_lead_one_without_gaps_is_the_v2_rule():
    """Lead 1 on every command: rows for n+1..n+4 as in v2; 1..4 late periods get them, past
    that the continuation starts from the values of the 3rd and 4th rows (v2: v(3), v(4))."""
    s = 20
    wd = fed_wd(s, ROT_200HZ)
    got = np.array([list(wd.output_for(n)) for n in range(s, s + 11)])
    np.testing.assert_allclose(got, [sinus(n) for n in range(s, s + 11)], rtol=0, atol=1e-9)
    assert wd.cmd_seq == s and wd.lead == 1
    assert [wd.queued(s + 1 + j, 0) for j in range(4)] == [sinus(s + 1 + j)[0] for j in range(4)]
    assert math.isnan(wd.queued(s + 5, 0))


def test_a_nan_row_keeps_the_older_prediction_and_the_newest_value_wins():
    wd = armed_wd(60000)
    wd.output_for(10)
    a = np.full((S.AHEAD, S.N_AXES), 1.0)
    wd.command(0.5, 0.5, 0.5, 0.5, 0, 0, now=0.005, seq=10, ahead=a, lead=5)     # 15..18
    b = S.new_ahead()
    b[0, 1] = 2.0
    b[1] = 3.0
    wd.command(0.5, 0.5, 0.5, 0.5, 0, 0, now=0.0055, seq=11, ahead=b, lead=4)    # 15..18 again
    q = [[wd.queued(n, k) for k in range(4)] for n in range(15, 19)]
    assert q == [[1.0, 2.0, 1.0, 1.0], [3.0] * 4, [1.0] * 4, [1.0] * 4]
    assert all(math.isnan(wd.queued(n, 0)) for n in (11, 12, 13, 14, 19))
    outs = [list(wd.output_for(n)) for n in range(11, 20)]
    assert outs[0] == [0.5] * 4 and outs[4:8] == q                  # 11 fresh, 15..18 bridged
    assert outs[1] == outs[2] == outs[3] == [0.5] * 4               # nothing queued: held
    assert outs[8] == [1.0] * 4                                     # ... the last applied value
    # unbridged: 10 (only the ARM had come), 12..14, 19; fresh: 11
    assert wd.periods_bridged == 4 and wd.periods_unbridged == 5 and wd.periods_fresh == 1
    # a row arriving for a period the board already has a value for replaces it
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.01, seq=19, ahead=np.full((4, 4), -1.0), lead=1)
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.01, seq=19, ahead=np.full((4, 4), 7.0), lead=2)
    assert [wd.queued(n, 3) for n in (20, 21, 22, 23, 24)] == [-1.0, 7.0, 7.0, 7.0, 7.0]


def test_stale_slots_and_stale_commands_are_recognised():
    """The slot of sample i serves i + 256 too: it holds its index, so a prediction for i is
    never applied at i + 256; and a command that answers a sample long past cannot file rows
    for past periods over the slots of periods still to come."""
    wd = armed_wd(60000)
    wd.output_for(0)
    wd.command(0.25, 0.25, 0.25, 0.25, 0, 0, now=0.0, seq=0, ahead=np.full((4, 4), 5.0))
    for n in range(1, 257):                    # answered every period, no rows: fresh
        if n > 4:
            wd.command(0.25, 0.25, 0.25, 0.25, 0, 0, now=n / 2000.0, seq=n)
        wd.output_for(n)
    assert wd.queued(1, 0) == 5.0 and math.isnan(wd.queued(257, 0))
    assert wd.output_for(257) == [0.25] * 4 and wd.flags() == ARM | UNBRIDGED   # not 5.0
    # queue rows for 260..263, then a stale command answering 10 (rows 11..14 = slots 267..270
    # share with 11..14; and 260 - 256 = 4): nothing of it is filed
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.13, seq=257, ahead=np.full((4, 4), 0.75), lead=3)
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.13, seq=6, ahead=np.full((4, 4), 9.0), lead=1)
    assert [wd.queued(n, 0) for n in (260, 261, 262, 263)] == [0.75] * 4
    assert all(math.isnan(wd.queued(n, 0)) for n in (7, 8, 9, 10))
    # the stale command is the newest: its corr is not for these periods; the queue bridges
    wd.output_for(258)
    wd.output_for(259)
    assert wd.output_for(260) == [0.75] * 4 and wd.flags() == ARM | BRIDGED


def test_reevaluating_a_period_after_its_command_arrives_makes_it_fresh():
    """A real board re-evaluates the running period when a command arrives inside it: the
    same n again does not advance the continuation or count twice."""
    wd = armed_wd(60000)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.001, seq=4, rot=ROT_200HZ)
    wd.output_for(4)
    late = list(wd.output_for(5))              # the answer to 5 is late: continuation
    assert wd.flags() == ARM | UNBRIDGED and wd.periods_unbridged == 1
    assert late == pytest.approx([2 * ROT_200HZ - 0.0] * 4)         # v(4) = 1, v(3) = 0
    wd.command(0.5, 0.5, 0.5, 0.5, 0, 0, now=0.0026, seq=5, rot=ROT_200HZ)
    assert wd.output_for(5) == [0.5] * 4 and wd.flags() == ARM
    assert (wd.periods_fresh, wd.periods_unbridged) == (2, 0)
    assert wd.output_for(6) == pytest.approx([2 * ROT_200HZ * 0.5 - 1.0] * 4)   # from 1 and 0.5


def test_arm_and_disarm_empty_the_queue_and_the_period_bits():
    wd = armed_wd(60000)
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=1, ahead=np.full((4, 4), 0.5), lead=10)
    assert wd.queued(11, 2) == 0.5
    wd.output_for(2)
    assert wd.flags() == ARM | UNBRIDGED
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, now=0.001, seq=2)
    assert math.isnan(wd.queued(11, 2)) and wd.flags() == ARM
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.001, seq=2, ahead=np.full((4, 4), 0.5), lead=10)
    wd.output_for(3)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_DISARM, 0, now=0.002, seq=3)
    assert math.isnan(wd.queued(12, 2)) and wd.flags() == 0
    assert wd.output_for(12) == [0.0] * 4 and wd.flags() == 0      # disarmed: neither bit


def test_direct_command_with_a_bad_lead_files_no_rows():
    wd = armed_wd(60000)
    for bad in (0, 253, 2.5, math.nan):
        wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=1, ahead=np.full((4, 4), 0.5), lead=bad)
        assert wd.lead == 0 and all(math.isnan(wd.queued(n, 0)) for n in range(1, 260))
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=1, ahead=np.full((4, 4), 0.5), lead=252)
    assert wd.lead == 252 and wd.queued(253, 0) == wd.queued(256, 0) == 0.5


def test_stall_under_acceleration_drifts_by_pi_a_T_squared():
    """docs/safety.md, "How long may the board continue": the PC predicts at constant speed and
    the board continues at the last rot, so when the rotor accelerates by a (Hz/s) during a
    stall of T, the board's 1x correction lags the true one by pi a T^2: 7.5 deg at 1,000 rpm/s
    after the 50 ms default timeout.  A far row (lead 37, made ~18.5 ms before its period)
    carries the drift of its own age, ~1.0 deg.  Measured on the board model with the
    daemon's alternating leads, H = 40, both axes of one bearing (cos/sin: the phase is read
    with atan2)."""
    fs, f0, a, base = 2000.0, 200.0, 1000.0 / 60.0, 1000

    def phase(n):
        t = n / fs
        return 2 * math.pi * (f0 * t + a * t * t / 2)

    wd = P.BoardWatchdog(fs=fs)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, now=(base - 200) / fs, seq=base - 200)
    lag = {}
    for n in range(-200, 101):                 # the PC answers up to n = 0, then stalls
        k = base + n
        assert not wd.check(k / fs)
        if n <= 0:
            lead = 1 if n % 2 == 0 else 37
            f = f0 + a * n / fs                # the tach's speed now: predictions at constant f
            ph = [phase(n) + 2 * math.pi * f * (lead + j) / fs for j in range(S.AHEAD)]
            rows = np.array([[math.cos(p), math.sin(p), 0.0, 0.0] for p in ph])
            wd.command(math.cos(phase(n)), math.sin(phase(n)), 0.0, 0.0, 0, 0, now=k / fs + 1e-5,
                       seq=k, ahead=rows, rot=math.cos(2 * math.pi * f / fs), lead=lead)
        o = wd.output_for(k)
        d = phase(n) - math.atan2(o[1], o[0])
        lag[n] = math.degrees((d + math.pi) % (2 * math.pi) - math.pi)
        assert math.hypot(o[0], o[1]) == pytest.approx(1.0, abs=1e-3)   # rot and seeds: f(0), f(-1)
    want = math.degrees(math.pi * a * 0.05 ** 2)
    print(f"\n1,000 rpm/s: the board's correction lags by {lag[100]:.2f} deg after a 50 ms stall "
          f"(pi a T^2 = {want:.2f} deg); a far row 5 ms into it: {lag[10]:.2f} deg")
    assert want == pytest.approx(7.5, abs=0.01)
    assert lag[100] == pytest.approx(want, abs=0.2)
    assert lag[10] == pytest.approx(math.degrees(math.pi * a * (37.5 / fs) ** 2), abs=0.1)
    assert 2 * math.sin(math.radians(want) / 2) == pytest.approx(0.131, abs=0.001)   # 13 %
    assert math.sqrt(1 / (3 * a)) == pytest.approx(0.1414, abs=1e-4)    # 60 deg after 141 ms
