"""The optional extras [ray] and [sb3]: without one, what needs it says which extra to install."""

from __future__ import annotations

import re

import pytest

from cgraph_trl.errors import MissingExtraError
from cgraph_trl.experiments import extras, methods, runner

MISSING = "cgraph_trl_no_such_module"


def test_a_missing_extra_raises_naming_the_install_command(monkeypatch):
    """require_extra of an extra whose module is absent raises MissingExtraError with ``pip install -e ".[sb3]"``."""
    monkeypatch.setitem(extras.EXTRAS, "sb3", MISSING)
    assert not extras.is_installed("sb3")
    with pytest.raises(MissingExtraError, match=re.escape('pip install -e ".[sb3]"')):
        extras.require_extra("sb3", needed_by="recipes/train_sb3_sac.py")


def test_the_ray_backend_without_ray_names_the_ray_extra(monkeypatch, tmp_path):
    """run_all(backend="ray") without Ray raises MissingExtraError naming ``[ray]`` before it runs anything."""
    monkeypatch.setitem(extras.EXTRAS, "ray", MISSING)
    spec = runner.RunSpec(name="sac/seed_0", folder=str(tmp_path / "sac"), script="recipes/train_sac.py", args=())
    with pytest.raises(MissingExtraError, match=re.escape('pip install -e ".[ray]"')):
        runner.run_all([spec], backend="ray", report=lambda line: None)
    assert not (tmp_path / "sac").exists()


def test_the_comparison_refuses_its_sb3_row_without_stable_baselines3(monkeypatch):
    """The comparison's ``sb3`` method is unavailable, with the install command as the reason."""
    monkeypatch.setitem(extras.EXTRAS, "sb3", MISSING)

    class Task:
        name = "fake"
        methods = ()
        internal_agents: dict = {}
        external_agents: dict = {}
        env_options = None
        gym_id = "cgraph/CartStemContact-v0"
        demonstrator = None
        evaluator_rule = None

    assert 'pip install -e ".[sb3]"' in methods.available_methods(Task)["sb3"]
