"""End to end with the firmware's C core as the board: ``amb-hil serve --board c`` on a pty,
``ambd --driver serial`` against it, in real time at 12,000 rpm (the harness of
tests/e2e/test_e2e_transports.py).

The bench's board logic is then firmware/core (the command stream parser, the prediction queue,
the continuation, the watchdog and the fade) through hil_sim/cboard.py.  Asserted: the LMS on 1x
reaches 20 dB within 4 s of being switched on, every sample frame decodes, the C board reports
itself (``"board": "c"``) and counted no bad command; SIGKILL of the daemon: the C board's
watchdog trips within its timeout (+ one tick + 1 ms) and the fade starts.
"""

from __future__ import annotations

import os
import signal
import time

import pytest
import test_e2e_transports as E
from bench._procs import ServeProc, alive

pytestmark = E.pytestmark


@pytest.mark.slow
def test_serial_daemon_against_the_c_board_converges_and_trips_when_killed(tmp_path, cpu_noise):
    link = str(tmp_path / "board")
    bench = ServeProc(tmp_path, "cbench", "serial", link=link, priority=E.BENCH_PRIO,
                      args=("--board", "c"))
    d = None
    try:
        bench.wait_ready()
        d = E.Daemon(tmp_path, "ambd", "serial", link=link, seconds=40.0)
        d.wait_ready()
        t_on, _ = d.poller.wait_for(lambda s: s["axes"]["1x"]["enabled"], 10, "1x enabled", d.proc)
        t20 = None
        end = time.monotonic() + E.CONVERGE_S + 4.0
        while time.monotonic() < end and t20 is None:
            time.sleep(0.1)
            t20 = E._first_20db(d.poller.obs, t_on, axes=("1x",))["1x"]
        st = d.poller.latest()
        assert t20 is not None and t20 <= E.CONVERGE_S, \
            f"1x did not reach 20 dB within {E.CONVERGE_S} s on the C board: {st['axes']['1x']}"
        loop_pid = d.loop_pid()
        d.poller.stop_evt.set()
        d.poller.join(5)
        os.kill(d.proc.pid, signal.SIGKILL)
        d.proc.wait(10)
        t_kill = time.monotonic()
        while alive(loop_pid) and time.monotonic() < t_kill + 5.0:
            time.sleep(0.001)
        time.sleep(0.3)
        summ = bench.stop()
        wd = summ["watchdog"]
        print(f"\nC board: 20 dB {t20:.2f} s after 1x on; commands {summ['commands']}; "
              f"periods {summ['periods']}; watchdog {wd}")
        assert summ["board"] == "c"
        assert summ["commands"]["valid"] > 1000 and summ["commands"]["bad"] == 0
        assert summ["periods"]["fresh"] > 1000
        assert wd["tripped"] and wd["trips"] >= 1 and wd["trip_fades"] >= 1 and wd["trip_delay_ms"]
        assert wd["timeout_ms"] <= wd["trip_delay_ms"][-1] <= wd["timeout_ms"] + 1000.0 / 2000 + 1.0
    finally:
        if d is not None:
            d.close()
        bench.stop()
