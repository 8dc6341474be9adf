"""The one board model (hil_sim/board.py): the board owns time, every sample it makes is kept
in its FIFO until sent, a late bench catches up and sends every sample, in order."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S
from hil_sim import board as B
from hil_sim import serve
from tests._fakes import FakePlant, ListLink


def _seqs(frames):
    out = np.zeros(S.SAMPLE_LEN)
    seqs = []
    for f in frames:
        assert P.decode_sample_frame(f, out) == P.OK
        seqs.append(int(out[S.SEQ]))
    return seqs


def test_fifo_order_capacity_and_overflow_drops_the_oldest():
    f = B.SampleFifo(4)
    s = S.new_sample()
    for k in range(1, 7):
        s[S.SEQ] = k
        assert f.push(s) == (k <= 4)
    assert len(f) == 4 and f.overflow == 2 and f.high_water == 4
    got = []
    while f.pop_into(s):
        got.append(int(s[S.SEQ]))
    assert got == [3, 4, 5, 6]
    assert not f.pop_into(s) and len(f) == 0
    with pytest.raises(ValueError, match="capacity 0"):
        B.SampleFifo(0)


def test_fifo_capacity_is_time():
    assert B.fifo_capacity(2000.0) == 2000
    assert B.fifo_capacity(10.0) == B.FIFO_MIN
    assert B.fifo_capacity(20000.0, 0.5) == 10000


def test_board_ticks_number_every_sample_and_queue_it():
    b = B.Board(FakePlant(), 2000.0)
    for _ in range(10):
        b.tick()
    assert b.n == 10 and len(b.fifo) == 10
    s = S.new_sample()
    seqs = []
    while b.fifo.pop_into(s):
        seqs.append(int(s[S.SEQ]))
        assert s[S.T] == pytest.approx(seqs[-1] / 2000.0)
    assert seqs == list(range(1, 11))


def test_late_bench_catches_up_and_sends_every_sample_in_order():
    """The bench process itself stalls 30 ms (60 periods): it then ticks every missed period at
    its own instant and sends every sample -- no gap, nothing skipped -- and reports the
    lateness."""
    link = ListLink()
    link.stall_at = 50
    link.stall_s = 0.030
    board = B.Board(FakePlant(), 2000.0)
    bench = serve.Bench(board, link, seconds=0.25)
    bench.run()
    seqs = _seqs(link.frames)
    assert seqs == list(range(1, board.n + 1))
    assert board.n >= 0.25 * 2000
    summ = bench.summary()
    assert summ["bench_late"]["max_ms"] >= 25.0
    assert summ["bench_late"]["periods_caught_up"] >= 50
    assert summ["samples"]["sent"] == board.n and summ["samples"]["fifo_overflow"] == 0


def test_a_link_that_does_not_take_frames_leaves_them_in_the_fifo():
    """A full pty (the PC not reading): samples wait in the board's FIFO, in order, and go out
    when the link takes them again."""
    link = ListLink()
    board = B.Board(FakePlant(), 2000.0)
    board.last_cmd_at = time.monotonic()         # a PC is on the link (it just sent a command)
    bench = serve.Bench(board, link)
    for _ in range(5):
        board.tick()
    bench._flush()
    link.open = False
    for _ in range(7):
        board.tick()
    bench._flush()
    assert len(link.frames) == 5 and len(board.fifo) == 7
    link.open = True
    bench._flush()
    assert _seqs(link.frames) == list(range(1, 13)) and len(board.fifo) == 0


def test_nobody_listening_drops_what_the_link_cannot_take():
    """No PC on the link (no command for LISTEN_S): a full link loses the frames, as a wire
    nobody reads does, instead of keeping a second of stale samples for a PC that connects
    later; once commands come, samples queue again."""
    link = ListLink()
    board = B.Board(FakePlant(), 2000.0)
    bench = serve.Bench(board, link)
    link.open = False
    for _ in range(9):
        board.tick()
    bench._flush()
    assert len(board.fifo) == 0 and board.unheard == 9
    board.last_cmd_at = time.monotonic()
    for _ in range(3):
        board.tick()
    bench._flush()
    assert len(board.fifo) == 3 and board.unheard == 9
    link.open = True
    bench._flush()
    assert _seqs(link.frames) == [10, 11, 12]
