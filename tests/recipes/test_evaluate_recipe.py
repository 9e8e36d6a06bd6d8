"""recipes/evaluate.py on a saved train_graph.py run, trained here in this process (160 env steps of the default
CartStemContact task with QP internal agents): its evaluation equals training's last one, ``--goal`` plays the goals
asked and writes their GIFs and node traces, ``--transfer`` writes the transfer experiment, and bad input is refused
with one line naming the problem."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cgraph_envs
import imageio.v3 as iio
import pytest
import torch
from recipe_loader import load_recipe

from cgraph_trl.errors import ConfigError
from cgraph_trl.experiments.config import CollectorConfig, EnvConfig, LoggerConfig, run_cli
from cgraph_trl.experiments.graph_agent import GraphRunConfig
from cgraph_trl.experiments.run_folder import load_config, save_config, write_summary


@pytest.fixture(scope="module")
def recipe():
    return load_recipe("evaluate.py", "evaluate_recipe_test")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A 160-step QP run (evaluations of 12 fixed episodes every 40 env steps, the last at 160: the checkpoint's)."""
    train = load_recipe("train_graph.py", "train_graph_for_evaluate_test")
    root = tmp_path_factory.mktemp("runs")
    train.main(train.Config(
        internal="qp", env=EnvConfig(num_envs=2, eval_episodes=12),
        collector=CollectorConfig(total_frames=160, steps_per_batch=10, warmup_frames=20, eval_interval=40),
        buffer=train.BufferConfig(batch_size=8), network=train.GraphNetworkConfig(num_cells=16, depth=1),
        logger=LoggerConfig(root=str(root), progress=False, checkpoint_interval=40)))
    (run,) = (root / "train_graph").iterdir()
    return run


def _cli(monkeypatch, recipe, *args: str) -> None:
    """``recipes/evaluate.py <args>`` through its command line (run_cli), in this process."""
    monkeypatch.setattr(sys, "argv", ["evaluate.py", *args])
    run_cli(recipe.main, recipe.Config)


@pytest.mark.slow
def test_the_evaluation_equals_the_last_evaluation_of_training(recipe, run_dir, tmp_path):
    """evaluation.json holds what training's last evaluation (in the checkpoint, at its 160 env steps) gives: the
    same success, overall and by goal class, the same returns, node occupancy and task metrics on the same fixed
    episodes; the run folder is left as it was."""
    before = {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()}
    result = recipe.main(recipe.Config(run=run_dir, out=tmp_path / "out"))
    evaluation = json.loads((tmp_path / "out" / "evaluation.json").read_text())
    assert evaluation == json.loads(json.dumps(result["evaluation"]).replace("NaN", "null"))
    state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert state["frames"] == state["evaluations"]["steps"][-1] == evaluation["frames"] == 160
    task = cgraph_envs.make_task("cart_stem_contact")
    write_summary(tmp_path / "training.json", recipe.evaluation_figures(task, state["last_eval"]))
    training = json.loads((tmp_path / "training.json").read_text())
    assert {key: evaluation[key] for key in training} == training
    summary = json.loads((run_dir / "summary.json").read_text())
    assert evaluation["success_rate"] == summary["final_success_rate"]
    assert evaluation["mean_return"] == pytest.approx(summary["final_mean_return"], rel=1e-6, abs=1e-6)
    assert evaluation["success_by_goal"] == summary["final_eval_success_by_goal"]
    assert evaluation["episodes"] == 12 and evaluation["eval_seed"] == 1_000_003
    assert sum(evaluation["node_occupancy"].values()) == pytest.approx(1.0)
    assert set(evaluation["node_occupancy"]) == {"left", "free", "right"}
    assert {path.name: path.read_bytes() for path in run_dir.iterdir() if path.is_file()} == before


