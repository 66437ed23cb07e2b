"""Bad model files give a ModelError naming the file, the key, the value and what is allowed."""
import re

import pytest

from stage_sim.config import load_design
from stage_sim.errors import ModelError

from conftest import MODELS

BASE_TEXT = (MODELS / "stage_proposed.toml").read_text()


def write(tmp_path, text):
    (tmp_path / "materials.toml").write_text((MODELS / "materials.toml").read_text())
    p = tmp_path / "stage.toml"
    p.write_text(text)
    return p


def replace(key, new_line):
    out, n = re.subn(rf"^{key} = .*$", new_line, BASE_TEXT, flags=re.M)
    assert n == 1, key
    return out


def assert_error(tmp_path, text, key, value_text, allowed_text):
    p = write(tmp_path, text)
    with pytest.raises(ModelError) as info:
        load_design(p)
    msg = str(info.value)
    assert str(p) in msg and key in msg and value_text in msg and allowed_text in msg, msg


def test_model_files_load():
    for name in ("stage_proposed.toml", "stage_baseline.toml"):
        d = load_design(MODELS / name)
        assert d.layout.size == pytest.approx(0.3)
        assert d.magnets.length == pytest.approx(0.06985)


def test_missing_file(tmp_path):
    with pytest.raises(ModelError, match="file not found"):
        load_design(tmp_path / "nope.toml")


def test_not_toml(tmp_path):
    assert_error(tmp_path, "name = [", "<file>", "stage.toml", "not valid TOML")


def test_missing_key(tmp_path):
    text = re.sub(r"^rib_height = .*\n", "", BASE_TEXT, flags=re.M)
    assert_error(tmp_path, text, "geometry.rib_height", "None", "missing")


def test_unknown_key(tmp_path):
    text = BASE_TEXT.replace("[geometry]\n", "[geometry]\nrib_heigth = 0.02\n")
    assert_error(tmp_path, text, "geometry.rib_heigth", "0.02", "unknown key")


@pytest.mark.parametrize("key,line,value,allowed", [
    ("base_thickness", "base_thickness = -1e-3", "-0.001", "allowed range [0.000635"),
    ("base_thickness", "base_thickness = 0.5e-3", "0.0005", "allowed range [0.000635"),
    ("rib_width", "rib_width = 0.8e-3", "0.0008", "allowed range [0.001"),
    ("diagonal_width", "diagonal_width = 0.0", "0.0", "allowed range [0.001"),
    ("rib_height", "rib_height = \"tall\"", "tall", "expected a number"),
    ("size", "size = 0.0", "0.0", "allowed range (0"),
])
def test_bad_geometry_values(tmp_path, key, line, value, allowed):
    assert_error(tmp_path, replace(key, line), key, value, allowed)


def test_diagonal_taller_than_ribs(tmp_path):
    text = replace("diagonal_height", "diagonal_height = 0.035")
    assert_error(tmp_path, text, "geometry.diagonal_height", "0.035", "must be <= rib_height")


def test_rib_does_not_fit(tmp_path):
    text = replace("rib_lines", "rib_lines = [0.0, 0.1495]")
    assert_error(tmp_path, text, "layout.rib_lines[1]", "0.1495", "must fit")


def test_magnets_do_not_fit(tmp_path):
    text = replace("length", "length = 0.16").replace("width = 0.06985", "width = 0.16")
    assert_error(tmp_path, text, "arrays[0].center", "0.115075", "must lie on the 0.3 m stage")


def test_sensor_off_the_surface(tmp_path):
    text = BASE_TEXT.replace("position = [0.141, 0.07615, 0.0]", "position = [0.141, 0.07615, 0.002]")
    assert_error(tmp_path, text, "sensors[0].position", "0.002", "must lie on the stage surface")


def test_sensor_on_magnet(tmp_path):
    from stage_sim.config import load_hardware
    from stage_sim.instruments import sensor_types

    text = BASE_TEXT.replace("position = [0.141, 0.07615, 0.0]", "position = [0.12, 0.12, 0.0]")
    design = load_design(write(tmp_path, text))
    with pytest.raises(ModelError, match=r"sensors\[0\].position.*magnet array"):
        sensor_types(design, load_hardware())


def test_unknown_sensor_type(tmp_path):
    from stage_sim.config import load_hardware
    from stage_sim.instruments import sensor_types

    text = BASE_TEXT.replace('type = "laser"', 'type = "sonar"', 1)
    design = load_design(write(tmp_path, text))
    with pytest.raises(ModelError, match=r"sensors\[4\].type.*'sonar'.*capacitive"):
        sensor_types(design, load_hardware())


def test_duplicate_sensor_names(tmp_path):
    assert_error(tmp_path, BASE_TEXT.replace('name = "z2"', 'name = "z1"'), "sensors", "z1", "distinct")


def test_placement_names_a_sensor(tmp_path):
    text = BASE_TEXT.replace('sensors = ["z1", "z2", "z3", "z4"]', 'sensors = ["z1", "z9"]')
    assert_error(tmp_path, text, "placement.sensors[1]", "z9", "one of the sensors")


def test_optimization_bounds_and_frozen(tmp_path):
    text = BASE_TEXT.replace("frozen = []", 'frozen = ["diagonal_height"]\nbounds = { base_thickness = [0.7e-3, 2e-3] }')
    d = load_design(write(tmp_path, text))
    b = d.parameter_bounds()
    assert b["base_thickness"] == (0.7e-3, 2e-3)
    assert b["diagonal_height"] == (d.geometry.diagonal_height,) * 2
    assert b["rib_width"] == (1e-3, 8e-3)  # the family's declared limits
    bad = BASE_TEXT.replace("frozen = []", "bounds = { base_thickness = [0.1e-3, 2e-3] }")
    assert_error(tmp_path, bad, "optimization.bounds.base_thickness", "0.0001", "the family's limits")
    own = BASE_TEXT.replace("frozen = []", "bounds = { base_thickness = [1e-3, 2e-3] }")
    assert_error(tmp_path, own, "geometry.base_thickness", "0.000737157", "outside its own optimization bounds")
    unknown = BASE_TEXT.replace("frozen = []", 'frozen = ["rib_count"]')
    assert_error(tmp_path, unknown, "optimization.frozen[0]", "rib_count", "one of")


def test_bad_name_is_refused(tmp_path):
    text = BASE_TEXT.replace('name = "proposed"', 'name = "../../escape"')
    assert_error(tmp_path, text, "name", "../../escape", "letters, digits")


def test_omega_order(tmp_path):
    text = replace("omega_high", "omega_high = 100.0")
    assert_error(tmp_path, text, "control.omega_high", "100.0", "must exceed control.omega_low")


def test_cli_prints_error_without_traceback(tmp_path, capsys):
    from stage_sim.cli import main

    p = write(tmp_path, replace("rib_width", "rib_width = 0.5e-3"))
    assert main(["modes", str(p)]) == 2
    err = capsys.readouterr().err
    assert "geometry.rib_width" in err and "Traceback" not in err
