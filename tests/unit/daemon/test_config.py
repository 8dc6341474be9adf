"""daemon.config: every error names key path, value and expectation; precedence; examples load."""

from __future__ import annotations

import dataclasses
import pathlib

import pytest
import yaml
from hypothesis import given, settings, strategies as st

from daemon.config import (AXES, ENV_VARS, Config, build_config, default_socket_path,
                           load_config, markdown_reference, override)
from daemon.errors import ConfigError

ROOT = pathlib.Path(__file__).resolve().parents[3]
EXAMPLES = sorted((ROOT / "systemd").glob("ambd-*.yaml"))


def errors_of(raw, overrides=(), environ=None):
    with pytest.raises(ConfigError) as ei:
        if environ is not None:
            from daemon.config import env_overrides
            build_config(raw, list(env_overrides(environ)) + list(overrides))
        else:
            build_config(raw, list(overrides))
    return str(ei.value)


def test_defaults_are_valid_and_frozen():
    cfg = build_config({})
    assert cfg.fs == 2000.0 and cfg.driver.kind == "sim"
    assert cfg.control.mode == 0o660
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.fs = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.axes["1x"].mu = 1.0  # type: ignore[misc]


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_files_load(path):
    cfg = load_config(path, environ={})
    assert isinstance(cfg, Config)
    kind = path.stem.split("-")[1]
    assert cfg.driver.kind == kind
    # round trip: the resolved config re-validates to the same object
    assert build_config(cfg.to_dict()) == cfg


def test_all_three_example_files_exist():
    assert {p.stem for p in EXAMPLES} >= {"ambd-sim", "ambd-serial", "ambd-can"}


