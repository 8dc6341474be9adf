"""The hard loop itself: the board owns time, and this loop may be late.

:class:`_HardLoop` runs in the hard-loop process (:mod:`daemon.loop` builds it) named steps,
one block of samples at a time (ros2_control's read → update → write); every method is RT-safe
unless its docstring says otherwise:

* **drain** -- ``driver.read_block``: every sample the board has sent since the last drain,
  oldest first (the board's FIFO and the transport hold them while this process is late);
  waits up to ``safety.sample_timeout_s`` for the first.
* **parameters** -- a newly published parameter block (seqlock, never waits), the resets, the
  identification requests and a new secondary-path table; once per block.
* per sample, in order, exactly once: **update** (the board's flags: watchdog re-arm,
  periods the board bridged or could not bridge; sequence continuity; then the controller,
  ``bank.step()`` with the identifier's probe on top while it runs), **write**
  (``driver.write(out, bank.ahead, bank.rot, bank.lead)``: the correction, its predictions and
  the 1× rotation; the board applies them over periods whose command comes late, so a late
  loop is bridged, not punished; a command whose every period the board has already passed
  is not sent), **telemetry** (one record into the shared ring, the timing histograms).
* about once a second, **link check**: the driver's counts (no dict: ``link_counts``) and the
  link quality.

Loss is only what never arrived: board sequence numbers missing (a frame lost or damaged on the
wire, a FIFO overflow on the board).  Over a short gap (≤ 10 ms) the bank is ticked with the
last sample held, so its tach clock stays in step (nothing is written for those); a longer gap
re-acquires the tach and fades the correction back in.  A link that loses more than
``safety.max_seq_gaps_per_s`` samples or ``safety.max_bad_frame_rate`` of its frames in a
second holds the bank for the next second (``Bank.set_hold``: weights frozen, the correction
faded out over ``fade_s`` and back in after).  The loop's own lateness is not a fault and not a
link problem: it is measured (wake latency, backlogs, deadline misses as statistics) and the
board reports what it bridged (``FLAG_BRIDGED``: ``commands_late``) and what it could not
(``FLAG_UNBRIDGED``: ``periods_unbridged``).

No sample for ``safety.sample_timeout_s``: the safe status (weights frozen, nothing sent -- a
command answers a sample; the board's watchdog fades the correction out if the silence lasts;
the parameters are still taken).  A tripped or restarted board is re-armed and the correction
fades back in from zero.

Timing (ns, ``time.monotonic_ns``): *wake latency* = wake-up − the sample's expected arrival
(its board timestamp mapped onto the host clock by the earliest arrival seen); *compute* =
``bank.step`` and the bookkeeping of one sample; *io latency* = wake-up → its command written.
A *deadline miss* is a command written after the next sample was due (not counted where there
is no deadline: the embedded rig in lockstep, ``loop.deadlines``).  Timer clocking
(``loop.clocking: timer``) first waits for an absolute deadline at fs, then drains.

The loop never logs, allocates no arrays per tick and takes no locks; everything it has to say
goes through :mod:`daemon.shm` (and the start-up report over a pipe).

Imports: :mod:`daemon.shm`, :mod:`daemon.loop_record`, :mod:`daemon.identify` (the loop side),
``drivers.protocol``/``drivers.sample`` and ``lms_core.bank`` (column constants).
"""

from __future__ import annotations

import time

import numpy as np

from daemon import shm, timing
from daemon.loop_record import _post_tick
from daemon.shm import LS_SAFE, LS_STOPPED, LS_STOPPING, LS_TICKING
from drivers import protocol as P
from drivers import sample as S

N_AXES = 4


def deadlines_apply(cfg) -> bool:
    """Whether the loop has deadlines to miss: ``loop.deadlines`` ``on``/``off``; ``auto`` =
    off for the embedded rig in lockstep (the plant waits for the loop), on otherwise."""
    mode = getattr(cfg.loop, "deadlines", "auto")
    if mode == "auto":
        return not (cfg.driver.kind == "sim" and cfg.driver.sim.mode == "lockstep")
    return mode == "on"


