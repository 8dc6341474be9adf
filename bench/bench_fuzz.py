"""Fuzz the wire-frame parsers and the control-protocol request parser (issue 6, security).

A seeded, structure-aware random generator (reproducible: the seed is in the report) feeds at
least 100,000 inputs to each target (``quick``: 10,000):

* ``decode_sample_frame`` / ``decode_command_frame`` (serial, fixed size, at an offset) and
  ``decode_sample_can`` / ``decode_command_can`` (CAN FD data fields) of ``drivers.protocol``
  (command frames: 80 % version 3 with a random look-ahead block, rot and lead — edge leads 1,
  2, 251, 252 often —, 10 % version 2, 10 % version 1);
* ``StreamParser`` (the serial byte stream: good, corrupted, truncated, duplicated frames and
  garbage, arriving in arbitrary pieces through ``feed`` and ``writable``/``commit``);
* ``daemon.control.parse_request`` (request lines: mutated valid requests, bad types, bad UTF-8,
  deep nesting, huge numbers, NaN tokens, random bytes);
* the same lines through a live ``daemon.control.ControlServer`` on a Unix socket (a fake API
  that answers at once), pipelined 32 at a time on one connection.

Each input is checked against an oracle, not only for "did not raise":

* a decoder returns ``OK`` or one BAD_* code, and never anything else or an exception;
* 1-3 flipped bits or a burst of up to 16 bits inside the CRC-covered bytes is always rejected
  (CRC-16/CCITT detects all of them): an ``OK`` there is an *undetected corruption* failure,
  except the one case docs/protocol.md ("CRC") documents: on serial a version byte 3 or 2
  turned into 1 is checked as the 30-byte version-1 frame at its head (passes 1 in 65,536),
  counted as its own kind;
* frames with a good CRC but random payload values ("resealed": volts, look-ahead, rot, and the
  lead byte at random and edge values 0, 1, 250..255) are decoded exactly when every value is
  within the documented limits (an independent check with ``struct``: version 3 lead byte
  <= 251, versions 1 and 2 lead byte 0), an ``OK`` command record carries lead 1..252 (1 for
  versions 1 and 2), and an ``OK``
  frame never carries NaN/inf or an out-of-range value into the sample buffer; a rejected frame
  leaves the buffer untouched;
* the stream parser returns every good frame that was sent (none lost, none invented) whatever
  damage surrounds it, and its buffer stays within its capacity;
* ``parse_request`` returns a ``Request`` or raises ``RequestError`` with a non-empty message
  (the error it gets), and that error reply encodes to exactly one protocol line;
* the server answers every line with exactly one JSON reply, in order, carrying the id the
  parser reads and ``ok`` exactly when the parser accepts; afterwards a fresh client is still
  answered and an over-long line gets its error.

Reported per target: inputs, inputs/s, results by kind, slowest single input, failures, and
the resident memory after 10 % and after 100 % of the inputs (no growth = bounded memory), plus
the process's peak RSS before and after.  Hangs: each target runs under an interval timer.

``python -m bench.bench_fuzz [--quick] [--n N] [--seed S]`` (exit 1 on any failure);
in ``make bench`` through ``run(quick)``.  The small-budget versions of these fuzzers are the
hypothesis tests in ``tests/unit/drivers/test_protocol_stream.py`` and ``tests/unit/daemon/test_control_fuzz.py``.
"""

from __future__ import annotations

import argparse
import random
import sys
from collections import Counter

from bench.fuzz_control import _control_server_target, _control_target
from bench.fuzz_harness import (
    N_FULL,
    N_QUICK,
    _run_target,
    peak_rss_bytes,
)
from bench.fuzz_wire import _fixed_decoder_target, _stream_target

# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------

def _mb(n: int) -> str:
    return f"{n / 2 ** 20:.1f}"


def _summarise_kinds(kinds: Counter, limit: int = 12) -> str:
    items = [(k, v) for k, v in kinds.most_common() if v]
    shown = ", ".join(f"{k} {v}" for k, v in items[:limit])
    if len(items) > limit:
        shown += f", … ({len(items) - limit} more kinds)"
    return shown