# (raw config, key path, bad value text, expectation text)
BAD = [
    ({"fs": -1}, "fs", "-1", "[100, 50000]"),
    ({"fs": "fast"}, "fs", "'fast'", "a finite number"),
    ({"fs": float("nan")}, "fs", "nan", "finite"),
    ({"fs": True}, "fs", "True", "a finite number"),
    ({"driver": {"kind": "usb"}}, "driver.kind", "'usb'", "'can', 'serial', 'sim'"),
    ({"driver": {"sim": {"mode": "fast"}}}, "driver.sim.mode", "'fast'", "'realtime', 'lockstep'"),
    ({"driver": {"sim": {"seed": 1.5}}}, "driver.sim.seed", "1.5", "an integer"),
    ({"driver": {"serial": {"url": ""}}}, "driver.serial.url", "''", "non-empty string"),
    ({"driver": {"serial": {"exclusive": "yes"}}}, "driver.serial.exclusive", "'yes'",
     "true or false"),
    # the driver sections are the drivers' own keywords, refused or checked in their words
    ({"driver": {"can": {"bus": ["socketcan"]}}}, "driver.can.bus", "['socketcan']",
     "the can driver takes bus= only in code"),
    ({"driver": {"can": {"bus_config": ["socketcan"]}}}, "driver.can.bus_config",
     "['socketcan']", "mapping"),
    ({"driver": {"can": {"interface": "virtual", "x": [1]}}}, "driver.can.x", "[1]", "scalar"),
    ({"driver": {"kind": "can", "can": {"channel": "vcan0"}}},
     "driver.can.interface", "None", "python-can interface"),
    ({"driver": {"sim": {"bogus": 1}}}, "driver.sim.bogus", "1",
     "unknown key of the sim driver; expected one of its keys: fs, rpm, rpm_ramp"),
    ({"driver": {"sim": {"rpm": 70000}}}, "driver.sim.rpm", "70000", "0 .. 60000 rpm"),
    ({"driver": {"sim": {"fs": 1000}}}, "driver.sim.fs", "1000", "the top-level fs"),
    ({"driver": {"sim": {"watchdog_ms": 0}}}, "driver.sim.watchdog_ms", "0", "0.001 .. 65.535"),
    ({"driver": {"kind": "serial", "serial": {"url": "loop://", "baudrate": 5}}},
     "driver.serial.baudrate", "5", "1200 .. 20000000"),
    ({"driver": {"serial": {"plant": 1}}}, "driver.serial.plant", "1",
     "unknown key of the serial driver; expected one of its keys: url, baudrate"),
    ({"driver": {"serial": 3}}, "driver.serial", "3", "a mapping of the serial driver's keys"),
    ({"loop": {"priority": 120}}, "loop.priority", "120", "[0, 99]"),
    ({"loop": {"affinity": [0, "a"]}}, "loop.affinity[1]", "'a'", "an integer"),
    ({"loop": {"affinity": [999]}}, "loop.affinity", "[999]", "CPU numbers below"),
    ({"loop": {"affinity": []}}, "loop.affinity", "[]", "at least 1"),
    ({"loop": {"clocking": "tsc"}}, "loop.clocking", "'tsc'", "'driver', 'timer'"),
    ({"loop": {"prio": 80}}, "loop.prio", "80", "allowed here: clocking, priority"),
    ({"bogus": 1}, "bogus", "1", "allowed here: fs, driver"),
    ({"axes": {"3x": {}}}, "axes.3x", "{}", "default, 1x, 1y, 2x, 2y"),
    ({"axes": {"1x": {"mu": 0.5}}}, "axes.1x.mu", "0.5", "[mu_min, mu_max] = [0, 0.1]"),
    ({"axes": {"default": {"mu": -0.1}}}, "axes.default.mu", "-0.1", ">= 0"),
    ({"axes": {"1y": {"mu_min": 0.2, "mu_max": 0.1}}}, "axes.1y.mu_min", "0.2", "<= axes.1y.mu_max"),
    ({"axes": {"2x": {"taps": 0}}}, "axes.2x.taps", "0", "[1, 512]"),
    ({"axes": {"1x": {"leakage": 1.0}}}, "axes.1x.leakage", "1.0", "[0, 1)"),
    ({"axes": {"1x": {"algorithm": "rls"}}}, "axes.1x.algorithm", "'rls'", "'paper', 'fxlms', 'sync'"),
    ({"axes": {"1x": {"reference": "cos"}}}, "axes.1x.reference", "'cos'", "'pulse-zero-mean'"),
    ({"axes": {"1x": {"harmonics": [1, 1]}}}, "axes.1x.harmonics", "[1, 1]", "no repeated"),
    ({"axes": {"1x": {"harmonics": 2}}}, "axes.1x.harmonics", "2", "a list of integers"),
    ({"axes": {"1x": {"harmonics": [6]}}}, "axes.1x.harmonics", "[6]", "below Nyquist"),
    ({"axes": {"1x": {"error": "current"}}}, "axes.1x.error", "'current'", "'displacement', 'force'"),
    ({"axes": {"1x": {"clamp_v": 0}}}, "axes.1x.clamp_v", "0", "(0, 10]"),
    ({"axes": {"1x": {"slew_v_per_s": -5}}}, "axes.1x.slew_v_per_s", "-5", "(0, 1e+07]"),
    ({"axes": {"1x": {"fade_s": "slow"}}}, "axes.1x.fade_s", "'slow'", "a finite number"),
    ({"axes": {"1x": {"enabled": 1}}}, "axes.1x.enabled", "1", "true or false"),
    ({"axes": {"1x": 3}}, "axes.1x", "3", "a mapping"),
    ({"axes": [1]}, "axes", "[1]", "a mapping"),
    ({"safety": {"rpm_min": 5e4}}, "safety.rpm_min", "50000.0", "< safety.rpm_max"),
    ({"safety": {"sample_timeout_s": 0.0001}}, "safety.sample_timeout_s", "0.0001", "[0.0005, 1]"),
    ({"fs": 1000, "safety": {"sample_timeout_s": 0.0006}}, "safety.sample_timeout_s", "0.0006",
     "one sample period"),
    ({"control": {"mode": "0999"}}, "control.mode", "'0999'", "an integer"),
    ({"control": {"mode": 0o1777}}, "control.mode", "1023", "[0o0, 0o777]"),
    ({"control": {"socket": 5}}, "control.socket", "5", "string"),
    ({"telemetry": {"ring_records": 1000}}, "telemetry.ring_records", "1000", "power of two"),
    ({"telemetry": {"decimation": 0}}, "telemetry.decimation", "0", "[1, 10000]"),
    ({"sensor": {"lin_v_per_m": 0}}, "sensor.lin_v_per_m", "0", "> 0"),
    ({"logging": {"format": "xml"}}, "logging.format", "'xml'", "'auto', 'json', 'console'"),
    ({"driver": 7}, "driver", "7", "mapping"),
]


@pytest.mark.parametrize("raw,path,value,expected", BAD, ids=[b[1] + "=" + b[2] for b in BAD])
def test_every_error_names_path_value_and_expectation(raw, path, value, expected):
    msg = errors_of(raw)
    line = next((ln for ln in msg.splitlines() if ln.strip().startswith(path + ":")), None)
    assert line is not None, msg
    assert value in line and expected in line and "expected" in line, line


