"""The firmware's command parsers under AddressSanitizer + UndefinedBehaviorSanitizer, on
bench/fuzz_wire.py's structure-aware inputs (``make bench``: bench_fuzz), 100,000 per target, differentially against
drivers.protocol.

Targets: ``amb_decode_command_serial`` (a serial frame), ``amb_decode_command_can`` (a CAN FD
data field) and the stream parser (good and mutated frames and garbage, in pieces of 1..97
bytes, now and then a reset).  The inputs are fuzz_wire's (``good_command_frame`` and
``_mutate``: random bytes, bit flips, bursts, truncation, extension, resealed random values,
random headers).  ``firmware/build/fuzz_parser`` (``make -C firmware fuzz``: ``-fsanitize=
address,undefined -fno-sanitize-recover=all``, every input in an exact-size heap buffer) decodes
each; the test requires exit 0, no sanitizer report on stderr, and for every input the status and
the decoded record that drivers.protocol gives.  ``AMB_FIRMWARE_FUZZ_N`` sets the count.
"""

from __future__ import annotations

import os
import random
import struct
import subprocess

import numpy as np
import pytest

from bench import fuzz_wire as F
from drivers import protocol as P
from hil_sim import cboard as C

N = int(os.environ.get("AMB_FIRMWARE_FUZZ_N", "100000"))
SEED = 20261214
_REC = struct.Struct(f"<i{P.COMMAND_REC_LEN}d")


def _build() -> str:
    r = subprocess.run(["make", "-s", "-C", C.FIRMWARE_DIR, "fuzz"], capture_output=True, text=True)
    assert r.returncode == 0, f"make -C firmware fuzz failed: {r.stderr}{r.stdout}"
    return os.path.join(C.FIRMWARE_DIR, "build", "fuzz_parser")


def _record(kind: int, data: bytes) -> bytes:
    return struct.pack("<BI", kind, len(data)) + data


def _expect(st: int, rec) -> tuple:
    return (st, tuple(rec.tolist()) if st == P.OK else None)


def _inputs(target: str, rng: random.Random):
    """(input file bytes, the Python decoder's results in order, counts by mutation)."""
    out, expected, kinds = [], [], {}
    rec = np.zeros(P.COMMAND_REC_LEN)
    sentinel = np.full(P.COMMAND_REC_LEN, -777.0)
    parser = P.StreamParser("command", capacity=C.CStreamParser.capacity)
    for _ in range(N):
        if target == "serial":
            how, buf = F._mutate(rng, F.good_command_frame(rng, sync=True), 2, "command")
            rec[:] = sentinel
            st = P.decode_command_frame(bytes(buf), rec)
            out.append(_record(0, bytes(buf)))
            expected.append(_expect(st, rec))
        elif target == "can":
            frame = F.good_command_frame(rng, sync=False)
            pad = P.CAN_COMMAND_V1_DLEN if frame[0] == 1 else P.CAN_COMMAND_DLEN
            how, buf = F._mutate(rng, frame, 0, "command", pad_to=pad)
            rec[:] = sentinel
            st = P.decode_command_can(bytes(buf), rec)
            out.append(_record(1, bytes(buf)))
            expected.append(_expect(st, rec))
        else:
            if rng.random() < 0.002:
                how = "reset"
                parser.reset()
                out.append(_record(3, b""))
            else:
                if rng.random() < 0.45:
                    how, buf = "good", F.good_command_frame(rng, sync=True)
                    if rng.random() < 0.05:
                        buf = buf + buf
                else:
                    how, buf = F._mutate(rng, F.good_command_frame(rng, sync=True), 2, "command")
                data = bytes(buf)
                i = 0
                while i < len(data):
                    k = rng.randint(1, 97)
                    piece = data[i:i + k]
                    i += k
                    parser.feed(piece)
                    out.append(_record(2, piece))
                    while True:
                        rec[:] = sentinel
                        st = parser.next_into(rec)
                        expected.append(_expect(st, rec))
                        if st == P.NEED_MORE:
                            break
        kinds[how] = kinds.get(how, 0) + 1
    return b"".join(out), expected, kinds


@pytest.mark.slow
@pytest.mark.parametrize("target", ["serial", "can", "stream"])
def test_c_parsers_under_asan_ubsan_agree_with_the_python_decoders(target, tmp_path):
    exe = _build()
    rng = random.Random(f"{SEED}-{target}")
    data, expected, kinds = _inputs(target, rng)
    fin, fout = tmp_path / "in.bin", tmp_path / "out.bin"
    fin.write_bytes(data)
    env = dict(os.environ, ASAN_OPTIONS="abort_on_error=0:detect_leaks=1:halt_on_error=1",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
    r = subprocess.run([exe, str(fin), str(fout)], capture_output=True, text=True, env=env,
                       timeout=600)
    assert r.returncode == 0, f"fuzz_parser exit {r.returncode}: {r.stderr[-3000:]}"
    assert "runtime error" not in r.stderr and "Sanitizer" not in r.stderr, r.stderr[-3000:]
    raw = fout.read_bytes()
    assert len(raw) == len(expected) * _REC.size, (len(raw), len(expected))
    ok = bad = 0
    for i, (want, got) in enumerate(zip(expected, _REC.iter_unpack(raw))):
        st = got[0]
        have = (st, tuple(got[1:]) if st == P.OK else None)
        if want[0] == P.OK:
            ok += 1
            same = have[0] == P.OK and np.array_equal(np.array(want[1]), np.array(have[1]),
                                                      equal_nan=True)
        else:
            bad += want[0] != P.NEED_MORE
            same = have == want
        assert same, f"{target} result {i}: python {want}, c {have}"
    print(f"{target}: {N} inputs {dict(sorted(kinds.items()))}; {len(expected)} results, "
          f"{ok} OK, {bad} rejected, all equal; {r.stderr.strip()}")
    assert ok > N // 20 and bad > N // 20
