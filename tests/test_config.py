"""Scenario presets load into a validated config; bad values name the field."""

from __future__ import annotations

import pytest

from services.common.config import ConfigError
from services.env.config import WorldConfig, load_scenario


@pytest.mark.parametrize("name, grid, uavs, survivors, debris, steps", [
    ("tiny", (12, 12, 4), 3, 10, 2, 40), ("small", (24, 24, 6), 10, 50, 30, 100),
    ("paper", (128, 128, 10), 150, 500, 1500, 300),
])
def test_presets_match_the_design(name, grid, uavs, survivors, debris, steps):
    cfg = load_scenario(name)
    assert (cfg.size_x, cfg.size_y, cfg.size_z) == grid
    assert (cfg.uavs, cfg.survivors, cfg.debris, cfg.max_steps) == (uavs, survivors, debris, steps)
    assert cfg.name == name


def test_overrides_apply_and_are_validated():
    assert load_scenario("paper", uavs=50).uavs == 50
    with pytest.raises(ConfigError, match=r"^uavs: 0 is out of range \[1, "):
        load_scenario("paper", uavs=0)


@pytest.mark.parametrize("field, value, message", [
    ("layers", 5, r"layers: 5 is out of range \[1, 4\]"),
    ("rpr", 0, r"rpr: 0 is out of range"),
    ("size_x", 2.5, r"size_x: expected int"),
    ("disaster", "flood", r"disaster: 'flood' is not one of typhoon"),
    ("detect_p_max", float("nan"), r"detect_p_max: must be a finite number"),
    ("severity_probs", (0.5, 0.5, 0.5), r"severity_probs: must sum to 1"),
    ("severity_probs", (1.0,), r"severity_probs: expected 3"),
    ("uavs", 100_000, r"uavs: 100000 do not fit"),
    ("spawn", "sky", r"spawn: 'sky' is not one of"),
])
def test_bad_values_name_the_field(field, value, message):
    with pytest.raises(ConfigError, match=message):
        WorldConfig(**{field: value})


def test_unknown_field_and_bad_files(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("size_x: 12\nsizex: 4\n")
    with pytest.raises(ConfigError, match="sizex: unknown field"):
        load_scenario(str(path))
    path.write_text("size_x: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_scenario(str(path))
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        load_scenario("huge")
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(str(tmp_path / "missing.yaml"))