def test_all_errors_are_reported_together():
    msg = errors_of({"fs": "x", "driver": {"kind": "usb"}, "axes": {"1x": {"taps": -1}}})
    assert "fs:" in msg and "driver.kind:" in msg and "axes.1x.taps:" in msg


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.yaml", environ={})
    bad = tmp_path / "bad.yaml"
    bad.write_text("fs: [1,\n")
    with pytest.raises(ConfigError, match=r"not valid YAML at line \d+"):
        load_config(bad, environ={})
    top = tmp_path / "top.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_config(top, environ={})
    # safe_load: no python object tags
    evil = tmp_path / "evil.yaml"
    evil.write_text("fs: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(evil, environ={})
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config(empty, environ={}) == build_config({})


def test_axes_default_and_per_axis_override():
    cfg = build_config({"axes": {"default": {"mu": 0.02, "taps": 10}, "1x": {"mu": 0.03}}})
    assert cfg.axes["1x"].mu == 0.03 and cfg.axes["1x"].taps == 10
    assert all(cfg.axes[a].mu == 0.02 for a in AXES[1:])


def test_octal_mode_forms():
    assert build_config({"control": {"mode": "0600"}}).control.mode == 0o600
    assert build_config({"control": {"mode": "0o640"}}).control.mode == 0o640
    assert build_config(yaml.safe_load("control: {mode: 0660}")).control.mode == 0o660


def test_precedence_cli_over_env_over_file_over_default(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("driver: {sim: {rpm: 6000}}\nfs: 4000\n")
    assert load_config(None, environ={}).driver.sim.rpm == 12000.0            # default
    assert load_config(f, environ={}).driver.sim.rpm == 6000.0                # file
    env = {"AMBD_SIM_RPM": "9000", "AMBD_SOCKET": "/tmp/x.sock"}
    cfg = load_config(f, environ=env)
    assert cfg.driver.sim.rpm == 9000.0 and cfg.control.socket == "/tmp/x.sock"  # env
    assert cfg.fs == 4000.0                                                   # file kept
    cfg = load_config(f, [override("driver.sim.rpm", 3000.0, "command line --rpm")], environ=env)
    assert cfg.driver.sim.rpm == 3000.0                                       # cli
    assert cfg.control.socket == "/tmp/x.sock"


def test_env_values_are_parsed_and_errors_name_the_variable():
    cfg = build_config({}, [])
    from daemon.config import env_overrides
    cfg = build_config({}, env_overrides({"AMBD_LOOP_AFFINITY": "0,1", "AMBD_LOOP_PRIORITY": "50",
                                          "AMBD_DRIVER": "sim", "AMBD_CAN_CHANNEL": "vcan0"}))
    assert cfg.loop.affinity == (0, 1) and cfg.loop.priority == 50
    assert cfg.driver.can.channel == "vcan0"
    msg = errors_of({}, environ={"AMBD_LOOP_PRIORITY": "high"})
    assert "loop.priority: got 'high' (from environment AMBD_LOOP_PRIORITY)" in msg
    msg = errors_of({}, [override("axes.all.mu", 2.0, "command line --mu")])
    assert "axes.1x.mu: got 2.0 (from command line --mu)" in msg or "axes.1x.mu" in msg


def test_axes_all_override_sets_every_axis():
    cfg = build_config({}, [override("axes.all.enabled", True)])
    assert all(cfg.axes[a].enabled for a in AXES)


def test_env_var_table_paths_are_real_keys():
    for var, path in ENV_VARS.items():
        # a bad value at each path must be refused naming that path and the variable
        msg = errors_of({}, environ={var: "\0bad"})
        assert path in msg and var in msg, (var, msg)


def test_driver_keys_are_the_drivers_keywords():
    """driver.<kind> takes what the driver's constructor takes: watchdog_ms for every driver
    (it was missing for sim and serial while the config repeated the drivers' arguments)."""
    import drivers
    for kind, extra in (("sim", {}), ("serial", {"url": "loop://"}),
                        ("can", {"interface": "virtual", "channel": "x"})):
        cfg = build_config({"driver": {"kind": kind, kind: {"watchdog_ms": 30, **extra}}})
        kw = cfg.driver_kwargs()
        assert kw["watchdog_ms"] == 30.0 and getattr(cfg.driver, kind).watchdog_ms == 30.0
        assert all(kw[k] == v for k, v in extra.items())
        cls = drivers.driver_class(kind)
        # every key the config lets through is one the driver takes, with the driver's default
        keys = set(cls.config_keys()) - {"fs"}
        assert set(kw) - {"fs"} == keys | set(extra)
    assert "fs" in build_config({"fs": 4000}).driver_kwargs() and \
        build_config({"fs": 4000}).driver_kwargs()["fs"] == 4000.0
    cfg = build_config({}, env_overrides_for({"AMBD_SIM_MODE": "lockstep", "AMBD_SIM_RPM": "900"}))
    assert cfg.driver.sim.mode == "lockstep" and cfg.driver.sim.rpm == 900.0


def env_overrides_for(environ):
    from daemon.config import env_overrides
    return list(env_overrides(environ))


def test_every_driver_key_is_documented():
    """docs/config.md's meaning column comes from each driver's config_doc: it covers exactly
    the driver's configuration keys."""
    import drivers
    for kind in drivers.kinds():
        cls = drivers.driver_class(kind)
        assert set(cls.config_doc) == set(cls.config_keys()), kind


def test_default_socket_path():
    assert default_socket_path({"RUNTIME_DIRECTORY": "/run/ambd"}) == "/run/ambd/control.sock"
    assert default_socket_path({"XDG_RUNTIME_DIR": "/run/user/5"}) == "/run/user/5/ambd/control.sock"
    assert default_socket_path({}).startswith("/tmp/ambd-")


def test_docs_reference_matches_code():
    page = (ROOT / "docs" / "config.md").read_text()
    assert markdown_reference() in page, "docs/config.md is stale: regenerate with " \
        "`python -m daemon.config --markdown`"


@settings(max_examples=150, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(
                        st.sampled_from(["fs", "driver", "kind", "axes", "1x", "mu", "loop",
                                         "priority", "default", "x", "sim", "rpm", "control",
                                         "mode", "bus", "harmonics"]), c, max_size=4),
                    max_leaves=12))
def test_arbitrary_input_gives_config_or_config_error(raw):
    try:
        cfg = build_config(raw if isinstance(raw, dict) else {"fs": raw})
    except ConfigError as exc:
        for line in str(exc).splitlines()[1:]:
            assert "expected" in line
    else:
        assert isinstance(cfg, Config)


# ------------------------------------------------------------------------------------------
# what the user typed: duplicate keys, errors in axes.default (issue 11)

def _ambd(*argv):
    import subprocess
    import sys
    return subprocess.run([sys.executable, "-m", "daemon.cli", *argv], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)


def test_duplicate_keys_are_refused_naming_the_key_and_both_lines(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("fs: 2000\n"                # 1
                 "axes:\n"                   # 2
                 "  1x:\n"                   # 3
                 "    mu: 0.01\n"            # 4
                 "    mu: 0.02\n"            # 5
                 "driver:\n"                 # 6
                 "  kind: sim\n"             # 7
                 "axes:\n"                   # 8
                 "  default: {mu: 0.03}\n")  # 9
    r = _ambd("--check-config", "--config", str(f))
    print(r.stderr)
    assert r.returncode == 2 and r.stdout == ""
    assert "duplicate key axes at line 8 (first at line 2)" in r.stderr
    assert "duplicate key axes.1x.mu at line 5 (first at line 4)" in r.stderr
    assert str(f) in r.stderr
    # the same file without the repeats loads
    f.write_text("fs: 2000\naxes:\n  1x:\n    mu: 0.02\ndriver:\n  kind: sim\n")
    assert load_config(f, environ={}).axes["1x"].mu == 0.02
    # the same key in two different mappings is no duplicate
    f.write_text("axes:\n  1x: {mu: 0.02}\n  2x: {mu: 0.02}\n")
    assert load_config(f, environ={}).axes["2x"].mu == 0.02


def test_a_bad_default_is_reported_once_under_the_key_written(tmp_path):
    f = tmp_path / "default.yaml"
    f.write_text("axes:\n  default: {mu: 0.5}\n")
    r = _ambd("--check-config", "--config", str(f))
    print(r.stderr)
    assert r.returncode == 2
    lines = [ln.strip() for ln in r.stderr.splitlines() if ".mu" in ln]
    assert lines == ["axes.default.mu: got 0.5; expected a number in [mu_min, mu_max] = "
                     "[0, 0.1]"], r.stderr
    # an axis giving its own value is not covered by the default's error
    msg = errors_of({"axes": {"default": {"mu": 0.5}, "2x": {"mu": 0.01}}})
    assert "axes.default.mu (for 1x, 1y, 2y): got 0.5" in msg and "2x" not in msg.replace(
        "1x, 1y, 2y", "")
    # an error in the axis's own key keeps the axis's path
    msg = errors_of({"axes": {"default": {"mu": 0.01}, "1y": {"taps": 0}}})
    assert "axes.1y.taps: got 0" in msg and "default" not in msg
    # an override of every axis is no longer the default's value
    msg = errors_of({"axes": {"default": {"mu": -1}}}, [override("axes.1x.mu", 0.02)])
    assert "axes.default.mu (for 1y, 2x, 2y): got -1" in msg

