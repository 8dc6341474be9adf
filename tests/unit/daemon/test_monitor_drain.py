"""The monitor's drain (``daemon/monitor.py`` ``Monitor.drain``): a record becomes the one
``status`` shows only after every sink (the recorder) has its block, so a client that saw a
board time in ``status`` and stops the recording next finds that time's row in it.  (Published
before the sinks, a loaded supervisor's large block went to a recording the client had already
stopped: the real-time mass-shed runs lost the 1-2 s after the shed from their records.)"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from daemon import shm
from daemon.monitor import Monitor


class _Ring:
    """Hands out ``blocks`` one per read (then nothing), as ``shm.TelemetryRing.read``."""

    def __init__(self, blocks):
        self.blocks = list(blocks)

    def read(self, out):
        if not self.blocks:
            return 0, 0
        b = self.blocks.pop(0)
        out[:len(b)] = b
        return len(b), 0


def _block(first: int, n: int) -> np.ndarray:
    blk = np.zeros((n, shm.REC_LEN))
    blk[:, shm.R_TICK] = np.arange(first, first + n)
    blk[:, shm.R_T] = blk[:, shm.R_TICK] * 5e-4
    return blk


def test_status_shows_a_record_only_once_the_sinks_hold_it():
    cfg = SimpleNamespace(telemetry=SimpleNamespace(ring_records=64), fs=2000.0)
    life = SimpleNamespace(ring=_Ring([_block(0, 64), _block(64, 64), _block(128, 10)]))
    m = Monitor(SimpleNamespace(cfg=cfg), life)
    fed: list[int] = []
    seen_in_sink: list[float | None] = []

    def recorder(blk):
        # what a status call answering now would show, while this block is being recorded
        rec = m.record()
        seen_in_sink.append(None if rec is None else float(rec[shm.R_TICK]))
        fed.extend(int(x) for x in blk[:, shm.R_TICK])

    m.connect(sinks=(recorder,), after_drain=lambda: None)
    assert m.drain() == 138
    assert fed == list(range(138))
    # during each block's sink call, status still showed the previous block's last record
    assert seen_in_sink == [None, 63.0, 127.0]
    assert m.record()[shm.R_TICK] == 137 and m.record()[shm.R_T] == 137 * 5e-4
