"""hil_sim.params: the plant parameter file is validated, errors name the key path."""

from __future__ import annotations

import copy

import pytest
import yaml
from hypothesis import given, settings, strategies as st

from hil_sim.params import DEFAULT_PATH, ParamError, Params, load_params

DOC = yaml.safe_load(DEFAULT_PATH.read_text())


def _write(tmp_path, doc, name="p.yaml"):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(doc))
    return p


def _with(section, key, value):
    d = copy.deepcopy(DOC)
    d[section][key]["value"] = value
    return d


def test_default_file_loads_and_has_provenance_everywhere():
    p = load_params()
    assert isinstance(p, Params)
    for sec, body in DOC.items():
        for key, leaf in body.items():
            assert set(leaf) == {"value", "unit", "source"}, f"{sec}.{key}"
            src = leaf["source"]
            assert src.split(":")[0] in ("paper", "fitted", "chosen"), f"{sec}.{key}: {src}"
    # what the paper fixes is what the file says
    assert p.sensor.lin_v_per_m == 5000.0 and p.sensor.cubic_v_per_m3 == 24e9
    assert (p.controller.gain, p.controller.zero_s, p.controller.pole1_s, p.controller.pole2_s) == (1.41, 8.9e-4, 3.3e-4, 2.2e-5)
    assert p.actuator.gap_m == 4e-4 and p.actuator.bias_a == 0.5


def test_frozen():
    p = load_params()
    with pytest.raises(Exception):
        p.rotor.mass_kg = 1.0  # type: ignore[misc]


def test_overrides_dotted_and_double_underscore():
    assert load_params(**{"rotor.mass_kg": 0.6}).rotor.mass_kg == 0.6
    assert load_params(rotor__mass_kg=0.7).rotor.mass_kg == 0.7
    assert load_params().replace(**{"tach.duty": 0.25}).tach.duty == 0.25


@pytest.mark.parametrize("section,key,value,expect", [
    ("rotor", "mass_kg", -0.5, "rotor.mass_kg"),
    ("rotor", "mass_kg", 0.0, "rotor.mass_kg"),
    ("actuator", "gap_m", 0.0, "actuator.gap_m"),
    ("actuator", "gap_m", -4e-4, "actuator.gap_m"),
    ("rotor", "inertia_kg_m2", -1.0, "rotor.inertia_kg_m2"),
    ("tach", "duty", 1.5, "tach.duty"),
    ("bending", "damping_ratio", [0.005, 1.2], "bending.damping_ratio"),
    ("bending", "freq_hz", [3000.0, 1000.0], "bending.freq_hz"),
    ("integration", "substeps", 0, "integration.substeps"),
    ("touchdown", "clearance_m", 5e-4, "touchdown.clearance_m"),     # beyond the 0.4 mm gap
    ("actuator", "current_limit_a", 0.8, "actuator.current_limit_a"),  # coil current < 0
    ("rotor", "bearing_from_end_m", 0.2, "rotor.bearing_from_end_m"),  # past the centre
])
def test_non_physical_values_refused_naming_key_value_and_expectation(tmp_path, section, key, value, expect):
    with pytest.raises(ParamError) as ei:
        load_params(_write(tmp_path, _with(section, key, value)))
    msg = str(ei.value)
    assert expect in msg
    assert "expected" in msg
    assert str(value) in msg          # the bad value itself


@pytest.mark.parametrize("section,key,value,expect", [
    ("rotor", "mass_kg", "heavy", "expected a number"),
    ("rotor", "mass_kg", True, "expected a number"),
    ("integration", "substeps", 4.5, "expected an integer"),
    ("bending", "freq_hz", 1000.0, "list of two numbers"),
    ("rotor", "mass_kg", float("nan"), "finite"),
])
def test_wrong_types_refused(tmp_path, section, key, value, expect):
    with pytest.raises(ParamError) as ei:
        load_params(_write(tmp_path, _with(section, key, value)))
    assert f"{section}.{key}" in str(ei.value)
    assert expect in str(ei.value)


def test_yaml_exponent_without_sign_gets_a_hint(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_text(DEFAULT_PATH.read_text().replace("value: 5.0e+7", "value: 5.0e7"))
    with pytest.raises(ParamError, match=r"touchdown.stiffness_n_per_m.*1.0e\+7"):
        load_params(p)


def test_unknown_key_and_section_refused(tmp_path):
    d = copy.deepcopy(DOC)
    d["rotor"]["colour"] = {"value": 1.0, "unit": "1", "source": "chosen: x"}
    with pytest.raises(ParamError, match=r"rotor\.colour: unknown key"):
        load_params(_write(tmp_path, d))
    d = copy.deepcopy(DOC)
    d["gearbox"] = {}
    with pytest.raises(ParamError, match="unknown section 'gearbox'"):
        load_params(_write(tmp_path, d))
    with pytest.raises(ParamError, match=r"rotor\.colour: unknown key"):
        load_params(**{"rotor.colour": 1.0})
    with pytest.raises(ParamError, match="unknown parameter"):
        load_params(colour=1.0)


def test_missing_key_missing_provenance_and_bad_files(tmp_path):
    d = copy.deepcopy(DOC)
    del d["actuator"]["bias_a"]
    with pytest.raises(ParamError, match=r"actuator\.bias_a: missing key"):
        load_params(_write(tmp_path, d))
    d = copy.deepcopy(DOC)
    d["actuator"]["bias_a"]["source"] = ""
    with pytest.raises(ParamError, match=r"actuator\.bias_a\.source"):
        load_params(_write(tmp_path, d))
    d = copy.deepcopy(DOC)
    d["actuator"]["bias_a"] = 0.5          # a bare value without unit and source
    with pytest.raises(ParamError, match=r"actuator\.bias_a: expected a mapping"):
        load_params(_write(tmp_path, d))
    with pytest.raises(ParamError, match="cannot read"):
        load_params(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rotor: [1, 2\n")
    with pytest.raises(ParamError, match="not valid YAML"):
        load_params(bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ParamError, match="expected a mapping of sections"):
        load_params(bad)


_KEYS = [(s, k) for s, body in DOC.items() for k in body]


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(_KEYS),
       st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                 st.text(max_size=8), st.lists(st.floats(-1e4, 1e4), max_size=3)))
def test_any_value_either_loads_or_raises_param_error(sk, value):
    section, key = sk
    try:
        p = load_params(**{f"{section}.{key}": value})
    except ParamError as exc:
        assert f"{section}." in str(exc)   # names the key path (or a key it constrains)
    else:
        assert isinstance(p, Params)
