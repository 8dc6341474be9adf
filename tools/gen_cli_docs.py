"""Man pages and shell completions of ``ambd``, ``ambctl`` and ``amb-hil``, generated from
their own argparse parsers, so they cannot drift from the options the programs take.

    python tools/gen_cli_docs.py --write     # regenerate share/ (what `make cli-docs` runs)
    python tools/gen_cli_docs.py --check     # exit 1 naming each stale file (the test does this)

Outputs (checked in; `make install-service` installs them, with no build step on the target):

* ``share/man/man1/PROG.1`` — roff, written here from the parser (name, synopsis, description,
  options, each subcommand with its options, the epilog, see also);
* ``share/bash-completion/completions/PROG`` and ``share/zsh/site-functions/_PROG`` — static
  scripts from shtab (a development dependency, in the ``dev`` extra; the daemon needs nothing
  at run time: the scripts are plain shell).

Not part of the installed package; not real-time code.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARE = ROOT / "share"

#: program -> (module with build_parser(), one-line summary for NAME, docs for SEE ALSO)
PROGS = {
    "ambd": ("daemon.cli", "adaptive LMS spindle balancing daemon for the MBC500",
             ["docs/config.md", "docs/service.md", "docs/operating.md"]),
    "ambctl": ("daemon.ambctl", "control a running ambd over its control socket, plot records",
               ["docs/operating.md", "docs/record-format.md"]),
    "amb-hil": ("hil_sim.cli", "MBC500 hardware-in-the-loop model: FRF, simulation, the bench",
                ["docs/plant.md", "docs/protocol.md"]),
}
#: metavars that name a file: the completions offer file names there
FILE_METAVARS = {"FILE", "PATH", "PNG", "F", "F.png", "FILE.yaml", "LINK"}


def parser_of(prog: str) -> argparse.ArgumentParser:
    return importlib.import_module(PROGS[prog][0]).build_parser()


def _version() -> str:
    sys.path.insert(0, str(ROOT))
    from cliutil.args import package_version
    return package_version()


# ------------------------------------------------------------------------------------------
# roff

def _esc(text: str) -> str:
    """Roff-escape running text (backslashes, hyphens of options, leading dots)."""
    text = text.replace("\\", "\\e").replace("-", "\\-")
    return "\n".join(("\\&" + ln) if ln.startswith((".", "'")) else ln
                     for ln in text.splitlines())


def _help(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    if not action.help or action.help is argparse.SUPPRESS:
        return ""
    return parser._get_formatter()._expand_help(action)          # %(default)s and friends


def _invocation(parser, action) -> str:
    return parser._get_formatter()._format_action_invocation(action)


def _usage(parser: argparse.ArgumentParser) -> str:
    u = parser.format_usage().strip()
    return re.sub(r"\s+", " ", u.removeprefix("usage:").strip())


def _options(parser: argparse.ArgumentParser, out: list[str]) -> None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            continue
        if action.help is argparse.SUPPRESS:
            continue
        out.append(".TP")
        out.append(f".B {_esc(_invocation(parser, action))}")
        h = _help(parser, action)
        if action.choices and not action.option_strings:
            h = (h + " " if h else "") + "(" + ", ".join(map(str, action.choices)) + ")"
        out.append(_esc(h) if h else "")


def manpage(prog: str) -> str:
    parser = parser_of(prog)
    _, summary, docs = PROGS[prog]
    out = [f'.TH {prog.upper()} 1 "" "ambalance {_version()}" "ambalance manual"',
           ".SH NAME", f"{_esc(prog)} \\- {_esc(summary)}",
           ".SH SYNOPSIS", f".B {_esc(_usage(parser))}",
           ".SH DESCRIPTION", _esc(parser.description or summary)]
    out += [".SH OPTIONS"]
    _options(parser, out)
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for sa in subs:
        out.append(".SH COMMANDS")
        helps = {ca.dest: ca.help for ca in sa._choices_actions}
        for name, sp in sa.choices.items():
            out.append(f'.SS "{_esc(_usage(sp))}"')
            text = sp.description or helps.get(name) or ""
            if text:
                out.append(_esc(text))
            if any(a.help is not argparse.SUPPRESS for a in sp._actions):
                _options(sp, out)
    if parser.epilog:
        out += [".SH NOTES", _esc(parser.epilog)]
    out += [".SH SEE ALSO",
            _esc(", ".join(f"{p}(1)" for p in PROGS if p != prog)
                 + "; in the ambalance sources: " + ", ".join(docs))]
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------
# completions (shtab)

def completion(prog: str, shell: str) -> str:
    import shtab

    parser = parser_of(prog)

    def mark(p: argparse.ArgumentParser) -> None:
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sp in a.choices.values():
                    mark(sp)
            elif a.metavar in FILE_METAVARS or (a.dest in ("file", "config") and not a.choices):
                a.complete = shtab.FILE
    mark(parser)
    return shtab.complete(parser, shell=shell)


def outputs() -> dict[Path, str]:
    out = {}
    for prog in PROGS:
        out[SHARE / "man" / "man1" / f"{prog}.1"] = manpage(prog)
        out[SHARE / "bash-completion" / "completions" / prog] = completion(prog, "bash")
        out[SHARE / "zsh" / "site-functions" / f"_{prog}"] = completion(prog, "zsh")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="gen_cli_docs.py", description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", action="store_true", help="regenerate the files under share/")
    g.add_argument("--check", action="store_true", help="exit 1 if any file is stale")
    args = ap.parse_args(argv)
    stale = []
    for path, text in outputs().items():
        old = path.read_text() if path.exists() else None
        if old == text:
            continue
        if args.write:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)}")
        else:
            stale.append(str(path.relative_to(ROOT)))
    if stale:
        print("stale (regenerate with `make cli-docs`): " + ", ".join(stale), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
