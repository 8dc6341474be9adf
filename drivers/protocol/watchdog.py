"""The board's end of the arm/watchdog contract, its prediction queue and the continuation.

Owns :class:`BoardWatchdog`, the reference model of docs/protocol.md, "The board watchdog" and
"Look-ahead", shared by the sim driver and the HIL bench's Python board (the firmware's
``amb_board.c`` is the same state machine, checked call for call by tests/unit/firmware/test_firmware_sequences.py).
Pure Python on preallocated lists: RT-safe after construction.  Imports ``drivers.sample``
and ``drivers.protocol.layout``.
"""

from __future__ import annotations

import math

from drivers import sample as S

from .layout import (CMD_AHEAD, CMD_ARM, CMD_CORR, CMD_DISARM, CMD_FLAGS, CMD_LEAD, CMD_ROT,
                     CMD_SEQ, CMD_WD_US, COMMAND_VOLT_LIMIT, MAX_LEAD, QLEN, ROT_LIMIT,
                     TRIP_FADE_DEFAULT_S, WATCHDOG_DEFAULT_S)

_AHEAD = S.AHEAD
_NAX = S.N_AXES
_M32 = 0xFFFFFFFF
_QMASK = QLEN - 1
_FRESH, _BRIDGED, _UNBRIDGED = 1, 2, 3          # how an armed period was served (0: not counted)


def watchdog_fade_periods(default_timeout_s: float, fade_s: float, fs: float) -> int:
    """A board watchdog's set-up arguments checked (``ValueError`` naming the value and what was
    expected), and its trip fade's length in periods, ``round(fade_s * fs)`` (0: cut at once).
    For :class:`BoardWatchdog` and the C core's (``hil_sim.cboard.CWatchdog``).  Not RT-safe."""
    if not (default_timeout_s > 0.0 and math.isfinite(default_timeout_s)):
        raise ValueError(f"watchdog default timeout {default_timeout_s!r} s: expected > 0")
    if not (fade_s >= 0.0 and math.isfinite(fade_s)):
        raise ValueError(f"watchdog trip fade {fade_s!r} s: expected >= 0 (0 = cut at once)")
    if not (fs > 0.0 and math.isfinite(fs)):
        raise ValueError(f"watchdog sample rate fs={fs!r} Hz: expected > 0")
    return int(round(float(fade_s) * float(fs)))