def run(quick: bool = False, n: int | None = None, seed: int = 20261214) -> str:
    n = n or (N_QUICK if quick else N_FULL)
    rng = random.Random(seed)
    peak_before = peak_rss_bytes()
    targets = [
        ("decode_sample_frame (serial)", _fixed_decoder_target("sample", "serial")),
        ("decode_command_frame (serial)", _fixed_decoder_target("command", "serial")),
        ("decode_sample_can", _fixed_decoder_target("sample", "can")),
        ("decode_command_can", _fixed_decoder_target("command", "can")),
        ("StreamParser (serial stream)", _stream_target()),
        ("control parse_request", _control_target()),
        ("control server (live socket)", _control_server_target),
    ]
    results = []
    for name, one in targets:
        seed_i = rng.getrandbits(64)
        if name.startswith("control server"):
            one = one()                      # starts the server only when its turn comes
        res = _run_target(name, n, one, random.Random(seed_i))
        fin = getattr(one, "finish", None)
        if fin:
            fin(res)
        results.append(res)
    peak_after = peak_rss_bytes()

    total_fail = sum(sum(r.failures.values()) for r in results)
    lines = [
        "## Fuzz: wire-frame parsers and control requests (`bench/bench_fuzz.py`)",
        "",
        f"Seeded structure-aware random inputs (seed {seed}), {n:,} per target, each checked "
        "against an oracle (see the module docstring): decoders return OK or a BAD_* code, "
        "corruption of ≤3 bits or a ≤16-bit burst is always caught, CRC-valid frames are "
        "accepted exactly when an independent range check says so, no NaN/out-of-range value "
        "reaches the sample buffer, the stream parser loses and invents no good frame, every "
        "bad request gets a RequestError whose reply is one line, and the live control server "
        "answers every line once, in order, with the parser's id and verdict.",
        "",
        "`inputs/s` includes generating and checking each input; `parser µs/input` is the "
        "time inside the parser alone (for the stream: all `next_into` calls per segment). "
        "`slowest input` is wall time on a shared machine (scheduling noise included).",
        "",
        "| target | inputs | inputs/s | parser µs/input | slowest input (µs) | failures | "
        "RSS at 10 % → end (MiB) |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        rate = r.inputs / r.seconds if r.seconds else float("nan")
        per = r.parse_s / r.inputs * 1e6 if r.inputs else float("nan")
        lines.append(f"| {r.name} | {r.inputs:,} | {rate:,.0f} | {per:.2f} | "
                     f"{r.slowest_us:,.0f} | {sum(r.failures.values())} | "
                     f"{_mb(r.rss_10)} → {_mb(r.rss_end)} |")
    lines += ["", f"Peak RSS of the process: {_mb(peak_before)} MiB before, "
              f"{_mb(peak_after)} MiB after all targets.", ""]
    lines.append("Results by kind (mutation: status, or error kind):")
    lines.append("")
    for r in results:
        lines.append(f"- **{r.name}**: {_summarise_kinds(r.kinds)}")
        if r.note:
            lines.append(f"  - {r.note}")
        if r.failures:
            lines.append(f"  - FAILURES: {dict(r.failures)}")
            for ex in r.examples:
                lines.append(f"    - `{ex}`")
    lines.append("")
    lines.append(f"**Total failures (crashes, hangs, wrong answers): {total_fail}**"
                 + ("" if total_fail == 0 else " — FAILED"))
    lines.append("")
    lines.append(f"Reproduce: `python -m bench.bench_fuzz --n {n} --seed {seed}`")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_fuzz",
                                 description="fuzz the frame parsers and the control protocol")
    ap.add_argument("--quick", action="store_true", help=f"{N_QUICK:,} inputs per target")
    ap.add_argument("--n", type=int, default=None, help="inputs per target (overrides --quick)")
    ap.add_argument("--seed", type=int, default=20261214)
    args = ap.parse_args(argv)
    if args.n is not None and args.n < 1:
        ap.error(f"--n {args.n}: expected a positive number of inputs")
    text = run(quick=args.quick, n=args.n, seed=args.seed)
    print(text)
    return 0 if "**Total failures (crashes, hangs, wrong answers): 0**" in text else 1


if __name__ == "__main__":
    sys.exit(main())

