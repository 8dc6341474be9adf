"""The bank's tuning constants: time constants of the monitors, the guard's thresholds, the
convergence schedule's bounds, automatic force mode and re-convergence after a mass shed.

Owns: every named number the bank's kernels compare against (``TAU_*``, ``LOCK_*``, ``SHED_*``,
``AUTO_*`` ...), each with the measurement or reason behind it.  Plain module constants
(numba freezes them into the machine code).  May import nothing.
"""

from __future__ import annotations

# --- time constants of the monitors (s) ---------------------------------------------------------
TAU_DEMOD_S = 0.1       # synchronous runout demodulator
TAU_DC_S = 0.5          # DC tracker (removed from the force error and the guard's power)
TAU_FAST_S = 0.01       # guard's fast error power
TAU_SLOW_S = 0.2        # error power baseline (taken at enable)
TAU_LOCK_S = 0.3        # slow runout average for the lock test
LOCK_TOL = 0.1          # runout within ±10% of its slow average (or under LOCK_FLOOR_V) ...
LOCK_FLOOR_V = 2e-3
LOCK_HOLD_S = 0.2       # ... for this long -> LOCKED
GROWTH_FLOOR_V = 0.02   # guard: error rms floor for the growth test (sensor noise level)
STUCK_S = 0.05          # guard: a bit-identical sensor reading this long while running = stuck
#: convergence schedule (schedule_mu): the plane inverse is used while ρ stays within
#: RHO_MIMO_MAX (measured, natural imbalance, mimo at μ 0.01: ρ 2.15 at 4,200 rpm converged in
#: 0.19 s, ρ 3.10 at 12,000 rpm did not (25×, still converging at 2 s); docs/lms.md: mimo
#: diverges at 12,000 and 24,000 rpm (ρ 2.8)); the bound lies between the two measured cases;
#: per-axis, μ·|λ_fast| stays within AXIS_LOOP_MAX (0.01·1.68 at 12,000 rpm converges;
#: 0.0178·1.65 at 24,000 rpm trips, the sweep's design map), Re(λ_slow) is floored at SLOW_FLOOR
RHO_MIMO_MAX = 2.5
AXIS_LOOP_MAX = 0.017
SLOW_FLOOR = 0.1
#: speed-change feed-forward of the 1× weight (converge_s > 0, displacement error;
#: bank_axis._ramp_feedforward, docs/lms.md "Crossing the critical speeds"): the correction that holds the
#: rotor still at the sensors balances the imbalance force, me·ω², whatever the rotor dynamics
#: (the critical speeds included), so the optimum weight grows as ω² along a ramp; each tick the
#: weight is scaled by 1 + 2·α·dt/ω (α the tach's acceleration estimate).  A factor outside
#: 1 ± RAMP_FF_MAX_STEP (a speed change of more than 0.5 % per tick: no real spindle, a tach
#: transient) is not applied
RAMP_FF_MAX_STEP = 0.01
#: with converge_s > 0, a locked axis (runout steady, STATE_LOCKED) adapts at LOCKED_MU × the
#: schedule's step: the weights' noise from the sensor (0.4 µm rms) goes as √μ, and at the
#: schedule's μ it left ~0.05 µm of 1× in the true displacement (27-28 dB of a 1.2-1.3 µm
#: runout on the coast-down); a change (a mass shed, a mode change) unlocks the axis at once
#: and the full step comes back
LOCKED_MU = 0.25
#: automatic force mode (error = auto, docs/lms.md "Force mode, automatic"): a bearing goes to
#: force mode when the 1× correction displacement mode needs reaches AUTO_ON_FRAC of the clamp
#: (a 15 % margin before the clamp's projection saturates it), back below AUTO_OFF_FRAC (the
#: correction grows as ω², so the pair is a speed hysteresis of sqrt(0.85/0.6) = 1.19×), at
#: most one change per AUTO_DWELL_S (the demodulator's τ is 0.1 s: the estimates settle first);
#: from force to limit at once when the orbit reaches orbit_limit_v, back to force when the
#: orbit force mode would leave is below LIMIT_BACK_FRAC of it
AUTO_ON_FRAC = 0.85
AUTO_OFF_FRAC = 0.6
AUTO_DWELL_S = 0.5
LIMIT_BACK_FRAC = 0.85
#: a change to displacement or force needs its condition to hold this long without a break
#: (two demodulator time constants: while a canceller converges the demodulated error lags the
#: weights and the need is overestimated for a moment; natural imbalance at 40,000 rpm switched
#: bearing 1 to force mode at switch-on without it)
AUTO_CONFIRM_S = 0.2
#: for AUTO_SOFT_S after a change to displacement or force the bearing adapts at AUTO_SOFT_MU·μ:
#: its correction then moves to the new optimum over ~0.6 s instead of ~0.1 s, slowly enough for
#: the other bearing's canceller to follow the coupling (measured, paper imbalance run-up 6k → 40k
#: rpm at 1,000 rpm/s: with the full μ bearing 2 kept 18.1 dB in the 0.2 s after bearing 1's
#: change; docs/lms.md "Force mode, automatic").  A change to limit keeps the full μ
AUTO_SOFT_S = 0.5
AUTO_SOFT_MU = 0.25
#: re-convergence after a sudden imbalance change (bank_shed._shed_tick; docs/lms.md "After a mass shed"):
#: armed SHED_ARM_S after enable (the slow error power has settled), an event when the error's AC
#: part exceeds SHED_K × its running rms (τ TAU_SLOW_S) and SHED_FLOOR_V on SHED_TICKS ticks in
#: a row; the error's 1× phasor is then measured over whole revolutions spanning at least
#: SHED_BLOCK_S (adaptation frozen) and the weights take one full plane-inverse step
#: ΔW = −Ĝ⁻¹E; for SHED_EVENT_S from the detection the state is RECONVERGING and the
#: displacement guard's limit is SHED_DISP_FACTOR × disp_limit_v (0.8 → 1.2 V ≈ 200 µm, the
#: touchdown clearance): the first revolutions' excursion after a shed is the plant's response
#: to the force step, not the balancer's (docs/lms.md)
SHED_ARM_S = 0.4
SHED_K = 5.0
SHED_FLOOR_V = 0.01
SHED_TICKS = 2
SHED_BLOCK_S = 0.02
SHED_EVENT_S = 0.1
SHED_DISP_FACTOR = 1.5
#: touchdown inside an event (bank_shed._shed_touchdown; docs/lms.md "After a mass shed"): a tick
#: with the sensor past disp_limit_v (0.8 V ≈ 145 µm of the 200 µm clearance) while an event
#: lasts is a touchdown tick; the state shows TOUCHDOWN until TD_HOLD_S after the last one (the
#: pressed rotor leaves and meets the backup bearing once a revolution: 5 ms at 12,000 rpm), and
#: the event (its widened guards, its held growth test) lasts on every axis in it while the
#: touchdown does on any (one rigid rotor), but at
#: most TD_MAX_S from its detection: a rotor still pressed then is not the first swing of a
#: recognised change, the normal guards come back and latch.  While in touchdown the
#: displacement guard's limit is TD_DISP_FACTOR × disp_limit_v (2.0 V ≈ 287 µm: past the
#: clearance plus the backup bearing's compliance; the pressed orbit measured 246-253 µm), so a
#: reading beyond it (a sensor spike) still trips
#: a measuring block with more than TD_BLOCK_FRAC of its ticks in touchdown (on any axis of a plane)
#: measured the rotor on the backup bearing, not the levitated response Ĝ maps: no Newton step
#: from it on that plane (the LMS carries on in the contact path's direction; the other plane,
#: uncoupled, steps, and the pressed one takes its change of imbalance, SHED_RATIO_MIN); a
#: touch on a tick or two (paper × 0.3 and 90°: 1 tick of
#: 40) leaves the step valid.  After such a block, once no axis has touched for a revolution,
#: every axis of the event measures again, adapting meanwhile, and steps from the weights'
#: mean (bank_shed._shed_liftoff), the event held SHED_EVENT_S from then (within TD_MAX_S)
TD_BLOCK_FRAC = 0.25
#: a plane whose block rode the backup bearing takes the other plane's change of imbalance
#: (bank_shed._shed_ratio: W ← r·W, r from that plane's frozen block and Newton step) when that
#: plane's 1× weights reach SHED_RATIO_MIN of the clamp (Σ|W|² > (SHED_RATIO_MIN·clamp_v)²):
#: below it their phase is no measure of the imbalance (paper imbalance at 12,000 rpm,
#: converged: |W| ≈ 0.96 V on 1x and 1y of a 1.5 V clamp, 0.002-0.01 V on 2x and 2y)
SHED_RATIO_MIN = 0.05
TD_HOLD_S = 0.02
TD_MAX_S = 0.5
TD_DISP_FACTOR = 2.5
SAT_FRAC = 0.1          # fraction of recent ticks (τ 50 ms) at the clamp (FIR: output; sync: weight
                        # amplitude) that counts as saturated


#: sync: a harmonic above this fraction of fs is not adapted (its weight decays at the rate μ):
#: sampled, k·f and fs − k·f are the same sequence (two harmonics can alias onto one frequency
#: and fight), and the identified table ends at 0.49·fs (docs/lms.md, "Harmonics")
HARMONIC_MAX_FRAC = 0.49
#: relative speed change below which the cached path gain and filtered-x two-tap filter are reused
GAIN_REUSE_REL = 1e-3
UPOW_EXACT_TICKS = 32  # NLMS: the running power is re-summed exactly this often (no drift)

__all__ = sorted(n for n in dict(globals()) if n.isupper())
