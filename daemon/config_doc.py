"""docs/config.md's key table, generated from the schema and the drivers' own signatures.

``python -m daemon.config --markdown`` prints :func:`markdown_reference`; tests/unit/daemon/test_config.py
checks the page holds it.  The driver rows come from each registered driver's constructor
(``Driver.config_keys``: type and default) and its ``config_doc`` (meaning): the ranges of
those keys are the driver's own checks, named in its messages.  Owns the page's table only;
imports ``daemon.config_schema``, ``daemon.config_values``, ``daemon.config_driver`` and
``drivers``.  Not RT code.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import get_args, get_origin

import yaml

from daemon.config_driver import SUPPLIED
from daemon.config_schema import ENV_VARS, AxesConfig, AxisConfig, Config, DriverConfig, _yaml_key
from daemon.config_values import _hints, _range_text, _type_text


def _value_text(v) -> str:
    if isinstance(v, tuple):
        v = list(v)
    return "`" + yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip() + "`"


def _default_text(f, tp) -> str:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        v = f.default_factory()
    else:
        v = f.default
    if dataclasses.is_dataclass(v):
        return ""
    if f.name == "mode" and tp is int:
        return f"`0o{v:o}`"
    return _value_text(v)


def _driver_rows():
    import drivers          # here, not at the top: see daemon.config_driver
    kinds = drivers.kinds()
    yield ("driver.kind", "one of " + ", ".join(repr(k) for k in kinds), "`sim`", "",
           "Driver by name, as `drivers.open_driver(kind, ...)`: the built-in `serial` and "
           "`can`, and the `ambalance.drivers` entry points (`sim`: hil_sim's embedded rig).")
    for kind in kinds:
        cls = drivers.driver_class(kind)
        for key, (tp, default) in cls.config_keys().items():
            if key in SUPPLIED:
                continue
            dflt = "" if default is inspect.Parameter.empty else _value_text(default)
            yield (f"driver.{kind}.{key}", _type_text(tp), dflt, "", cls.config_doc.get(key, ""))
        if cls.takes_other_keys():
            yield (f"driver.{kind}.<other>", "a scalar", "", "",
                   f"Any other key goes to the {kind} driver unchanged"
                   + (" and on to python-can's `can.Bus` (`interface` (required), `channel`, "
                      "`bitrate`, `fd`, ...)." if kind == "can" else "."))


def _rows(cls, prefix: str):
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = _yaml_key(cls, f.name)
        path = prefix + key
        if tp is DriverConfig:
            yield from _driver_rows()
            continue
        if dataclasses.is_dataclass(tp):
            if cls is AxesConfig:
                continue
            yield from _rows(tp, path + ".")
            continue
        md = f.metadata
        integer = tp is int or (get_origin(tp) is tuple and get_args(tp)[0] is int)
        rng = _range_text(md, integer) if (md.get("lo") is not None or md.get("hi") is not None) \
            else ""
        yield path, _type_text(tp), _default_text(f, tp), rng, md.get("doc", "")


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def markdown_reference() -> str:
    """The key table of ``docs/config.md`` (generated; a test keeps the page in step)."""
    lines = ["| key | type | default | range | meaning |", "| --- | --- | --- | --- | --- |"]
    for path, tp, dflt, rng, doc in _rows(Config, ""):
        lines.append(f"| `{path}` | {tp} | {dflt} | {rng} | {_cell(doc)} |")
    for path, tp, dflt, rng, doc in _rows(AxisConfig, "axes.<axis>."):
        lines.append(f"| `{path}` | {tp} | {dflt} | {rng} | {_cell(doc)} |")
    env = ["| variable | key |", "| --- | --- |"]
    env += [f"| `{k}` | `{v}` |" for k, v in ENV_VARS.items()]
    return "\n".join(lines) + "\n\n" + "\n".join(env) + "\n"