@pytest.mark.slow
def test_goals_write_a_gif_and_a_node_trace_each_with_the_goal_asked(recipe, run_dir, tmp_path, monkeypatch, capsys):
    """--goal -4.5 2 (command line, negative goal included) plays one episode per goal: its GIF, node timeline and
    trace, whose goal, goal class and positions are those of the goal
    asked; --no-fixed writes no evaluation.json."""
    out = tmp_path / "goals"
    _cli(monkeypatch, recipe, str(run_dir), "--no-fixed", "--goal", "-4.5", "2", "--out", str(out))
    printed = capsys.readouterr().out
    assert not (out / "evaluation.json").exists()
    for asked, label, goal_class in ((-4.5, "-4.5", "behind_left"), (2.0, "2", "free")):
        assert f"goal {label}: " in printed
        trace = json.loads((out / f"goal_{label}_nodes.json").read_text())
        assert trace["goal_asked"] == trace["goal"] == asked and trace["goal_class"] == goal_class
        assert len(trace["steps"]) == trace["length"] and 1 <= trace["length"] <= 30
        assert all(step["positions"]["x_goal"] == asked for step in trace["steps"])  # observation entry 7
        assert {step["node"] for step in trace["steps"]} <= {"left", "free", "right"}
        assert trace["options_started"] == sum(step["option_started"] for step in trace["steps"])
        for step in trace["steps"]:
            assert (step["option_goal"] is not None) == step["in_option"]
            assert not step["option_started"] or step["in_option"]
        frames = iio.imread(out / f"goal_{label}.gif", index=None)
        # one frame after the reset and one per action, less those Pillow merges into an identical predecessor
        assert 2 <= frames.shape[0] <= trace["length"] + 1 and frames.shape[-1] in (3, 4)
        assert (out / f"goal_{label}_nodes.png").stat().st_size > 0
    again = tmp_path / "again"  # seeded and deterministic: the same episode again
    recipe.main(recipe.Config(run=run_dir, fixed=False, goal=(-4.5,), out=again))
    assert (again / "goal_-4.5_nodes.json").read_text() == (out / "goal_-4.5_nodes.json").read_text()


@pytest.mark.slow
def test_transfer_writes_the_transfer_experiment(recipe, run_dir, tmp_path):
    """--transfer on a QP run: the learned agent and the task's Evaluator rule on the transfer's fixed episodes
    (no internal swaps: the run's internal agents are not SAC)."""
    recipe.main(recipe.Config(run=run_dir, fixed=False, transfer=True, transfer_episodes=6, out=tmp_path))
    transfer = json.loads((tmp_path / "transfer.json").read_text())
    assert transfer["frames"] == 160 and set(transfer) == {"frames", "learned", "evaluator_rule"}
    assert transfer["learned"]["return_change_percent"] == 0.0
    for entry in (transfer["learned"], transfer["evaluator_rule"]):
        assert 0.0 <= entry["success_rate"] <= 1.0 and entry["mean_length"] <= 30.0
        assert set(entry["success_by_goal"]) == {"behind_left", "behind_right", "free"}


@pytest.mark.slow
@pytest.mark.parametrize(("args", "message"), [
    (("--goal", "7"), "--goal: goals [7.0] lie outside [-6, 6] cm"),
    (("--goal", "1", "1.0"), "--goal lists ['1'] more than once"),
    (("--goal", "inf"), "--goal takes finite numbers"),
    (("--episodes", "0"), "--episodes must be a positive number of episodes"),
])
def test_bad_goals_on_a_saved_run_are_one_line_errors(recipe, run_dir, tmp_path, monkeypatch, capsys, args,
                                                      message):
    with pytest.raises(SystemExit) as exit_info:
        _cli(monkeypatch, recipe, str(run_dir), *args, "--out", str(tmp_path))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not list(tmp_path.iterdir())  # refused before anything is written


