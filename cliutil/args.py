"""argparse helpers shared by the command lines: ``amb-hil`` (hil_sim.cli), its ``--lms`` options
(hil_sim.closed_loop) and ``ambd``/``ambctl`` (daemon.cli, daemon.ambctl).

Owns the converters, the parser class and the version lookup; imports the standard library only
(``cliutil`` is a leaf: see its package docstring).  Pure Python, no numba; not real-time code.

``number(parse, accept, not_parsed, rejected, name)`` makes an argparse ``type=`` converter:
``parse(text)`` (``float`` or ``int``), then ``accept(value)``; either failing raises
``argparse.ArgumentTypeError`` with its message template formatted with ``text`` (the argument
as typed, e.g. ``"{text!r}: expected a number > 0"``), so each command line keeps its own
wording.  argparse prefixes the argument's name (``argument --rpm: ...``).
``OneLineParser``: bad arguments print one line ``PROG: error: MESSAGE`` (no usage block) and
exit with status 2.
``package_version()``: the installed distribution's version (``importlib.metadata``, the one
place it is written is pyproject.toml); ``add_version(parser)``: ``--version`` printing
``PROG VERSION``.
"""

from __future__ import annotations

import argparse
import math
from typing import Callable


def number(parse: Callable[[str], float], accept: Callable[[float], bool], not_parsed: str,
           rejected: str, name: str = "number") -> Callable[[str], float]:
    """An argparse ``type=`` converter (see the module docstring).  ``not_parsed`` is the
    message when ``parse`` raises ``ValueError``, ``rejected`` when ``accept`` is false."""

    def conv(text: str):
        try:
            v = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(not_parsed.format(text=text)) from None
        if not accept(v):
            raise argparse.ArgumentTypeError(rejected.format(text=text))
        return v

    conv.__name__ = name
    return conv


def positive(v: float) -> bool:
    """Finite and > 0 (NaN and infinities are refused)."""
    return math.isfinite(v) and v > 0


def nonneg(v: float) -> bool:
    """Finite and >= 0 (NaN and infinities are refused)."""
    return math.isfinite(v) and v >= 0


DIST = "ambalance"


def package_version() -> str:
    """The version of the installed ``ambalance`` distribution (pyproject.toml's, through the
    package metadata); ``"unknown"`` when the tree is imported without being installed."""
    from importlib import metadata
    try:
        return metadata.version(DIST)
    except metadata.PackageNotFoundError:
        return "unknown"


def add_version(parser: argparse.ArgumentParser) -> None:
    """``--version``: print ``PROG VERSION`` and exit 0."""
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}",
                        help="print the version and exit")


class OneLineParser(argparse.ArgumentParser):
    """argparse with a one-line error naming the argument (``PROG: error: argument --x: ...``),
    no usage block, exit status 2; ``--help`` has the usage."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")
