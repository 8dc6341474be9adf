"""The ``ambd`` configuration's values: one leaf converted and checked, and the error list.

Owns the error collector (:class:`_Errors`: each line names the key path, the value as given,
where it came from and what was expected), the range text and the conversion of one leaf by
its type (:func:`_convert`: YAML values and the environment's / command line's text alike).
Used by ``daemon.config`` (the loader), ``daemon.config_driver`` (the driver sections),
``daemon.config_doc`` (the reference page) and the supervisor's live ``set``.  Imports the
standard library only.  Not RT-safe (allocates, raises).
"""

from __future__ import annotations

import math
import types
import typing
from typing import Literal, Mapping, get_args, get_origin, get_type_hints

_BOOL_TEXT = {"1": True, "true": True, "yes": True, "on": True,
              "0": False, "false": False, "no": False, "off": False}


def _fmt(v) -> str:
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "..."


class _Errors:
    def __init__(self):
        self.items: list[str] = []

    def add(self, path: str, value, expected: str, source: str | None = None):
        where = f" (from {source})" if source else ""
        self.items.append(f"{path}: got {_fmt(value)}{where}; expected {expected}")

    def refused(self, path: str, value, message: str, source: str | None = None):
        """A value a driver refused, in the driver's own words (``message`` says what it
        expected)."""
        where = f" (from {source})" if source else ""
        self.items.append(f"{path}: got {_fmt(value)}{where}; {message}")

    def unknown(self, path: str, value, allowed, source: str | None = None):
        where = f" (from {source})" if source else ""
        self.items.append(f"{path}: unknown key (value {_fmt(value)}){where}; expected one of "
                          f"the keys allowed here: {', '.join(allowed)}")


_HINTS: dict[type, dict] = {}


def _hints(cls) -> dict:
    if cls not in _HINTS:
        _HINTS[cls] = get_type_hints(cls)
    return _HINTS[cls]


def _range_text(md, integer=False) -> str:
    lo, hi = md.get("lo"), md.get("hi")
    def f(x):
        if md.get("octal"):
            return f"0o{int(x):o}"
        if integer:
            return str(int(x))
        return f"{x:g}"
    if lo is not None and hi is not None:
        return (f"in {'(' if md['lo_open'] else '['}{f(lo)}, {f(hi)}"
                f"{')' if md['hi_open'] else ']'}")
    if lo is not None:
        return f"{'>' if md['lo_open'] else '>='} {f(lo)}"
    if hi is not None:
        return f"{'<' if md['hi_open'] else '<='} {f(hi)}"
    return ""


def _in_range(x, md) -> bool:
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and (x < lo or (md["lo_open"] and x == lo)):
        return False
    if hi is not None and (x > hi or (md["hi_open"] and x == hi)):
        return False
    return True


def _type_text(tp) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _type_text(args[0]) + " or null"
    if origin is tuple:
        inner = get_args(tp)[0]
        if get_origin(inner) is Literal:
            return "a list, each " + _type_text(inner)
        return "a list of " + {int: "integers", float: "numbers", str: "strings",
                               bool: "true/false flags"}[inner]
    return {float: "a finite number", int: "an integer", bool: "true or false",
            str: "a string", dict: "a mapping"}.get(tp, getattr(tp, "__name__", str(tp)))


def _number(integer: bool, value, md, path, errs: _Errors, source, text: bool):
    """An int or float leaf: text parsed (int in any base, ``0x``/``0o``), then its type, that a
    float is finite, and the range; returns (ok, value).  Errors on a float name the value as
    given, on an int the value parsed."""
    orig = value
    if text:
        try:
            value = int(value.strip(), 0) if integer else float(value.strip())
        except ValueError:
            pass
    rng = _range_text(md, integer)
    kind = "an integer" if integer else "a finite number"
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        errs.add(path, value, kind + (f" {rng}" if rng else ""), source)
        return False, None
    if not integer:
        value = float(value)
        if not math.isfinite(value):
            errs.add(path, orig, kind + (f" {rng}" if rng else ""), source)
            return False, None
    if not _in_range(value, md):
        errs.add(path, value if integer else orig,
                 f"{'an integer' if integer else 'a number'} {rng}", source)
        return False, None
    return True, value


def _convert(tp, value, md, path, errs: _Errors, source, text: bool):
    """Convert/validate one leaf value; returns (ok, value)."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None or (text and value.strip().lower() in ("null", "none", "")):
            return True, None
        return _convert(args[0], value, md, path, errs, source, text)
    if origin is Literal:
        choices = get_args(tp)
        if isinstance(value, str) and value in choices:
            return True, value
        errs.add(path, value, "one of " + ", ".join(repr(c) for c in choices), source)
        return False, None
    if origin is tuple:
        inner = get_args(tp)[0]
        if text:
            value = [p.strip() for p in value.split(",") if p.strip()]
            item_text = True
        else:
            item_text = False
        if not isinstance(value, (list, tuple)):
            errs.add(path, value, _type_text(tp), source)
            return False, None
        if md.get("min_len") and len(value) < md["min_len"]:
            errs.add(path, value, f"{_type_text(tp)}, at least {md['min_len']}", source)
            return False, None
        out, ok = [], True
        for i, v in enumerate(value):
            good, cv = _convert(inner, v, md, f"{path}[{i}]", errs, source, item_text)
            ok &= good
            out.append(cv)
        if ok and md.get("unique", True) and len(set(out)) != len(out):
            errs.add(path, value, "no repeated entries", source)
            return False, None
        return ok, tuple(out)
    if tp is bool:
        if text and value.strip().lower() in _BOOL_TEXT:
            return True, _BOOL_TEXT[value.strip().lower()]
        if isinstance(value, bool):
            return True, value
        errs.add(path, value, "true or false", source)
        return False, None
    if tp is int or tp is float:
        return _number(tp is int, value, md, path, errs, source, text)
    if tp is str:
        if isinstance(value, str) and value != "" and "\0" not in value:
            return True, value
        errs.add(path, value, "a non-empty string", source)
        return False, None
    if tp is dict:
        if not isinstance(value, Mapping):
            errs.add(path, value, "a mapping of keyword arguments (python-can Bus keywords for "
                     "the can driver)", source)
            return False, None
        ok = True
        for k, v in value.items():
            if not isinstance(k, str) or not k.isidentifier():
                errs.add(f"{path}.{k}", k, "a keyword-argument name", source)
                ok = False
            elif v is not None and not isinstance(v, (str, int, float, bool)):
                errs.add(f"{path}.{k}", v, "a scalar (string, number, bool or null)", source)
                ok = False
        return ok, dict(value)
    raise TypeError(f"config schema: unsupported type {tp!r} at {path}")  # programming error


def check_field(cls, field: str, value, name: str | None = None):
    """``value`` converted and checked as the config checks ``cls.field`` (a dataclass of the
    schema, e.g. ``AxisConfig``): returns the value, or raises ``ValueError("<name>: got
    <value>; expected <rule>")`` (``name`` defaults to the field).  The public door to one
    value's checks, for the control API's ``set``."""
    import dataclasses
    from typing import get_type_hints
    f = next((x for x in dataclasses.fields(cls) if x.name == field), None)
    if f is None:
        raise KeyError(f"{cls.__name__} has no field {field!r}")
    errs = _Errors()
    ok, v = _convert(get_type_hints(cls)[field], value, f.metadata, field, errs, None, False)
    if not ok:
        raise ValueError(f"{name or field}: " + errs.items[0].split(": ", 1)[1])
    return v
