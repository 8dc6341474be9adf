"""Run a command on a pseudo-terminal, as a person at a terminal would (progress tests)."""

from __future__ import annotations

import os
import pty
import select
import subprocess
import time


def run_on_pty(cmd: list[str], timeout: float, env: dict | None = None,
               cwd: str | None = None, columns: int = 100) -> tuple[int, str]:
    """Run ``cmd`` with stdin, stdout and stderr on one new pty; return (exit status, all it
    wrote, decoded).  Killed (and the test fails on the status) after ``timeout`` s."""
    master, slave = pty.openpty()
    try:
        import fcntl
        import struct
        import termios
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, columns, 0, 0))
    except OSError:
        pass
    env = dict(os.environ if env is None else env, COLUMNS=str(columns), TERM="xterm")
    proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=env, cwd=cwd,
                            close_fds=True, start_new_session=True)
    os.close(slave)
    out = bytearray()
    end = time.monotonic() + timeout
    try:
        while True:
            left = end - time.monotonic()
            if left <= 0:
                proc.kill()
                break
            r, _, _ = select.select([master], [], [], min(0.2, left))
            if r:
                try:
                    chunk = os.read(master, 65536)
                except OSError:          # EIO: every writer closed the pty
                    chunk = b""
                if not chunk:
                    if proc.poll() is not None:
                        break
                    continue
                out += chunk
            elif proc.poll() is not None:
                # drain what is left
                try:
                    while select.select([master], [], [], 0.05)[0]:
                        chunk = os.read(master, 65536)
                        if not chunk:
                            break
                        out += chunk
                except OSError:
                    pass
                break
        rc = proc.wait(10)
    finally:
        os.close(master)
    return rc, out.decode("utf-8", "replace")