class BoardWatchdog:
    """The board's end of the arm/watchdog contract, its prediction queue and the continuation
    where the queue is empty (docs/protocol.md, "The board watchdog" and "Look-ahead").

    Outputs are zero unless armed (or fading out after a trip, below).  A valid command with
    ``CMD_ARM`` arms (or re-arms, clearing TRIPPED) with the timeout it carries (``wd_us``,
    0 = :data:`WATCHDOG_DEFAULT_S`, 50 ms); ``CMD_DISARM`` disarms and zeroes the outputs at
    once.  ARM and DISARM both empty the prediction queue.  While armed, every valid command
    feeds the watchdog; when none arrives for longer than the timeout, :meth:`check` trips it:
    ARMED cleared and TRIPPED set at once, until an explicit re-arm.  Times are in seconds on
    the board's clock.

    Prediction queue: :data:`QLEN` (256) entries keyed by the absolute sample index (mod 2**32;
    each entry stores its index, so a slot left from 256 periods ago is recognised as stale),
    four axes each, NaN = no value.  A valid armed command answering sample ``s`` with lead
    ``L`` files its row ``j`` under index ``s + L + j`` (j = 0..3); a NaN element leaves that
    entry as it is, a value overwrites what an earlier command filed there (the newest command
    received wins).  Only indices from the period evaluated last to QLEN periods after it are
    filed (a stale command's rows for past periods must not evict predictions still to come).

    :meth:`output_for` ``(n)``: the correction over the period that starts at sample ``n``,
    per axis:

    (a) the newest command answers ``n`` (or its ``seq`` is ahead of ``n`` or unknown): its
        ``corr`` (the period is *fresh*);
    (b) else the queue holds a value for ``n``: that value (*bridged*: a prediction);
    (c) else the continuation of the 1x sinusoid from the last two values this axis applied
        (before any fade ramp): ``v(n) = 2 rot v(n-1) - v(n-2)``, clamped to +-10 V, with the
        newest command's ``rot``; ``rot`` NaN: hold ``v(n-1)`` (*unbridged*).

    An armed period is fresh, bridged (every axis from the queue) or unbridged (any axis on the
    continuation); :meth:`flags` reports ``FLAG_BRIDGED`` / ``FLAG_UNBRIDGED`` for the period
    last evaluated, and every period of a trip fade is unbridged.  Zero outputs by rule
    (disarmed, or tripped once the fade is over) set neither bit.

    Trip fade: on a trip the outputs do not drop to zero at once; they follow the rule above
    (with no new commands: the queue, then the continuation) multiplied by a linear ramp over
    ``fade_n = round(fade_s * fs)`` periods (period k = 1, 2, ... of the fade gets
    ``(fade_n - k) / fade_n``, so period ``fade_n`` and everything after it is exactly zero).
    ``fade_s = 0``: zero at once.  A command without ARM does not bring the outputs back; an
    ARM ends the fade (outputs = its corr; an ARM whose ``rot`` is NaN keeps the ``rot`` the
    board had), and the continuation, where a later period needs it, goes on from the level
    the fade had reached (the history it extrapolates is scaled by
    that period's fade gain, ``(fade_n - k) / fade_n``), not from the full correction the fade
    started from; a DISARM zeroes at once.

    Call :meth:`output_for` once per period of the board's sample clock (``n`` + 1 each call).
    A call for the same ``n`` again re-evaluates that period (a real board does on a command
    that arrives inside it) without advancing the continuation, the fade or the counters; a
    jump of ``n`` steps through the periods in between (each a full period: counters, fade),
    at most :data:`EXTRAP_MAX_STEPS`; a longer jump, or ``n`` going backwards, restarts there
    (the last two applied values taken as the two before ``n``).

    Counters (armed periods): ``periods_fresh``, ``periods_bridged``, ``periods_unbridged``,
    ``extrapolated`` (unbridged periods continued with a known ``rot``), ``late_periods``
    (= bridged + unbridged), ``trips``, ``trip_fades`` (trips that started a fade).  Kept as
    aliases for older callers: ``lookahead_used`` (= ``periods_bridged``) and
    ``lookahead_exhausted`` (= ``periods_unbridged``).

    ``out`` (a list of 4) is the correction being applied: set to ``corr`` by a command, to the
    chosen value by :meth:`output_for`, to zero by a disarm (and by a trip with ``fade_s = 0``).
    Not RT-safe to construct; every method RT-safe (no allocation beyond CPython's transient
    floats).
    """

    EXTRAP_MAX_STEPS = 1 << 16     # a longer jump of n in one call restarts the continuation

    def __init__(self, default_timeout_s: float = WATCHDOG_DEFAULT_S,
                 fade_s: float = TRIP_FADE_DEFAULT_S, fs: float = 2000.0):
        self.fade_n = watchdog_fade_periods(default_timeout_s, fade_s, fs)   # 0: cut
        self.default_timeout_s = default_timeout_s
        self.timeout_s = default_timeout_s
        self.fade_s = float(fade_s)
        self.fs = float(fs)
        self.armed = False
        self.tripped = False
        self.last_feed = 0.0
        self.trips = 0
        self.trip_fades = 0
        self.trip_time = math.nan
        self.out = [0.0, 0.0, 0.0, 0.0]       # the correction volts actually applied
        self.corr = [0.0, 0.0, 0.0, 0.0]      # the newest valid command's corr
        self.rot = math.nan                   # ... and its rot, NaN = unknown
        self.cmd_seq = -1                     # ... and the sample it answers (-1: unknown)
        self.lead = 1                         # ... and its lead (0: invalid, rows dropped)
        self._qkey = [-1] * QLEN              # the queue: index held by each slot (-1: none)
        self._qval = [math.nan] * (QLEN * _NAX)   # ... and its values [slot * 4 + axis]
        self._n = -1                          # the period output_for evaluated last (-1: none)
        self._v = [0.0, 0.0, 0.0, 0.0]        # v(_n): applied over it, before the fade ramp
        self._v1 = [0.0, 0.0, 0.0, 0.0]       # v(_n - 1)
        self._v2 = [0.0, 0.0, 0.0, 0.0]       # v(_n - 2)
        self._cls = 0                         # how period _n was counted (_FRESH, ...; 0: not)
        self._ext = False                     # ... and whether it counted in extrapolated
        self._pflags = 0                      # FLAG_BRIDGED / FLAG_UNBRIDGED of period _n
        self._fade_k = 0                      # periods of the fade done
        self.fading = False
        self.periods_fresh = 0
        self.periods_bridged = 0
        self.periods_unbridged = 0
        self.extrapolated = 0

    # the counters older callers read
    @property
    def late_periods(self) -> int:
        return self.periods_bridged + self.periods_unbridged

    @property
    def lookahead_used(self) -> int:
        return self.periods_bridged

    @property
    def lookahead_exhausted(self) -> int:
        return self.periods_unbridged

    def _take(self, c0: float, c1: float, c2: float, c3: float, flags: int, wd_us: int,
              now: float, seq: int, rot, lead) -> bool:
        """The command's effect except its rows; True when they are to be filed."""
        if flags & CMD_DISARM:
            self.armed = False
            self.tripped = False
            self.fading = False
            self._zero()
            self._clear_queue()
            self._pflags = 0
            return False
        if flags & CMD_ARM:
            if self.fading:
                # re-armed mid-fade: the continuation goes on from the level the fade reached
                # (its history scaled by the fade gain), not from the full correction the fade
                # started from -- a late first command would step the rotor back up to it
                g = (self.fade_n - self._fade_k) / self.fade_n
                for h in (self._v, self._v1, self._v2):
                    h[0] *= g
                    h[1] *= g
                    h[2] *= g
                    h[3] *= g
            self.armed = True
            self.tripped = False
            self.fading = False
            self.timeout_s = wd_us * 1e-6 if wd_us else self.default_timeout_s
            self._clear_queue()
            self._pflags = 0
        if not self.armed:
            return False
        self.last_feed = now
        o = self.out
        c = self.corr
        c[0] = o[0] = c0
        c[1] = o[1] = c1
        c[2] = o[2] = c2
        c[3] = o[3] = c3
        self.cmd_seq = int(seq) & _M32 if seq >= 0 else -1
        r = float(rot)
        if -ROT_LIMIT <= r <= ROT_LIMIT:
            self.rot = r
        elif not flags & CMD_ARM:
            self.rot = math.nan
        # (an ARM without a rot -- Driver.arm(): zero, NaN -- leaves the rot as it was: landing
        # in a period of its own, before the PC's command, a re-arm mid-fade would hold the
        # faded value, and the continuation after it ran out of phase: 0.87 V over CAN)
        ld = lead
        self.lead = int(ld) if 1 <= ld <= MAX_LEAD and ld == int(ld) else 0
        return self.cmd_seq >= 0 and self.lead > 0

    def command(self, c0: float, c1: float, c2: float, c3: float, flags: int, wd_us: int,
                now: float, seq: int = -1, ahead=None, rot=math.nan, lead=1) -> None:
        """Apply one valid command frame received at ``now`` (board seconds).

        ``seq``: the sample it answers (-1 = unknown: its corr applies whatever the period, and
        its rows cannot be filed); ``ahead``: its 16 look-ahead volts (a flat row-major sequence,
        or float64[AHEAD, N_AXES]), NaN = no prediction, None = none at all (a version-1
        command); ``rot``: cos(2 pi f_rot / fs), NaN = unknown (a value that is not finite or
        outside [-1, 1] is taken as unknown); ``lead``: row j predicts the period starting at
        ``seq + lead + j`` (1 .. MAX_LEAD; anything else: the rows are dropped).  RT-safe."""
        if not self._take(c0, c1, c2, c3, flags, wd_us, now, seq, rot, lead) or ahead is None:
            return
        if getattr(ahead, "ndim", 1) == 2:
            for j in range(_AHEAD):
                slot = self._slot(self.cmd_seq + self.lead + j)
                if slot >= 0:
                    q = self._qval
                    b = slot * _NAX
                    for k in range(_NAX):
                        x = float(ahead[j, k])
                        if x == x:
                            q[b + k] = x
        else:
            self._file(ahead, 0)

    def command_rec(self, rec, now: float) -> None:
        """:meth:`command` from a decoded command record (float64[COMMAND_REC_LEN]).  RT-safe."""
        if self._take(rec[CMD_CORR], rec[CMD_CORR + 1], rec[CMD_CORR + 2], rec[CMD_CORR + 3],
                      int(rec[CMD_FLAGS]), int(rec[CMD_WD_US]), now, int(rec[CMD_SEQ]),
                      rec[CMD_ROT], rec[CMD_LEAD]):
            self._file(rec, CMD_AHEAD)

    def _file(self, src, off: int) -> None:
        """File the 16 row-major look-ahead values ``src[off:off + 16]`` of the command just
        taken into the queue."""
        q = self._qval
        for j in range(_AHEAD):
            slot = self._slot(self.cmd_seq + self.lead + j)
            if slot < 0:
                continue
            b = slot * _NAX
            i = off + j * _NAX
            for k in range(_NAX):
                x = float(src[i + k])
                if x == x:
                    q[b + k] = x

    def _slot(self, index: int) -> int:
        """The queue slot for sample ``index`` (claimed for it, emptied if it held another
        index), or -1 when the index is before the period evaluated last (``_n``; on a board the
        running one) or more than QLEN after it.  (``_n + QLEN`` shares ``_n``'s slot: the
        models evaluate a period before its command can arrive, so ``_n`` is over by then, and
        a board's command answers a sample at most ``_n``, so its rows end at ``_n + 255``.)"""
        key = index & _M32
        if self._n >= 0 and ((key - self._n) & _M32) > QLEN:
            return -1
        slot = key & _QMASK
        if self._qkey[slot] != key:
            self._qkey[slot] = key
            q = self._qval
            b = slot * _NAX
            q[b] = q[b + 1] = q[b + 2] = q[b + 3] = math.nan
        return slot

    def _clear_queue(self) -> None:
        k = self._qkey
        for i in range(QLEN):
            k[i] = -1

    def queued(self, n: int, axis: int) -> float:
        """The queue's value for the period starting at sample ``n`` on ``axis`` (NaN: none).
        For tests and diagnostics.  RT-safe."""
        key = int(n) & _M32
        slot = key & _QMASK
        if self._qkey[slot] != key:
            return math.nan
        return self._qval[slot * _NAX + axis]

    def output_for(self, n: int) -> list:
        """The correction to apply over the period that starts at sample ``n`` (the newest
        sample the board sent), written into and returned as :attr:`out` (zero unless armed or
        fading).  Call once per period, after :meth:`check`.  RT-safe."""
        n = int(n)
        last = self._n
        if n == last:
            self._period(n, False)
        else:
            if last >= 0 and 1 < n - last <= self.EXTRAP_MAX_STEPS:
                for m in range(last + 1, n):     # periods the caller skipped: stepped through
                    self._period(m, True)
            self._period(n, True)
        return self.out

    def _period(self, n: int, advance: bool) -> None:
        """Evaluate period ``n``: a new one (``advance``: the history moves on, the fade
        advances, the counters count it) or ``_n`` again."""
        if advance:
            self._v2, self._v1, self._v = self._v1, self._v, self._v2
            self._n = n
            self._cls = 0
            self._ext = False
        elif self._cls:                          # re-evaluation: undo the period's count
            self._count(self._cls, self._ext, -1)
            self._cls = 0
            self._ext = False
        v = self._v
        o = self.out
        armed = self.armed
        if not armed and not self.fading:
            v[0] = v[1] = v[2] = v[3] = 0.0
            o[0] = o[1] = o[2] = o[3] = 0.0
            self._pflags = 0
            return
        s = self.cmd_seq
        key = n & _M32
        d = (key - s) & _M32 if s >= 0 else 0
        ext = False
        if d == 0 or d >= 0x80000000:            # answered (or the command is ahead / unknown)
            c = self.corr
            v[0], v[1], v[2], v[3] = c[0], c[1], c[2], c[3]
            cls = _FRESH
        else:
            slot = key & _QMASK
            hit = self._qkey[slot] == key
            b = slot * _NAX
            q = self._qval
            v1, v2 = self._v1, self._v2
            rot = self.rot
            cont = False
            for k in range(_NAX):
                x = q[b + k] if hit else math.nan
                if x != x:                       # nothing queued: the continuation
                    cont = True
                    if rot == rot:
                        x = 2.0 * rot * v1[k] - v2[k]
                        if x > COMMAND_VOLT_LIMIT:
                            x = COMMAND_VOLT_LIMIT
                        elif x < -COMMAND_VOLT_LIMIT:
                            x = -COMMAND_VOLT_LIMIT
                        ext = True
                    else:
                        x = v1[k]
                v[k] = x
            cls = _UNBRIDGED if cont else _BRIDGED
        o[0], o[1], o[2], o[3] = v[0], v[1], v[2], v[3]
        if armed:
            self._pflags = (0 if cls == _FRESH else
                            S.FLAG_BRIDGED if cls == _BRIDGED else S.FLAG_UNBRIDGED)
            ext = ext and cls == _UNBRIDGED
            self._count(cls, ext, 1)
            self._cls = cls
            self._ext = ext
            return
        # fading after a trip (no counters: the board is not armed)
        self._pflags = S.FLAG_UNBRIDGED
        if advance:
            self._fade_k += 1
        m = self.fade_n - self._fade_k
        if m <= 0:
            self.fading = False
            o[0] = o[1] = o[2] = o[3] = 0.0
        else:
            g = m / self.fade_n
            o[0] *= g
            o[1] *= g
            o[2] *= g
            o[3] *= g

    def _count(self, cls: int, ext: bool, k: int) -> None:
        if cls == _FRESH:
            self.periods_fresh += k
        elif cls == _BRIDGED:
            self.periods_bridged += k
        else:
            self.periods_unbridged += k
            if ext:
                self.extrapolated += k

    def check(self, now: float) -> bool:
        """Trip if armed and starved past the timeout; True when it tripped on this call.  The
        flags change at once; the outputs fade out over the next ``fade_n`` periods of
        :meth:`output_for` (or are zeroed now when ``fade_n`` is 0).  RT-safe."""
        if self.armed and now - self.last_feed > self.timeout_s:
            self.armed = False
            self.tripped = True
            self.trips += 1
            self.trip_time = now
            if self.fade_n > 0:
                self.fading = True
                self._fade_k = 0
                self.trip_fades += 1
            else:
                self._zero()
            return True
        return False

    def flags(self) -> int:
        """The sample flags the board sets: ARMED/TRIPPED now, and BRIDGED/UNBRIDGED for the
        period :meth:`output_for` evaluated last (the period that ends at the next sample).
        RT-safe."""
        return ((S.FLAG_WATCHDOG_ARMED if self.armed else 0)
                | (S.FLAG_WATCHDOG_TRIPPED if self.tripped else 0) | self._pflags)

    def _zero(self) -> None:
        o = self.out
        o[0] = o[1] = o[2] = o[3] = 0.0
