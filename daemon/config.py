"""The ``ambd`` configuration: one YAML file → typed, frozen, fully validated dataclasses.

This module loads and validates; the parts it puts together are ``daemon.config_schema`` (the
sections and their keys), ``daemon.config_driver`` (the ``driver`` section: the drivers' own
constructor keywords), ``daemon.config_values`` (one value converted, the error list) and
``daemon.config_doc`` (the reference page).  The public names (``load_config``,
``build_config``, ``override``, ``Config``, ...) are imported from here.  Imports those modules,
``daemon.errors`` and pyyaml.

Load with :func:`load_config`; every problem is collected and raised together as one
:class:`daemon.errors.ConfigError` whose lines each name the key path (``axes.1x.mu``), the bad
value and what was expected.  Unknown keys are errors.  The configuration is validated whole
before the daemon starts and before a reload (SIGHUP) is accepted.

Precedence (highest first): command line > environment (``AMBD_*``, see :data:`ENV_VARS`) >
the YAML file > the defaults written in the schema (``daemon.config_schema``; the drivers'
signatures for ``driver.<kind>``).  ``docs/config.md`` is the reference page; its key table is
generated (``python -m daemon.config --markdown``, ``daemon.config_doc``) and a test checks the
two agree.

Drivers: ``driver.kind`` names the driver and ``driver.<kind>`` holds its keys, which are the
driver's own keywords (``drivers.base.Driver.config_keys``); a key the driver does not take is
refused in the driver's words, and the chosen driver checks its values itself.

Axes: the ``axes`` block takes a ``default`` entry and one entry per axis (``1x``, ``1y``,
``2x``, ``2y``); each axis is ``default`` with that axis's keys laid over it.

Nothing here is RT-safe (it parses, allocates and raises); the hard loop receives the finished,
frozen :class:`Config` object once, at start.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import sys
import typing
from typing import Any, Mapping

import yaml

from daemon.config_doc import markdown_reference
from daemon.config_driver import DriverConfig, build_driver, check_driver
from daemon.config_schema import (AXES, ENV_VARS, AxisConfig, Config, _yaml_key,
                                  default_socket_path, default_state_dir)
from daemon.config_values import _convert, _Errors, _fmt, _hints
from daemon.errors import ConfigError

__all__ = ["AXES", "ENV_VARS", "AxisConfig", "Config", "ConfigError", "build_config",
           "default_socket_path", "default_state_dir", "duplicate_keys", "env_overrides",
           "load_config", "markdown_reference", "override"]


class _Override(typing.NamedTuple):
    path: str          # dotted key path, e.g. "axes.1x.mu" or "axes.all.mu"
    value: Any         # a typed value, or text (parsed by the key's type)
    source: str        # "environment AMBD_FS", "command line --rpm"
    text: bool         # value is text to be parsed


def env_overrides(environ: Mapping[str, str] | None = None) -> list[_Override]:
    env = os.environ if environ is None else environ
    out = []
    for var, path in ENV_VARS.items():
        if var in env and env[var] != "":
            out.append(_Override(path, env[var], f"environment {var}", True))
    return out


def override(path: str, value: Any, source: str = "command line") -> _Override:
    """A command-line override of one key path (``axes.all.X`` sets X on every axis)."""
    return _Override(path, value, source, isinstance(value, str))


# ------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------

def _build(cls, data, path: str, errs: _Errors, sources: dict, text_paths: set):
    """Build dataclass ``cls`` from mapping ``data`` (missing keys → defaults)."""
    prefix = path + "." if path else ""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        errs.add(path or "<top level>", data, f"a mapping of {cls.__name__} keys",
                 sources.get(path))
        return cls()
    hints = _hints(cls)
    by_key = {_yaml_key(cls, f.name): f for f in dataclasses.fields(cls)}
    for k in data:
        if k not in by_key:
            errs.unknown(f"{prefix}{k}", data[k], list(by_key), sources.get(f"{prefix}{k}"))
    kwargs = {}
    for key, f in by_key.items():
        tp = hints[f.name]
        kpath = prefix + key
        if tp is DriverConfig:
            kwargs[f.name] = build_driver(data.get(key), errs, sources, text_paths)
            continue
        if dataclasses.is_dataclass(tp):
            kwargs[f.name] = _build(tp, data.get(key), kpath, errs, sources, text_paths)
            continue
        if key not in data:
            continue
        ok, v = _convert(tp, data[key], f.metadata, kpath, errs, sources.get(kpath),
                         kpath in text_paths)
        if ok:
            kwargs[f.name] = v
    try:
        obj = cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - schema programming error
        raise ConfigError(f"{path}: {exc}") from None
    return obj


def _cross_checks(cfg: Config, errs: _Errors):
    for a, ax in cfg.axes.items():
        p = f"axes.{a}"
        if ax.mu_min > ax.mu_max:
            errs.add(f"{p}.mu_min", ax.mu_min, f"<= axes.{a}.mu_max ({ax.mu_max:g})")
        elif not (ax.mu_min <= ax.mu <= ax.mu_max):
            errs.add(f"{p}.mu", ax.mu, f"a number in [mu_min, mu_max] = "
                     f"[{ax.mu_min:g}, {ax.mu_max:g}]")
        if ax.error == "auto" and ax.algorithm != "sync":
            errs.add(f"{p}.error", ax.error, f"displacement or force with algorithm "
                     f"{ax.algorithm!r} (auto needs algorithm sync: its weight is the 1× correction)")
        nyq_h = cfg.fs / 2.0
        for h in ax.harmonics:
            if cfg.driver.kind == "sim" and h * cfg.driver.sim.rpm / 60.0 >= nyq_h:
                errs.add(f"{p}.harmonics", list(ax.harmonics),
                         f"harmonics below Nyquist: {h}× at {cfg.driver.sim.rpm:g} rpm is "
                         f"{h * cfg.driver.sim.rpm / 60.0:g} Hz >= fs/2 = {nyq_h:g} Hz")
    if cfg.safety.orbit_limit_m >= cfg.safety.displacement_limit_m:
        errs.add("safety.orbit_limit_m", cfg.safety.orbit_limit_m,
                 f"less than safety.displacement_limit_m ({cfg.safety.displacement_limit_m:g} m): "
                 "the orbit limit acts before the guard trips")
    if cfg.lms.identify_fmin_hz >= 0.49 * cfg.fs:
        errs.add("lms.identify_fmin_hz", cfg.lms.identify_fmin_hz,
                 f"a frequency below 0.49·fs = {0.49 * cfg.fs:g} Hz")
    taps = {cfg.axes[a].taps for a in AXES}
    if len(taps) > 1:
        t0 = cfg.axes["1x"].taps
        for a in AXES[1:]:
            if cfg.axes[a].taps != t0:
                errs.add(f"axes.{a}.taps", cfg.axes[a].taps,
                         f"the same taps on every axis (one FIR length for the bank; 1x has {t0})")
    fade = max(cfg.axes[a].fade_s for a in AXES)
    if cfg.safety.auto_reset.after_s < fade:
        errs.add("safety.auto_reset.after_s", cfg.safety.auto_reset.after_s,
                 f">= the longest axes.*.fade_s ({fade:g} s): the correction must have faded "
                 "out before an automatic reset")
    if cfg.safety.rpm_min >= cfg.safety.rpm_max:
        errs.add("safety.rpm_min", cfg.safety.rpm_min,
                 f"< safety.rpm_max ({cfg.safety.rpm_max:g})")
    if cfg.safety.sample_timeout_s < 1.0 / cfg.fs:
        errs.add("safety.sample_timeout_s", cfg.safety.sample_timeout_s,
                 f">= one sample period 1/fs = {1.0 / cfg.fs:g} s")
    n = cfg.telemetry.ring_records
    if n & (n - 1):
        errs.add("telemetry.ring_records", n, "a power of two (e.g. 8192)")
    check_driver(cfg.driver, cfg.fs, errs)
    if cfg.loop.affinity is not None and hasattr(os, "sched_getaffinity"):
        ncpu = os.cpu_count() or 1
        bad = [c for c in cfg.loop.affinity if c >= ncpu]
        if bad:
            errs.add("loop.affinity", list(cfg.loop.affinity),
                     f"CPU numbers below {ncpu} (this machine has CPUs 0..{ncpu - 1})")


def _set_path(raw: dict, parts: list[str], value, path: str, errs: _Errors, source: str):
    d = raw
    for i, p in enumerate(parts[:-1]):
        nxt = d.get(p)
        if nxt is None:
            nxt = {}
            d[p] = nxt
        elif not isinstance(nxt, dict):
            errs.add(".".join(parts[: i + 1]), nxt, "a mapping", source)
            return
        d = nxt
    d[parts[-1]] = value


def _expand_axes(raw: dict, errs: _Errors, inherited: set | None = None) -> dict:
    """``axes: {default: {...}, 1x: {...}}`` → one full mapping per axis.  ``inherited`` gets
    the (axis, key) pairs whose value came from ``default`` (errors name ``axes.default.KEY``,
    the key the user wrote)."""
    axes = raw.get("axes")
    if axes is None:
        return raw
    if not isinstance(axes, Mapping):
        errs.add("axes", axes, "a mapping with keys default, 1x, 1y, 2x, 2y")
        raw = dict(raw)
        raw.pop("axes")
        return raw
    axes = dict(axes)
    default = axes.pop("default", None) or {}
    if not isinstance(default, Mapping):
        errs.add("axes.default", default, "a mapping of axis keys")
        default = {}
    out = {}
    for k, v in axes.items():
        if k not in AXES:
            errs.unknown(f"axes.{k}", v, ("default",) + AXES)
            continue
        if v is None:
            v = {}
        if not isinstance(v, Mapping):
            errs.add(f"axes.{k}", v, "a mapping of axis keys")
            continue
        out[k] = {**default, **v}
    for a in AXES:
        out.setdefault(a, dict(default))
        if inherited is not None:
            inherited.update((a, key) for key in default if key not in (axes.get(a) or {}))
    raw = dict(raw)
    raw["axes"] = out
    return raw


def _explicit_mu_is_raw(raw: dict):
    """An axis whose configuration gives ``mu`` (in ``axes.default``, its own entry or an
    override) and no ``converge_s`` runs on that raw μ: ``converge_s`` 0.  The shipped default
    is the convergence schedule (``converge_s`` 0.2 s), which does not use ``mu``; a μ written
    down is meant to be used (docs/config.md)."""
    axes = raw.get("axes")
    if not isinstance(axes, dict):
        return
    for a, v in axes.items():
        if isinstance(v, dict) and "mu" in v and "converge_s" not in v:
            axes[a] = {**v, "converge_s": 0.0}


def _normalise_mode(raw: dict):
    c = raw.get("control")
    if isinstance(c, dict) and isinstance(c.get("mode"), str):
        s = c["mode"].strip()
        try:
            c["mode"] = int(s, 8) if not s.lower().startswith("0o") else int(s, 0)
        except ValueError:
            pass  # left as a string: the validator names it


def build_config(raw: Mapping | None, overrides: list[_Override] = ()) -> Config:
    """Validate a raw mapping (the parsed YAML) plus overrides into a :class:`Config`.

    Overrides are applied in order, later ones winning (pass environment first, then the
    command line).  Raises :class:`ConfigError` listing every problem.  Not RT-safe.
    """
    errs = _Errors()
    raw = copy.deepcopy(dict(raw or {})) if isinstance(raw, Mapping) or raw is None else raw
    if not isinstance(raw, dict):
        errs.add("<top level>", raw, "a mapping of top-level keys (fs, driver, loop, axes, ...)")
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(errs.items))
    inherited: set = set()
    raw = _expand_axes(raw, errs, inherited)
    sources: dict[str, str] = {}
    text_paths: set[str] = set()
    for ov in overrides:
        parts = ov.path.split(".")
        targets = [parts]
        if len(parts) >= 3 and parts[0] == "axes" and parts[1] == "all":
            targets = [["axes", a] + parts[2:] for a in AXES]
        for t in targets:
            if len(t) >= 3 and t[0] == "axes":
                inherited.discard((t[1], t[2]))     # this axis's value is the override's now
            p = ".".join(t)
            _set_path(raw, t, ov.value, p, errs, ov.source)
            sources[p] = ov.source
            if ov.text:
                text_paths.add(p)
            else:
                text_paths.discard(p)
    _normalise_mode(raw)
    _explicit_mu_is_raw(raw)
    cfg = _build(Config, raw, "", errs, sources, text_paths)
    # cross-key checks too, but none that involves a key already reported (it was defaulted)
    reported = {ln.split(":", 1)[0].split("[", 1)[0] for ln in errs.items}
    cross = _Errors()
    _cross_checks(cfg, cross)
    for ln in cross.items:
        path = ln.split(":", 1)[0]
        group = path.rsplit(".", 1)[0] if path.startswith("axes.") else path
        if not any(r == path or r.startswith(group + ".") for r in reported):
            errs.items.append(ln)
    if errs.items:
        raise ConfigError("invalid configuration:\n  "
                          + "\n  ".join(_name_defaults(errs.items, inherited)))
    return cfg


def _name_defaults(items: list[str], inherited: set) -> list[str]:
    """Errors about a value an axis took from ``axes.default`` are reported once, under
    ``axes.default.KEY`` (the key the user wrote), not once per axis; ``(for 1x, 2y)`` follows
    when the default applies to some axes only (the others give their own value)."""
    out: list[str | None] = []
    merged: dict[str, tuple[int, list[str]]] = {}
    for ln in items:
        path, sep, rest = ln.partition(":")
        parts = path.split(".")
        if sep and len(parts) >= 3 and parts[0] == "axes" and \
                (parts[1], parts[2].split("[", 1)[0]) in inherited:
            dpath = ".".join(["axes", "default"] + parts[2:])
            key = dpath + ":" + rest
            if key in merged:
                merged[key][1].append(parts[1])
            else:
                merged[key] = (len(out), [parts[1]])
                out.append(None)
            continue
        out.append(ln)
    for key, (i, axes) in merged.items():
        dpath, _, rest = key.partition(":")
        who = "" if len(axes) == len(AXES) else f" (for {', '.join(axes)})"
        out[i] = f"{dpath}{who}:{rest}"
    return [ln for ln in out if ln is not None]


def load_config(path: str | os.PathLike | None = None, overrides: list[_Override] = (),
                environ: Mapping[str, str] | None = None) -> Config:
    """Read ``path`` (YAML, safe-loaded; None = defaults only), apply the environment
    (:data:`ENV_VARS`) and then ``overrides`` (the command line), validate, return the frozen
    :class:`Config`.  Raises :class:`ConfigError` naming every bad key.  Not RT-safe."""
    raw: Any = {}
    if path is not None:
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.read()
            dups = duplicate_keys(text)
            if dups:
                raise ConfigError(f"config file {os.fspath(path)!r}: "
                                  + ("; ".join(dups) if len(dups) == 1
                                     else "\n  " + "\n  ".join(dups)))
            raw = yaml.safe_load(text)
        except FileNotFoundError:
            raise ConfigError(f"config file {os.fspath(path)!r}: no such file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"config file {os.fspath(path)!r}: cannot read: {exc}") from None
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            raise ConfigError(f"config file {os.fspath(path)!r}: not valid YAML{where}: "
                              f"{getattr(exc, 'problem', exc)}") from None
        if raw is None:
            raw = {}
        if not isinstance(raw, dict):
            raise ConfigError(f"config file {os.fspath(path)!r}: top level: got {_fmt(raw)}; "
                              "expected a mapping of keys (fs, driver, loop, axes, ...)")
    return build_config(raw, list(env_overrides(environ)) + list(overrides))


def duplicate_keys(text: str) -> list[str]:
    """Keys given twice in one YAML mapping, which ``yaml.safe_load`` would let pass (the last
    wins): ``"duplicate key axes.1x.mu at line 9 (first at line 4) ..."`` for each.  The text is
    composed (parsed into nodes, nothing constructed); a YAML syntax error is left for the
    loader to report."""
    try:
        loader = yaml.SafeLoader(text)
        try:
            root = loader.get_single_node()
        finally:
            loader.dispose()
    except yaml.YAMLError:
        return []
    out: list[str] = []
    seen_nodes: set[int] = set()

    def walk(node, path: str) -> None:
        if node is None or id(node) in seen_nodes:
            return
        seen_nodes.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first: dict[str, int] = {}
            for knode, vnode in node.value:
                if not isinstance(knode, yaml.ScalarNode):
                    continue
                key = knode.value
                if key == "<<":                 # a merge key: its mappings are walked alone
                    walk(vnode, path)
                    continue
                kpath = f"{path}.{key}" if path else key
                line = knode.start_mark.line + 1
                if key in first:
                    out.append(f"duplicate key {kpath} at line {line} (first at line "
                               f"{first[key]}); expected each key once in a mapping (YAML "
                               "would keep the last one silently)")
                else:
                    first[key] = line
                walk(vnode, kpath)
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                walk(item, f"{path}[{i}]")

    walk(root, "")
    return out


# ------------------------------------------------------------------------------------------
# python -m daemon.config
# ------------------------------------------------------------------------------------------

def _main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m daemon.config",
                                 description="check an ambd config file or print the reference")
    ap.add_argument("file", nargs="?", help="config file to validate")
    ap.add_argument("--markdown", action="store_true", help="print the key reference table")
    args = ap.parse_args(argv)
    if args.markdown:
        sys.stdout.write(markdown_reference())
        return 0
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    yaml.safe_dump(cfg.to_dict(), sys.stdout, sort_keys=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
