"""Fixtures of the recipe tests: a reference run that several test files read, made once per session."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType, SimpleNamespace

import pytest
from recipe_loader import load_recipe

from cgraph_trl.experiments.config import CollectorConfig, EnvConfig, LoggerConfig


def rod_graph_config(recipe: ModuleType, root: Path):
    """The RodManipulator graph agent (collision Selector, SAC internal agents, the expert options), tiny: 120 env
    steps in batches of 20 (2 envs), evaluations of 2 episodes at 60 and 120, a checkpoint every 40, the swap
    evaluation on 2 episodes; ``recipe``: a loaded train_graph.py."""
    return recipe.Config(
        task="rod_manipulator", transfer_episodes=2, env=EnvConfig(num_envs=2, eval_episodes=2),
        collector=CollectorConfig(total_frames=120, steps_per_batch=10, warmup_frames=20, eval_interval=60),
        buffer=recipe.BufferConfig(batch_size=8), network=recipe.GraphNetworkConfig(num_cells=16, depth=1),
        logger=LoggerConfig(root=str(root), progress=False, checkpoint_interval=40))


@pytest.fixture(scope="session")
def rod_graph_run(tmp_path_factory) -> SimpleNamespace:
    """One run of :func:`rod_graph_config` through train_graph.py's ``main``, made once for the session (the
    RodManipulator runs are the slow ones): test_recipes_smoke.py checks its outputs, test_train_graph_resume.py
    resumes a stopped copy against it. ``run_dir``: its folder (read it, do not write it); ``config(recipe, root)``:
    the same configuration under another root."""
    recipe = load_recipe("train_graph.py", "train_graph_rod_reference")
    root = tmp_path_factory.mktemp("rod_graph_run")
    summary = recipe.main(rod_graph_config(recipe, root))
    assert summary["frames"] == 120
    (run_dir,) = (root / "train_graph").iterdir()
    return SimpleNamespace(run_dir=run_dir, config=rod_graph_config)
