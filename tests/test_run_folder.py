"""Run folders' config files: a saved config reads back as it was; a config of another version is refused by name."""

from __future__ import annotations

import dataclasses
import json

import pytest

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments.run_folder import load_config, save_config


@dataclasses.dataclass
class _Group:
    policy: str = "reference"
    sizes: tuple[int, ...] = (64, 64)


@dataclasses.dataclass
class _Config:
    seed: int = 0
    group: _Group = dataclasses.field(default_factory=_Group)


def test_a_saved_config_reads_back_and_a_missing_field_keeps_its_default(tmp_path):
    config = _Config(seed=3, group=_Group(policy="categorical", sizes=(8,)))
    path = save_config(tmp_path / "config.json", config)
    assert load_config(_Config, path) == config
    path.write_text(json.dumps({"seed": 5}))
    assert load_config(_Config, path) == _Config(seed=5)


def test_settings_this_recipe_does_not_read_are_refused_not_dropped(tmp_path):
    """A run folder written before a setting moved into a group (``evaluator: "categorical"`` then, a group now) or
    with a setting since removed: resuming it would silently run the defaults, so it is a named ConfigError."""
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"seed": 1, "group": "categorical"}))
    with pytest.raises(ConfigError, match="setting 'group' is 'categorical'"):
        load_config(_Config, path)
    path.write_text(json.dumps({"seed": 1, "evaluator_lr": 1e-3, "group": {"policy": "x", "width": 4}}))
    with pytest.raises(ConfigError, match=r"\['evaluator_lr'\] are not read"):
        load_config(_Config, path)
    path.write_text(json.dumps({"seed": 1, "group": {"policy": "x", "width": 4}}))
    with pytest.raises(ConfigError, match=r"\['group.width'\] are not read"):
        load_config(_Config, path)
    assert load_config(_Config, path, partial=True) == _Config(seed=1, group=_Group(policy="x"))
