"""Smoke tests of the training recipes with a tiny budget (CleanRL style): each recipe's command line once in a
subprocess (a real interpreter: its exit status, stdout and stderr), the other runs through the same command line
in this process (no interpreter start and imports per run)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from recipe_loader import load_recipe, run_recipe_cli

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
TINY = [
    "--collector.total-frames", "100", "--collector.steps-per-batch", "10", "--collector.warmup-frames", "20",
    "--collector.eval-interval", "50", "--env.num-envs", "2", "--env.eval-episodes", "4",
    "--network.num-cells", "16", "--network.depth", "1", "--logger.no-progress",
]


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(RECIPES / script), *args], capture_output=True, text=True,
                          timeout=300, check=False)


def _cli_in_process(monkeypatch, script: str, *args: str, starts_at: int | None = None) -> None:
    """``recipes/<script> <args>`` through the recipe's own command line (run_cli), in this process: the same parse
    and the same one-line errors (SystemExit 2) as a new interpreter, without its start. ``starts_at``: assert that
    training starts at this many env steps (a resumed run goes on from its checkpoint; a fresh start of the same
    seed would end the same)."""
    from cgraph_trl.experiments.config import run_cli

    recipe = load_recipe(script)
    if starts_at is not None:
        original = recipe.train_with_progress

        def checked(trainer, **kwargs):
            assert trainer.frames == starts_at, (trainer.frames, starts_at)
            return original(trainer, **kwargs)

        monkeypatch.setattr(recipe, "train_with_progress", checked)
    monkeypatch.setattr(sys, "argv", [script, *args])
    run_cli(recipe.main, recipe.Config)


def _only_run_dir(root: Path, recipe: str) -> Path:
    runs = list((root / recipe).iterdir())
    assert len(runs) == 1, runs
    return runs[0]




@pytest.mark.parametrize("script", ["train_graph.py", "train_sac.py"])
def test_help_lists_the_config_groups(script, capsys):
    """--help works (exit 0) and documents the nested, kebab-case groups (the recipe's command line, in this
    process; a real interpreter runs each recipe below)."""
    assert run_recipe_cli(script, "--help") == 0
    out = capsys.readouterr().out
    for flag in ("--collector.total-frames", "--buffer.batch-size", "--optim.lr", "--network.num-cells",
                 "--logger.root", "--resume"):
        assert flag in out, flag


@pytest.mark.slow
def test_graph_recipe_with_qp_writes_the_run_outputs_and_resumes(tmp_path, monkeypatch, capsys):
    """A 100-step QP graph run (categorical Evaluators, semi-MDP option discount) writes config, events, checkpoint,
    curve and summary; resuming it at its cap trains nothing and rewrites the same summary; --extend-to 160 adds the
    evaluation at 160 to the same curve; a lower cap is refused; inspect_critics.py reads its checkpoint. The run is
    the recipe's command line in a real interpreter; the rest goes through the same command lines in this process.
    (A run resumed mid-run against the uninterrupted one: tests/recipes/test_train_graph_resume.py and the SIGINT
    test below.)"""
    result = _run("train_graph.py", *TINY, "--internal", "qp", "--evaluator.policy", "categorical", "--option-discount",
                  "smdp", "--buffer.batch-size", "8", "--logger.root", str(tmp_path))
    assert result.returncode == 0, result.stderr[-3000:]
    run_dir = _only_run_dir(tmp_path, "train_graph")
    outputs = ("config.json", "summary.json", "learning_curve.png", "checkpoint.pt", "episode.gif", "episode_nodes.png")
    for name in outputs:
        assert (run_dir / name).is_file(), name
    assert list(run_dir.glob("events.out.tfevents.*"))
    config = json.loads((run_dir / "config.json").read_text())
    assert config["internal"] == "qp" and config["evaluator"]["policy"] == "categorical"
    assert config["option_discount"] == "smdp"
    assert config["collector"]["total_frames"] == 100
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 100 and summary["eval_steps"] == [60, 100]  # batches of 20 steps
    assert '"steps_to_solve"' in result.stdout  # the summary is printed

    _cli_in_process(monkeypatch, "train_graph.py", "--resume", str(run_dir), starts_at=100)
    assert json.loads((run_dir / "summary.json").read_text()) == summary

    _cli_in_process(monkeypatch, "train_graph.py", "--resume", str(run_dir), "--extend-to", "160", starts_at=100)
    longer = json.loads((run_dir / "summary.json").read_text())
    assert longer["frames"] == 160 and longer["eval_steps"] == [60, 100, 160]
    assert longer["eval_success_rate"][:2] == summary["eval_success_rate"]  # the same curve, continued
    assert longer["eval_mean_return"][:2] == summary["eval_mean_return"]
    assert json.loads((run_dir / "config.json").read_text())["collector"]["total_frames"] == 160
    capsys.readouterr()
    with pytest.raises(SystemExit) as lowered:
        _cli_in_process(monkeypatch, "train_graph.py", "--resume", str(run_dir), "--extend-to", "100")
    assert lowered.value.code == 2 and "would lower the run's cap of 160" in capsys.readouterr().err

    assert run_recipe_cli("studies/inspect_critics.py", str(run_dir), "--last", "30", "--output",
                          str(tmp_path / "critics.json")) == 0
    report = json.loads((tmp_path / "critics.json").read_text())
    buffers = torch.load(run_dir / "checkpoint.pt", weights_only=False)["agents"]["evaluator"]["buffers"]["nodes"]
    stored = {name: node["data"] for name, node in zip(("left", "free", "right"), buffers, strict=True)
              if node["data"] is not None}
    assert report["frames"] == 160 and set(report["nodes"]) == set(stored)
    assert max(float(node["discount_exponent"].max()) for node in stored.values()) > 1  # gamma^T: the flag arrived
    for name, figures in report["nodes"].items():
        recent = stored[name][-30:]
        assert figures["transitions"] == len(recent)
        assert figures["reward"]["min"] == pytest.approx(float(recent["reward"].min()))
        assert sum(figures["share_of_transitions"].values()) == pytest.approx(1.0)
        assert figures["residual_rms"] >= abs(figures["residual_mean"])
        assert set(figures["q_by_goal_class"]) <= {"behind_left", "behind_right", "free"}
    capsys.readouterr()
    assert run_recipe_cli("studies/inspect_critics.py", str(tmp_path)) == 2
    assert "is not a train_graph.py run folder" in capsys.readouterr().err


@pytest.mark.slow
def test_sac_recipe_sb3_preset_writes_the_run_outputs(tmp_path, monkeypatch):
    """A 600-step SAC run with the sb3 preset records batch 200, 5 updates per step and learning_starts 500 in its
    resolved config, and takes its gradient steps: none before 500 env steps, then 5 per env step of every batch
    from the one that reaches 500 (batches of 20: 500, 520, ..., 600), 600 update rounds in all."""
    frames = TINY.index("--collector.total-frames") + 1
    args = [*TINY[:frames], "600", *TINY[frames + 1:]]
    _cli_in_process(monkeypatch, "train_sac.py", *args, "--preset", "sb3", "--logger.root", str(tmp_path))
    run_dir = _only_run_dir(tmp_path, "train_sac")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["buffer"]["batch_size"] == 200 and config["optim"]["updates_per_frame"] == 5.0
    assert config["optim"]["learning_starts"] == 500
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 600 and summary["preset"] == "sb3"
    assert list(run_dir.glob("events.out.tfevents.*")) and (run_dir / "learning_curve.png").is_file()
    events = _events(run_dir)
    rounds = {event.step: event.value for event in events.Scalars("train/update_rounds")}
    assert all(value == 0 for step, value in rounds.items() if step < 500), rounds
    assert sum(rounds.values()) == 5 * (600 - 500 + 20), rounds
    losses = [tag for tag in events.Tags()["scalars"] if tag.startswith("train/loss/internal/")]
    assert losses and min(event.step for event in events.Scalars(losses[0])) >= 500, losses


@pytest.mark.parametrize(("args", "message"), [
    (("--task", "nope"), "unknown task 'nope'"),
    (("--internal", "lqr"), "offers no internal agent 'lqr'"),
    (("--selector", "oracle"), "offers no Selector 'oracle'"),
    (("--env.options", "reset_mode=sideways"), "env option 'reset_mode' must be one of ['fixed', 'sofagym2022']"),
    (("--env.options", "gravity=0"), "has no env option(s) ['gravity']"),
    (("--env.options", "reset_mode"), "env options are key=value strings"),
    (("--resume", "{tmp}/missing"), "cannot resume: no checkpoint at"),
    (("--resume", "{tmp}/corrupt"), "is not a valid checkpoint"),
    (("--extend-to", "10"), "--extend-to raises the cap of a resumed run"),
    (("--evaluator.entropy-fraction", "1.5"), "--evaluator.entropy-fraction must lie in [0, 1)"),
    (("--evaluator.target-twins", "mean"), "--evaluator.target-twins mean needs --evaluator.policy categorical"),
    (("--evaluator.critic-loss", "huber"), "--evaluator.critic-loss huber needs --evaluator.policy categorical"),
    (("--evaluator.critic-lr", "0"), "--evaluator.critic-lr must be > 0, got 0.0"),
    (("--collector.warmup", "rule", "--evaluator.warmup-rule-share", "1.5"),
     "--evaluator.warmup-rule-share must lie in [0, 1], got 1.5"),
])
def test_bad_configuration_and_resume_errors_are_one_line(tmp_path, capsys, monkeypatch, args, message):
    """An unknown task, agent or env option, a resume folder without a checkpoint and a corrupt checkpoint each
    print one 'error: ...' line naming the problem and exit with status 2 (run_cli, as the command line does)."""
    from cgraph_trl.experiments.config import run_cli

    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "checkpoint.pt").write_text("garbage\n")
    (corrupt / "config.json").write_text("{}")
    recipe = load_recipe("train_graph.py")  # in this process: no interpreter start per case
    argv = [arg.format(tmp=tmp_path) for arg in args]
    monkeypatch.setattr(sys, "argv", ["train_graph.py", *argv, "--logger.root", str(tmp_path / "runs")])
    with pytest.raises(SystemExit) as exit_info:
        run_cli(recipe.main, recipe.Config)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err


@pytest.mark.slow
def test_the_command_line_prints_the_error_without_a_traceback(tmp_path):
    """The same through a real interpreter: one line on stderr, exit status 2, no traceback."""
    result = _run("train_sac.py", "--task", "nope", "--logger.root", str(tmp_path))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        "error: unknown task 'nope': choose from " + str(sorted(__import__("cgraph_envs").TASKS))
        + " or give 'package.module:make_task'"]


@pytest.mark.slow
def test_graph_recipe_with_sac_runs_the_transfer_experiment(tmp_path, monkeypatch):
    """With SAC internal agents (warm-up with the task's Evaluator rule in half the environments) the run logs the
    task's evaluation quantities and ends with the swap evaluation: the QP in three node sets and the Evaluator rule
    in the Evaluators' place, each against learned (0 %), with success and return per goal class."""
    from cgraph_envs.cart_stem_contact.graph_task import METRIC_NAMES

    _cli_in_process(monkeypatch, "train_graph.py", *TINY, "--internal", "sac", "--buffer.batch-size", "8",
                    "--collector.warmup", "rule", "--transfer-episodes", "12", "--logger.root", str(tmp_path))
    run_dir = _only_run_dir(tmp_path, "train_graph")
    assert json.loads((run_dir / "config.json").read_text())["collector"]["warmup"] == "rule"
    metrics = {tag.removeprefix("eval/") for tag in _scalar_tags(run_dir)} & set(METRIC_NAMES)
    assert {"final_error/free", "contact_share/free", "free_goals/failed_after_contact"} <= metrics
    transfer = json.loads((run_dir / "summary.json").read_text())["transfer"]
    assert set(transfer) == {"learned", "qp_node_1", "qp_nodes_0_2", "qp_all_nodes", "evaluator_rule"}
    assert transfer["learned"]["return_change_percent"] == 0.0
    for entry in transfer.values():  # reward max(-M, -|x_tip - x_goal|) / M in [-1, 0): -length <= return < 0
        assert -entry["mean_length"] - 1e-4 <= entry["mean_return"] < 0.0 and 0.0 <= entry["success_rate"] <= 1.0
        assert entry["mean_length"] <= 30.0 and (entry["success_rate"] == 0.0 or entry["mean_length"] < 30.0)
        assert set(entry["success_by_goal"]) == set(entry["return_by_goal"]) == {"behind_left", "behind_right", "free"}
        returns = [value for value in entry["return_by_goal"].values() if value is not None]  # None: no such goal
        assert returns and all(-30.0 <= value <= 0.0 for value in returns)
        assert min(returns) <= entry["mean_return"] + 1e-3 and entry["mean_return"] <= max(returns) + 1e-3


@pytest.mark.slow
def test_graph_recipe_stacks_seeds_in_one_process(tmp_path, monkeypatch, capsys):
    """--stack 2 (graph + QP): one process, two runs on the graph's disjoint union, each with its own learning
    curve, summary, nodes, transitions and task quantities per group; agents that read one run's node numbers are
    refused."""
    _cli_in_process(monkeypatch, "train_graph.py", *TINY, "--stack", "2", "--logger.root", str(tmp_path))
    run_dir = _only_run_dir(tmp_path, "train_graph")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["stack"] == 2 and len(summary["groups"]) == 2
    for group in range(2):
        run_summary = json.loads((run_dir / f"run_{group}" / "summary.json").read_text())
        assert run_summary["eval_steps"] == [60, 100] and (run_dir / f"run_{group}" / "learning_curve.png").is_file()
        assert set(run_summary["final_eval_success_by_goal"]) == {"behind_left", "behind_right", "free"}
    tags = _scalar_tags(run_dir)
    for group in range(2):
        assert {f"eval/group_{group}/success_rate", f"node/run_{group}/free/occupancy"} <= tags
        assert any(tag.startswith(f"eval/group_{group}/contact_share/") for tag in tags)
    checkpoint = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    for kind in ("evaluator", "external"):  # run g owns nodes 3g..3g+2: no transition crosses into the other run
        nodes = checkpoint["agents"][kind]["buffers"]["nodes"]
        filled = [(node, stored["data"][:stored["writer"]["_write_count"]])
                  for node, stored in enumerate(nodes) if stored["data"] is not None]
        assert {node // 3 for node, _ in filled} == {0, 1}, kind
        for node, data in filled:
            assert bool((data["node"] == node).all()), (kind, node)
            assert bool((data["next", "node"] // 3 == node // 3).all()), (kind, node)
    capsys.readouterr()
    refused = run_recipe_cli("train_graph.py", *TINY, "--stack", "2", "--internal", "sac", "--collector.warmup",
                             "rule", "--logger.root", str(tmp_path / "refused"))
    assert refused != 0 and "--stack 2 needs --external sac and no --collector.warmup rule" in capsys.readouterr().err


def _events(run_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return accumulator


def _scalar_tags(run_dir: Path) -> set[str]:
    return set(_events(run_dir).Tags()["scalars"])


@pytest.mark.slow
def test_graph_recipe_on_rod_manipulator_logs_options_and_episode_metrics(rod_graph_run):
    """The RodManipulator graph agent (collision Selector, SAC internal agents, expert options) through the generic
    recipe: the run outputs, the expert options' counters per start node, the task's episode metrics and the
    per-goal-class success in TensorBoard, and the swap evaluation (the scripted turn, the Evaluator rule). The run:
    the session's 120-step rod_graph_run (tests/recipes/conftest.py), which test_train_graph_resume.py resumes."""
    run_dir = rod_graph_run.run_dir
    for name in ("config.json", "summary.json", "learning_curve.png", "checkpoint.pt"):
        assert (run_dir / name).is_file(), name
    config = json.loads((run_dir / "config.json").read_text())
    assert (config["task"], config["selector"], config["internal"], config["external"]) == (
        "rod_manipulator", "contact", "sac", "expert")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 120 and summary["eval_steps"] == [60, 120]
    assert all(-1_000.0 < value < 0.0 for value in summary["eval_mean_return"])
    tags = _scalar_tags(run_dir)
    assert "option/from_none/started" in tags
    by_goal = {tag for tag in tags if tag.startswith("eval/success_by_goal/")}  # the classes 2 episodes drew
    classes = ("0-90", "90-180", "180-270", "270-360")
    assert by_goal and by_goal <= {f"eval/success_by_goal/{goals}" for goals in classes}
    assert {"eval/abs_error", "eval/angle_reached_max", "eval/options_per_episode"} <= tags
    assert set(summary["transfer"]) == {"learned", "turn_all_nodes", "evaluator_rule"}
    assert all("abs_error" in entry["metrics"] for entry in summary["transfer"].values())


@pytest.mark.slow
def test_sac_recipe_on_rod_manipulator_without_the_distance_term_and_with_demonstrations(tmp_path, monkeypatch):
    """The one-node SAC baseline on RodManipulator with the reward's distance term switched off by an env option and
    the task's demonstrator playing the warm-up (one 30-action episode per env): its grasp and turn are in the
    buffer, the later (learned) actions are not its, and the actor's cloning of them at the warm-up's end lowered
    the cloning loss."""
    from cgraph_envs.rod_manipulator.experts import SQUEEZE_GRASP

    warmup = TINY.index("--collector.warmup-frames") + 1
    args = [*TINY[:warmup], "60", *TINY[warmup + 1:]]
    _cli_in_process(monkeypatch, "train_sac.py", *args, "--task", "rod_manipulator", "--env.options",
                    "distance_term=false", "--collector.warmup", "demonstrator", "--optim.cloning-steps", "200",
                    "--optim.lr", "1e-3", "--buffer.batch-size", "16", "--logger.root", str(tmp_path))
    run_dir = _only_run_dir(tmp_path, "train_sac")
    config = json.loads((run_dir / "config.json").read_text())
    assert config["task"] == "rod_manipulator" and config["env"]["options"] == ["distance_term=false"]
    assert config["collector"]["warmup"] == "demonstrator" and config["collector"]["warmup_frames"] == 60
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 100 and (run_dir / "learning_curve.png").is_file()
    data = torch.load(run_dir / "checkpoint.pt", weights_only=False)["agents"]["internal"]["buffers"]["nodes"][0]
    action, tot_ang = data["data"]["action"], data["data"]["observation"][:, 21]
    grasping = (action == torch.tensor(SQUEEZE_GRASP[0])).all(-1)
    assert int(grasping[:60].sum()) >= 4 and not grasping[60:].any()  # its first action, twice in each env
    assert float(tot_ang[:60].max()) > 90.0  # the scripted turn turned the bar
    events = _events(run_dir)
    (first,), (last,) = (events.Scalars(f"train/loss/internal/node_0/cloning_{end}") for end in ("first", "last"))
    assert first.step == last.step == 60 and last.value < 0.5 * first.value, (first, last)


def test_a_demonstrator_warmup_needs_a_task_that_offers_one(tmp_path, capsys, monkeypatch):
    """CartStemContact offers no demonstrator: the recipe stops with one line that says so (its command line, in
    this process)."""
    with pytest.raises(SystemExit) as exit_info:
        _cli_in_process(monkeypatch, "train_sac.py", *TINY, "--collector.warmup", "demonstrator", "--logger.root",
                        str(tmp_path))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "offers no demonstrator" in err and err.count("\n") == 1, err


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("internal", ["qp", "sac"])
def test_graph_recipe_trains_and_evaluates_on_cuda(tmp_path, internal):
    """The graph recipe on a CUDA env: a short real training (collector, router, CUDA-graph updates of every learned
    kind), evaluations, the recorded episode and a resume from the checkpoint."""
    result = _run("train_graph.py", *TINY, "--internal", internal, "--buffer.batch-size", "8", "--env.device",
                  "cuda:0", "--transfer-episodes", "8", "--logger.root", str(tmp_path))
    assert result.returncode == 0, result.stderr[-5000:]
    run_dir = _only_run_dir(tmp_path, "train_graph")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 100 and summary["eval_steps"] == [60, 100]
    assert all(-30.0 <= value <= 0.0 for value in summary["eval_mean_return"])
    assert (run_dir / "episode.gif").is_file()
    resumed = _run("train_graph.py", "--resume", str(run_dir), "--extend-to", "140")
    assert resumed.returncode == 0, resumed.stderr[-5000:]
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 140


@pytest.mark.slow
def test_a_graph_run_stopped_by_sigint_leaves_its_checkpoint_dies_by_the_signal_and_resumes(tmp_path, monkeypatch):
    """SIGINT once training runs (its first interval checkpoint written): the recipe stops at a batch boundary,
    writes the checkpoint there, prints one `stopped:` line naming the step and dies by SIGINT, as a runner's time
    limit expects; `--resume` then goes on from that step, mid-run, to the cap and ends with the summary of the
    same command run without a stop (same process, same machine: exactly)."""
    import signal
    import time

    args = [*TINY, "--internal", "qp", "--collector.total-frames", "600", "--logger.checkpoint-interval", "20"]
    process = subprocess.Popen([sys.executable, str(RECIPES / "train_graph.py"), *args,
                                "--logger.root", str(tmp_path / "stopped")], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not list(tmp_path.glob("stopped/train_graph/*/checkpoint.pt")) and time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()[1][-3000:]
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == -signal.SIGINT, stderr[-3000:]
    (line,) = [line for line in stderr.splitlines() if line.startswith("stopped: ")]
    frames = int(line.split(" at ")[1].split(" env steps")[0])
    run_dir = _only_run_dir(tmp_path / "stopped", "train_graph")
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert checkpoint["frames"] == frames and 20 <= frames < 600 and frames % 20 == 0  # batches of 20 env steps
    assert "Traceback" not in stderr and not (run_dir / "summary.json").exists()

    _cli_in_process(monkeypatch, "train_graph.py", "--resume", str(run_dir), starts_at=frames)
    _cli_in_process(monkeypatch, "train_graph.py", *args, "--logger.root", str(tmp_path / "straight"))
    resumed, straight = (json.loads((_only_run_dir(tmp_path / name, "train_graph") / "summary.json").read_text())
                         for name in ("stopped", "straight"))
    assert resumed.pop("run_dir") != straight.pop("run_dir")
    assert resumed["frames"] == 600 and resumed == straight
