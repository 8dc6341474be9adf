"""Test helpers shared by the wire-protocol and board-watchdog tests (tests/unit/drivers/):
a sample and its frame, the hypothesis strategies of corrections, rot, look-ahead values and
leads, the 1x correction sinus(m) and the armed or fed board watchdogs the tests start from."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import strategies as st

from drivers import protocol as P
from drivers import sample as S


corr = st.floats(-P.COMMAND_VOLT_LIMIT, P.COMMAND_VOLT_LIMIT, allow_nan=False, width=32)
rots = st.one_of(st.just(math.nan), st.floats(-1.0, 1.0, width=32))
ROT_200HZ = math.cos(2 * math.pi * 200 / 2000)     # 12,000 rpm at 2 kHz


def make_sample(seq=1, t=0.5, sensors=(0.1, -0.2, 0.3, -0.4), control=(1.0, -1.0, 0.5, -0.5),
                tach=5.0, age=1e-3, edges=3, flags=1):
    s = S.new_sample()
    s[S.SEQ] = seq
    s[S.T] = t
    s[S.SENSOR:S.SENSOR + 4] = sensors
    s[S.CONTROL:S.CONTROL + 4] = control
    s[S.TACH] = tach
    s[S.TACH_EDGE_AGE] = age
    s[S.TACH_EDGES] = edges
    s[S.FLAGS] = flags
    return s


def frame(s) -> bytes:
    b = bytearray(P.SAMPLE_FRAME_LEN)
    P.encode_sample_into(b, s)
    return bytes(b)


# look-ahead values: anything, including NaN / inf (-> no prediction) and beyond +-10 V (clamped)
ahead_v = st.one_of(st.just(math.nan), st.just(math.inf), st.just(-math.inf),
                    st.floats(-10.0, 10.0), st.floats(-1e6, 1e6, allow_nan=False),
                    st.integers(-20000, 20000).map(lambda r: r * 0.0005))

leads = st.one_of(st.sampled_from([1, 2, 37, P.MAX_LEAD]), st.integers(1, P.MAX_LEAD))


def armed_wd(timeout_us=5000):
    wd = P.BoardWatchdog()
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, timeout_us, now=0.0, seq=0)
    return wd


def sinus(m, amp=(0.96, 0.96, 0.5, 0.5), ph=(0.0, 1.5707963, 0.3, 1.9), f=200.0, fs=2000.0):
    """The 1x correction per axis for the period starting at sample m (a closed form)."""
    return np.array([a * math.cos(2 * math.pi * f * m / fs + p) for a, p in zip(amp, ph)])


def fed_wd(s, rot, fade_s=0.02, timeout_us=60000, fs=2000.0, now=None):
    """An armed board whose newest command answers sample s with the true corr and the true
    predictions (passed as floats, so no wire rounding) and the given rot."""
    wd = P.BoardWatchdog(fade_s=fade_s, fs=fs)
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, timeout_us, now=0.0, seq=0)
    ahead = np.array([sinus(s + 1 + j) for j in range(S.AHEAD)])
    wd.command(*sinus(s), 0, 0, now=s / fs if now is None else now, seq=s, ahead=ahead, rot=rot)
    return wd
