"""Evaluation: deterministic rollouts of a controller on fixed episodes, and the record of a run's evaluations.

The protocol (docs/method.md#evaluation-protocol): every ``eval_interval`` training env steps, one batch of fixed
evaluation episodes (the same seed every time) with deterministic policies; "steps to solve" is the first training
step at which the rolling mean (window 8 evaluations) of the success rate reaches 0.9. :func:`rollout` is the one
rollout of the kit: evaluation scores, the per-episode trace the views read, and the frames of a recorded episode all
come from it.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from cgraph_trl.logging import rolling_mean
from cgraph_trl.modules.controller import HierarchicalController

__all__ = ["EvaluationRecord", "evaluate_controller", "evaluation_mode", "rollout", "steps_to_solve"]


def steps_to_solve(steps: Sequence[int], success_rates: Sequence[float], *, window: int = 8,
                   threshold: float = 0.9) -> int | None:
    """The first training step whose rolling mean success rate (full windows of ``window`` evaluations) reaches
    ``threshold``; None if it never does (docs/method.md#decision-6-evaluation)."""
    for step, value in zip(steps, rolling_mean(success_rates, window), strict=True):
        if not math.isnan(value) and value >= threshold - 1e-12:
            return int(step)
    return None


@contextlib.contextmanager
def evaluation_mode(controller: HierarchicalController) -> Iterator[None]:
    """Deterministic policies, no random phase, no logging counters, and the caller's CPU RNG streams untouched."""
    random_phase, track = controller.random_phase, controller.track_counters
    controller.random_phase, controller.track_counters = False, False
    try:
        with torch.random.fork_rng(devices=[]), set_exploration_type(ExplorationType.DETERMINISTIC):
            yield
    finally:
        controller.random_phase, controller.track_counters = random_phase, track


@torch.no_grad()
def rollout(controller: HierarchicalController, env: EnvBase, *, seed: int, max_steps: int,
            render_index: int | None = None,
            trace_keys: Sequence[str] = ()) -> tuple[dict[str, float], dict[str, torch.Tensor], list[Any]]:
    """One batch of evaluation episodes: ``env`` reseeded with ``seed`` (the same episodes every time), run under
    :func:`evaluation_mode` until every episode ended or ``max_steps`` actions.

    Args:
        controller: The controller to evaluate.
        env: A batched env wrapped with ``InitTracker`` and the controller's primer; one episode per environment.

    Keyword Args:
        seed: Seed of ``env`` before its reset.
        max_steps: Actions at most per episode.
        render_index: Also return the pictures of this episode (the base env's ``render(index)``), one after the
            reset and one per action until it ends.
        trace_keys: Env entries also recorded before each action (e.g. a simulated contact label a task's
            episode metrics read), each [episodes, steps, ...] in ``episodes``.

    Returns:
        ``scores``: ``mean_return``, ``success_rate`` and ``mean_length`` [actions]; ``episodes``: the trace of
        every episode, ``node``, ``in_option``, ``observation`` [episodes, steps, ...] (before each action),
        ``final_observation`` [episodes, obs_dim] (after the last action), ``length``, ``success`` and
        ``episode_return`` [episodes]; ``frames``: the pictures (empty without ``render_index``).
    """
    base = getattr(env, "base_env", env)
    frames: list[Any] = []
    with evaluation_mode(controller):
        env.set_seed(seed)
        td = env.reset()
        n = td.batch_size[0]
        alive = torch.ones(n, dtype=torch.bool)
        returns, success, length = torch.zeros(n), torch.zeros(n, dtype=torch.bool), torch.zeros(n)
        trace: dict[str, list[torch.Tensor]] = {key: [] for key in ("node", "in_option", "observation",
                                                                      *trace_keys)}
        final = None
        if render_index is not None:
            frames.append(base.render(render_index))
        for _ in range(max_steps):
            td = controller(td)
            trace["node"].append(td.get("node").cpu())
            trace["in_option"].append(td.get(("option", "active")).cpu())
            trace["observation"].append(td.get("observation").cpu())
            for key in trace_keys:
                trace[key].append(td.get(key).cpu())
            td = env.step(td)
            next_observation = td.get(("next", "observation")).cpu()
            final = next_observation.clone() if final is None else torch.where(alive[:, None], next_observation, final)
            if render_index is not None and bool(alive[render_index]):
                frames.append(base.render(render_index))
            reward = td.get(("next", "reward")).reshape(n).cpu()
            returns += torch.where(alive, reward, 0.0)
            length += alive.float()
            success |= alive & td.get(("next", "terminated")).reshape(n).cpu()
            alive &= ~td.get(("next", "done")).reshape(n).cpu()
            if not bool(alive.any()):
                break
            td = step_mdp(td)
    episodes = {name: torch.stack(values, dim=1) for name, values in trace.items()}
    episodes.update(length=length, success=success, episode_return=returns, final_observation=final)
    scores = {"mean_return": float(returns.mean()), "success_rate": float(success.float().mean()),
              "mean_length": float(length.mean())}
    return scores, episodes, frames


def evaluate_controller(controller: HierarchicalController, env: EnvBase, *, seed: int, max_steps: int,
                        trace_keys: Sequence[str] = ()) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
    """:func:`rollout`'s scores and episode trace (no pictures)."""
    scores, episodes, _ = rollout(controller, env, seed=seed, max_steps=max_steps, trace_keys=trace_keys)
    return scores, episodes


class EvaluationRecord:
    """The evaluations of G stacked runs: scores per evaluation and run, and steps to solve.

    Args:
        stack: Runs stacked in the trainer (their evaluation episodes are contiguous blocks of the batch).

    Keyword Args:
        window: Rolling window [evaluations].
        threshold: Rolling success rate that counts as solved.
    """

    def __init__(self, stack: int, *, window: int, threshold: float) -> None:
        self.stack, self.window, self.threshold = stack, window, threshold
        self.steps: list[int] = []
        self.returns: list[list[float]] = []  # [evaluation][group]
        self.success: list[list[float]] = []
        self.solved_at: list[int | None] = [None] * stack

    def add(self, frames: int, episodes: Mapping[str, torch.Tensor]) -> dict[str, float]:
        """Records one evaluation at ``frames`` training env steps; returns its TensorBoard scalars (per group
        ``eval/...`` or ``eval/group_<g>/...``)."""
        per_group = {name: episodes[key].float().view(self.stack, -1).mean(1).tolist()
                     for name, key in (("mean_return", "episode_return"), ("success_rate", "success"),
                                       ("mean_length", "length"))}
        self.steps.append(frames)
        self.returns.append(per_group["mean_return"])
        self.success.append(per_group["success_rate"])
        scalars: dict[str, float] = {}
        for group in range(self.stack):
            prefix = "eval" if self.stack == 1 else f"eval/group_{group}"
            scalars.update({f"{prefix}/{name}": values[group] for name, values in per_group.items()})
            success, returns = self.curve(self.success, group), self.curve(self.returns, group)
            rolling_success = rolling_mean(success[-self.window:], self.window)[-1]
            if not math.isnan(rolling_success):
                scalars[f"{prefix}/rolling_success_rate"] = rolling_success
                scalars[f"{prefix}/rolling_mean_return"] = rolling_mean(returns[-self.window:], self.window)[-1]
            if self.solved_at[group] is None:
                self.solved_at[group] = steps_to_solve(self.steps, success, window=self.window,
                                                       threshold=self.threshold)
            if self.solved_at[group] is not None:
                scalars[f"{prefix}/steps_to_solve"] = self.solved_at[group]
        if self.stack > 1:
            scalars.update({f"eval/{name}": float(np.mean(values)) for name, values in per_group.items()})
        return scalars

    @staticmethod
    def curve(values: Sequence[Sequence[float]], group: int) -> list[float]:
        """One group's column of a per-evaluation, per-group record."""
        return [row[group] for row in values]

    def stopped(self, margin: int | None) -> bool:
        """Every run solved, and ``margin`` evaluations have run since the last of them solved (None: never)."""
        if margin is None or any(solved is None for solved in self.solved_at):
            return False
        last = max(self.steps.index(solved) for solved in self.solved_at)
        return len(self.steps) - 1 - last >= margin

    def summary(self, group: int) -> dict[str, Any]:
        """One run's evaluations, final and best scores, and steps to solve (None if unsolved)."""
        success, returns = self.curve(self.success, group), self.curve(self.returns, group)
        return {
            "evaluations": len(self.steps),
            "final_mean_return": returns[-1] if returns else None,
            "final_success_rate": success[-1] if success else None,
            "best_success_rate": max(success) if success else None,
            "steps_to_solve": self.solved_at[group],
            "eval_steps": list(self.steps),
            "eval_mean_return": returns,
            "eval_success_rate": success,
        }

    def state_dict(self) -> dict[str, Any]:
        """The record, as plain lists."""
        return {"steps": list(self.steps), "returns": self.returns, "success": self.success,
                "solved_at": list(self.solved_at)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`.

        Raises:
            ValueError: The record holds another number of runs.
        """
        if len(state["solved_at"]) != self.stack:
            raise ValueError(f"the checkpoint holds {len(state['solved_at'])} runs, this trainer has "
                             f"stack={self.stack}")
        self.steps = list(state["steps"])
        self.returns = [list(row) for row in state["returns"]]
        self.success = [list(row) for row in state["success"]]
        self.solved_at = list(state["solved_at"])
