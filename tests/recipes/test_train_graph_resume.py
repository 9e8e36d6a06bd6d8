"""train_graph.py resumed equals the uninterrupted run, in this process (no interpreter start per run).

The README's configuration (QP internal agents, SAC external agents, learned Evaluators) with the reference and the
categorical Evaluators: a run stopped mid-run by a signal (as Ctrl-C stops it) and resumed with ``--resume`` ends
with the uninterrupted run's summary and checkpoint; a run that reached its cap and is continued with ``--extend-to``
ends on the same curve too. Same process, same machine: the comparison is exact (``torch.equal``), the
determinism the README promises on one machine.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from recipe_loader import load_recipe
from tensordict import TensorDictBase

from cgraph_trl.errors import TrainingStopped
from cgraph_trl.experiments.config import CollectorConfig, EnvConfig, LoggerConfig

pytestmark = pytest.mark.slow  # recipe runs (tens of seconds together)

FRAMES, STOP_AT = 160, 60
"""Batches of 20 env steps (2 envs x 10), evaluations every 40: the signal comes between two evaluations, after the
warm-up and the first updates."""


def _config(recipe, root: Path, *, evaluator: str, frames: int = FRAMES):
    return recipe.Config(
        internal="qp", evaluator=recipe.EvaluatorConfig(policy=evaluator),
        env=EnvConfig(num_envs=2, eval_episodes=4),
        collector=CollectorConfig(total_frames=frames, steps_per_batch=10, warmup_frames=20, eval_interval=40),
        buffer=recipe.BufferConfig(batch_size=8),
        network=recipe.GraphNetworkConfig(num_cells=16, depth=1),
        logger=LoggerConfig(root=str(root), progress=False, checkpoint_interval=40),
    )


class _SignalAt:
    """A progress-bar stand-in that sends this process SIGINT once the trainer has passed ``frames``: the trainer's
    own handler (installed while it trains, in the main thread) takes it, as it takes Ctrl-C."""

    def __init__(self, trainer, frames: int) -> None:
        self.trainer, self.frames, self.sent = trainer, frames, False

    def update(self, steps: int) -> None:
        if not self.sent and self.trainer.frames >= self.frames:
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)

    def set_postfix(self, postfix: dict) -> None:
        pass


def _only_run_dir(root: Path) -> Path:
    (run_dir,) = (root / "train_graph").iterdir()
    return run_dir


def _summary(run_dir: Path) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    summary.pop("run_dir")
    return summary


def _assert_same(a, b, where: str = "checkpoint") -> None:
    """Two checkpoints (nested dicts, lists, tensors, numbers) are equal, tensors bit for bit."""
    if isinstance(a, TensorDictBase):  # the buffers' storages
        assert isinstance(b, TensorDictBase), where
        _assert_same(a.to_dict(), b.to_dict(), where)
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):  # numpy's RNG state
        assert isinstance(b, np.ndarray) and np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for index, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{index}]")
    else:
        assert a == b, (where, a, b)


def _checkpoint(run_dir: Path) -> dict:
    """The run's checkpoint less what may differ between a resumed and an uninterrupted run: the wall-clock timings
    in the logged history (``time/``) and the torchrl collector's trajectory counter (``("collector", "traj_ids")``,
    numbered anew by a new collector and read by nothing in the kit). Every other logged scalar stays in."""
    state = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)
    state["carrier"] = state["carrier"].exclude(("collector", "traj_ids"))
    history = state["logger"]["history"]
    state["logger"]["history"] = {tag: points for tag, points in history.items() if not tag.startswith("time/")}
    assert len(state["logger"]["history"]) > 20  # losses, evaluations, buffers, counters: a real record
    return state


@pytest.fixture(scope="module")
def recipe():
    return load_recipe("train_graph.py", "train_graph_resume_test")


@pytest.fixture(scope="module")
def straight(recipe, tmp_path_factory):
    """The uninterrupted 160-step run of each Evaluator kind, made once for the module's tests (a function:
    evaluator -> its run folder)."""
    runs: dict[str, Path] = {}

    def run(evaluator: str) -> Path:
        if evaluator not in runs:
            root = tmp_path_factory.mktemp(f"straight_{evaluator}")
            summary = recipe.main(_config(recipe, root, evaluator=evaluator))
            assert summary["frames"] == FRAMES and summary["eval_steps"] == [40, 80, 120, 160]
            runs[evaluator] = _only_run_dir(root)
        return runs[evaluator]

    return run


@pytest.mark.parametrize("evaluator", ["reference", "categorical"])
def test_a_run_stopped_mid_run_and_resumed_equals_the_uninterrupted_run(recipe, straight, tmp_path, monkeypatch,
                                                                       evaluator):
    """SIGINT at 60 of 160 env steps: the run stops at that batch boundary with its checkpoint, and --resume goes
    on to 160 with the uninterrupted run's evaluations, summary and final checkpoint (networks, optimisers, buffers,
    RNG streams, counters), bit for bit."""
    original = recipe.train_with_progress

    def stopped_at(trainer, *, desc, progress):
        return trainer.train(progress=_SignalAt(trainer, STOP_AT)), 0.0

    monkeypatch.setattr(recipe, "train_with_progress", stopped_at)
    with pytest.raises(TrainingStopped, match=f"signal 2 at {STOP_AT} env steps"):
        recipe.main(_config(recipe, tmp_path / "resumed", evaluator=evaluator))
    run_dir = _only_run_dir(tmp_path / "resumed")
    assert _checkpoint(run_dir)["frames"] == STOP_AT and not (run_dir / "summary.json").exists()

    starts: list[int] = []

    def recorded(trainer, **kwargs):
        starts.append(trainer.frames)
        return original(trainer, **kwargs)

    monkeypatch.setattr(recipe, "train_with_progress", recorded)
    resumed = recipe.main(recipe.Config(resume=str(run_dir)))
    assert starts == [STOP_AT]  # it went on from the checkpoint (a fresh start of the same seed would end the same)
    assert resumed["frames"] == FRAMES
    assert json.loads((run_dir / "config.json").read_text())["evaluator"]["policy"] == evaluator
    assert _summary(run_dir) == _summary(straight(evaluator))
    _assert_same(_checkpoint(run_dir), _checkpoint(straight(evaluator)))


def test_extend_to_continues_a_capped_run_on_the_uninterrupted_curve(recipe, straight, tmp_path, monkeypatch):
    """A categorical-Evaluator run capped at 80 env steps, then --resume --extend-to 160, ends with the summary and
    checkpoint of the run capped at 160 from the start; --extend-to below the cap is refused by name."""
    recipe.main(_config(recipe, tmp_path / "extended", evaluator="categorical", frames=FRAMES // 2))
    run_dir = _only_run_dir(tmp_path / "extended")
    assert _checkpoint(run_dir)["frames"] == FRAMES // 2
    starts: list[int] = []
    original = recipe.train_with_progress

    def recorded(trainer, **kwargs):
        starts.append(trainer.frames)
        return original(trainer, **kwargs)

    monkeypatch.setattr(recipe, "train_with_progress", recorded)
    recipe.main(recipe.Config(resume=str(run_dir), extend_to=FRAMES))
    assert starts == [FRAMES // 2]  # it went on from the checkpoint
    assert json.loads((run_dir / "config.json").read_text())["collector"]["total_frames"] == FRAMES
    assert _summary(run_dir) == _summary(straight("categorical"))
    _assert_same(_checkpoint(run_dir), _checkpoint(straight("categorical")))
    with pytest.raises(recipe.ConfigError, match=f"would lower the run's cap of {FRAMES}"):
        recipe.main(recipe.Config(resume=str(run_dir), extend_to=FRAMES // 2))


def test_a_rod_manipulator_run_stopped_mid_run_and_resumed_equals_the_uninterrupted_run(recipe, rod_graph_run,
                                                                                        tmp_path, monkeypatch):
    """The RodManipulator graph agent (collision Selector, SAC internal agents, the expert options): SIGINT at 60 of
    120 env steps, then --resume, ends with the uninterrupted run's summary and checkpoint, the simulator's state
    (bodies, solver history, contacts) included, bit for bit (the uninterrupted run: the session's rod_graph_run,
    tests/recipes/conftest.py)."""
    straight = rod_graph_run.run_dir
    original = recipe.train_with_progress

    def stopped_at(trainer, *, desc, progress):
        return trainer.train(progress=_SignalAt(trainer, STOP_AT)), 0.0

    monkeypatch.setattr(recipe, "train_with_progress", stopped_at)
    with pytest.raises(TrainingStopped, match=f"signal 2 at {STOP_AT} env steps"):
        recipe.main(rod_graph_run.config(recipe, tmp_path / "resumed"))
    run_dir = _only_run_dir(tmp_path / "resumed")
    monkeypatch.setattr(recipe, "train_with_progress", original)
    resumed = recipe.main(recipe.Config(resume=str(run_dir)))
    assert resumed["frames"] == 120 and _checkpoint(run_dir)["frames"] == 120
    assert _summary(run_dir) == _summary(straight)
    _assert_same(_checkpoint(run_dir), _checkpoint(straight))
