"""The PC's end of "the board owns time": a late reader takes the whole backlog in order
(``Driver.read_block``), a command names the sample it answers (``write(seq=)``), and the
daemon refuses to balance against a secondary path identified at another rate."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import drivers
from drivers import protocol as P
from drivers import sample as S

ROOT = Path(__file__).resolve().parents[2]


def _frame(seq):
    s = S.new_sample()
    s[S.SEQ] = seq
    s[S.T] = seq / 2000.0
    s[S.TACH_EDGE_AGE] = 1e-3
    b = bytearray(P.SAMPLE_FRAME_LEN)
    P.encode_sample_into(b, s)
    return bytes(b)


def _loop_serial():
    import serial
    port = serial.serial_for_url("loop://", timeout=0, do_not_open=True)
    return drivers.open_driver("serial", url="loop://", port=port), port


def test_read_block_takes_the_backlog_in_order_and_counts_only_what_never_came():
    drv, port = _loop_serial()
    block = S.new_block(8)
    try:
        for k in (1, 2, 3, 3, 5, 6):            # a duplicate, and 4 never sent
            port.write(_frame(k))
        n = drv.read_block(block, 0.05)
        assert n == 5
        np.testing.assert_array_equal(block[:n, S.SEQ], [1, 2, 3, 5, 6])
        h = drv.health()
        assert h["seq_gaps"] == 1 and h["duplicates"] == 1
        for k in range(7, 20):                  # more than the block holds: the rest waits
            port.write(_frame(k))
        assert drv.read_block(block, 0.05) == 8
        np.testing.assert_array_equal(block[:, S.SEQ], np.arange(7, 15))
        assert drv.read_block(block, 0.05) == 5
        np.testing.assert_array_equal(block[:5, S.SEQ], np.arange(15, 20))
        assert drv.read_block(block, 0.01) == 0  # nothing: a timeout, counted
        assert drv.health()["timeouts"] == 1
        counts = np.zeros(3, dtype=np.int64)
        drv.link_counts(counts)
        assert counts.tolist() == [h["frames_in"] + 13, 0, 1]
    finally:
        drv.close()


def test_a_command_names_the_sample_it_answers():
    """Working through a backlog, the loop answers an older sample than the newest it read;
    the frame must carry that sample's number (it carried the newest's, so the board applied
    an old correction to the newest period)."""
    drv, port = _loop_serial()
    sample = S.new_sample()
    try:
        for k in (10, 11, 12):
            port.write(_frame(k))
        assert drv.read_block(S.new_block(4), 0.05) == 3
        rec = np.zeros(P.COMMAND_REC_LEN)

        def sent():
            data = port.read(4096)
            out = []
            buf = bytearray(data)
            p = 0
            while p + P.COMMAND_FRAME_LEN <= len(buf):
                assert P.decode_command_frame(buf, rec, p) == P.OK
                out.append(int(rec[P.CMD_SEQ]))
                p += P.COMMAND_FRAME_LEN
            return out

        drv.write(np.full(4, 0.1), seq=11)
        drv.write(np.full(4, 0.1))             # default: the newest sample read
        assert sent() == [11, 12]
        del sample
    finally:
        drv.close()


def test_daemon_refuses_to_balance_with_a_path_identified_at_another_rate(tmp_path):
    """fs 10 kHz with only the shipped 2 kHz secondary-path table: enabling is refused with a
    message naming both rates and what to do (the balancer would adapt against the wrong phase
    and diverge: 1.0x and displacement_limit on every axis, seen before this check)."""
    cfg = tmp_path / "fs10k.yaml"
    cfg.write_text("fs: 10000\n")
    env = dict(os.environ, AMBD_CONFIG="")
    r = subprocess.run([sys.executable, "-c", "import sys, daemon.cli; sys.exit(daemon.cli.main())",
                        "--config", str(cfg), "--sim",
                        "--lockstep", "--no-control", "--seconds", "0.5", "--enable-at", "0.1",
                        "--summary-json", "--log-format", "json"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    log = [json.loads(line) for line in r.stderr.splitlines() if line.startswith("{")]
    failed = [e for e in log if e.get("event") == "enable_at_failed"]
    assert failed, r.stderr[-2000:]
    why = failed[0]["reason"]
    assert "2000 Hz" in why and "10000 Hz" in why and "identify" in why
    summary = json.loads(r.stdout)
    assert all(a["state"] == "idle" for a in summary["axes"].values()), summary["axes"]
