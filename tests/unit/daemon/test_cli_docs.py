"""The man pages and shell completions in share/ (tools/gen_cli_docs.py): generated from the
three parsers and current, rendered by groff without a warning, and completing in a real bash.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
SHARE = ROOT / "share"
PROGS = ("ambd", "ambctl", "amb-hil")
sys.path.insert(0, str(ROOT / "tools"))


def test_generated_files_are_current():
    pytest.importorskip("shtab")          # the dev extra's completion generator
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "gen_cli_docs.py"), "--check"],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("prog", PROGS)
def test_man_page_names_every_option_of_the_parser(prog):
    import argparse

    import gen_cli_docs

    page = (SHARE / "man" / "man1" / f"{prog}.1").read_text()
    parser = gen_cli_docs.parser_of(prog)
    parsers = [parser] + [sp for a in parser._actions if isinstance(a, argparse._SubParsersAction)
                          for sp in a.choices.values()]
    for p in parsers:
        for a in p._actions:
            for opt in a.option_strings:
                assert opt.replace("-", "\\-") in page, f"{prog}: {opt} not in the man page"
    assert "\\-\\-version" in page


@pytest.mark.skipif(shutil.which("groff") is None, reason="groff is not installed")
@pytest.mark.parametrize("prog", PROGS)
def test_man_page_renders_without_warnings(prog):
    r = subprocess.run(["groff", "-man", "-Tutf8", "-ww", "-z",
                        str(SHARE / "man" / "man1" / f"{prog}.1")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stderr == "", r.stderr


BASH = r'''
source "$1"; shift
complete_it() {   # words...: what bash offers for the last one
    COMP_WORDS=("$@"); COMP_CWORD=$(( $# - 1 )); COMP_LINE="$*"; COMP_POINT=${#COMP_LINE}
    COMPREPLY=()
    "$(complete -p "$1" | sed 's/.* -F \([^ ]*\) .*/\1/')" "$1" "${@: -1}" "${@: -2:1}"
    echo "${COMPREPLY[*]}"
}
'''


def _complete(prog: str, *words: str) -> list[str]:
    script = BASH + 'complete_it "$@"\n'
    r = subprocess.run(["bash", "-c", script, "bash",
                        str(SHARE / "bash-completion" / "completions" / prog), prog, *words],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


@pytest.mark.skipif(shutil.which("bash") is None, reason="bash is not installed")
def test_bash_completes_commands_and_options(tmp_path):
    assert _complete("ambctl", "st") == ["status"]
    assert set(_complete("ambctl", "")) >= {"status", "enable", "identify", "plot", "version"}
    assert _complete("ambctl", "identify", "--w") == ["--wait"]
    assert "--version" in _complete("ambctl", "--v")
    assert _complete("amb-hil", "si") == ["simulate"]
    assert "--fmax" in _complete("amb-hil", "frf", "--fm")
    assert _complete("ambd", "--lock") == ["--lockstep"]
    assert set(_complete("ambd", "--driver", "")) == {"sim", "serial", "can"}
    (tmp_path / "run.csv").write_text("t\n")
    assert _complete("ambctl", "plot", str(tmp_path / "ru")) == [str(tmp_path / "run.csv")]
