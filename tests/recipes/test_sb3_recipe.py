"""recipes/train_sb3_sac.py: Stable-Baselines3's SAC evaluated with the kit's protocol.

Tiny real runs (1,200 env steps, an evaluation every 150 on 10 episodes, 16x16 networks; one in a subprocess, the
resumed one in this process): the run outputs and the kit's TensorBoard tags, its last evaluation against
``evaluate_controller`` called directly on the saved model through SB3's own ``predict``, SB3's time-out handling in
the saved buffer, resume against the same run uninterrupted, and bad input.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from recipe_loader import load_recipe, run_recipe_cli

SCRIPT = Path(__file__).resolve().parents[2] / "recipes" / "train_sb3_sac.py"
TINY = ["--collector.eval-interval", "150", "--env.eval-episodes", "10", "--sac.net-arch", "16", "16",
        "--sac.batch-size", "32", "--sac.buffer-size", "2000", "--logger.checkpoint-interval", "600",
        "--logger.no-progress"]
EVAL_STEPS = [150 * k for k in range(1, 9)]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300,
                          check=False, env={**os.environ, "OMP_NUM_THREADS": "1"})


def _only_run_dir(root: Path) -> Path:
    runs = list((root / "train_sb3_sac").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run "full": 1,200 steps at once, the recipe's command line in a real interpreter. Run "resumed": 600 steps
    (its cap), then --resume --extend-to 1200, through the same command line in this process (one intra-op thread,
    as the interpreter's OMP_NUM_THREADS=1)."""
    root = tmp_path_factory.mktemp("sb3")
    full = _run(*TINY, "--collector.total-frames", "1200", "--logger.root", str(root / "full"))
    assert full.returncode == 0, full.stderr[-3000:]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        recipe = load_recipe("train_sb3_sac.py")
        assert run_recipe_cli(SCRIPT.name, *TINY, "--collector.total-frames", "600", "--logger.root",
                              str(root / "resumed"), recipe=recipe) == 0
        resumed_dir = _only_run_dir(root / "resumed")
        halfway = json.loads((resumed_dir / "summary.json").read_text())
        assert run_recipe_cli(SCRIPT.name, "--resume", str(resumed_dir), "--extend-to", "1200", recipe=recipe) == 0
    finally:
        torch.set_num_threads(threads)
    return SimpleNamespace(full=_only_run_dir(root / "full"), full_stdout=full.stdout, resumed=resumed_dir,
                           halfway=halfway)


@pytest.mark.slow
def test_run_writes_the_kit_outputs_and_tags(runs):
    """summary.json has the kit's keys, the events file the kit's eval/ tags next to SB3's own, one events folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    summary = json.loads((runs.full / "summary.json").read_text())
    keys = {"frames", "evaluations", "final_mean_return", "final_success_rate", "best_success_rate",
            "steps_to_solve", "eval_steps", "eval_mean_return", "eval_success_rate"}
    assert keys <= set(summary)
    assert summary["frames"] == 1200 and summary["eval_steps"] == EVAL_STEPS and summary["evaluations"] == 8
    for name in ("config.json", "learning_curve.png", "model.zip", "replay_buffer.pkl", "checkpoint.pt"):
        assert (runs.full / name).is_file(), name
    events = list(runs.full.glob("**/events.out.tfevents.*"))
    assert {event.parent for event in events} == {runs.full}
    accumulator = EventAccumulator(str(runs.full), size_guidance={"scalars": 0})
    accumulator.Reload()
    tags = set(accumulator.Tags()["scalars"])
    assert {"eval/mean_return", "eval/success_rate", "eval/mean_length", "eval/rolling_success_rate",
            "eval/rolling_mean_return"} <= tags
    assert "train/actor_loss" in tags and "rollout/ep_rew_mean" in tags  # SB3's own, same file
    assert [event.step for event in accumulator.Scalars("eval/success_rate")] == EVAL_STEPS
    assert [event.step for event in accumulator.Scalars("eval/rolling_success_rate")] == [1200]
    assert runs.full_stdout.strip().splitlines()[-1].startswith("not solved (rolling success >= 0.9 over 8 ")


@pytest.mark.slow
def test_last_evaluation_equals_evaluate_controller_on_the_saved_model(runs):
    """The kit's evaluate_controller, run here on the saved model through SB3's public predict(), gives the last
    logged evaluation exactly."""
    import cgraph_envs
    from stable_baselines3 import SAC
    from tensordict.nn import TensorDictModule
    from torchrl.envs import Compose, InitTracker, TransformedEnv

    from cgraph_trl.evaluation import evaluate_controller
    from cgraph_trl.graph import ConfigurationGraph
    from cgraph_trl.modules.controller import HierarchicalController
    from cgraph_trl.modules.selector import RuleSelector
    from cgraph_trl.trainer import TrainerConfig

    model = SAC.load(runs.full / "model.zip", device="cpu")

    class Predict(torch.nn.Module):
        def forward(self, observation):
            action, _ = model.predict(observation.numpy(), deterministic=True)
            return torch.as_tensor(action)

    base = cgraph_envs.make_task("cart_stem_contact").make_env(10, device="cpu", seed=0)
    controller = HierarchicalController(
        ConfigurationGraph([[0]], identifier_dim=1),
        RuleSelector(lambda obs: torch.zeros(obs.shape[0], dtype=torch.long), in_keys=["observation"], num_nodes=1),
        None, [TensorDictModule(Predict(), in_keys=["observation"], out_keys=["action"])], [None],
        action_spec=base.action_spec)
    env = TransformedEnv(base, Compose(InitTracker(), controller.make_primer()))
    scores, _ = evaluate_controller(controller, env, seed=TrainerConfig().eval_seed, max_steps=base.max_episode_steps)
    summary = json.loads((runs.full / "summary.json").read_text())
    assert scores["mean_return"] == summary["final_mean_return"]
    assert scores["success_rate"] == summary["final_success_rate"]
    history = torch.load(runs.full / "checkpoint.pt", weights_only=False)["logger"]["history"]
    assert scores["mean_length"] == history["eval/mean_length"][-1][1]


@pytest.mark.slow
def test_time_outs_reach_the_buffer_as_non_terminal(runs):
    """The env truncates at 30 actions; SB3's buffer marks those dones as time-outs (bootstrapped), successes not."""
    import pickle

    with open(runs.full / "replay_buffer.pkl", "rb") as file:
        buffer = pickle.load(file)
    assert buffer.handle_timeout_termination
    dones, timeouts = buffer.dones[:buffer.pos, 0], buffer.timeouts[:buffer.pos, 0]
    assert timeouts.sum() > 0 and np.all(dones[timeouts > 0] == 1)
    ends = np.flatnonzero(dones)
    lengths = np.diff(np.concatenate([[-1], ends]))
    assert np.all(lengths[timeouts[ends] > 0] == 30) and np.all(lengths[timeouts[ends] == 0] <= 30)


