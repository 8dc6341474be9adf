"""Small stand-ins shared by the tests (not a test module)."""

from __future__ import annotations

import math

import numpy as np

from drivers import sample as S


class FakePlant:
    """Same contract as ``hil_sim.plant.Plant.step(u, sample)``: a 200 Hz sine plus 0.5 × u on
    every sensor, a tach pulse every 10 periods; logs every ``u`` it is stepped with."""

    def __init__(self, fs=2000.0, flags=0):
        self.fs = fs
        self.flags = flags        # the plant's own FLAGS bits (the board must keep them)
        self.n = 0
        self.u_log = []

    def step(self, u, sample):
        self.n += 1
        t = self.n / self.fs
        self.u_log.append(np.array(u))
        sample[S.SENSOR:S.SENSOR + 4] = 0.3 * math.sin(2 * math.pi * 200 * t) + 0.5 * u
        sample[S.CONTROL:S.CONTROL + 4] = 1.41 * sample[S.SENSOR:S.SENSOR + 4]
        sample[S.TACH] = 5.0 if (self.n % 10) == 0 else 0.0
        sample[S.TACH_EDGE_AGE] = (self.n % 10) / self.fs
        sample[S.TACH_EDGES] = self.n // 10
        sample[S.FLAGS] = self.flags


class ListLink:
    """A bench link that keeps every frame it is given (``frames``) and takes a frame only
    while ``open`` is True (a full pty: the rest waits in the board's FIFO)."""

    kind = "serial"

    def __init__(self):
        self.frames = []
        self.open = True
        self.polls = 0
        self.stall_at = None      # poll number at which to sleep ``stall_s`` (the bench is late)
        self.stall_s = 0.0
        self.frames_out = 0
        self.tx_dropped = 0

    def ready(self):
        return self.open

    def discard_pending(self):
        return False

    def send(self, data):
        self.frames.append(bytes(data))
        self.frames_out += 1
        return True

    def poll(self, timeout, board, t0):
        import time
        self.polls += 1
        if self.stall_at is not None and self.polls == self.stall_at:
            time.sleep(self.stall_s)
            return
        if timeout > 0:
            time.sleep(min(timeout, 0.0002))

    def describe(self):
        return "list"

    def publish(self):
        pass

    def close(self):
        pass
