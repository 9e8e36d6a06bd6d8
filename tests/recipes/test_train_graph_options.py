"""recipes/train_graph.py's options that change what is learned or routed, on tiny CartStemContact runs in this
process: frozen Evaluators (``--evaluator.no-learn``) and the boundary penalty's mode (``--penalty-mode``)."""

from __future__ import annotations

import dataclasses

import cgraph_envs
import pytest
import torch
from recipe_loader import load_recipe

from cgraph_trl.experiments.config import CollectorConfig, EnvConfig, LoggerConfig
from cgraph_trl.experiments.graph_agent import build_graph_agent
from cgraph_trl.experiments.training import load_task, make_env
from cgraph_trl.trainer import seed_everything

train = load_recipe("train_graph.py", "train_graph_options_test")


def tiny_config(root, **changes):
    """A 120-step run (2 training envs, 4 evaluation episodes, 16-unit networks) writing under ``root``."""
    return train.Config(
        env=EnvConfig(num_envs=2, eval_episodes=4),
        collector=CollectorConfig(total_frames=120, steps_per_batch=10, warmup_frames=20, eval_interval=120),
        buffer=train.BufferConfig(batch_size=8), network=train.GraphNetworkConfig(num_cells=16, depth=1),
        logger=LoggerConfig(root=str(root), progress=False), transfer_episodes=0, **changes)


@pytest.mark.slow
def test_frozen_evaluators_keep_their_initial_networks_while_the_agents_learn(tmp_path):
    """--evaluator.no-learn (the authors' untrained Evaluators): after training, the Evaluators' networks equal the
    ones the same seed draws before training, the Evaluator is no learned kind, and the SAC agents did learn."""
    config = tiny_config(tmp_path, internal="sac",
                         evaluator=dataclasses.replace(train.Config().evaluator, learn=False))
    train.main(config)
    (run,) = (tmp_path / "train_graph").iterdir()
    state = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    resolved = train.resolve(config, load_task(config.task, cgraph_envs.make_task))
    task = load_task(resolved.task, cgraph_envs.make_task)
    seed_everything(resolved.seed)
    env = make_env(task, resolved.env, resolved.env.num_envs, seed=10 * resolved.seed,
                   features=task.env_features(resolved.internal, resolved.external))
    fresh = build_graph_agent(resolved, task, env)
    assert "evaluator" not in fresh.kinds and set(fresh.kinds) == {"external", "internal"}
    initial = fresh.controller.state_dict()
    trained = state["controller"]
    evaluator = [key for key in initial if key.startswith("evaluator.actor.net")]
    agents = [key for key in initial if key.startswith("agents.") and ".actor." in key]
    assert evaluator and agents
    for key in evaluator:
        torch.testing.assert_close(trained[key], initial[key], rtol=0, atol=0)
    assert any(not torch.equal(trained[key], initial[key]) for key in agents)



@pytest.mark.parametrize("mode", ["none", "add"])
def test_the_penalty_mode_reaches_the_router(monkeypatch, tmp_path, mode):
    """--penalty-mode is the router's: the run's TransitionRouter is built with it (the modes' effect:
    tests/data/test_router.py)."""
    built = {}
    router = train.TransitionRouter

    def spy(*args, **kwargs):
        built.update(kwargs)
        return router(*args, **kwargs)

    monkeypatch.setattr(train, "TransitionRouter", spy)
    train.main(tiny_config(tmp_path, penalty_mode=mode))
    assert built["penalty_mode"] == mode and built["penalty"] == -1.0
