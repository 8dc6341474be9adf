"""The board in the loop with the daemon's bank as a *late PC*, in one process (no transport,
no wall clock): the board owns time, one period per :meth:`hil_sim.board.Board.tick`, and the
PC answers the way a loaded hard loop does.  Now and then it stalls for 1..``max_stall``
periods and then works through the whole backlog in one burst, every sample once and in
order; the samples that the board has passed by more than the horizon get no answer
(daemon/hardloop.py does the same).  A stall past the board's watchdog trips it; the PC then
re-arms it (an ARM frame, then the command).  Each answer goes back as a CAN FD command frame
with the bank's predictions, ``rot`` and ``lead``, through the decoder the caller gives.

Used by the firmware closed-loop conformance test (the Python and the C board alike) and by
the mass-shed figures with a late PC (bench/_late_pc.py), so that an algorithm is measured
offline under the lateness the daemon meets in real time.  The bank comes set up by the
caller (bench/_late_pc.py ``daemon_bank``: as the daemon builds it).

Not RT-safe (allocates per period); a test and bench harness.
"""

from __future__ import annotations

import math
import random
from typing import Callable

import numpy as np

from drivers import protocol as P
from drivers import sample as S

#: ``on_period(k, sample)`` after the board's period ``k`` (the sample it just made, a view):
#: record, change the plant or the settings; a positive return makes the PC stall that many
#: periods from now (an extra stall, beside the random ones).
OnPeriod = Callable[[int, np.ndarray], "int | None"]


def run(board, bank, horizon: int, decode, periods: int, *, rng: random.Random,
        p_stall: float = 0.03, max_stall: int = 12, on_period: OnPeriod | None = None) -> None:
    """Run ``periods`` board periods with ``bank`` (a :class:`lms_core.bank.Bank` set up as the
    daemon sets it, its horizon included) as the PC: after each period, with probability
    ``p_stall`` (``rng``) the PC stalls 1..``max_stall`` periods, else it steps the bank over
    the backlog and answers each sample still within ``horizon`` periods of the board.
    ``decode``: the board's command decoder (``drivers.protocol.decode_command_can`` or the C
    core's)."""
    if not 0.0 <= p_stall < 1.0:
        raise ValueError(f"p_stall={p_stall!r}; expected 0 <= p_stall < 1")
    if max_stall < 1:
        raise ValueError(f"max_stall={max_stall!r}; expected >= 1")
    buf = bytearray(P.COMMAND_FRAME_LEN)
    backlog: list[np.ndarray] = []
    stall, armed = 0, False

    def send(n: int, t: float) -> None:
        board.on_status(decode(memoryview(buf)[:n], board.rec), t)

    for k in range(periods):
        s = board.tick()
        backlog.append(s.copy())
        if on_period is not None:
            extra = on_period(k, s)
            if extra:
                stall = int(extra)
        if stall:
            stall -= 1
            continue
        if p_stall and rng.random() < p_stall:
            stall = rng.randint(1, max_stall)
            continue
        t = board.t + 0.2 / board.fs           # the answers land inside the running period
        if int(backlog[-1][S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED:
            armed = False                      # the daemon re-arms a tripped board
        for smp in backlog:
            bank.sample[:] = smp
            bank.step()
            seq = int(smp[S.SEQ])
            if seq < board.n - horizon:        # deep in the backlog: its periods are all past
                continue
            if not armed:
                armed = True
                send(P.encode_command_into(buf, seq, 0.0, 0.0, 0.0, 0.0, flags=P.CMD_ARM,
                                           sync=False), t)
            o = bank.out
            rot = float(bank.rot[0])
            send(P.encode_command_into(buf, seq, o[0], o[1], o[2], o[3], sync=False,
                                       ahead=bank.ahead, rot=rot if abs(rot) <= 1.0 else math.nan,
                                       lead=int(bank.lead[0])), t)
        backlog.clear()

