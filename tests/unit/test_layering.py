"""The import rule of docs/architecture.md, read from the code itself.

Every ``.py`` file of each package is parsed (``ast``, nothing is imported) and every import in
it is collected: top-level and function-local, ``import X``, ``from X import Y`` and relative
``from . import Y``.  An import of one of our top-level packages must be an edge the rule
allows; a forbidden one fails the test, naming ``file:line`` and the edge.

The rule (lower layers never import higher ones; numpy, numba, the standard library and the
third-party dependencies are free):

* ``recfile``, ``cliutil``: nothing of ours (leaves every package may import);
* ``drivers``: only its own package;
* ``lms_core``: its own package and ``drivers.sample``;
* ``daemon``: ``drivers``, ``lms_core`` and the leaves;
* ``hil_sim``: ``drivers``, ``lms_core`` and the leaves (never ``daemon``);
* ``bench``: anything but ``tests``; ``tests``, ``tools``: anything.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: our top-level names: an import of anything else is third-party or the standard library
OURS = ("daemon", "drivers", "lms_core", "hil_sim", "recfile", "cliutil", "bench", "tests", "tools")
LEAVES = ("recfile", "cliutil")

#: package -> the module prefixes it may import (its own package is always allowed)
ALLOWED: dict[str, tuple[str, ...]] = {
    "recfile": (),
    "cliutil": (),
    "drivers": (),
    "lms_core": ("drivers.sample",),
    "daemon": ("drivers", "lms_core") + LEAVES,
    "hil_sim": ("drivers", "lms_core") + LEAVES,
    "bench": tuple(p for p in OURS if p != "tests"),
}


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(dotted: str, root: Path) -> bool:
    p = root.joinpath(*dotted.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def imports_of(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """``(line, imported module)`` for every import in ``path``, relative ones resolved.
    ``from X import Y`` names ``X.Y`` when that is a module of ours, else ``X``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    me = _module_name(path, root)
    pkg = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".") if pkg else []
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                sub = f"{mod}.{a.name}" if mod else a.name
                out.append((node.lineno, sub if a.name != "*" and _is_module(sub, root) else mod))
    return sorted(set(out))


def _under(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def forbidden_edges(root: Path = ROOT, packages=tuple(ALLOWED)) -> list[str]:
    """``file:line: pkg -> module`` for every import of ours the rule does not allow."""
    bad = []
    for pkg in packages:
        allowed = (pkg,) + ALLOWED[pkg]
        for path in sorted((root / pkg).rglob("*.py")):
            if any(part.startswith(".") for part in path.relative_to(root).parts):
                continue
            for line, mod in imports_of(path, root):
                if mod.split(".")[0] not in OURS:
                    continue
                if not any(_under(mod, a) for a in allowed):
                    bad.append(f"{path.relative_to(root)}:{line}: {pkg} -> {mod}")
    return bad


def test_no_forbidden_import():
    bad = forbidden_edges()
    assert not bad, ("imports the layering forbids (docs/architecture.md):\n  "
                     + "\n  ".join(bad))


def test_every_package_has_a_rule():
    """A new top-level package must be given its place in the rule, not slip past it."""
    have = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file()}
    missing = have - set(ALLOWED) - {"tests", "tools"}
    assert not missing, f"packages without an import rule in {__file__}: {sorted(missing)}"


@pytest.mark.parametrize("src, pkg, expected", [
    ("from drivers import sample\n", "lms_core/x.py", []),
    ("from drivers.sample import AXES\n", "lms_core/x.py", []),
    ("from drivers import base\n", "lms_core/x.py", ["lms_core -> drivers.base"]),
    ("def f():\n    from hil_sim import plant\n", "lms_core/x.py", ["lms_core -> hil_sim.plant"]),
    ("from ..hil_sim import plant\n", "lms_core/x.py", ["lms_core -> hil_sim.plant"]),
    ("import daemon.shm\n", "hil_sim/x.py", ["hil_sim -> daemon.shm"]),
    ("from tests._procs import x\n", "bench/x.py", ["bench -> tests._procs"]),
    ("from . import protocol\n", "drivers/x.py", []),
    ("import numpy as np\nimport can\n", "drivers/x.py", []),
])
def test_the_checker_finds_each_kind_of_edge(tmp_path, src, pkg, expected):
    """The checker itself: function-local and relative imports are seen, ``from X import Y``
    resolves to the module ``X.Y``, third-party imports are ignored."""
    for p in ("drivers", "lms_core", "hil_sim", "daemon", "bench", "tests"):
        (tmp_path / p).mkdir()
        (tmp_path / p / "__init__.py").write_text("")
    for m in ("drivers/sample.py", "drivers/base.py", "drivers/protocol.py", "hil_sim/plant.py",
              "daemon/shm.py", "tests/_procs.py"):
        (tmp_path / m).write_text("")
    (tmp_path / pkg).write_text(src)
    got = [b.split(": ", 1)[1] for b in forbidden_edges(tmp_path, (pkg.split("/")[0],))]
    assert got == expected
