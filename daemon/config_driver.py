"""The ``driver`` section of the ``ambd`` configuration: the drivers' own keywords, not a copy.

``driver.kind`` names a driver as ``drivers.open_driver`` does (the built-in ``serial`` and
``can``, and what the ``ambalance.drivers`` entry points register, e.g. ``sim``).  Each driver
has a section ``driver.<kind>`` whose keys are that driver's configuration keys, read from its
constructor (``drivers.base.Driver.config_keys``: the annotated keyword-only parameters): the
type from the annotation (the environment's and command line's text is converted by it), the
default from the signature, the meaning from the driver's ``config_doc``.  A key the driver
does not take is refused with the driver's own message (``Driver.check_keys``: the key, the
driver and the keys it accepts); the values of the chosen driver are checked by constructing it
(construction checks and allocates, it opens nothing), so its range errors are the driver's
too.  ``fs`` is never a section key: the daemon passes its top-level ``fs`` to a driver that
takes one.

Owns :class:`DriverConfig` / :class:`DriverSection` (frozen, compared by value) and the
section's validation.  Imports ``drivers`` and ``daemon.config_values``.  Not RT-safe.
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass
from typing import Any, Mapping

from daemon.config_values import _convert, _Errors

# ``drivers`` (and with it numba, for the wire protocol's kernels) is imported where a section
# is built, not here: ``import daemon.config`` stays light for ``ambd --help``.

#: keys the daemon gives a driver itself (from the top level), never from ``driver.<kind>``
SUPPLIED = ("fs",)
DEFAULT_KIND = "sim"


@dataclass(frozen=True)
class DriverSection:
    """One driver's keys (``cfg.driver.sim.rpm``): every configuration key of the driver with
    the configured value, else the driver's default; for a driver that takes further keys
    (``can``), those given too."""
    kind: str
    values: tuple[tuple[str, Any], ...]

    def __getattr__(self, name: str):
        if name.startswith("_") or name in ("kind", "values"):
            raise AttributeError(name)
        for k, v in self.values:
            if k == name:
                return v
        raise AttributeError(f"driver.{self.kind} has no key {name!r}; it has "
                             f"{', '.join(k for k, _ in self.values) or 'none'}")

    def get(self, name: str, default=None):
        return dict(self.values).get(name, default)

    def as_dict(self) -> dict:
        return dict(self.values)


@dataclass(frozen=True)
class DriverConfig:
    """Which driver the loop opens (``kind``) and every driver's section (``cfg.driver.sim``)."""
    kind: str
    sections: tuple[DriverSection, ...]

    def __getattr__(self, name: str) -> DriverSection:
        if name.startswith("_") or name in ("kind", "sections"):
            raise AttributeError(name)
        for s in self.sections:
            if s.kind == name:
                return s
        raise AttributeError(f"no driver {name!r}; expected one of "
                             f"{', '.join(s.kind for s in self.sections)}")

    def kwargs(self, fs: float) -> dict:
        """The keywords ``drivers.open_driver(self.kind, ...)`` takes: the chosen driver's
        section, and ``fs`` when its constructor has one."""
        import drivers
        out = getattr(self, self.kind).as_dict()
        params = inspect.signature(drivers.driver_class(self.kind).__init__).parameters
        for k in SUPPLIED:
            if k in params:
                out[k] = fs
        return out

    def to_plain(self) -> dict:
        return {"kind": self.kind, **{s.kind: _plain(s.as_dict()) for s in self.sections}}


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def _defaults(cls) -> dict:
    return {k: d for k, (_, d) in cls.config_keys().items()
            if k not in SUPPLIED and d is not inspect.Parameter.empty}


def default_driver_config() -> DriverConfig:
    """Every registered driver with its own defaults, ``kind`` :data:`DEFAULT_KIND`."""
    import drivers
    return DriverConfig(DEFAULT_KIND, tuple(
        DriverSection(k, tuple(_defaults(drivers.driver_class(k)).items()))
        for k in drivers.kinds()))