class _HardLoop:
    """The hard loop as named steps, one block of samples at a time (ros2_control's read →
    update → write): :meth:`drain` → :meth:`parameters` → per sample :meth:`update` (the
    controller: the bank, with the identifier's probe on top while it runs) → :meth:`write` →
    :meth:`telemetry`; about once a second :meth:`link_check`.  Every method is RT-safe (no
    allocation beyond CPython's small transient objects, no logging, no locks) except
    ``__init__`` and :meth:`stop`."""

    BLOCK = 256           # samples taken per drain at most (a backlog spans several drains)
    REARM_NS = 20_000_000  # an unanswered ARM is repeated after 20 ms (a board answers in ~1)
    REARM_FADE_S = 0.2     # the fade back in after a watchdog trip (the bank's own fade_s: 0.05)

    def __init__(self, cfg, drv, bank, params, pbuf, settings, resets, applied_resets, ring,
                 status, status_cols, tach_cols, ident=None):
        from daemon import identify as I
        from lms_core.bank import SET_FADE_S, ST_FADE
        self.I = I
        self.ST_FADE = ST_FADE
        self.SET_FADE_S = SET_FADE_S
        self.cfg = cfg
        self.drv = drv
        self.bank = bank
        self.params = params
        self.pbuf = pbuf
        self.settings = settings
        self.resets = resets
        self.applied_resets = applied_resets
        self.ring_data = ring.data
        self.ring_hdr = ring.hdr
        self.st = status.ints
        self.hc = status.hist_counts
        self.hs = status.hist_stats
        self.status_cols = status_cols
        self.tach_cols = tach_cols
        # identification (daemon/identify.py): requests, the probe, path swaps
        self.ihdr = ident[0].hdr if ident else np.zeros(I.N_HDR, dtype=np.int64)
        self.ipath = ident[0].path if ident else None
        self.idf = ident[1] if ident else None
        self.id_seq = int(self.ihdr[I.H_REQ])     # requests before this loop started are not runs
        self.id_on = False
        self.path_seq = int(self.ihdr[I.H_PATH_SEQ])
        self.probe = S.new_command()
        # buffers
        self.block = S.new_block(self.BLOCK)
        self.sample = bank.sample     # each sample is copied into the bank's own buffer ...
        self.out = bank.out           # ... and bank.step() writes its output here
        self.prev = S.new_sample()
        self.held = S.new_sample()
        self.zero = S.new_command()
        self.ahead = bank.ahead       # the predictions sent with every command (protocol v3) ...
        self.rot = bank.rot           # ... cos(ω·dt), for the board's continuation ...
        self.lead = bank.lead         # ... and the lead of the ahead rows
        self.link = np.zeros(3, dtype=np.int64)   # driver link counts (frames in, bad, gaps)
        # settings
        fs = cfg.fs
        self.period_ns = int(round(1e9 / fs))
        self.timeout_s = cfg.safety.sample_timeout_s
        self.timer = cfg.loop.clocking == "timer"
        self.spin_ns = int(cfg.loop.spin_us * 1000)
        self.decim = cfg.telemetry.decimation
        self.fs_ticks = max(1, int(round(fs)))
        self.max_catchup = max(1, int(fs * 0.01))   # replay at most 10 ms over lost samples
        self.max_gaps = cfg.safety.max_seq_gaps_per_s
        self.max_bad_rate = cfg.safety.max_bad_frame_rate
        self.deadlines = deadlines_apply(cfg)
        # ``auto`` over a real link: deadlines until the board shows it does not run in real
        # time (a lockstep bench: its clock waits for the PC), judged once a second
        self.deadlines_auto = getattr(cfg.loop, "deadlines", "auto") == "auto" and self.deadlines
        self.rt_prev = None       # (board s, host ns, backlogs, gaps + timeouts) at the last judgement
        self.next_clock_ns = 0    # host ns of the next clock judgement (once a second)
        self.not_rt = 0           # link checks in a row with the board clock off real time
        # state
        self.tick = 0
        self.w = int(self.ring_hdr[shm.T_WRITE])
        self.anchor = None        # host ns - board ns of the earliest arrival
        self.last_bseq = -1
        self.safe = False         # no samples
        self.hold_until = 0       # link degraded: hold (fade out, weights frozen) until this tick
        self.hold_on = False      # the bank's hold flag as last set
        self.rearm_at = 0         # monotonic ns before which no new ARM is sent
        self.arm_pending = False  # the next command written goes with the ARM flag
        self.trip_run = 0         # tripped samples in a row (the board's trip fade position)
        self.arm_gain = 0.0       # the fade gain the last ARM picks the correction up at
        self.trip_fade_n = max(1.0, round(P.TRIP_FADE_DEFAULT_S * fs))
        self.fs = float(fs)
        self.reset_gain = np.full(N_AXES, -1.0)   # an axis' reset fading out (< 0: none)
        self.reset_step = np.zeros(N_AXES)
        self.resetting = False
        self.gaps_prev = 0
        self.bad_prev = 0
        self.in_prev = 0
        self.k_timer = 0
        self.next_health = self.fs_ticks
        self.start_ns = 0

    # --- the steps ---------------------------------------------------------------------------
    def drain(self) -> int:
        """Read every sample the board has sent since the last drain, oldest first (waiting up
        to ``safety.sample_timeout_s`` for the first).  0 = none came (safe status).  Timer
        clocking first waits for the next absolute deadline."""
        st = self.st
        if self.timer:
            deadline = self.start_ns + self.k_timer * self.period_ns
            now = time.monotonic_ns()
            if now > deadline + self.period_ns:        # overrun: skip ahead, never burst
                skipped = (now - deadline) // self.period_ns
                self.k_timer += skipped
                st[shm.S_OVERRUNS] += skipped
                deadline = self.start_ns + self.k_timer * self.period_ns
            wait = deadline - self.spin_ns - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait * 1e-9)
            while time.monotonic_ns() < deadline:
                pass
            self.k_timer += 1
        n = self.drv.read_block(self.block, self.timeout_s)
        st[shm.S_ALIVE_NS] = time.monotonic_ns()
        if n > 1:
            st[shm.S_BACKLOGS] += 1
            if n > st[shm.S_BACKLOG_MAX]:
                st[shm.S_BACKLOG_MAX] = n
        return n

    def silence(self) -> None:
        """No sample within the timeout: the safe status.  Nothing is written (a command needs
        a sample to answer; the board's watchdog fades the correction out if the silence lasts),
        the bank is not stepped (weights frozen), identification aborts; the control path keeps
        answering."""
        st = self.st
        st[shm.S_TIMEOUT_TICKS] += 1
        if not self.safe:
            self.safe = True
            st[shm.S_SAMPLE_LOSS] += 1
            st[shm.S_SAFE] = 1
            st[shm.S_STATE] = LS_SAFE
        if self.id_on:                # the probe record has a hole: abort the identification
            self._abort_ident(1)
        if self.params.try_load(self.pbuf):
            self._take_params()
            self.params.ack()

    def parameters(self) -> bool:
        """Take a newly published parameter block, if any (seqlock; never waits), and the
        identification requests.  Once per drained block.  Returns whether a block was taken
        (acknowledged after the block's commands are written)."""
        newp = self.params.try_load(self.pbuf)
        if newp:
            self._take_params()
        I = self.I
        ihdr = self.ihdr
        if ihdr[I.H_REQ] != self.id_seq:          # identification requested: start the probe
            self.id_seq = int(ihdr[I.H_REQ])
            if self.idf is not None:
                self.idf.restart()
                ihdr[I.H_GAPS] = 0
                ihdr[I.H_PROGRESS] = 0
                self.id_on = True
        if ihdr[I.H_PATH_SEQ] != self.path_seq:   # a new secondary-path table: swap it in
            self.path_seq = int(ihdr[I.H_PATH_SEQ])
            if self.ipath is not None:
                I.swap_path(self.bank, self.ipath, int(ihdr[I.H_PATH_LEN]))
            ihdr[I.H_PATH_ACK] = self.path_seq
        return newp

    def _take_params(self) -> None:
        bank = self.bank
        bank.apply(self.settings)
        resets, applied = self.resets, self.applied_resets
        fade = bank.status
        for a in range(N_AXES):
            if resets[a] != applied[a]:
                applied[a] = resets[a]
                if fade[a, self.ST_FADE] > 0.0:
                    # a correction on the rotor: zeroing its weights at once is a step of the
                    # whole correction (a kick); it fades out first (:meth:`_resetting`)
                    fs_ = self.settings[a, self.SET_FADE_S]
                    self.reset_step[a] = 1.0 if fs_ * self.fs <= 1.0 else 1.0 / (fs_ * self.fs)
                    self.reset_gain[a] = fade[a, self.ST_FADE]
                    self.resetting = True
                else:
                    bank.reset(a)
                    self.reset_gain[a] = -1.0

    def _resetting(self) -> None:
        """An operator's (or the auto-reset's) reset of an axis with a correction on: the
        correction fades out over the axis' ``fade_s`` with the weights frozen (the bank adapts
        at full gain only), then the weights are zeroed and the faults cleared, then it fades
        back in from zero weights.  Fade out -> clear -> fade in, never a step."""
        bank = self.bank
        fade = bank.status
        left = False
        for a in range(N_AXES):
            g = self.reset_gain[a]
            if g < 0.0:
                continue
            g -= self.reset_step[a]
            if g <= 0.0:
                bank.reset(a)
                fade[a, self.ST_FADE] = 0.0
                self.reset_gain[a] = -1.0
            else:
                self.reset_gain[a] = g
                if fade[a, self.ST_FADE] > g:
                    fade[a, self.ST_FADE] = g
                left = True
        self.resetting = left

    def update(self, row) -> int:
        """One sample, in order: the board's flags (watchdog re-arm, bridged / unbridged
        periods), sequence continuity (only numbers that never arrived are loss), then the
        controller: ``bank.step()`` (with the identifier's probe on top while it runs).
        Returns the telemetry flags."""
        st = self.st
        bank = self.bank
        sample = self.sample
        sample[:] = row
        flags = 0
        holding = self.hold_until > self.tick
        if holding != self.hold_on:
            # a degraded link: the bank fades the correction out over fade_s and freezes the
            # weights (no abrupt zero: that is a kick of its own); when the hold ends it fades
            # back in with the weights it had
            bank.set_hold(holding)
            self.hold_on = holding
        if self.safe:             # samples are back (the sequence check below judges the gap)
            self.safe = False
            st[shm.S_SAFE] = 1 if holding else 0
            st[shm.S_STATE] = LS_TICKING
        fl = sample[S.FLAGS]
        if fl == fl:
            f = int(fl)
            if f & S.FLAG_BRIDGED:
                st[shm.S_CMDS_LATE] += 1
                flags |= shm.F_BRIDGED
            if f & S.FLAG_UNBRIDGED:
                st[shm.S_UNBRIDGED] += 1
                flags |= shm.F_UNBRIDGED
            if f & S.FLAG_WATCHDOG_TRIPPED or not f & S.FLAG_WATCHDOG_ARMED:
                if time.monotonic_ns() >= self.rearm_at:     # no ARM of ours in flight
                    self._tripped(f)
                else:
                    # made before our ARM landed (a backlog after a long stall, the wire): the
                    # board's output in this period was still its own, so the bank's fade stays
                    # where the ARM set it and rises only from the first sample that shows the
                    # board armed.  Else a backlog longer than REARM_FADE_S (a 350 ms freeze of
                    # the whole host: 700 tripped samples worked through well within REARM_NS)
                    # took the bank to full gain on samples of a faded-out board: it adapted
                    # on the uncorrected runout, wound up to the 1.5 V clamp, and the ARM's
                    # command kicked the rotor past the 145 um guard (displacement_limit)
                    self.bank.cap_fade(self.arm_gain, self.REARM_FADE_S)
            else:
                self.trip_run = 0
        bseq = int(sample[S.SEQ])
        last = self.last_bseq
        if last >= 0:
            d = (bseq - last) & 0xFFFFFFFF
            if d != 1:
                if 1 < d < 0x80000000:
                    missing = d - 1       # never arrived: the only samples that count as lost
                    st[shm.S_SEQ_GAPS] += missing
                    flags |= shm.F_SEQ_GAP
                    if self.id_on:
                        self.ihdr[self.I.H_GAPS] += missing
                    if missing <= self.max_catchup:
                        # the bank's tach clock advances one period per tick: over the lost
                        # samples hold the last one (ZOH of the input) so the rotor angle stays
                        # in step -- internal state only, nothing is written for them
                        self.held[:] = sample
                        sample[:] = self.prev
                        for _ in range(missing):
                            bank.step()
                        sample[:] = self.held
                    else:                 # a long gap: re-acquire, fade back in
                        bank.reset_tach()
                        bank.status[:, self.ST_FADE] = 0.0
                else:                     # the board restarted its count
                    bank.reset_tach()
                    bank.status[:, self.ST_FADE] = 0.0
                    self.rearm_at = 0
        self.last_bseq = bseq
        if self.resetting:
            self._resetting()
        if holding:
            flags |= shm.F_SAFE
            if self.id_on:
                self._abort_ident(2)
        bank.step()
        self.prev[:] = sample
        st[shm.S_SAMPLES] += 1
        if self.id_on:
            self._ident_step()
        return flags

    def _tripped(self, f: int) -> None:
        """A sample from a board whose watchdog tripped (its outputs on the trip fade, or faded
        to zero), or that is not armed at all (it restarted: a power cycle, a crashed bench; it
        discards every correction).  The output of this period was the board's, not the bank's:
        the bank's own fade gain comes down to where the board's is (the trip fade's k-th period
        has ``1 - k/fade_n``, protocol.TRIP_FADE_DEFAULT_S; an unarmed board, 0), so the bank
        does not adapt on it (it adapts at full gain only), and the next command written follows
        an ARM and picks the correction up where the board has it, then fades back in.
        Re-arming with a zero (or with the bank's full output) is a step on the rotor: after a
        stall of about the watchdog's length, the one the fade was ramping down from."""
        self.trip_run += 1
        g = 0.0
        if f & S.FLAG_WATCHDOG_TRIPPED:
            # where the board's fade is by the time this command lands: the tripped samples
            # seen in a row, plus the periods the board has gone on since this one (its clock,
            # read from the earliest arrival: a bench that was itself stalled delivers a burst
            # whose first samples are long past -- arming at their fade position would step
            # a faded-out board back up)
            k = float(self.trip_run)
            if self.anchor is not None:
                ahead = (time.monotonic_ns() - self.anchor) * 1e-9 - self.sample[S.T]
                if ahead > 0.0:
                    k += ahead * self.fs
            g = max(0.0, 1.0 - k / self.trip_fade_n)
        self.arm_gain = g
        # back in from there over REARM_FADE_S, slower than the bank's own fade: the board's
        # 20 ms trip fade set the rotor ringing in its rigid-body modes (45-70 Hz), and a 50 ms
        # ramp straight back up on top of that swing (a stall that ended mid-fade) reached the
        # 145 um guard (CAN, 50 ms stalls: displacement_limit).  The cap is the bank's, so the
        # predictions follow it: a board that plays a far row (its commands still late while
        # the loop works through the backlog) gets the capped gain, not the bank's own 50 ms
        # rise (+0.38 at a lead of 38: 0 -> 45 % of the correction at once, a kick past the
        # guard over CAN when the bench stalled 50 ms)
        self.bank.cap_fade(g, self.REARM_FADE_S)
        self.arm_pending = True

    def _ident_step(self) -> None:
        """The identifier's probe on top of the (faded-out) balancer output."""
        I = self.I
        ihdr = self.ihdr
        idf = self.idf
        idf.tick(self.sample, self.probe)
        np.add(self.out, self.probe, self.out)
        ihdr[I.H_PROGRESS] = idf._k
        if idf._k >= idf.n_ticks:
            self.id_on = False
            ihdr[I.H_DONE] = self.id_seq
        elif ihdr[I.H_CANCEL] == self.id_seq:
            self._abort_ident(3)

    def _abort_ident(self, why: int) -> None:
        self.id_on = False
        self.ihdr[self.I.H_ABORT_WHY] = why
        self.ihdr[self.I.H_ABORT] = self.id_seq

    def write(self, newest: int) -> bool:
        """Send this sample's command (correction, predictions, rotation, lead) unless the
        board has already passed every period it covers (a sample deep in a backlog, with
        ``newest`` the newest sample in hand): its rows would all be stale.  Returns whether
        it was written."""
        bseq = self.last_bseq
        lead = self.lead
        if bseq != newest and bseq + int(lead[0]) + S.AHEAD - 1 <= newest:
            self.st[shm.S_CMDS_SKIPPED] += 1
            return False
        if self.arm_pending:
            # the ARM goes right before this command, which then sets the correction where the
            # board's trip fade has it (the ARM's own zero never reaches a period: both frames
            # arrive together; a lockstep bench waits for the command, not the ARM); no other
            # ARM until REARM_NS of wall time passed: the samples already made (a backlog, the
            # wire) still show the board tripped
            self.drv.arm()
            self.arm_pending = False
            self.rearm_at = time.monotonic_ns() + self.REARM_NS
            self.st[shm.S_REARMS] += 1
        self.drv.write(self.out, self.ahead, self.rot, lead, seq=bseq)
        return True

    def telemetry(self, flags: int, t_wake: int, t0: int, t1: int, t2: int) -> None:
        """Timing of this sample and one telemetry record (every ``decimation``-th) into the
        shared ring; the three histograms (one jitted call).  Wake latency: the time from the
        sample's expected arrival (its board timestamp on the host clock, by the earliest
        arrival seen) to the wake-up that found it; a *deadline miss*: its command written (or
        found stale) after the next sample was due -- a statistic, not a fault (the board
        bridges it); not counted where there is no deadline (lockstep)."""
        st = self.st
        sample = self.sample
        tb = int(sample[S.T] * 1e9)
        off = t_wake - tb
        if self.anchor is None or off < self.anchor:
            self.anchor = off
        expected = self.anchor + tb
        wake_ns = t_wake - expected
        if self.deadlines and t2 > expected + self.period_ns:
            st[shm.S_DEADLINE_MISSES] += 1
            flags |= shm.F_DEADLINE_MISS
        tick = self.tick
        if tick % self.decim == 0:
            sc0, sc1, sc2, sc3 = self.status_cols
            tc0, tc1, tc2 = self.tach_cols
            _post_tick(self.ring_data, self.w, sample, self.out, self.bank.status,
                       self.bank.tach_status, self.hc, self.hs, tick, float(wake_ns),
                       float(t1 - t0), float(t2 - t_wake), float(flags), float(t_wake),
                       sc0, sc1, sc2, sc3, tc0, tc1, tc2)
            self.w += 1
            self.ring_hdr[shm.T_WRITE] = self.w
        else:
            hc, hs = self.hc, self.hs
            timing.hist_add(hc[0], hs[0], float(wake_ns))
            timing.hist_add(hc[1], hs[1], float(t1 - t0))
            timing.hist_add(hc[2], hs[2], float(t2 - t_wake))
        self.tick = tick + 1
        st[shm.S_TICKS] = self.tick
        st[shm.S_HEARTBEAT_NS] = t2

    def link_check(self) -> None:
        """About once a second: the driver's link counts into the status block, and the link
        quality judged on what the board and the wire report -- samples that never arrived and
        bad frames -- never on this loop's own lateness (samples that came late arrived, and
        the board bridged their periods).  A degraded link holds the bank for a second."""
        st = self.st
        self.next_health = self.tick + self.fs_ticks
        link = self.link
        self.drv.link_counts(link)
        fin, fbad = int(link[0]), int(link[1])
        st[shm.S_FRAMES_IN] = fin
        st[shm.S_FRAMES_BAD] = fbad
        st[shm.S_DRV_SEQ_GAPS] = link[2]
        gaps = int(st[shm.S_SEQ_GAPS])
        d_gaps = gaps - self.gaps_prev
        self.gaps_prev = gaps
        d_in = fin - self.in_prev
        d_bad = fbad - self.bad_prev
        self.in_prev, self.bad_prev = fin, fbad
        rate = d_bad / max(1, d_in + d_bad)
        if d_gaps > self.max_gaps or (d_bad > 0 and rate > self.max_bad_rate):
            self.hold_until = self.tick + self.fs_ticks
            st[shm.S_LINK_HOLDS] += 1
            st[shm.S_SAFE] = 1
        elif self.hold_until <= self.tick:
            st[shm.S_SAFE] = 0

    NOT_RT_OFF = 0.05     # board seconds per host second further than this from 1 ...
    NOT_RT_CHECKS = 1     # ... over one second of host time (no crystal is 5 % off)

    def _judge_clock(self) -> None:
        """``loop.deadlines: auto`` over a real link: a board whose clock runs slower than the
        host's, or faster (by more than 5 %), while the loop waited for every one of its samples (no
        backlog drained, none lost, no silence) over a second of host time, is not a real-time board but a
        lockstep bench (it makes the next sample when the PC has answered: ~0.9x real time
        over CAN beside busy cores, ~1.1x on a quiet host): it has no deadline.  The deadline count stops and restarts from zero,
        and ``S_DEADLINES_ON`` goes to 0 (the summary and status say so; the supervisor stops
        logging misses).  A real-time board cannot do this: its samples come at its own pace,
        and a loop slower than them builds a backlog (then loses samples)."""
        st = self.st
        tb = float(self.sample[S.T])
        th = time.monotonic_ns()
        self.next_clock_ns = th + 1_000_000_000
        nb = int(st[shm.S_BACKLOGS])
        ng = int(st[shm.S_SEQ_GAPS]) + int(st[shm.S_TIMEOUT_TICKS])
        prev = self.rt_prev
        self.rt_prev = (tb, th, nb, ng)
        if prev is None:
            return
        dh = (th - prev[1]) * 1e-9
        db = tb - prev[0]
        # a second with a backlog, a lost sample or a silence (a board that died or restarted)
        # says nothing about the board's clock
        off = (dh > 0.0 and abs(db - dh) > self.NOT_RT_OFF * dh
               and nb == prev[2] and ng == prev[3])
        self.not_rt = self.not_rt + 1 if off else 0
        if self.not_rt >= self.NOT_RT_CHECKS:
            self.deadlines = False
            self.deadlines_auto = False
            st[shm.S_DEADLINES_ON] = 0
            st[shm.S_DEADLINE_MISSES] = 0

    # --- the loop ----------------------------------------------------------------------------
    def run(self) -> None:
        st = self.st
        mono = time.monotonic_ns
        block = self.block
        self.start_ns = mono()
        st[shm.S_START_NS] = self.start_ns
        st[shm.S_STATE] = LS_TICKING
        st[shm.S_DEADLINES_ON] = 1 if self.deadlines else 0
        while st[shm.S_STOP] == 0:
            n = self.drain()
            if n == 0:
                self.silence()
                continue
            t_wake = mono()
            newest = int(block[n - 1, S.SEQ])
            newp = self.parameters()
            for i in range(n):
                t0 = mono()
                flags = self.update(block[i])
                if newp and i == 0:
                    flags |= shm.F_PARAM_NEW
                t1 = mono()
                self.write(newest)
                t2 = mono()
                self.telemetry(flags, t_wake, t0, t1, t2)
            if newp:
                self.params.ack()
            if self.tick >= self.next_health:
                self.link_check()
            if self.deadlines_auto and t_wake >= self.next_clock_ns:
                self._judge_clock()
        self.stop()

    def stop(self) -> None:
        """Outputs to zero, disarm, close (not RT)."""
        st = self.st
        st[shm.S_STATE] = LS_STOPPING
        try:
            self.drv.write(self.zero)
        except Exception:
            pass
        try:
            self.drv.link_counts(self.link)
            st[shm.S_FRAMES_IN] = self.link[0]
            st[shm.S_FRAMES_BAD] = self.link[1]
            st[shm.S_DRV_SEQ_GAPS] = self.link[2]
            self.drv.close()
        except Exception:
            pass
        st[shm.S_STATE] = LS_STOPPED

