"""`make bench`: run every benchmark module and write bench/REPORT.md.

Each module ``bench/bench_*.py`` exposes ``run(quick: bool) -> str`` returning a Markdown
section (its own ``## heading``, tables of figures measured side by side in this run, and the
command that reproduces them).  Benchmarks report ratios measured in one run, not timed
assertions.  ``python -m bench.run [--quick] [--only NAME ...] [--update]``; ``--update``
rewrites only the sections of the modules run and keeps the others of the existing report
(saying when each was generated).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import os
import pkgutil
import platform
import re
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller budgets (for a smoke run)")
    ap.add_argument("--only", nargs="*", default=None, help="module names, e.g. bench_plant")
    ap.add_argument("--out", default=str(HERE / "REPORT.md"))
    ap.add_argument("--update", action="store_true",
                    help="replace only these modules' sections in the existing --out")
    args = ap.parse_args(argv)

    names = sorted(m.name for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_"))
    if args.only:
        unknown = sorted(set(args.only) - set(names))
        if unknown:
            print(f"bench: unknown module(s) {unknown}; expected some of {names}", file=sys.stderr)
            return 2
        names = [n for n in names if n in args.only]
    sections = {}
    failed = 0
    for name in names:
        t0 = time.perf_counter()
        print(f"bench: running {name} ...", flush=True)
        try:
            mod = importlib.import_module(f"bench.{name}")
            text = mod.run(quick=args.quick)
        except Exception:  # a failing benchmark is reported, the others still run
            failed += 1
            text = f"## {name}\n\nFAILED:\n\n```\n{traceback.format_exc()}```\n"
        dt = time.perf_counter() - t0
        sections[name] = text.rstrip() + f"\n\n_({name} took {dt:.1f} s)_\n"
        print(text, flush=True)
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')
    head = (
        "# Benchmark report\n\n"
        f"Generated {now} by "
        f"`make bench` on {platform.node()} ({platform.machine()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}).\n"
        "Figures are measured side by side in this one run; ratios matter, absolute times "
        "depend on the (shared, noisy) machine.\n"
    )
    if args.update and Path(args.out).exists():
        text = Path(args.out).read_text()
        old, when = _sections(text)
        kept = sorted(set(old) - set(sections))
        for name in kept:
            sections[name] = old[name]
        if kept:    # the old head (when the rest was generated) and a line for this update
            head = text[:text.find("\n## ") + 1].rstrip("\n") + "\n" + (
                f"Updated {now} with {', '.join(sorted(set(sections) - set(kept)))} "
                f"(`python -m bench.run --only ... --update`); {', '.join(kept)} from the run "
                f"{when or 'before'} and after.\n")
    Path(args.out).write_text(head + "\n" + "\n".join(sections[n] for n in sorted(sections)))
    print(f"bench: wrote {args.out}")
    return 1 if failed else 0


def _sections(text: str) -> tuple[dict, str | None]:
    """The sections of an existing report by module name and when that report was generated.
    A section starts at a ``## `` heading and belongs to the module its closing ``_(bench_NAME
    ...)_`` line names (``took N s``, or a note such as ``run on its own ...``); a chunk with no
    such line stays with the section before it."""
    m = re.search(r"^Generated (\S+)", text, re.M)
    i = text.find("\n## ")
    chunks = re.split(r"\n(?=## )", text[i + 1:]) if i >= 0 else []
    out: dict = {}
    last = None
    for chunk in chunks:
        names = re.findall(r"^_\((bench_\w+)\b", chunk, re.M)
        if names:
            last = names[-1]
            out[last] = out.get(last, "") + chunk.strip("\n") + "\n"
        elif last is not None:
            out[last] = out[last].rstrip("\n") + "\n\n" + chunk.strip("\n") + "\n"
    return out, m.group(1) if m else None


if __name__ == "__main__":
    raise SystemExit(main())