def _other_value(value, path, errs: _Errors, source, text: bool):
    """A key a driver takes through ``**kwargs`` (python-can's): a scalar or null."""
    if text or isinstance(value, str):
        return _convert(str, value, {}, path, errs, source, False)
    if value is None or isinstance(value, (bool, int, float)):
        return True, value
    errs.add(path, value, "a scalar (string, number, bool or null)", source)
    return False, None


def _section(cls, kind: str, data, errs: _Errors, sources: dict, text_paths: set) -> dict:
    """The converted keys given under ``driver.<kind>`` (missing keys are not added)."""
    from drivers.base import DriverConfigError
    path = f"driver.{kind}"
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        errs.add(path, data, f"a mapping of the {kind} driver's keys", sources.get(path))
        return {}
    keys = cls.config_keys()
    out = {}
    for k, v in data.items():
        kpath = f"{path}.{k}"
        src, text = sources.get(kpath), kpath in text_paths
        if k in SUPPLIED and k in keys:
            errs.add(kpath, v, f"no {k} here: the daemon passes the top-level {k} to the "
                     f"{kind} driver", src)
            continue
        try:
            cls.check_keys({k: v})
        except DriverConfigError as exc:
            errs.refused(kpath, v, str(exc), src)
            continue
        if k in keys:
            try:
                ok, cv = _convert(keys[k][0], v, {"unique": False}, kpath, errs, src, text)
            except TypeError:        # a type the schema does not know: the driver checks it
                ok, cv = True, v
        else:
            ok, cv = _other_value(v, kpath, errs, src, text)
        if ok:
            out[k] = cv
    return out


def build_driver(data, errs: _Errors, sources: dict, text_paths: set) -> DriverConfig:
    """Validate the ``driver`` mapping (key types and names; the values of the chosen driver
    are checked by :func:`check_driver` once ``fs`` is known)."""
    import drivers
    kinds = drivers.kinds()
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        errs.add("driver", data, "a mapping of driver keys: kind, and a section per driver ("
                 + ", ".join(kinds) + ")", sources.get("driver"))
        data = {}
    for k in data:
        if k != "kind" and k not in kinds:
            errs.unknown(f"driver.{k}", data[k], ["kind"] + kinds, sources.get(f"driver.{k}"))
    kind = data.get("kind", DEFAULT_KIND)
    if not (isinstance(kind, str) and kind in kinds):
        errs.add("driver.kind", kind, "one of " + ", ".join(repr(k) for k in kinds)
                 + " (drivers.open_driver's names)", sources.get("driver.kind"))
        kind = DEFAULT_KIND
    sections = []
    for k in kinds:
        cls = drivers.driver_class(k)
        values = {**_defaults(cls), **_section(cls, k, data.get(k), errs, sources, text_paths)}
        sections.append(DriverSection(k, tuple(values.items())))
    return DriverConfig(kind, tuple(sections))


def check_driver(d: DriverConfig, fs: float, errs: _Errors) -> None:
    """The chosen driver checks its own values: it is constructed (not opened) from them; its
    refusal is reported under the key it names (``rpm=...: expected ...``)."""
    import drivers
    from drivers.base import DriverConfigError
    try:
        drv = drivers.make_driver(d.kind, **d.kwargs(fs))
    except DriverConfigError as exc:
        msg = str(exc)
        m = re.match(r"(\w+)(?:\[\d+\])?=", msg)   # "key=..." or "key[i]=..." (a list item)
        section = getattr(d, d.kind)
        cls = drivers.driver_class(d.kind)
        key = m.group(1) if m and (m.group(1) in dict(section.values) or cls.takes_other_keys()
                                   or m.group(1) in cls.config_keys()) else None
        path = f"driver.{d.kind}" + (f".{key}" if key else "")
        value = section.get(key) if key else section.as_dict()
        errs.refused(path, value, f"the {d.kind} driver says: {msg}")
        return
    except (TypeError, ValueError) as exc:   # a driver outside this tree, less careful
        errs.refused(f"driver.{d.kind}", getattr(d, d.kind).as_dict(),
                     f"expected keys the {d.kind} driver accepts ({type(exc).__name__}: {exc})")
        return
    del drv