@pytest.mark.slow
def test_resume_continues_the_run_bit_for_bit(runs):
    """600 steps, then --resume --extend-to 1200: the evaluation history continues and ends with the same
    evaluations and the same network parameters as the run of 1,200 steps at once."""
    from stable_baselines3 import SAC

    assert runs.halfway["eval_steps"] == EVAL_STEPS[:4]
    full = json.loads((runs.full / "summary.json").read_text())
    resumed = json.loads((runs.resumed / "summary.json").read_text())
    assert resumed["eval_steps"] == EVAL_STEPS and resumed["frames"] == 1200
    assert resumed["eval_success_rate"][:4] == runs.halfway["eval_success_rate"]
    assert resumed["eval_mean_return"] == full["eval_mean_return"]
    assert resumed["eval_success_rate"] == full["eval_success_rate"]
    a, b = SAC.load(runs.full / "model.zip", device="cpu"), SAC.load(runs.resumed / "model.zip", device="cpu")
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items(), strict=True):
        assert torch.equal(x, y), name
    assert torch.equal(a.log_ent_coef, b.log_ent_coef) and a._n_updates == b._n_updates


def test_stop_after_solved_ends_between_steps(tmp_path):
    """With a perfect policy the run is solved at the 8th evaluation and stops right after the 16th (the kit's
    stop_after_solved=8), logging eval/steps_to_solve."""
    from cgraph_trl.logging import TrainingLogger

    recipe = load_recipe("train_sb3_sac.py")
    logger = TrainingLogger(tmp_path)

    def perfect():
        episodes = {"episode_return": torch.zeros(4), "success": torch.ones(4, dtype=torch.bool),
                    "length": torch.full((4,), 5.0)}
        return {"mean_return": 0.0, "success_rate": 1.0, "mean_length": 5.0}, episodes

    callback = recipe.KitEvaluation(perfect, logger, eval_interval=600, stop_after_solved=8, checkpoint_interval=0,
                                    save=lambda: None)
    callback.model = SimpleNamespace(num_timesteps=0, n_envs=1)
    stopped_at = None
    for step in range(1, 20_000):
        callback.model.num_timesteps = step
        try:
            callback._on_rollout_start()
        except recipe._Stop:
            stopped_at = step
            break
    logger.close()
    assert stopped_at == 16 * 600 and callback.summary()["steps_to_solve"] == 8 * 600
    assert logger.last("eval/steps_to_solve") == 8 * 600 and len(logger.history["eval/success_rate"]) == 16


@pytest.mark.parametrize(("args", "message"), [
    (["--task", "no_such_task"], "unknown task 'no_such_task'"),
    (["--total-frames", "-5"], "--collector.total-frames must be an integer >= 1, got -5"),
])
def test_bad_input_is_one_line_and_a_non_zero_exit(tmp_path, capsys, monkeypatch, args, message):
    """Through the recipe's own command line (run_cli), in this process: one 'error: ...' line, exit status 2, no
    run folder (a real interpreter prints the same: tests/recipes/test_recipes_smoke.py)."""
    from cgraph_trl.experiments.config import run_cli

    recipe = load_recipe("train_sb3_sac.py")
    monkeypatch.setattr(sys, "argv", ["train_sb3_sac.py", *args, "--logger.root", str(tmp_path)])
    with pytest.raises(SystemExit) as exit_info:
        run_cli(recipe.main, recipe.Config, prog=recipe.RECIPE)
    assert exit_info.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not list(tmp_path.iterdir())  # no run folder
