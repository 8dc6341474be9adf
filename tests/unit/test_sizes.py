"""Issue 13's size limits, checked on the code itself: no module of the packages over 600 lines,
no function over 120 (a jitted kernel may exceed it only when a comment gives the reason: the
exceptions below name it), and no test module (``tests/``: the test files and their shared
helpers) over 600 lines either.  A newcomer should be able to read one module as one concern."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("daemon", "drivers", "lms_core", "hil_sim", "recfile", "cliutil", "bench")
MODULE_MAX = 600
FUNCTION_MAX = 120
#: (file, function) -> why it may be longer
EXCEPTIONS: dict[tuple[str, str], str] = {}


def _sizes():
    modules, functions = [], []
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).as_posix()
            src = p.read_text()
            modules.append((rel, src.count("\n")))
            for node in ast.walk(ast.parse(src)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    functions.append((rel, node.name, node.end_lineno - node.lineno + 1))
    return modules, functions


def test_no_test_module_over_600_lines():
    tests = [(p.relative_to(ROOT).as_posix(), p.read_text().count("\n"))
             for p in sorted((ROOT / "tests").rglob("*.py"))]
    assert len(tests) > 50
    assert [t for t in tests if t[1] > MODULE_MAX] == []


def test_no_module_over_600_lines():
    modules, _ = _sizes()
    assert len(modules) > 100
    assert [m for m in modules if m[1] > MODULE_MAX] == []


def test_no_function_over_120_lines_but_the_named_exceptions():
    _, functions = _sizes()
    long = [f for f in functions if f[2] > FUNCTION_MAX and (f[0], f[1]) not in EXCEPTIONS]
    assert long == []
    # an exception that no longer needs to be one is taken off the list
    present = {(f[0], f[1]) for f in functions if f[2] > FUNCTION_MAX}
    assert set(EXCEPTIONS) <= present, set(EXCEPTIONS) - present