def _folder(tmp_path: Path, *, config: dict | None = None, checkpoint: bool = True) -> Path:
    folder = tmp_path / "run"
    folder.mkdir()
    if checkpoint:
        (folder / "checkpoint.pt").write_text("garbage\n")
    if config is not None:
        (folder / "config.json").write_text(json.dumps(config))
    return folder


@pytest.mark.parametrize(("setup", "args", "message"), [
    ({"checkpoint": False, "config": {}}, (), "is not a saved train_graph.py run: no checkpoint at"),
    ({"config": None}, (), "is not a saved train_graph.py run: no config.json in"),
    ({"config": {"preset": "sb3"}}, (), "is not a train_graph.py run's config"),
    ({"config": {"stack": 2}}, (), "stacks 2 runs (--stack 2); evaluate.py evaluates one run"),
    ({"config": {}}, (), "is not a valid checkpoint"),
    ({"config": {}}, ("--no-fixed",), "nothing to evaluate: --no-fixed needs --goal, --transfer or --export"),
])
def test_a_folder_that_is_not_a_saved_run_is_a_one_line_error(recipe, tmp_path, monkeypatch, capsys, setup, args,
                                                              message):
    """No checkpoint, no config.json, another recipe's config, a stacked run, a corrupt checkpoint, nothing to do:
    each is one 'error: ...' line and exit status 2."""
    folder = _folder(tmp_path, **setup)
    with pytest.raises(SystemExit) as exit_info:
        _cli(monkeypatch, recipe, str(folder), *args)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.startswith("error: ") and message in err and err.count("\n") == 1, err


def test_a_task_whose_env_cannot_set_a_goal_is_named(recipe, tmp_path):
    task = cgraph_envs.make_task("cart_stem_contact")
    with pytest.raises(ConfigError, match="task 'cart_stem_contact''s env \\(object\\) offers no way to set a goal"):
        recipe.check_goals(recipe.Config(run=tmp_path, goal=(1.0,)), task, object())


def test_a_config_of_an_older_run_with_the_retired_transfer_only_flag_still_loads(tmp_path):
    """Runs written before the transfer experiment moved to evaluate.py hold "transfer_only" in config.json: it is
    skipped (they resume and evaluate), while a setting that no version had is still refused."""
    save_config(tmp_path / "config.json", GraphRunConfig(seed=3))
    saved = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**saved, "transfer_only": False}))
    assert load_config(GraphRunConfig, tmp_path / "config.json") == GraphRunConfig(seed=3)
    (tmp_path / "config.json").write_text(json.dumps({**saved, "transfer_everything": True}))
    with pytest.raises(ConfigError, match="transfer_everything"):
        load_config(GraphRunConfig, tmp_path / "config.json")


@pytest.mark.slow
def test_an_exported_policy_folder_plays_as_the_run_without_its_training_state(recipe, run_dir, tmp_path):
    """--export writes config.json and a checkpoint of the controller alone (no critics, optimisers, buffers:
    smaller than the run's), which evaluate.py plays with the run's evaluation, to the figure; exporting onto the
    run folder is refused."""
    recipe.main(recipe.Config(run=run_dir, fixed=False, export=tmp_path / "policy"))
    saved = torch.load(tmp_path / "policy" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert set(saved) == {"format", "frames", "controller"} and saved["frames"] == 160
    assert (tmp_path / "policy" / "checkpoint.pt").stat().st_size < (run_dir / "checkpoint.pt").stat().st_size
    played = recipe.main(recipe.Config(run=tmp_path / "policy", out=tmp_path / "played"))
    original = recipe.main(recipe.Config(run=run_dir, out=tmp_path / "original"))
    assert json.dumps(played["evaluation"]["success_by_goal"]) == json.dumps(original["evaluation"]["success_by_goal"])
    assert played["evaluation"]["mean_return"] == original["evaluation"]["mean_return"]
    with pytest.raises(ConfigError, match="the run folder itself"):
        recipe.main(recipe.Config(run=run_dir, fixed=False, export=run_dir))
